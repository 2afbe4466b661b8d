// Backward of resample, last kernel: one thread per block (as resample_bwd). A block whose last
// range runs on past its end adds the heads of the following blocks, in order, until the range
// ends, and writes that ancestor's adjoints.
#include "model_header"
#include "lib/common.wgsl"

@group(0) @binding(1) var<storage, read_write> lw_prev: array<f32>;
@group(0) @binding(2) var<storage, read_write> flags: array<u32>;
@group(0) @binding(3) var<storage, read_write> dx_prev: array<PX>;
@group(0) @binding(4) var<storage, read_write> dlw_prev: array<f32>;
@group(0) @binding(5) var<storage, read_write> rbblk: array<f32>;
@group(0) @binding(6) var<storage, read_write> rbidx: array<u32>;

// dL/dx_{t-1} as vec2 where D is even (generated for the header's D)
#include "lib/pvec_rtail"
#include "lib/resample_bwd_io.wgsl"

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let n = P.n;
    let nb = (n + RBP - 1u) / RBP;
    let gid = flat_wg(wid, nwg) * 64u + li;
    if gid >= P.b * nb {
        return;
    }
    let b = gid / nb;
    let rec = gid * RB_STRIDE;
    if flags[(P.t - 1u) * P.b + b] == 0u || rbidx[3u * gid + 1u] == 0u {
        return;
    }
    var acc: array<f32, D>;
#unroll k D
    acc[{k}] = rbblk[rec + D + 1u + {k}u];
#end
    var g = rbblk[rec + 2u * D + 1u];
    // the range ends inside some later block of the same trajectory (the last block's tail
    // is never open)
    var k = gid + 1u;
    loop {
        let o = k * RB_STRIDE;
#unroll q D
        acc[{q}] += rbblk[o + {q}u];
#end
        g += rbblk[o + D];
        if rbidx[3u * k] == 0u {
            break;
        }
        k++;
    }
    ancestor_write(b * n, n, rbidx[3u * gid + 2u], acc, g);
}
