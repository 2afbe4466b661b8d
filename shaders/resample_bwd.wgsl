// Backward of resample, per trajectory (one workgroup each). The systematic ancestors are
// sorted, so the children of ancestor j are one contiguous range; each range is summed by one
// thread in child order (no atomics, deterministic). Gradients flow through W and q, not
// through the discrete choice.
#include "model_header"
#include "lib/common.wgsl"
#include "lib/reduce.wgsl"

@group(0) @binding(1) var<storage, read_write> lw_prev: array<f32>;
@group(0) @binding(2) var<storage, read_write> anc: array<u32>;
@group(0) @binding(3) var<storage, read_write> lwt: array<f32>;
@group(0) @binding(4) var<storage, read_write> flags: array<u32>;
@group(0) @binding(5) var<storage, read_write> du: array<f32>;
@group(0) @binding(6) var<storage, read_write> gpar: array<f32>;
@group(0) @binding(7) var<storage, read_write> dx_prev: array<f32>;
@group(0) @binding(8) var<storage, read_write> dlw_prev: array<f32>;

// One ancestor's contiguous range of children [c0, c1): dL/dx_{t-1} is the sum of the children's
// dL/dparent, dL/dlog W_{t-1} goes through W and q.
fn ancestor_bwd(base: u32, n: u32, j: u32, c0: u32, c1: u32, sum_dl: f32) {
    var g = 0.0;
    // unrolled (see the preprocessor): constant indices keep acc in registers
    var acc: array<f32, D>;
    for (var i = c0; i < c1; i++) {
        g += du[base + i] - exp(lwt[base + i]) * sum_dl;
        let e = (base + i) * D;
#unroll k D
        acc[{k}] += gpar[e + {k}u];
#end
    }
    let o = (base + j) * D;
#unroll k D
    dx_prev[o + {k}u] = acc[{k}];
#end
    let l = lw_prev[base + j];
    let q = P.alpha * exp(l) + (1.0 - P.alpha) / f32(n);
    dlw_prev[base + j] = g * (1.0 - P.alpha * exp(l) / q);
}

fn ancestor_zero(base: u32, j: u32) {
    let o = (base + j) * D;
#unroll k D
    dx_prev[o + {k}u] = 0.0;
#end
    dlw_prev[base + j] = 0.0;
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let b = flat_wg(wid, nwg);
    if b >= P.b {
        return;
    }
    let n = P.n;
    let base = b * n;
    let per = (n + RWG - 1u) / RWG;
    let lo = min(li * per, n);
    let hi = min(lo + per, n);
    let fl = wg_bcast_u32(li, flags[(P.t - 1u) * P.b + b]);
    if fl == 0u {
        for (var i = lo; i < hi; i++) {
            let e = (base + i) * D;
#unroll k D
            dx_prev[e + {k}u] = gpar[e + {k}u];
#end
            dlw_prev[base + i] = du[base + i];
        }
        return;
    }
    var sl = 0.0;
    for (var i = lo; i < hi; i++) {
        sl += du[base + i];
    }
    let sum_dl = wg_sum(li, sl);
    // One linear pass over this thread's children (no searches): the thread holding a range's
    // first child owns that range (reading past its block if the range runs on) and zeroes the
    // childless ancestors between the previous range and it.
    var c0 = lo;
    if c0 > 0u && c0 < n {
        // skip the tail of a range that began in the previous block
        let prev = anc[base + c0 - 1u];
        while c0 < hi && anc[base + c0] == prev {
            c0++;
        }
    }
    while c0 < hi {
        let j = anc[base + c0];
        var gap_lo = 0u;
        if c0 > 0u {
            gap_lo = anc[base + c0 - 1u] + 1u;
        }
        for (var z = gap_lo; z < j; z++) {
            ancestor_zero(base, z);
        }
        var c1 = c0 + 1u;
        while c1 < n && anc[base + c1] == j {
            c1++;
        }
        ancestor_bwd(base, n, j, c0, c1, sum_dl);
        if c1 == n {
            for (var z = j + 1u; z < n; z++) {
                ancestor_zero(base, z);
            }
        }
        c0 = c1;
    }
}
