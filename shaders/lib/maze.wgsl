// The maze model's per-particle code (src/maze/model.rs, dpf.rs): the odometry motion model,
// the state features, the state encoder e_s (four dense layers, ReLU after the hidden ones) and
// the cosine log-likelihood against one observation encoding.
//
// The layer widths and parameter offsets come from the generated header ("model_header",
// gpu/maze.rs MazeLayout::header): MZ_ENC (floats) and MZ_ENC4 the encodings' width, MZ_O{k}
// layer k's outputs, MZ_W{k} / MZ_B{k} its weights' and bias's offsets, MZ_NSE the parameter
// slice's floats, MZ_NORM the normalisation's offset, MZ_NSP4 a run's block (all but MZ_ENC
// and MZ_NSE in vec4s). This file keeps what does not depend on the layout.
//
// Binding 1, `sp`: the dispatch's run's parameter block of MZ_NSP4 vec4s, e_s's parameters
// layer by layer (weights row-major [out][in], then the bias), then the feature normalisation
// (pos_mean x, y, pos_scale, 0). Every row and vector starts at a multiple of 4 floats, so the
// kernels read them as vec4s. It is a uniform read at constant offsets, which llvmpipe loads
// once for all lanes; several runs' blocks (44 KB each) do not fit one uniform binding, so
// gpu/maze.rs dispatches once per run with that run's block bound (a storage array indexed by
// run compiled for minutes on llvmpipe, every load a loop over the lanes).
#include "lib/common.wgsl"
#include "model_header"

@group(0) @binding(1) var<uniform> sp: array<vec4<f32>, MZ_NSP4>;

// Epsilons of model.rs: under the norms' square roots and in the likelihood's denominator
// (1e-8 + 1 rounds to 1 in f32, as on the CPU path in f32).
const MZ_NORM_EPS: f32 = 1e-12;
const MZ_LIK_EPS: f32 = 1e-8;
const MZ_PI: f32 = 3.14159265358979;
const MZ_MOTION_STD: vec3<f32> = vec3<f32>(20.0, 20.0, 0.5);

// geometry.rs wrap_angle: (a + pi) rem_euclid 2 pi - pi, with the same guard against rounding
// up to pi. floor(v / 2 pi) is v's quotient except within rounding of a multiple of 2 pi.
fn mz_wrap(a: f32) -> f32 {
    let tp = 2.0 * MZ_PI;
    let v = a + MZ_PI;
    let w = v - tp * floor(v / tp) - MZ_PI;
    return select(w, w - tp, w >= MZ_PI);
}

// sim.rs motion_model plus the bootstrap proposal's noise z (dpf.rs propose_particle).
fn mz_move(p: vec3<f32>, a: vec3<f32>, z: vec3<f32>) -> vec3<f32> {
    let s = sin(p.z);
    let c = cos(p.z);
    let mx = p.x + a.x * c + a.y * s;
    let my = p.y + a.x * s - a.y * c;
    let mw = mz_wrap(p.z + a.z);
    return vec3<f32>(mx + MZ_MOTION_STD.x * z.x, my + MZ_MOTION_STD.y * z.y, mz_wrap(mw + MZ_MOTION_STD.z * z.z));
}

// model.rs MazeNorm::features.
fn mz_features(x: vec3<f32>) -> vec4<f32> {
    let nm = sp[MZ_NORM];
    return vec4<f32>((x.x - nm.x) / nm.z, (x.y - nm.y) / nm.z, cos(x.z), sin(x.z));
}

// The state encoder's activations of one particle (after the ReLUs) and its encoding.
struct MzAct {
    h0: array<vec4<f32>, MZ_O0>,
    h1: array<vec4<f32>, MZ_O1>,
    h2: array<vec4<f32>, MZ_O2>,
    s: array<vec4<f32>, MZ_O3>,
}

// Each layer loops over groups of four outputs; the inputs' dot products are unrolled (a
// loop's iterations count against llvmpipe's per-kernel budget, lib/common.wgsl).
fn mz_encode(f: vec4<f32>, a: ptr<function, MzAct>) {
    for (var o = 0u; o < MZ_O0; o++) {
        var v: vec4<f32>;
#unroll r 4
        v[{r}] = sp[MZ_B0 + o][{r}] + dot(sp[MZ_W0 + o * 4u + {r}u], f);
#end
        (*a).h0[o] = max(v, vec4<f32>(0.0));
    }
    for (var o = 0u; o < MZ_O1; o++) {
        var v: vec4<f32>;
#unroll r 4
        v[{r}] = sp[MZ_B1 + o][{r}];
#unroll q MZ_O0
        v[{r}] += dot(sp[MZ_W1 + (o * 4u + {r}u) * MZ_O0 + {q}u], (*a).h0[{q}]);
#end
#end
        (*a).h1[o] = max(v, vec4<f32>(0.0));
    }
    for (var o = 0u; o < MZ_O2; o++) {
        var v: vec4<f32>;
#unroll r 4
        v[{r}] = sp[MZ_B2 + o][{r}];
#unroll q MZ_O1
        v[{r}] += dot(sp[MZ_W2 + (o * 4u + {r}u) * MZ_O1 + {q}u], (*a).h1[{q}]);
#end
#end
        (*a).h2[o] = max(v, vec4<f32>(0.0));
    }
    for (var o = 0u; o < MZ_O3; o++) {
        var v: vec4<f32>;
#unroll r 4
        v[{r}] = sp[MZ_B3 + o][{r}];
#unroll q MZ_O2
        v[{r}] += dot(sp[MZ_W3 + (o * 4u + {r}u) * MZ_O2 + {q}u], (*a).h2[{q}]);
#end
#end
        (*a).s[o] = v;
    }
}
