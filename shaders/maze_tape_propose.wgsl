// Stage maze_tape_propose (the maze model on the GPU path's tape, src/gpu/maze_tape.rs): the
// maze's propose_weigh.wgsl. One thread per particle (b, i) of the driver's step t = P.t, which
// is the maze's step s = t - 1 (it weighs its first image at the start particles, so step 1
// keeps the ancestor). At s >= 1 the particle moves from its ancestor by the odometry motion
// model and the bootstrap proposal's noise (Philox stream 2 at (s, trajectory, particle), as
// the CPU path draws it). Then the state features, the state
// encoder and the scaled cosine log-likelihood against the trajectory's observation encoding
// of step s: writes x_t, u = log W~ + log r into log W_t (normalise turns it into log W), log r
// of every step where bit 0 of P.want is set (the PL reads it back), and normalise's partial
// of the particle, (u, 1, features) with the features of the estimate (x, y, cos, sin), D = 4.
// Where bit 1 of P.want is set it also writes the cosines and the state encodings (the
// stage-by-stage tests, gpu/maze.rs MazeGpu, which binds one step's rows: P.b = 0 there, so
// the per-step buffers are indexed by trajectory alone).
//
// Run axis: one dispatch per run, P.run0, with that run's parameters bound as `sp`
// (lib/maze.wgsl; its normalisation's fourth value is the log-likelihood scale); its key is
// runs[4 run0], runs[4 run0 + 1] and its first trajectory runs[4 run0 + 3] on top of P.traj0
// (GpuBackend's run table holds 0 there), its trajectories numbered as alone.
#include "lib/philox.wgsl"
#include "lib/maze.wgsl"

// [T][B][ENC] every step's observation encodings
@group(0) @binding(2) var<storage, read_write> oenc: array<vec4<f32>>;
// [B][N][3] x_{t-1} and x_t (the tape's particles, 3 of each 4 floats used)
@group(0) @binding(3) var<storage, read_write> x_prev: array<f32>;
@group(0) @binding(4) var<storage, read_write> anc: array<u32>;
// [T][B][3] every step's odometry
@group(0) @binding(5) var<storage, read_write> act: array<f32>;
@group(0) @binding(6) var<storage, read_write> x: array<f32>;
@group(0) @binding(7) var<storage, read_write> lw: array<f32>;
@group(0) @binding(8) var<storage, read_write> lwt: array<f32>;
// [B][N][6] normalise's partials (PPT = 1)
@group(0) @binding(9) var<storage, read_write> npart: array<f32>;
// [T][B][N] scaled log r
@group(0) @binding(10) var<storage, read_write> logr: array<f32>;
@group(0) @binding(11) var<storage, read_write> runs: array<u32>;
// [B][N] the cosines and [B][N][ENC] the state encodings (bit 1 of P.want)
@group(0) @binding(12) var<storage, read_write> cosv: array<f32>;
@group(0) @binding(13) var<storage, read_write> senc: array<vec4<f32>>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let per_run = P.br * P.n;
    let gi = P.run0 * per_run + flat_wg(wid, nwg) * 64u + li;
    if gi >= (P.run0 + 1u) * per_run {
        return;
    }
    let b = gi / P.n;
    let i = gi - b * P.n;
    let r = P.run0;
    let s = P.t - 1u;
    let j = b * P.n + anc[gi];
    var xo = vec3<f32>(x_prev[j * 3u], x_prev[j * 3u + 1u], x_prev[j * 3u + 2u]);
    if s > 0u {
        RNG_KEY = vec2<u32>(runs[4u * r], runs[4u * r + 1u]);
        let ab = (s * P.b + b) * 3u;
        let a = vec3<f32>(act[ab], act[ab + 1u], act[ab + 2u]);
        let z = rng_normal4(STREAM_PROPOSAL, 0u, s, b - r * P.br + runs[4u * r + 3u], i).xyz;
        xo = mz_move(xo, a, z);
    }
    x[gi * 3u] = xo.x;
    x[gi * 3u + 1u] = xo.y;
    x[gi * 3u + 2u] = xo.z;
    var h: MzAct;
    mz_encode(mz_features(xo), &h);
    let ob = (s * P.b + b) * MZ_ENC4;
    var oo = 0.0;
    var os = 0.0;
    var ss = 0.0;
#unroll q MZ_ENC4
    {
        let o = oenc[ob + {q}u];
        oo += dot(o, o);
        os += dot(o, h.s[{q}]);
        ss += dot(h.s[{q}], h.s[{q}]);
    }
#end
    let c = os / (sqrt(oo + MZ_NORM_EPS) * sqrt(ss + MZ_NORM_EPS));
    let lr = sp[MZ_NORM].w * -log(MZ_LIK_EPS + 1.0 - c);
    if (P.want & 1u) != 0u {
        logr[s * P.b * P.n + gi] = lr;
    }
    if (P.want & 2u) != 0u {
        cosv[gi] = c;
#unroll q MZ_ENC4
        senc[gi * MZ_ENC4 + {q}u] = h.s[{q}];
#end
    }
    let u = lwt[gi] + lr;
    lw[gi] = u;
    // propose_weigh.wgsl's max-shifted sums over this one particle
    let m = max(-FLT_MAX, u);
    let e = exp(u - m);
    let o = gi * 6u;
    npart[o] = m;
    npart[o + 1u] = e;
    npart[o + 2u] = e * xo.x;
    npart[o + 3u] = e * xo.y;
    npart[o + 4u] = e * cos(xo.z);
    npart[o + 5u] = e * sin(xo.z);
}
