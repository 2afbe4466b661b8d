// Backward of propose_weigh and resample in one kernel, for models without parameters (the
// known linear-Gaussian model): the host uses it in place of propose_weigh_bwd,
// resample_bwd_sum and resample_bwd where the model has no parameter gradient to keep
// (gpu/backend.rs). One thread per block of RBP consecutive children, as resample_bwd: each
// child's dL/du and dL/dparent are computed where resample_bwd sums them, in registers, so
// neither goes through memory, and the trajectory's normalise coefficients and observation are
// loaded once per block instead of once per particle. On llvmpipe every storage access is a
// loop over the SIMD lanes; this takes the two kernels' 80 per-particle accesses to 36.
//
// resample_bwd needs S = sum_i dL/du_i over the trajectory before any ancestor's
// dL/dlog W_{t-1}. With u_i = log W~_i + log r_i, log W = u - logsumexp(u) and log Zhat =
// logsumexp(u) + const, shifting every u_i by c moves only log Zhat, so S = dL/dlog Zhat_t
// (normalise_bwd.wgsl: sum_i dL/du_i = sum dl_i - s + dL/dlog Zhat with s = sum dl_i, as
// sum_i W_i = 1 and sum_i W_i x_i = xhat). S is read from ncoef, not summed.
#include "model"
#include "lib/common.wgsl"

@group(0) @binding(1) var<storage, read_write> obs: array<f32>;
@group(0) @binding(2) var<storage, read_write> x_prev: array<PX>;
@group(0) @binding(3) var<storage, read_write> anc: array<u32>;
@group(0) @binding(4) var<storage, read_write> x: array<PX>;
@group(0) @binding(5) var<storage, read_write> dx: array<PX>;
@group(0) @binding(6) var<storage, read_write> lw: array<f32>;
@group(0) @binding(7) var<storage, read_write> dlw: array<f32>;
@group(0) @binding(8) var<storage, read_write> ncoef: array<f32>;
@group(0) @binding(9) var<storage, read_write> lw_prev: array<f32>;
@group(0) @binding(10) var<storage, read_write> lwt: array<f32>;
@group(0) @binding(11) var<storage, read_write> flags: array<u32>;
@group(0) @binding(12) var<storage, read_write> dx_prev: array<PX>;
@group(0) @binding(13) var<storage, read_write> dlw_prev: array<f32>;
@group(0) @binding(14) var<storage, read_write> rbblk: array<f32>;
@group(0) @binding(15) var<storage, read_write> rbidx: array<u32>;

// x_{t-1}, x_t, dL/dx_t (V) and dL/dx_{t-1} (D floats) as vec2 where D is even
#include "lib/pvec_fused"
#include "lib/resample_bwd_io.wgsl"

// What one block reads once of its trajectory: normalise_bwd's coefficients and y_t.
struct Traj {
    cg: array<f32, D>,
    dlogz: f32,
    s: f32,
    y: V,
}

// One child's dL/du and dL/dparent, as propose_weigh_bwd computes them.
struct Child {
    du: f32,
    gp: V,
}

fn traj_load(b: u32) -> Traj {
    var tr: Traj;
    let co = b * (D + 2u);
#unroll k D
    tr.cg[{k}] = ncoef[co + {k}u];
#end
    tr.dlogz = ncoef[co + D];
    tr.s = ncoef[co + D + 1u];
    let yo = (b * P.t_len + P.t - 1u) * M;
#unroll k M
    tr.y[{k}] = obs[yo + {k}u];
#end
    return tr;
}

// Child g's backward (propose_weigh_bwd.wgsl, particle_bwd): normalise's per-particle part,
// then the model's. `parent` is only read by models whose backward needs it.
fn child_bwd(g: u32, tr: Traj, parent: V) -> Child {
    var c: Child;
    let l = lw[g];
    let w = exp(l);
    let xc = px_load_x(g);
    let dxg = px_load_dx(g);
    var dot = 0.0;
#unroll k D
    dot += xc[{k}] * tr.cg[{k}];
#end
    c.du = dlw[g] + w * dot - w * tr.s + w * tr.dlogz;
    var gx: V;
    var zero_adj = c.du == 0.0;
#unroll k D
    gx[{k}] = dxg[{k}] + w * tr.cg[{k}];
    zero_adj = zero_adj && gx[{k}] == 0.0;
#end
    if zero_adj || (!is_finite(l) && l < 0.0) {
        // no adjoint or no weight: exactly zero, as propose_weigh_bwd (0 x inf would be NaN)
        return c;
    }
    var eps: V;
    c.gp = model_propose_weigh_bwd_x(parent, tr.y, eps, xc, gx, c.du, 0u);
    return c;
}

// The block's trajectory (block_begin) and the parent last loaded (child_grad): the children
// of one ancestor are consecutive, so the parent is loaded once per range.
var<private> TR: Traj;
var<private> PARENT_J: u32;
var<private> PARENT: V;

fn block_begin(b: u32) -> f32 {
    TR = traj_load(b);
    PARENT_J = NONE;
    // the sum of dL/du over the trajectory (see the top)
    return TR.dlogz;
}

fn child_grad(g: u32, a: u32) -> ChildGrad {
    let j = g - g % P.n + a;
    if MODEL_BWD_USES_PARENT && j != PARENT_J {
        PARENT = px_load_x_prev(j);
        PARENT_J = j;
    }
    let c = child_bwd(g, TR, PARENT);
    var out: ChildGrad;
    out.du = c.du;
#unroll k D
    out.gp[{k}] = c.gp[{k}];
#end
    return out;
}

#include "lib/resample_bwd_walk.wgsl"
