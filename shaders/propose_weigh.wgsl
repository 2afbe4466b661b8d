// Stage propose_weigh: each thread proposes PPT particles of one trajectory (interleaved:
// particles c, c + NCH, ..., NCH = ceil(N / PPT)): x_t from the proposal given the ancestor, y_t
// and the Philox noise; u = log W~ + log r, written to lw[t] (normalise turns it into log W
// in place). It also starts normalise's reductions: each thread writes the partial
// (m, sum exp(u - m), sum exp(u - m) x) of its particles, m their max, so normalise reads
// D + 2 values per thread instead of D + 2 per particle. The model comes from the "model"
// include; PPT (header) is chosen by the host per adapter and model.
#include "lib/philox.wgsl"

// binding 1: the parameters `pbuf` and `par(i)` (lib/params)
#include "lib/params"
@group(0) @binding(2) var<storage, read_write> obs: array<f32>;
@group(0) @binding(3) var<storage, read_write> x_prev: array<PX>;
@group(0) @binding(4) var<storage, read_write> anc: array<u32>;
@group(0) @binding(5) var<storage, read_write> x: array<PX>;
@group(0) @binding(6) var<storage, read_write> lw: array<f32>;
@group(0) @binding(7) var<storage, read_write> runs: array<u32>;
@group(0) @binding(8) var<storage, read_write> lwt: array<f32>;
@group(0) @binding(9) var<storage, read_write> npart: array<f32>;
// Set (bit 1) when llvmpipe's loop limit cut this kernel short (lib/common.wgsl).
@group(0) @binding(10) var<storage, read_write> lcheck: array<atomic<u32>>;

// The forward pass accumulates no gradient.
fn gadd(i: u32, v: f32) {}
fn gadd4(q: u32, v: vec4<f32>) {}

#include "model"
#include "lib/propose_io.wgsl"
// x_{t-1} and x_t as vec2 where D is even (generated for the header's D)
#include "lib/pvec_fwd"

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let nch = (P.n + PPT - 1u) / PPT;
    let g = flat_wg(wid, nwg) * 64u + li;
    if g >= P.b * nch {
        return;
    }
    let b = g / nch;
    let c = g % nch;
    let r = run_of(b);
    PBASE = r * NP;
    RNG_KEY = vec2<u32>(runs[4u * r], runs[4u * r + 1u]);
    let y = load_obs(b);
    // online max-shifted sums: rescaled whenever the running max grows
    var m = -FLT_MAX;
    var se = 0.0;
    var acc: V;
    // unrolled over the thread's particles: a loop here (even of one iteration) made llvmpipe
    // keep the model's per-particle arrays in memory (2x slower)
#unroll p PPT
    {
        let i = c + {p}u * nch;
        if i < P.n {
            let gi = b * P.n + i;
            let parent = load_parent(b * P.n + anc[gi]);
            let eps = proposal_noise(b - r * P.br, i);
            var xo: V;
            let u = lwt[gi] + model_propose_weigh(parent, y, eps, &xo);
            px_store_x(gi, xo);
            lw[gi] = u;
            let mn = max(m, u);
            let sa = exp(m - mn);
            let sb = exp(u - mn);
            se = se * sa + sb;
#unroll k D
            acc[{k}] = acc[{k}] * sa + sb * xo[{k}];
#end
            m = mn;
        }
    }
#end
    let o = g * (D + 2u);
    npart[o] = m;
    npart[o + 1u] = se;
#unroll k D
    npart[o + {k+2}u] = acc[{k}];
#end
    if HAS_PARAMS && loop_budget_spent() {
        atomicOr(&lcheck[0], 1u);
    }
}
