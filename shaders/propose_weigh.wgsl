// Stage propose_weigh: one thread per particle draws x_t from the proposal given its ancestor,
// y_t and the Philox noise, and writes log r (the model comes from the "model" include).
#include "lib/philox.wgsl"

@group(0) @binding(1) var<storage, read_write> pbuf: array<f32>;
@group(0) @binding(2) var<storage, read_write> obs: array<f32>;
@group(0) @binding(3) var<storage, read_write> x_prev: array<f32>;
@group(0) @binding(4) var<storage, read_write> anc: array<u32>;
@group(0) @binding(5) var<storage, read_write> x: array<f32>;
@group(0) @binding(6) var<storage, read_write> logr: array<f32>;
@group(0) @binding(7) var<storage, read_write> runs: array<u32>;

// Start of the current run's parameters.
var<private> PBASE: u32;

fn par(i: u32) -> f32 {
    return pbuf[PBASE + i];
}

// The forward pass accumulates no gradient.
fn gadd(i: u32, v: f32) {}

#include "model"
#include "lib/propose_io.wgsl"

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let g = flat_wg(wid, nwg) * 64u + li;
    if g >= P.b * P.n {
        return;
    }
    let b = g / P.n;
    let i = g % P.n;
    let j = b * P.n + anc[g];
    let r = run_of(b);
    PBASE = r * NP;
    RNG_KEY = vec2<u32>(runs[4u * r], runs[4u * r + 1u]);
    let parent = load_parent(j);
    let y = load_obs(b);
    let eps = proposal_noise(b - r * P.br, i);
    var xo: V;
    let lr = model_propose_weigh(parent, y, eps, &xo);
#unroll k D
    x[g * D + {k}u] = xo[{k}];
#end
    logr[g] = lr;
}
