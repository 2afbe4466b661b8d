// The NF-DPF and the bootstrap DPF (src/model/nf_dpf.rs, realnvp.rs, mlp.rs) per particle:
// RealNVP coupling flows whose tanh MLPs read their weights through the stage's `par`, and the
// hand-written reverse mode. Parameter gradients go through the stage's `gadd(i, v)` into the
// calling thread's own slice (deterministic: no two threads share a slot). Backward passes
// recompute each layer's MLP from the stored layer input instead of keeping activations.
// Flows: 0 = dynamic T (dim D, no context), 1 = proposal F (dim D, context y), 2 = measurement
// G (dim M, context x). Layout offsets come from the generated model header.
alias V = array<f32, MAXV>;
alias WV = array<f32, MAXW>;
alias ACT = array<f32, NACT>;

const SCALE_BOUND: f32 = 3.0;

fn flow_dim(f: u32) -> u32 {
    if f == 2u {
        return M;
    }
    return D;
}

fn flow_ctx(f: u32) -> u32 {
    if f == 0u {
        return 0u;
    }
    if f == 1u {
        return M;
    }
    return D;
}

// Layer l keeps x_A (i % 2 == l % 2) and transforms x_B.
fn cl_na(dim: u32, l: u32) -> u32 {
    return (dim + 1u - (l & 1u)) / 2u;
}

fn cl_ia(l: u32, k: u32) -> u32 {
    return 2u * k + (l & 1u);
}

fn cl_ib(l: u32, j: u32) -> u32 {
    return 2u * j + 1u - (l & 1u);
}

fn mlp_index(f: u32, l: u32) -> u32 {
    return (f * NL + l) * (NH + 1u);
}

// out = MLP(inp); hidden activations (after tanh) go to `acts` for the backward.
fn mlp_fwd(wi: u32, nin: u32, nout: u32, inp: WV, acts: ptr<function, ACT>) -> WV {
    var cur = inp;
    var ni = nin;
    for (var k = 0u; k <= NH; k++) {
        var no = nout;
        if k < NH {
            no = HID[k];
        }
        let wo = W_OFF[wi + k];
        let bo = B_OFF[wi + k];
        var nxt: WV;
        for (var o = 0u; o < no; o++) {
            var acc = par(bo + o);
            for (var i = 0u; i < ni; i++) {
                acc += par(wo + o * ni + i) * cur[i];
            }
            if k < NH {
                let h = tanh_safe(acc);
                nxt[o] = h;
                (*acts)[HOFF[k] + o] = h;
            } else {
                nxt[o] = acc;
            }
        }
        cur = nxt;
        ni = no;
    }
    return cur;
}

// Backward of mlp_fwd: adds the parameter gradient (when `want`), returns dL/dinput.
fn mlp_bwd(wi: u32, nin: u32, nout: u32, inp: WV, acts: ptr<function, ACT>, gout: WV, want: bool) -> WV {
    var g = gout;
    var x0 = inp;
    for (var kk = 0u; kk <= NH; kk++) {
        let k = NH - kk;
        var ni = nin;
        if k > 0u {
            ni = HID[k - 1u];
        }
        var no = nout;
        if k < NH {
            no = HID[k];
        }
        let wo = W_OFF[wi + k];
        let bo = B_OFF[wi + k];
        var gi: WV;
        for (var o = 0u; o < no; o++) {
            let go = g[o];
            if go == 0.0 {
                continue;
            }
            if want {
                gadd(bo + o, go);
            }
            for (var i = 0u; i < ni; i++) {
                var a: f32;
                if k == 0u {
                    a = x0[i];
                } else {
                    a = (*acts)[HOFF[k - 1u] + i];
                }
                if want {
                    gadd(wo + o * ni + i, go * a);
                }
                gi[i] += go * par(wo + o * ni + i);
            }
        }
        if k > 0u {
            for (var i = 0u; i < ni; i++) {
                let a = (*acts)[HOFF[k - 1u] + i];
                gi[i] *= 1.0 - a * a;
            }
        }
        g = gi;
    }
    return g;
}

