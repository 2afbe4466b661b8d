// Backward of resample, main kernel: one thread per block of RBP consecutive children
// (lib/resample_bwd_io.wgsl), so a trajectory spreads over many workgroups. The systematic
// ancestors are sorted, so the children of ancestor j are one contiguous range. Each thread
// sums the ranges in its block in child order and writes the ancestors whose ranges end inside
// it; a range that began in an earlier block leaves its sums as the block's head, and a range
// that began here and runs on past the block leaves them as its tail, for resample_bwd_tail to
// finish (no atomics, deterministic, and a heavy ancestor's many children are spread over
// many threads). Gradients flow through W and q, not through the discrete choice.
#include "model_header"
#include "lib/common.wgsl"

@group(0) @binding(1) var<storage, read_write> lw_prev: array<f32>;
@group(0) @binding(2) var<storage, read_write> anc: array<u32>;
@group(0) @binding(3) var<storage, read_write> lwt: array<f32>;
@group(0) @binding(4) var<storage, read_write> flags: array<u32>;
@group(0) @binding(5) var<storage, read_write> du: array<f32>;
@group(0) @binding(6) var<storage, read_write> gpar: array<PX>;
@group(0) @binding(7) var<storage, read_write> dx_prev: array<PX>;
@group(0) @binding(8) var<storage, read_write> dlw_prev: array<f32>;
@group(0) @binding(9) var<storage, read_write> rbsum: array<f32>;
@group(0) @binding(10) var<storage, read_write> rbblk: array<f32>;
@group(0) @binding(11) var<storage, read_write> rbidx: array<u32>;

// dL/dparent and dL/dx_{t-1} as vec2 where D is even (generated for the header's D)
#include "lib/pvec_rbwd"
#include "lib/resample_bwd_io.wgsl"

const NONE: u32 = 0xffffffffu;

// Ancestors z0 .. z1 - 1 have no children.
fn ancestors_zero(base: u32, z0: u32, z1: u32) {
    var zero: array<f32, D>;
    for (var z = z0; z < z1; z++) {
        px_store_dx_prev(base + z, zero);
        dlw_prev[base + z] = 0.0;
    }
}

// Sums and g of a partial range at offset `at` of block record `r`.
fn part_save(r: u32, at: u32, acc: array<f32, D>, g: f32) {
    let o = r * RB_STRIDE + at;
#unroll k D
    rbblk[o + {k}u] = acc[{k}];
#end
    rbblk[o + D] = g;
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let n = P.n;
    let nb = (n + RBP - 1u) / RBP;
    let gid = flat_wg(wid, nwg) * 64u + li;
    if gid >= P.b * nb {
        return;
    }
    let b = gid / nb;
    let blk = gid % nb;
    let base = b * n;
    let lo = blk * RBP;
    let hi = min(lo + RBP, n);
    if flags[(P.t - 1u) * P.b + b] == 0u {
        for (var i = lo; i < hi; i++) {
            px_store_dx_prev(base + i, px_load_gpar(base + i));
            dlw_prev[base + i] = du[base + i];
        }
        return;
    }
    let sum_dl = rbsum[b];
    // unrolled (see the preprocessor): constant indices keep acc in registers
    var acc: array<f32, D>;
    var g = 0.0;
    var cur = NONE;
    var owned = false;
    var head_cont = false;
    var tail_open = false;
    var prev = NONE;
    if lo > 0u {
        prev = anc[base + lo - 1u];
    }
    for (var i = lo; i < hi; i++) {
        let a = anc[base + i];
        if a != cur {
            if i > lo {
                // the range [.., i) ends inside the block
                if owned {
                    ancestor_write(base, n, cur, acc, g);
                } else {
                    part_save(gid, 0u, acc, g);
                }
            }
            owned = !(i == lo && a == prev);
            if owned {
                // the childless ancestors between the previous range and this one
                var last = prev;
                if i > lo {
                    last = cur;
                }
                ancestors_zero(base, last + 1u, a);
            }
            cur = a;
#unroll k D
            acc[{k}] = 0.0;
#end
            g = 0.0;
        }
        let gp = px_load_gpar(base + i);
#unroll k D
        acc[{k}] += gp[{k}];
#end
        g += du[base + i] - exp(lwt[base + i]) * sum_dl;
    }
    let cont = hi < n && anc[base + hi] == cur;
    if owned {
        if cont {
            tail_open = true;
            part_save(gid, D + 1u, acc, g);
            rbidx[3u * gid + 2u] = cur;
        } else {
            ancestor_write(base, n, cur, acc, g);
        }
    } else {
        part_save(gid, 0u, acc, g);
        head_cont = cont;
    }
    if hi == n {
        ancestors_zero(base, cur + 1u, n);
    }
    rbidx[3u * gid] = select(0u, 1u, head_cont);
    rbidx[3u * gid + 1u] = select(0u, 1u, tail_open);
}
