// The deterministic reduction of the parameter gradient, second half: thread r * NP + k sums
// run r's block sums (reduce_grads_blocks.wgsl) in block order into grads[r * NP + k]. No
// atomics: the result does not depend on scheduling.
#include "lib/common.wgsl"

@group(0) @binding(1) var<storage, read_write> gpart: array<f32>;
@group(0) @binding(2) var<storage, read_write> grads: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let j = flat_wg(wid, nwg) * 64u + li;
    let nruns = P.nchunks / P.ncr;
    let nblk = (P.ncr + RGL - 1u) / RGL;
    if j >= nruns * P.np {
        return;
    }
    let r = j / P.np;
    let k = j - r * P.np;
    var s = 0.0;
    for (var q = 0u; q < nblk; q++) {
        s += gpart[(r * nblk + q) * P.np + k];
    }
    grads[j] = s;
}