struct St {
    s: V,
    th: V,
    t: V,
    inp: WV,
}

// (s, t) of coupling layer l of flow f given the kept half of `keep` and the context.
fn cl_st(f: u32, l: u32, keep: V, ctx: V, acts: ptr<function, ACT>) -> St {
    var kp = keep;
    var cx = ctx;
    let dim = flow_dim(f);
    let nc = flow_ctx(f);
    let na = cl_na(dim, l);
    let nb = dim - na;
    var r: St;
    for (var k = 0u; k < na; k++) {
        r.inp[k] = kp[cl_ia(l, k)];
    }
    for (var k = 0u; k < nc; k++) {
        r.inp[na + k] = cx[k];
    }
    var out = mlp_fwd(mlp_index(f, l), na + nc, 2u * nb, r.inp, acts);
    for (var j = 0u; j < nb; j++) {
        let th = tanh_safe(out[j] / SCALE_BOUND);
        r.th[j] = th;
        r.s[j] = SCALE_BOUND * th;
        r.t[j] = out[nb + j];
    }
    return r;
}

fn flow_fwd(f: u32, x: ptr<function, V>, ctx: V) -> f32 {
    let dim = flow_dim(f);
    var ld = 0.0;
    for (var l = 0u; l < NL; l++) {
        var acts: ACT;
        let st = cl_st(f, l, *x, ctx, &acts);
        let nb = dim - cl_na(dim, l);
        for (var j = 0u; j < nb; j++) {
            let i = cl_ib(l, j);
            (*x)[i] = (*x)[i] * exp(st.s[j]) + st.t[j];
            ld += st.s[j];
        }
    }
    return ld;
}

fn flow_inv(f: u32, y: ptr<function, V>, ctx: V) -> f32 {
    let dim = flow_dim(f);
    var ld = 0.0;
    for (var ll = 0u; ll < NL; ll++) {
        let l = NL - 1u - ll;
        var acts: ACT;
        let st = cl_st(f, l, *y, ctx, &acts);
        let nb = dim - cl_na(dim, l);
        for (var j = 0u; j < nb; j++) {
            let i = cl_ib(l, j);
            (*y)[i] = ((*y)[i] - st.t[j]) * exp(-st.s[j]);
            ld -= st.s[j];
        }
    }
    return ld;
}

// Backward of flow_fwd from input x0: g holds dL/dy on entry, dL/dx on exit; dL/dctx is added
// to gc.
fn flow_fwd_bwd(f: u32, x0: V, ctx: V, g: ptr<function, V>, gld: f32, gc: ptr<function, V>, want: bool) {
    let dim = flow_dim(f);
    let nc = flow_ctx(f);
    var ins: array<V, NL>;
    var cur = x0;
    for (var l = 0u; l < NL; l++) {
        ins[l] = cur;
        var acts: ACT;
        let st = cl_st(f, l, cur, ctx, &acts);
        let nb = dim - cl_na(dim, l);
        for (var j = 0u; j < nb; j++) {
            let i = cl_ib(l, j);
            cur[i] = cur[i] * exp(st.s[j]) + st.t[j];
        }
    }
    for (var ll = 0u; ll < NL; ll++) {
        let l = NL - 1u - ll;
        var acts: ACT;
        var xin = ins[l];
        let st = cl_st(f, l, xin, ctx, &acts);
        let na = cl_na(dim, l);
        let nb = dim - na;
        var gout: WV;
        for (var j = 0u; j < nb; j++) {
            let i = cl_ib(l, j);
            let gy = (*g)[i];
            let e = exp(st.s[j]);
            let gs = gy * xin[i] * e + gld;
            (*g)[i] = gy * e;
            gout[j] = gs * (1.0 - st.th[j] * st.th[j]);
            gout[nb + j] = gy;
        }
        let gin = mlp_bwd(mlp_index(f, l), na + nc, 2u * nb, st.inp, &acts, gout, want);
        for (var k = 0u; k < na; k++) {
            (*g)[cl_ia(l, k)] += gin[k];
        }
        for (var k = 0u; k < nc; k++) {
            (*gc)[k] += gin[na + k];
        }
    }
}

