// Stage maze_propose_weigh (the maze model, src/gpu/maze.rs): one thread per particle (b, i).
// At t >= 1 the particle moves from its ancestor by the odometry motion model and the
// bootstrap proposal's noise (Philox stream 2, the CPU path's address); at t = 0 it is the
// uploaded initial particle. Then the state features, the state encoder and the cosine
// log-likelihood against the trajectory's observation encoding of this step (computed on the
// CPU and uploaded): writes x_t, log r and the cosine, and the encoding itself where P.want = 1
// (the parity tests).
//
// Run axis: R runs, trajectories run-major (P.br per run). One dispatch per run, P.run0, with
// that run's parameters bound as `sp` (lib/maze.wgsl), covers its P.br trajectories; its Philox
// key and first trajectory are runs[4 run0 .. 4 run0 + 3] (key0, key1, traj0, unused), so each
// run draws the noise it draws alone (P.traj0 is 0: the offset is per run).
#include "lib/philox.wgsl"
#include "lib/maze.wgsl"

// [B][ENC] this step's observation encodings
@group(0) @binding(2) var<storage, read_write> oenc: array<vec4<f32>>;
// [B][N][3] x_{t-1} (t >= 1) or x_0 (t = 0)
@group(0) @binding(3) var<storage, read_write> x_prev: array<f32>;
@group(0) @binding(4) var<storage, read_write> anc: array<u32>;
// [B][3] this step's odometry
@group(0) @binding(5) var<storage, read_write> act: array<f32>;
@group(0) @binding(6) var<storage, read_write> x: array<f32>;
@group(0) @binding(7) var<storage, read_write> logr: array<f32>;
@group(0) @binding(8) var<storage, read_write> cosv: array<f32>;
// [B][N][ENC] the state encodings, written where P.want = 1
@group(0) @binding(9) var<storage, read_write> senc: array<vec4<f32>>;
// [R][4] each run's key0, key1, traj0
@group(0) @binding(10) var<storage, read_write> runs: array<u32>;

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
    var xo: vec3<f32>;
    if P.t == 0u {
        xo = vec3<f32>(x_prev[gi * 3u], x_prev[gi * 3u + 1u], x_prev[gi * 3u + 2u]);
    } else {
        RNG_KEY = vec2<u32>(runs[4u * r], runs[4u * r + 1u]);
        let j = b * P.n + anc[gi];
        let parent = vec3<f32>(x_prev[j * 3u], x_prev[j * 3u + 1u], x_prev[j * 3u + 2u]);
        let a = vec3<f32>(act[b * 3u], act[b * 3u + 1u], act[b * 3u + 2u]);
        let z = rng_normal4(STREAM_PROPOSAL, 0u, P.t, b - r * P.br + runs[4u * r + 2u], i).xyz;
        xo = mz_move(parent, a, z);
    }
    x[gi * 3u] = xo.x;
    x[gi * 3u + 1u] = xo.y;
    x[gi * 3u + 2u] = xo.z;
    var h: MzAct;
    mz_encode(mz_features(xo), &h);
    var oo = 0.0;
    var os = 0.0;
    var ss = 0.0;
#unroll q MZ_ENC4
    {
        let o = oenc[b * MZ_ENC4 + {q}u];
        oo += dot(o, o);
        os += dot(o, h.s[{q}]);
        ss += dot(h.s[{q}], h.s[{q}]);
    }
#end
    let c = os / (sqrt(oo + MZ_NORM_EPS) * sqrt(ss + MZ_NORM_EPS));
    cosv[gi] = c;
    logr[gi] = -log(MZ_LIK_EPS + 1.0 - c);
    if P.want == 1u {
#unroll q MZ_ENC4
        senc[gi * MZ_ENC4 + {q}u] = h.s[{q}];
#end
    }
}
