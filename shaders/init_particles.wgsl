// Stage init_particles: x_0 from the prior (Gaussian: mean + std * z; uniform box: lo + width * u),
// log W_0 = -log N. One thread per particle; each run has its own prior ([R][2d]) and key, and
// draws with its own trajectory index, as it would alone.
#include "lib/philox.wgsl"

@group(0) @binding(1) var<storage, read_write> prior: array<f32>;
@group(0) @binding(2) var<storage, read_write> x0: array<f32>;
@group(0) @binding(3) var<storage, read_write> lw0: array<f32>;
@group(0) @binding(4) var<storage, read_write> runs: array<u32>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let g = flat_wg(wid, nwg) * 64u + li;
    if g >= P.b * P.n {
        return;
    }
    let b = g / P.n;
    let i = g % P.n;
    let d = P.d;
    let r = run_of(b);
    RNG_KEY = vec2<u32>(runs[4u * r], runs[4u * r + 1u]);
    let pr = r * 2u * d;
    for (var blk = 0u; blk * 4u < d; blk++) {
        let u = rng_uniform4(STREAM_PRIOR, blk, 0u, b - r * P.br, i);
        var z = u;
        if P.prior_kind == 0u {
            z = box_muller(u);
        }
        for (var c = 0u; c < 4u; c++) {
            let k = blk * 4u + c;
            if k < d {
                x0[g * d + k] = prior[pr + k] + prior[pr + d + k] * z[c];
            }
        }
    }
    lw0[g] = P.log_inv_n;
}