// Backward of flow_inv from input y0: g holds dL/dx on entry, dL/dy on exit.
fn flow_inv_bwd(f: u32, y0: V, ctx: V, g: ptr<function, V>, gld: f32, gc: ptr<function, V>, want: bool) {
    let dim = flow_dim(f);
    let nc = flow_ctx(f);
    var ins: array<V, NL>;
    var cur = y0;
    for (var ll = 0u; ll < NL; ll++) {
        let l = NL - 1u - ll;
        ins[l] = cur;
        var acts: ACT;
        let st = cl_st(f, l, cur, ctx, &acts);
        let nb = dim - cl_na(dim, l);
        for (var j = 0u; j < nb; j++) {
            let i = cl_ib(l, j);
            cur[i] = (cur[i] - st.t[j]) * exp(-st.s[j]);
        }
    }
    for (var l = 0u; l < NL; l++) {
        var acts: ACT;
        var yin = ins[l];
        let st = cl_st(f, l, yin, ctx, &acts);
        let na = cl_na(dim, l);
        let nb = dim - na;
        var gout: WV;
        for (var j = 0u; j < nb; j++) {
            let i = cl_ib(l, j);
            let gx = (*g)[i];
            let e = exp(-st.s[j]);
            let out_b = (yin[i] - st.t[j]) * e;
            let gs = -gx * out_b - gld;
            (*g)[i] = gx * e;
            gout[j] = gs * (1.0 - st.th[j] * st.th[j]);
            gout[nb + j] = -gx * e;
        }
        let gin = mlp_bwd(mlp_index(f, l), na + nc, 2u * nb, st.inp, &acts, gout, want);
        for (var k = 0u; k < na; k++) {
            (*g)[cl_ia(l, k)] += gin[k];
        }
        for (var k = 0u; k < nc; k++) {
            (*gc)[k] += gin[na + k];
        }
    }
}

fn diag_logpdf(x: V, mu: V, logs: u32, n: u32) -> f32 {
    var xx = x;
    var mm = mu;
    var lp = 0.0;
    for (var i = 0u; i < n; i++) {
        let ls = par(logs + i);
        let z = (xx[i] - mm[i]) * exp(-ls);
        lp -= 0.5 * z * z + ls + HALF_LOG_2PI;
    }
    return lp;
}

fn diag_logpdf_bwd(x: V, mu: V, logs: u32, n: u32, g: f32, gx: ptr<function, V>, gmu: ptr<function, V>, glogs: ptr<function, V>) {
    var xx = x;
    var mm = mu;
    for (var i = 0u; i < n; i++) {
        let inv = exp(-par(logs + i));
        let z = (xx[i] - mm[i]) * inv;
        (*gx)[i] -= g * z * inv;
        (*gmu)[i] += g * z * inv;
        (*glogs)[i] += g * (z * z - 1.0);
    }
}

// out = W v + b for a (rows x cols) block of the parameters.
fn p_mv_b(w: u32, b: u32, rows: u32, cols: u32, v: V) -> V {
    var vv = v;
    var out: V;
    for (var r = 0u; r < rows; r++) {
        var acc = par(b + r);
        for (var c = 0u; c < cols; c++) {
            acc += par(w + r * cols + c) * vv[c];
        }
        out[r] = acc;
    }
    return out;
}

