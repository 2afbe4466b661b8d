// The deterministic reduction of the parameter gradient: one thread per parameter sums the
// per-chunk slices in chunk order (no atomics; the result does not depend on scheduling). With
// a run axis, thread r * NP + j sums only run r's chunks [r * P.ncr, (r + 1) * P.ncr) into
// grads[r * NP + j].
#include "lib/common.wgsl"

@group(0) @binding(1) var<storage, read_write> gacc: array<f32>;
@group(0) @binding(2) var<storage, read_write> grads: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let j = flat_wg(wid, nwg) * 64u + li;
    let nruns = P.nchunks / P.ncr;
    if j >= nruns * P.np {
        return;
    }
    let r = j / P.np;
    let k = j - r * P.np;
    var s = 0.0;
    for (var c = r * P.ncr; c < (r + 1u) * P.ncr; c++) {
        s += gacc[c * P.np + k];
    }
    grads[j] = s;
}
