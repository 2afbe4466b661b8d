// Stage maze_propose_weigh_bwd (src/gpu/maze.rs): the backward of maze_propose_weigh's
// log-likelihood from dL/dlog r. The bootstrap particles do not depend on the parameters, so
// there is no adjoint of x: only e_s's parameter gradient and dL/do, the gradient with respect
// to the step's observation encodings (read back for the observation encoder's backward on the
// CPU). One thread per chunk of P.chunk consecutive particles of one trajectory (P.ncr chunks
// per trajectory): it recomputes each particle's encoding from the stored x_t, adds e_s's
// gradient into its chunk's slice of `gacc` ([chunk][MZ_NSE], accumulated over the steps; the
// host clears it) and writes its particles' sum of dL/do into `goacc` ([chunk][ENC], this
// step's). reduce_grads_blocks and reduce_grads sum the slices in a fixed order. Run axis:
// trajectories run-major (P.br per run); one dispatch per run, P.run0, with that run's
// parameters bound as `sp`, covers its chunks [run0 * P.br * P.ncr, (run0 + 1) * P.br * P.ncr),
// partitioned as alone.
#include "lib/maze.wgsl"

@group(0) @binding(2) var<storage, read_write> oenc: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> x: array<f32>;
@group(0) @binding(4) var<storage, read_write> glogr: array<f32>;
@group(0) @binding(5) var<storage, read_write> gacc: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read_write> goacc: array<vec4<f32>>;
// bit 2 set when llvmpipe's loop limit cut this kernel short (lib/common.wgsl)
@group(0) @binding(7) var<storage, read_write> lcheck: array<atomic<u32>>;

#include "lib/gacc.wgsl"

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let per_run = P.br * P.ncr;
    let g = P.run0 * per_run + flat_wg(wid, nwg) * 64u + li;
    if g >= (P.run0 + 1u) * per_run {
        return;
    }
    let b = g / P.ncr;
    let i0 = (g - b * P.ncr) * P.chunk;
    let i1 = min(i0 + P.chunk, P.n);
    GBASE = g * MZ_NSE;
    // on the GPU path's tape every step's rows are in one buffer, step P.s0 of P.b
    // trajectories (P.b and P.s0 are 0 for one step's rows)
    let ob = (P.s0 * P.b + b) * MZ_ENC4;
    var oo = 0.0;
#unroll q MZ_ENC4
    oo += dot(oenc[ob + {q}u], oenc[ob + {q}u]);
#end
    let no = sqrt(oo + MZ_NORM_EPS);
    var go: array<vec4<f32>, MZ_ENC4>;
    for (var i = i0; i < i1; i++) {
        let gi = b * P.n + i;
        let gl = glogr[P.s0 * P.b * P.n + gi];
        // no adjoint, no gradient (the CPU twin writes zero rows)
        if gl == 0.0 {
            continue;
        }
        let xi = vec3<f32>(x[gi * 3u], x[gi * 3u + 1u], x[gi * 3u + 2u]);
        let f = mz_features(xi);
        var h: MzAct;
        mz_encode(f, &h);
        var os = 0.0;
        var ss = 0.0;
#unroll q MZ_ENC4
        os += dot(oenc[ob + {q}u], h.s[{q}]);
        ss += dot(h.s[{q}], h.s[{q}]);
#end
        let ns = sqrt(ss + MZ_NORM_EPS);
        let c = os / (no * ns);
        // model.rs cosine_loglik_bwd: dlog r / dcos = 1 / (eps + 1 - cos)
        let gc = gl / (MZ_LIK_EPS + 1.0 - c);
        let ca = gc / (no * ns);
        let cbs = gc * c / (ns * ns);
        let cbo = gc * c / (no * no);
        // output layer: dL/ds, then its weight rows, bias and dL/dh2
        var g2: array<vec4<f32>, MZ_O2>;
        for (var o = 0u; o < MZ_O3; o++) {
            let ov = oenc[ob + o];
            let sv = h.s[o];
            let gs = ca * ov - cbs * sv;
            go[o] += ca * sv - cbo * ov;
            gadd4(MZ_B3 + o, gs);
#unroll r 4
#unroll q MZ_O2
            gadd4(MZ_W3 + (o * 4u + {r}u) * MZ_O2 + {q}u, gs[{r}] * h.h2[{q}]);
            g2[{q}] += gs[{r}] * sp[MZ_W3 + (o * 4u + {r}u) * MZ_O2 + {q}u];
#end
#end
        }
#unroll q MZ_O2
        g2[{q}] = select(vec4<f32>(0.0), g2[{q}], h.h2[{q}] > vec4<f32>(0.0));
#end
        var g1: array<vec4<f32>, MZ_O1>;
        for (var o = 0u; o < MZ_O2; o++) {
            let gy = g2[o];
            gadd4(MZ_B2 + o, gy);
#unroll r 4
#unroll q MZ_O1
            gadd4(MZ_W2 + (o * 4u + {r}u) * MZ_O1 + {q}u, gy[{r}] * h.h1[{q}]);
            g1[{q}] += gy[{r}] * sp[MZ_W2 + (o * 4u + {r}u) * MZ_O1 + {q}u];
#end
#end
        }
#unroll q MZ_O1
        g1[{q}] = select(vec4<f32>(0.0), g1[{q}], h.h1[{q}] > vec4<f32>(0.0));
#end
        var g0: array<vec4<f32>, MZ_O0>;
        for (var o = 0u; o < MZ_O1; o++) {
            let gy = g1[o];
            gadd4(MZ_B1 + o, gy);
#unroll r 4
#unroll q MZ_O0
            gadd4(MZ_W1 + (o * 4u + {r}u) * MZ_O0 + {q}u, gy[{r}] * h.h0[{q}]);
            g0[{q}] += gy[{r}] * sp[MZ_W1 + (o * 4u + {r}u) * MZ_O0 + {q}u];
#end
#end
        }
#unroll q MZ_O0
        g0[{q}] = select(vec4<f32>(0.0), g0[{q}], h.h0[{q}] > vec4<f32>(0.0));
#end
        // first layer: the features are no parameters' functions, so only its gradient
        for (var o = 0u; o < MZ_O0; o++) {
            let gy = g0[o];
            gadd4(MZ_B0 + o, gy);
#unroll r 4
            gadd4(MZ_W0 + o * 4u + {r}u, gy[{r}] * f);
#end
        }
    }
#unroll q MZ_ENC4
    goacc[(P.s0 * P.nchunks + g) * MZ_ENC4 + {q}u] = go[{q}];
#end
    if loop_budget_spent() {
        atomicOr(&lcheck[0], 2u);
    }
}
