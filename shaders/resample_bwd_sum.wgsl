// Backward of resample, first kernel: per trajectory (one workgroup each) the sum of
// dL/dlog W~ over its particles, which every ancestor's dL/dlog W_{t-1} needs (through the
// renormalisation of W~).
#include "model_header"
#include "lib/common.wgsl"
#include "lib/reduce.wgsl"

@group(0) @binding(1) var<storage, read_write> du: array<f32>;
@group(0) @binding(2) var<storage, read_write> rbsum: array<f32>;

@compute @workgroup_size(RWG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let b = flat_wg(wid, nwg);
    if b >= P.b {
        return;
    }
    let n = P.n;
    let base = b * n;
    var sl = 0.0;
    // interleaved: neighbouring threads read neighbouring elements (one SIMD load on llvmpipe)
    for (var i = li; i < n; i += RWG) {
        sl += du[base + i];
    }
    let s = wg_sum(li, sl);
    if li == 0u {
        rbsum[b] = s;
    }
}
