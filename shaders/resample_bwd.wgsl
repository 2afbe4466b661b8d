// Backward of resample, per trajectory (one workgroup each). The systematic ancestors are
// sorted, so the children of ancestor j are one contiguous range. Each thread sums the ranges in
// its own block of children in child order; a range that runs on past the block is finished
// by the thread holding its first child, which adds the partial sums the following threads left
// in workgroup memory, in thread order (no atomics, deterministic, and a heavy ancestor's many
// children are spread over the threads instead of one thread walking them all). Gradients flow
// through W and q, not through the discrete choice.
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

const NONE: u32 = 0xffffffffu;
// A block's leading partial range (one that began in an earlier block): D sums, then g.
var<workgroup> head_part: array<f32, RWG * (D + 1u)>;
// Whether that range runs on past the block's end.
var<workgroup> head_cont: array<u32, RWG>;

// Thread li's leading partial range: its D sums and g.
fn head_save(li: u32, acc: array<f32, D>, g: f32) {
#unroll k D
    head_part[li * (D + 1u) + {k}u] = acc[{k}];
#end
    head_part[li * (D + 1u) + D] = g;
}

// Ancestor j's adjoints from its children's sums.
fn ancestor_write(base: u32, n: u32, j: u32, acc: array<f32, D>, g: f32) {
    let o = (base + j) * D;
#unroll k D
    dx_prev[o + {k}u] = acc[{k}];
#end
    let l = lw_prev[base + j];
    let q = P.alpha * exp(l) + (1.0 - P.alpha) / f32(n);
    dlw_prev[base + j] = g * (1.0 - P.alpha * exp(l) / q);
}

// Ancestors z0 .. z1 - 1 have no children.
fn ancestors_zero(base: u32, z0: u32, z1: u32) {
    for (var z = z0; z < z1; z++) {
        let o = (base + z) * D;
#unroll k D
        dx_prev[o + {k}u] = 0.0;
#end
        dlw_prev[base + z] = 0.0;
    }
}

@compute @workgroup_size(RWG)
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
    // unrolled (see the preprocessor): constant indices keep acc in registers
    var acc: array<f32, D>;
    var g = 0.0;
    var cur = NONE;
    var owned = false;
    var tail_open = false;
    head_cont[li] = 0u;
    if lo < hi {
        var prev = NONE;
        if lo > 0u {
            prev = anc[base + lo - 1u];
        }
        for (var i = lo; i < hi; i++) {
            let a = anc[base + i];
            if a != cur {
                if i > lo {
                    // the segment [.., i) ends inside the block
                    if owned {
                        ancestor_write(base, n, cur, acc, g);
                    } else {
                        head_save(li, acc, g);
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
            let e = (base + i) * D;
#unroll k D
            acc[{k}] += gpar[e + {k}u];
#end
            g += du[base + i] - exp(lwt[base + i]) * sum_dl;
        }
        let cont = hi < n && anc[base + hi] == cur;
        if owned {
            if cont {
                tail_open = true;
            } else {
                ancestor_write(base, n, cur, acc, g);
            }
        } else {
            head_save(li, acc, g);
            head_cont[li] = select(0u, 1u, cont);
        }
        if hi == n {
            ancestors_zero(base, cur + 1u, n);
        }
    }
    workgroupBarrier();
    if tail_open {
        // the following blocks' leading partials, in order, until the range ends
        var k = li + 1u;
        loop {
            let o = k * (D + 1u);
#unroll q D
            acc[{q}] += head_part[o + {q}u];
#end
            g += head_part[o + D];
            if head_cont[k] == 0u {
                break;
            }
            k++;
        }
        ancestor_write(base, n, cur, acc, g);
    }
}
