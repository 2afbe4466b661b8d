// First half of the deterministic reduction of the parameter gradient: thread
// (run r, block q, parameter k) sums chunk slices r * P.ncr + q * RGL .. (at most RGL of them,
// in chunk order) into gpart[(r * nblk + q) * NP + k]; reduce_grads then sums the blocks in
// order. Two levels instead of one loop over every chunk: f32 error grows with about
// RGL + nblk terms instead of P.ncr (65538 one-particle slices put a gradient 1e-2 off), and
// no thread's loop nears llvmpipe's per-kernel loop limit.
#include "lib/common.wgsl"

@group(0) @binding(1) var<storage, read_write> gacc: array<f32>;
@group(0) @binding(2) var<storage, read_write> gpart: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let j = flat_wg(wid, nwg) * 64u + li;
    let nruns = P.nchunks / P.ncr;
    let nblk = (P.ncr + RGL - 1u) / RGL;
    if j >= nruns * nblk * P.np {
        return;
    }
    let rq = j / P.np;
    let k = j - rq * P.np;
    let r = rq / nblk;
    let q = rq - r * nblk;
    let c0 = r * P.ncr + q * RGL;
    let c1 = min(c0 + RGL, (r + 1u) * P.ncr);
    var s = 0.0;
    for (var c = c0; c < c1; c++) {
        s += gacc[c * P.np + k];
    }
    gpart[j] = s;
}
