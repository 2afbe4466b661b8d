// Backward of propose_weigh, after normalise's per-particle backward (which needs x_t and
// dL/dx_t too, so it is done here: normalise_bwd.wgsl). One thread per chunk of consecutive
// particles (the chunk partition is fixed by the host): it recomputes what the model needs of
// each particle's forward from the stored parent, x_t and (for the flows) the RNG, writes dL/du
// and dL/dparent per particle, and adds the parameter gradient into its own slice of gacc
// (NPG slots per chunk, lib/gacc.wgsl) in particle order. No two threads share a slot and no
// float atomics are used, so the later reduction is independent of scheduling. Particles without an incoming
// adjoint or with a -inf log-weight contribute exactly zero and are skipped (their intermediate
// values may be infinite, and 0 x inf would turn the gradient into NaN), as on the CPU.
#include "lib/philox.wgsl"

// binding 1: the parameters `pbuf` and `par(i)` (lib/params)
#include "lib/params"
@group(0) @binding(2) var<storage, read_write> obs: array<f32>;
@group(0) @binding(3) var<storage, read_write> x_prev: array<PX>;
@group(0) @binding(4) var<storage, read_write> anc: array<u32>;
@group(0) @binding(5) var<storage, read_write> dx: array<PX>;
@group(0) @binding(6) var<storage, read_write> du: array<f32>;
@group(0) @binding(7) var<storage, read_write> gpar: array<PX>;
@group(0) @binding(8) var<storage, read_write> gacc: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> lw: array<f32>;
@group(0) @binding(10) var<storage, read_write> runs: array<u32>;
@group(0) @binding(11) var<storage, read_write> x: array<PX>;
@group(0) @binding(12) var<storage, read_write> dlw: array<f32>;
@group(0) @binding(13) var<storage, read_write> ncoef: array<f32>;
// Set (bit 2) when llvmpipe's loop limit cut this kernel short (lib/common.wgsl).
@group(0) @binding(14) var<storage, read_write> lcheck: array<atomic<u32>>;

#include "lib/gacc.wgsl"

#include "model"
#include "lib/propose_io.wgsl"
// x_{t-1}, x_t, dL/dx_t and dL/dparent as vec2 where D is even (generated for the header's D)
#include "lib/pvec_bwd"

// One particle's backward (g: its index in the pass, r: its run).
fn particle_bwd(g: u32, r: u32) {
    let b = g / P.n;
    let i = g % P.n;
    let j = b * P.n + anc[g];
    var gx: V;
    var xc: V;
    // unrolled (see the preprocessor): constant indices keep these arrays in registers
    // normalise's per-particle backward first (normalise_bwd.wgsl): dL/dx_t += W dL/dxhat and
    // dL/du = dL/dlog W + W (x . dL/dxhat) - W s + W dL/dlog Zhat
    let l = lw[g];
    let w = exp(l);
    let co = b * (D + 2u);
    var dot = 0.0;
    xc = px_load_x(g);
    let dxg = px_load_dx(g);
#unroll k D
    let cg{k} = ncoef[co + {k}u];
    dot += xc[{k}] * cg{k};
#end
    let dug = dlw[g] + w * dot - w * ncoef[co + D + 1u] + w * ncoef[co + D];
    du[g] = dug;
    var zero_adj = dug == 0.0;
#unroll k D
    gx[{k}] = dxg[{k}] + w * cg{k};
    zero_adj = zero_adj && gx[{k}] == 0.0;
#end
    if zero_adj || (!is_finite(l) && l < 0.0) {
        var zero: V;
        px_store_gpar(g, zero);
        return;
    }
    let parent = load_parent(j);
    let y = load_obs(b);
    var eps: V;
    if MODEL_BWD_USES_NOISE {
        eps = proposal_noise(b - r * P.br, i);
    }
    let gp = model_propose_weigh_bwd_x(parent, y, eps, xc, gx, dug, GBASE);
    px_store_gpar(g, gp);
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let c = flat_wg(wid, nwg) * 64u + li;
    if c >= P.nchunks {
        return;
    }
    GBASE = c * P.np;
    let r = c / P.ncr;
    PBASE = r * NP;
    RNG_KEY = vec2<u32>(runs[4u * r], runs[4u * r + 1u]);
    if NP == 0u {
        // one particle per chunk (grad_chunks): no loop, which software adapters run slower
        particle_bwd(c, r);
        return;
    }
    let run_len = P.br * P.n;
    for (var kk = 0u; kk < P.chunk; kk++) {
        let gl = (c - r * P.ncr) * P.chunk + kk;
        if gl >= run_len {
            break;
        }
        particle_bwd(r * run_len + gl, r);
    }
    if loop_budget_spent() {
        atomicOr(&lcheck[0], 2u);
    }
}
