// Stage loss_pl, one step s of one block [s0, te] (the host walks s from te down to s0). One
// thread per chunk of particles (the same partition as propose_weigh_bwd): each particle's
// lineage index at step s is in lin[P.lin], its parent's goes to lin[1 - P.lin]; the weighted
// score W_te * (log p(y_s | x_s) + log p(x_s | x_{s-1})) is added to the particle's own slot,
// and (when P.want) coef x its parameter gradient to the chunk's own slice. The chunks are those
// of propose_weigh_bwd (per run); coef is the run's own, from runs[4r + 2].
#include "lib/common.wgsl"

// binding 1: the parameters `pbuf` and `par(i)` (lib/params)
#include "lib/params"
@group(0) @binding(2) var<storage, read_write> obs: array<f32>;
@group(0) @binding(3) var<storage, read_write> x_s: array<f32>;
@group(0) @binding(4) var<storage, read_write> x_prev: array<f32>;
@group(0) @binding(5) var<storage, read_write> anc_s: array<u32>;
@group(0) @binding(6) var<storage, read_write> lw_te: array<f32>;
@group(0) @binding(7) var<storage, read_write> lin: array<u32>;
@group(0) @binding(8) var<storage, read_write> gacc: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> runs: array<u32>;
// Set (bit 4) when llvmpipe's loop limit cut this kernel short (lib/common.wgsl).
@group(0) @binding(10) var<storage, read_write> lcheck: array<atomic<u32>>;

#include "lib/gacc.wgsl"

#include "model"

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let c = flat_wg(wid, nwg) * 64u + li;
    if c >= P.nchunks {
        return;
    }
    GBASE = c * P.np;
    let total = P.b * P.n;
    let score_off = P.nchunks * P.np;
    let s = P.t;
    let cur = P.lin * total;
    let prv = (1u - P.lin) * total;
    let r = c / P.ncr;
    PBASE = r * NP;
    let coef = bitcast<f32>(runs[4u * r + 2u]);
    let run_len = P.br * P.n;
    let g0 = r * run_len + (c - r * P.ncr) * P.chunk;
    let g_end = min(g0 + P.chunk, (r + 1u) * run_len);
    for (var g = g0; g < g_end; g++) {
        let b = g / P.n;
        let i = g % P.n;
        var j = i;
        if s != P.te {
            j = lin[cur + g];
        }
        var xc: V;
        var y: V;
        for (var k = 0u; k < D; k++) {
            xc[k] = x_s[(b * P.n + j) * D + k];
        }
        let yo = (b * P.t_len + s - 1u) * M;
        for (var k = 0u; k < M; k++) {
            y[k] = obs[yo + k];
        }
        let w = exp(lw_te[g]);
        let gw = w * coef;
        var jp = 0u;
        if s > P.s0 {
            jp = anc_s[b * P.n + j];
            lin[prv + g] = jp;
        }
        if w == 0.0 {
            // no weight: its score may be -inf and 0 x -inf is NaN (the lineage is still traced)
            continue;
        }
        var score = model_log_obs(xc, y);
        if s > P.s0 {
            var xp: V;
            for (var k = 0u; k < D; k++) {
                xp[k] = x_prev[(b * P.n + jp) * D + k];
            }
            score += model_log_dyn(xp, xc);
            if P.want != 0u {
                model_log_dyn_bwd(xp, xc, gw, GBASE);
            }
        }
        if P.want != 0u {
            model_log_obs_bwd(xc, y, gw, GBASE);
        }
        let so = score_off + g;
        gacc[so >> 2u][so & 3u] += w * score;
    }
    if loop_budget_spent() {
        atomicOr(&lcheck[0], 4u);
    }
}