// Backward of p_mv_b: parameter gradient (when `want`) and dL/dv added to gv.
fn p_mv_b_bwd(w: u32, b: u32, rows: u32, cols: u32, v: V, g: V, gv: ptr<function, V>, want: bool) {
    var vv = v;
    var gg = g;
    for (var r = 0u; r < rows; r++) {
        let gr = gg[r];
        if want {
            for (var c = 0u; c < cols; c++) {
                gadd(w + r * cols + c, gr * vv[c]);
            }
            gadd(b + r, gr);
        }
        for (var c = 0u; c < cols; c++) {
            (*gv)[c] += par(w + r * cols + c) * gr;
        }
    }
}

struct ObsFwd {
    lp: f32,
    v: V,
    mu: V,
}

fn log_obs_fwd(x: V, y: V) -> ObsFwd {
    var r: ObsFwd;
    var v = y;
    let ld = flow_inv(2u, &v, x);
    r.v = v;
    r.mu = p_mv_b(OFF_CMAT, OFF_CBIAS, M, D, x);
    r.lp = diag_logpdf(v, r.mu, OFF_LOGS, M) + ld;
    return r;
}

fn log_obs_bwd_inner(x: V, y: V, fw: ObsFwd, g: f32, gx: ptr<function, V>, want: bool) {
    var gv: V;
    var gmu: V;
    var glogs: V;
    diag_logpdf_bwd(fw.v, fw.mu, OFF_LOGS, M, g, &gv, &gmu, &glogs);
    if want {
        for (var i = 0u; i < M; i++) {
            gadd(OFF_LOGS + i, glogs[i]);
        }
    }
    p_mv_b_bwd(OFF_CMAT, OFF_CBIAS, M, D, x, gmu, gx, want);
    // v = G^-1(y; x): the gradient reaches x through the context
    flow_inv_bwd(2u, y, x, &gv, g, gx, want);
}

fn log_dyn_fwd(parent: V, x: V) -> ObsFwd {
    var r: ObsFwd;
    var w = x;
    var none: V;
    let ld = flow_inv(0u, &w, none);
    r.v = w;
    r.mu = p_mv_b(OFF_AMAT, OFF_ABIAS, D, D, parent);
    r.lp = diag_logpdf(w, r.mu, OFF_LOGSIG, D) + ld;
    return r;
}

fn log_dyn_bwd_inner(parent: V, x: V, fw: ObsFwd, g: f32, gx: ptr<function, V>, gparent: ptr<function, V>, want: bool) {
    var gw: V;
    var gmu: V;
    var glogsig: V;
    diag_logpdf_bwd(fw.v, fw.mu, OFF_LOGSIG, D, g, &gw, &gmu, &glogsig);
    if want {
        for (var i = 0u; i < D; i++) {
            gadd(OFF_LOGSIG + i, glogsig[i]);
        }
    }
    p_mv_b_bwd(OFF_AMAT, OFF_ABIAS, D, D, parent, gmu, gparent, want);
    var none: V;
    flow_inv_bwd(0u, x, none, &gw, g, &none, want);
    for (var i = 0u; i < D; i++) {
        (*gx)[i] += gw[i];
    }
}

fn model_log_obs(x: V, y: V) -> f32 {
    return log_obs_fwd(x, y).lp;
}

fn model_log_dyn(parent: V, x: V) -> f32 {
    return log_dyn_fwd(parent, x).lp;
}

// Parameter gradient of g * log p(y | x) (x, y fixed).
fn model_log_obs_bwd(x: V, y: V, g: f32, gbase: u32) {
    let fw = log_obs_fwd(x, y);
    var gx: V;
    log_obs_bwd_inner(x, y, fw, g, &gx, true);
}

// Parameter gradient of g * log p(x | parent) (both fixed).
fn model_log_dyn_bwd(parent: V, x: V, g: f32, gbase: u32) {
    let fw = log_dyn_fwd(parent, x);
    var gx: V;
    var gp: V;
    log_dyn_bwd_inner(parent, x, fw, g, &gx, &gp, true);
}

