// The deterministic reduction of the parameter gradient: one thread per parameter sums the
// per-chunk slices in chunk order (no atomics; the result does not depend on scheduling).
#include "lib/common.wgsl"

@group(0) @binding(1) var<storage, read_write> gacc: array<f32>;
@group(0) @binding(2) var<storage, read_write> grads: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let j = flat_wg(wid, nwg) * 64u + li;
    if j >= P.np {
        return;
    }
    var s = 0.0;
    for (var c = 0u; c < P.nchunks; c++) {
        s += gacc[c * P.np + j];
    }
    grads[j] = s;
}
