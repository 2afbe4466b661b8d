// What the backward stages of propose_weigh share (propose_weigh_bwd.wgsl, and the NF-DPF's
// two halves propose_weigh_bwd_dens.wgsl and propose_weigh_bwd_draw.wgsl): the bindings, the
// normalise part of the per-particle backward and the loop over a thread's chunk of consecutive
// particles. The chunk partition is fixed by the host. Each thread adds its parameter gradient
// into its own slice of gacc (NPG slots per chunk, lib/gacc.wgsl) in particle order, or, on a
// GPU with subgroups, each subgroup sums every update over its threads and one thread adds the
// sum into its slice (lib/gacc_sg.wgsl; the "lib/gacc_bwd" include picks one). No two threads
// share a slot and no float atomics are used, so the later reduction is independent of
// scheduling. The including stage defines `particle_bwd(g, r, on)` (on: whether particle g
// is one of the thread's; if not it must make the same updates, of zeros).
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

#include "lib/gacc_bwd"

#include "model"
#include "lib/propose_io.wgsl"
// x_{t-1}, x_t, dL/dx_t and dL/dparent as vec2 where D is even (generated for the header's D)
#include "lib/pvec_bwd"

// The normalise part of particle g's backward (normalise_bwd.wgsl does the per-trajectory
// part): dL/dx_t += W dL/dxhat and dL/du = dL/dlog W + W (x . dL/dxhat) - W s + W dL/dlog Zhat,
// which the caller writes to du. `skip`: the particle contributes exactly zero (no incoming adjoint, or a
// -inf log-weight, whose intermediate values may be infinite: 0 x inf would be NaN), as on the
// CPU.
struct Prologue {
    dug: f32,
    gx: V,
    xc: V,
    skip: bool,
}

fn bwd_prologue(g: u32, b: u32) -> Prologue {
    var r: Prologue;
    let l = lw[g];
    let w = exp(l);
    let co = b * (D + 2u);
    var dot = 0.0;
    // unrolled (see the preprocessor): constant indices keep these arrays in registers
    r.xc = px_load_x(g);
    let dxg = px_load_dx(g);
#unroll k D
    let cg{k} = ncoef[co + {k}u];
    dot += r.xc[{k}] * cg{k};
#end
    r.dug = dlw[g] + w * dot - w * ncoef[co + D + 1u] + w * ncoef[co + D];
#unroll k D
    r.gx[{k}] = dxg[{k}] + w * cg{k};
#end
    r.skip = skips(r.dug, r.gx, l);
    return r;
}

// Whether a particle with dL/du `dug`, dL/dx_t `gx` and log-weight `l` contributes exactly
// zero (both halves of the NF-DPF's backward test it on the same values).
fn skips(dug: f32, gx: V, l: f32) -> bool {
    var zero_adj = dug == 0.0;
#unroll k D
    zero_adj = zero_adj && gx[{k}] == 0.0;
#end
    return zero_adj || (!is_finite(l) && l < 0.0);
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let c = flat_wg(wid, nwg) * 64u + li;
    // sets GBASE, where this thread's updates go; false when neither this thread nor any
    // thread it sums its updates with has a chunk
    if !gacc_setup(c) {
        return;
    }
    // a thread past the last chunk (only alongside threads with one) runs switched off
    let live = c < P.nchunks;
    let cc = min(c, P.nchunks - 1u);
    let r = cc / P.ncr;
    PBASE = r * NP;
    RNG_KEY = vec2<u32>(runs[4u * r], runs[4u * r + 1u]);
    if NP == 0u {
        // one particle per chunk (grad_chunks): no loop, which software adapters run slower
        if live {
            particle_bwd(c, r, true);
        }
        return;
    }
    let run_len = P.br * P.n;
    let start = (cc - r * P.ncr) * P.chunk;
    // a fixed trip count, the particles past the chunk's end switched off, so that threads
    // summing their updates together (lib/gacc_sg.wgsl) make the same updates
    for (var kk = 0u; kk < P.chunk; kk++) {
        let gl = start + kk;
        particle_bwd(r * run_len + min(gl, run_len - 1u), r, live && gl < run_len);
    }
    if loop_budget_spent() {
        atomicOr(&lcheck[0], 2u);
    }
}
