// Backward of resample, per trajectory (one workgroup each). The systematic ancestors are
// sorted, so the children of ancestor j are one contiguous range, found by binary search; each
// ancestor sums its own range (no atomics, deterministic). Gradients flow through W and q, not
// through the discrete choice.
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

// First child index i in [0, n] with anc[i] >= j.
fn lower_bound(base: u32, n: u32, j: u32) -> u32 {
    var a = 0u;
    var z = n;
    while a < z {
        let mid = (a + z) / 2u;
        if anc[base + mid] < j {
            a = mid + 1u;
        } else {
            z = mid;
        }
    }
    return a;
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let b = flat_wg(wid, nwg);
    if b >= P.b {
        return;
    }
    let n = P.n;
    let d = P.d;
    let base = b * n;
    let per = (n + RWG - 1u) / RWG;
    let lo = min(li * per, n);
    let hi = min(lo + per, n);
    let fl = wg_bcast_u32(li, flags[(P.t - 1u) * P.b + b]);
    if fl == 0u {
        for (var i = lo; i < hi; i++) {
            for (var k = 0u; k < d; k++) {
                dx_prev[(base + i) * d + k] = gpar[(base + i) * d + k];
            }
            dlw_prev[base + i] = du[base + i];
        }
        return;
    }
    var sl = 0.0;
    for (var i = lo; i < hi; i++) {
        sl += du[base + i];
    }
    let sum_dl = wg_sum(li, sl);
    let nf = f32(n);
    for (var j = lo; j < hi; j++) {
        let c0 = lower_bound(base, n, j);
        let c1 = lower_bound(base, n, j + 1u);
        var g = 0.0;
        for (var i = c0; i < c1; i++) {
            g += du[base + i] - exp(lwt[base + i]) * sum_dl;
        }
        for (var k = 0u; k < d; k++) {
            var acc = 0.0;
            for (var i = c0; i < c1; i++) {
                acc += gpar[(base + i) * d + k];
            }
            dx_prev[(base + j) * d + k] = acc;
        }
        let l = lw_prev[base + j];
        let q = P.alpha * exp(l) + (1.0 - P.alpha) / nf;
        dlw_prev[base + j] = g * (1.0 - P.alpha * exp(l) / q);
    }
}
