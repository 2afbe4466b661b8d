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

const NONE: u32 = 0xffffffffu;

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

fn parent_of(j: u32) -> V {
    if MODEL_BWD_USES_PARENT {
        return px_load_x_prev(j);
    }
    var unused: V;
    return unused;
}

// Ancestors z0 .. z1 - 1 have no children.
fn ancestors_zero(base: u32, z0: u32, z1: u32) {
    var zero: array<f32, D>;
    for (var z = z0; z < z1; z++) {
        px_store_dx_prev(base + z, zero);
        dlw_prev[base + z] = 0.0;
    }
}

// Sums and g of a partial range at offset `at` of block record `r`.
fn part_save(r: u32, at: u32, acc: array<f32, D>, g: f32) {
    let o = r * RB_STRIDE + at;
#unroll k D
    rbblk[o + {k}u] = acc[{k}];
#end
    rbblk[o + D] = g;
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let n = P.n;
    let nb = (n + RBP - 1u) / RBP;
    let gid = flat_wg(wid, nwg) * 64u + li;
    if gid >= P.b * nb {
        return;
    }
    let b = gid / nb;
    let blk = gid % nb;
    let base = b * n;
    let lo = blk * RBP;
    let hi = min(lo + RBP, n);
    let tr = traj_load(b);
    if flags[(P.t - 1u) * P.b + b] == 0u {
        for (var i = lo; i < hi; i++) {
            let c = child_bwd(base + i, tr, parent_of(base + anc[base + i]));
            var gp: array<f32, D>;
#unroll k D
            gp[{k}] = c.gp[{k}];
#end
            px_store_dx_prev(base + i, gp);
            dlw_prev[base + i] = c.du;
        }
        return;
    }
    // the sum of dL/du over the trajectory (see the top)
    let sum_dl = tr.dlogz;
    // unrolled (see the preprocessor): constant indices keep acc in registers
    var acc: array<f32, D>;
    var g = 0.0;
    var cur = NONE;
    var owned = false;
    var head_cont = false;
    var tail_open = false;
    var prev = NONE;
    var parent: V;
    if lo > 0u {
        prev = anc[base + lo - 1u];
    }
    for (var i = lo; i < hi; i++) {
        let a = anc[base + i];
        if a != cur {
            if i > lo {
                // the range [.., i) ends inside the block
                if owned {
                    ancestor_write(base, n, cur, acc, g);
                } else {
                    part_save(gid, 0u, acc, g);
                }
            }
            owned = !(i == lo && a == prev);
            if owned {
                // the childless ancestors between the previous range and this one
                var last = prev;
                if i > lo {
                    last = cur;
                }
                ancestors_zero(base, last + 1u, a);
            }
            cur = a;
            // the range's children share their parent: loaded once
            parent = parent_of(base + a);
#unroll k D
            acc[{k}] = 0.0;
#end
            g = 0.0;
        }
        let c = child_bwd(base + i, tr, parent);
#unroll k D
        acc[{k}] += c.gp[{k}];
#end
        g += c.du - exp(lwt[base + i]) * sum_dl;
    }
    let cont = hi < n && anc[base + hi] == cur;
    if owned {
        if cont {
            tail_open = true;
            part_save(gid, D + 1u, acc, g);
            rbidx[3u * gid + 2u] = cur;
        } else {
            ancestor_write(base, n, cur, acc, g);
        }
    } else {
        part_save(gid, 0u, acc, g);
        head_cont = cont;
    }
    if hi == n {
        ancestors_zero(base, cur + 1u, n);
    }
    rbidx[3u * gid] = select(0u, 1u, head_cont);
    rbidx[3u * gid + 1u] = select(0u, 1u, tail_open);
}
