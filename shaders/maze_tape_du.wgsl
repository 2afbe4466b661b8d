// Stage maze_tape_du (the maze model on the GPU path's tape, src/gpu/maze_tape.rs): the
// per-particle part of normalise's backward at step t = P.t (normalise_bwd.wgsl wrote the
// trajectory's coefficients), as propose_bwd.wgsl applies it,
//   dL/du_i = dL/dlog W_i + W_i (f_i . dL/dxhat) - W_i s + W_i dL/dlog Zhat,
// f_i the estimate's features (x, y, cos, sin) of x_t. The bootstrap particles do not depend on
// the parameters, so there is no adjoint of x: dL/du is dL/dlog r (kept per step in `du_all`
// for the weights' backward after the sweep) and dL/dlog W~ (resample_bwd's input `du`).
#include "lib/common.wgsl"

// The features' width (normalise's D for this model).
const FD: u32 = 4u;

@group(0) @binding(1) var<storage, read_write> dlw: array<f32>;
@group(0) @binding(2) var<storage, read_write> lw: array<f32>;
@group(0) @binding(3) var<storage, read_write> x: array<f32>;
@group(0) @binding(4) var<storage, read_write> ncoef: array<f32>;
@group(0) @binding(5) var<storage, read_write> du: array<f32>;
// [T][B][N]
@group(0) @binding(6) var<storage, read_write> du_all: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let gi = flat_wg(wid, nwg) * 64u + li;
    if gi >= P.b * P.n {
        return;
    }
    let b = gi / P.n;
    let co = b * (FD + 2u);
    let w = exp(lw[gi]);
    let h = x[gi * 3u + 2u];
    let f = vec4<f32>(x[gi * 3u], x[gi * 3u + 1u], cos(h), sin(h));
    let dot = f.x * ncoef[co] + f.y * ncoef[co + 1u] + f.z * ncoef[co + 2u] + f.w * ncoef[co + 3u];
    let g = dlw[gi] + w * dot - w * ncoef[co + FD + 1u] + w * ncoef[co + FD];
    du[gi] = g;
    du_all[(P.t - 1u) * P.b * P.n + gi] = g;
}
