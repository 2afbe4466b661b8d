// Backward of propose_weigh. One thread per chunk of consecutive particles (the chunk
// partition is fixed by the host): it recomputes what the model needs of each particle's forward
// from the stored parent, x_t and (for the flows) the RNG, writes dL/dparent per particle, and adds the parameter gradient into its own
// slice gacc[chunk * NP ..] in particle order. No two threads share a slot and no float atomics
// are used, so the later reduction is independent of scheduling. Particles without an incoming
// adjoint or with a -inf log-weight contribute exactly zero and are skipped (their intermediate
// values may be infinite, and 0 x inf would turn the gradient into NaN), as on the CPU.
#include "lib/philox.wgsl"

@group(0) @binding(1) var<storage, read_write> pbuf: array<f32>;
@group(0) @binding(2) var<storage, read_write> obs: array<f32>;
@group(0) @binding(3) var<storage, read_write> x_prev: array<f32>;
@group(0) @binding(4) var<storage, read_write> anc: array<u32>;
@group(0) @binding(5) var<storage, read_write> dx: array<f32>;
@group(0) @binding(6) var<storage, read_write> du: array<f32>;
@group(0) @binding(7) var<storage, read_write> gpar: array<f32>;
@group(0) @binding(8) var<storage, read_write> gacc: array<f32>;
@group(0) @binding(9) var<storage, read_write> lw: array<f32>;
@group(0) @binding(10) var<storage, read_write> runs: array<u32>;
@group(0) @binding(11) var<storage, read_write> x: array<f32>;

var<private> GBASE: u32;
// Start of the current run's parameters.
var<private> PBASE: u32;

fn par(i: u32) -> f32 {
    return pbuf[PBASE + i];
}

fn gadd(i: u32, v: f32) {
    gacc[GBASE + i] += v;
}

#include "model"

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
    let run_len = P.br * P.n;
    for (var kk = 0u; kk < P.chunk; kk++) {
        let gl = (c - r * P.ncr) * P.chunk + kk;
        if gl >= run_len {
            break;
        }
        let g = r * run_len + gl;
        let b = g / P.n;
        let i = g % P.n;
        let j = b * P.n + anc[g];
        var parent: V;
        var eps: V;
        var y: V;
        var gx: V;
        var xc: V;
        for (var k = 0u; k < D; k++) {
            parent[k] = x_prev[j * D + k];
            gx[k] = dx[g * D + k];
            xc[k] = x[g * D + k];
        }
        var zero_adj = du[g] == 0.0;
        for (var k = 0u; k < D; k++) {
            zero_adj = zero_adj && gx[k] == 0.0;
        }
        let l = lw[g];
        if zero_adj || (!is_finite(l) && l < 0.0) {
            for (var k = 0u; k < D; k++) {
                gpar[g * D + k] = 0.0;
            }
            continue;
        }
        let yo = (b * P.t_len + P.t - 1u) * M;
        for (var k = 0u; k < M; k++) {
            y[k] = obs[yo + k];
        }
        if MODEL_BWD_USES_NOISE {
            for (var blk = 0u; blk * 4u < D; blk++) {
                let z = rng_normal4(STREAM_PROPOSAL, blk, P.t, b - r * P.br, i);
                for (var q = 0u; q < 4u; q++) {
                    if blk * 4u + q < D {
                        eps[blk * 4u + q] = z[q];
                    }
                }
            }
        }
        let gp = model_propose_weigh_bwd_x(parent, y, eps, xc, gx, du[g], GBASE);
        for (var k = 0u; k < D; k++) {
            gpar[g * D + k] = gp[k];
        }
    }
}