struct PropFwd {
    logr: f32,
    mu: V,
    xdot: V,
    z1: V,
    x: V,
}

fn prop_fwd(parent: V, y: V, eps: V) -> PropFwd {
    var r: PropFwd;
    var ee = eps;
    r.mu = p_mv_b(OFF_AMAT, OFF_ABIAS, D, D, parent);
    for (var i = 0u; i < D; i++) {
        r.xdot[i] = r.mu[i] + exp(par(OFF_LOGSIG + i)) * ee[i];
    }
    var z1 = r.xdot;
    var none: V;
    let ld_t = flow_fwd(0u, &z1, none);
    r.z1 = z1;
    if NF_BOOTSTRAP {
        r.x = z1;
        r.logr = model_log_obs(z1, y);
        return r;
    }
    var x = z1;
    let ld_f = flow_fwd(1u, &x, y);
    r.x = x;
    let lq0 = diag_logpdf(r.xdot, r.mu, OFF_LOGSIG, D);
    let logq = lq0 - ld_t - ld_f;
    let lpd = model_log_dyn(parent, x);
    let lpo = model_log_obs(x, y);
    r.logr = lpd + lpo - logq;
    return r;
}

fn model_propose_weigh(parent: V, y: V, eps: V, x: ptr<function, V>) -> f32 {
    let r = prop_fwd(parent, y, eps);
    *x = r.x;
    return r.logr;
}

// Returns dL/dparent given dL/dx and dL/dlog r; adds the parameter gradient.
fn model_propose_weigh_bwd(parent: V, y: V, eps: V, gx_in: V, glogr: f32, gbase: u32) -> V {
    var ee = eps;
    let f = prop_fwd(parent, y, eps);
    var gx = gx_in;
    var gparent: V;
    var g_xdot: V;
    var gmu: V;
    var glogsig: V;
    var none: V;
    if !NF_BOOTSTRAP {
        let fo = log_obs_fwd(f.x, y);
        log_obs_bwd_inner(f.x, y, fo, glogr, &gx, true);
        let fd = log_dyn_fwd(parent, f.x);
        log_dyn_bwd_inner(parent, f.x, fd, glogr, &gx, &gparent, true);
        // log q = lq0 - ldT - ldF, and d log r / d log q = -1
        let glq = -glogr;
        var gy: V;
        flow_fwd_bwd(1u, f.z1, y, &gx, -glq, &gy, true);
        flow_fwd_bwd(0u, f.xdot, none, &gx, -glq, &none, true);
        g_xdot = gx;
        diag_logpdf_bwd(f.xdot, f.mu, OFF_LOGSIG, D, glq, &g_xdot, &gmu, &glogsig);
    } else {
        let fo = log_obs_fwd(f.z1, y);
        log_obs_bwd_inner(f.z1, y, fo, glogr, &gx, true);
        flow_fwd_bwd(0u, f.xdot, none, &gx, 0.0, &none, true);
        g_xdot = gx;
    }
    // xdot = mu + exp(log sigma) * eps
    for (var i = 0u; i < D; i++) {
        gmu[i] += g_xdot[i];
        glogsig[i] += g_xdot[i] * exp(par(OFF_LOGSIG + i)) * ee[i];
        gadd(OFF_LOGSIG + i, glogsig[i]);
    }
    p_mv_b_bwd(OFF_AMAT, OFF_ABIAS, D, D, parent, gmu, &gparent, true);
    return gparent;
}
const MODEL_BWD_USES_NOISE: bool = true;

// The flows recompute their intermediates from the noise; x_t is not needed.
fn model_propose_weigh_bwd_x(parent: V, y: V, eps: V, x: V, gx_in: V, glogr: f32, gbase: u32) -> V {
    return model_propose_weigh_bwd(parent, y, eps, gx_in, glogr, gbase);
}
