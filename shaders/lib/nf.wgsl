// The NF-DPF and the bootstrap DPF (src/model/nf_dpf.rs, realnvp.rs, mlp.rs) per particle:
// RealNVP coupling flows whose tanh MLPs read their weights through the stage's `par`, and the
// hand-written reverse mode. Parameter gradients go through the stage's `gadd(i, v)` into a
// slice no other thread (or subgroup, lib/gacc_sg.wgsl) writes: deterministic. The flows and their
// backward passes (nfl_*) are straight-line code generated for the model's shapes
// (src/gpu/nfgen.rs, the include "model_gen"); backward passes recompute the particle's
// forward from the stored x_t, parent and noise (the tape keeps no activations), recording
// what the flows' backward needs. propose_weigh's backward comes in two halves, one kernel
// each: the density terms (model_bwd_dens) and the draw (model_bwd_draw). Flows: 0 = dynamic
// T (dim D, no context), 1 = proposal F (dim D, context y), 2 = measurement G (dim M, context
// x).
alias V = array<f32, MAXV>;
alias WV = array<f32, MAXW>;
alias ACT = array<f32, NACT>;

// the contracting side's bound (src/model/realnvp.rs SCALE_BOUND)
const SCALE_BOUND: f32 = 3.0;

// One coupling layer's MLP input, hidden activations (after tanh) and outputs s = b tanh(. / b)
// (b: the coupling's expansion bound where the output is positive, SCALE_BOUND else),
// th = tanh(. / b), t (generated nfl_st_*).
struct St {
    s: V,
    th: V,
    t: V,
    inp: WV,
    acts: ACT,
}

// What a flow's backward needs of its forward (or inverse): each layer's input and St.
struct FR {
    ins: array<V, NL>,
    sts: array<St, NL>,
}

// Generated with the flows (src/gpu/nfgen.rs): diag_logpdf_d / _m (log N(x; mu, diag
// exp(logs)^2) over D or M entries) and their backward diag_logpdf_bwd_d / _m; pmv_a (A v + a,
// the dynamic mean) and pmv_c (C v + c, the measurement mean) and their backward pmv_a_bwd /
// pmv_c_bwd.

struct ObsFwd {
    lp: f32,
    v: V,
    mu: V,
    rec: FR,
}

fn log_obs_fwd(x: V, y: V) -> ObsFwd {
    var r: ObsFwd;
    var v = y;
    // a pointer argument must be a whole variable (naga's SPIR-V writer)
    var rec: FR;
    let ld = nfl_inv_2(&v, x, &rec);
    r.rec = rec;
    r.v = v;
    r.mu = pmv_c(x);
    r.lp = diag_logpdf_m(v, r.mu, OFF_LOGS) + ld;
    return r;
}

fn log_obs_bwd_inner(x: V, y: V, fw: ObsFwd, g: f32, gx: ptr<function, V>, want: bool) {
    var gv: V;
    var gmu: V;
    var glogs: V;
    diag_logpdf_bwd_m(fw.v, fw.mu, OFF_LOGS, g, &gv, &gmu, &glogs);
    if want {
        // a loop: one update site (a loop over the SIMD lanes on llvmpipe) instead of M
        for (var i = 0u; i < M; i++) {
            gadd(GOFF_LOGS + i, glogs[i]);
        }
    }
    pmv_c_bwd(x, gmu, gx, want);
    // v = G^-1(y; x): the gradient reaches x through the context
    nfl_inv_bwd_2(fw.rec, &gv, g, gx, want);
}

fn log_dyn_fwd(parent: V, x: V) -> ObsFwd {
    var r: ObsFwd;
    var w = x;
    var none: V;
    var rec: FR;
    let ld = nfl_inv_0(&w, none, &rec);
    r.rec = rec;
    r.v = w;
    r.mu = pmv_a(parent);
    r.lp = diag_logpdf_d(w, r.mu, OFF_LOGSIG) + ld;
    return r;
}

fn log_dyn_bwd_inner(parent: V, x: V, fw: ObsFwd, g: f32, gx: ptr<function, V>, gparent: ptr<function, V>, want: bool) {
    var gw: V;
    var gmu: V;
    var glogsig: V;
    diag_logpdf_bwd_d(fw.v, fw.mu, OFF_LOGSIG, g, &gw, &gmu, &glogsig);
    if want {
        for (var i = 0u; i < D; i++) {
            gadd(GOFF_LOGSIG + i, glogsig[i]);
        }
    }
    pmv_a_bwd(parent, gmu, gparent, want);
    var none: V;
    nfl_inv_bwd_0(fw.rec, &gw, g, &none, want);
#unroll i D
    (*gx)[{i}] += gw[{i}];
#end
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
    rec0: FR,
    rec1: FR,
}

// The proposal's draw and, when `want_logr` (the backward needs only the draw), log r.
fn prop_fwd(parent: V, y: V, eps: V, want_logr: bool) -> PropFwd {
    var r: PropFwd;
    r.mu = pmv_a(parent);
#unroll i D
    r.xdot[{i}] = r.mu[{i}] + exp(par(OFF_LOGSIG + {i}u)) * eps[{i}];
#end
    var z1 = r.xdot;
    var none: V;
    var rec0: FR;
    let ld_t = nfl_fwd_0(&z1, none, &rec0);
    r.rec0 = rec0;
    r.z1 = z1;
    if NF_BOOTSTRAP {
        r.x = z1;
        if want_logr {
            r.logr = model_log_obs(z1, y);
        }
        return r;
    }
    var x = z1;
    var rec1: FR;
    let ld_f = nfl_fwd_1(&x, y, &rec1);
    r.rec1 = rec1;
    r.x = x;
    if !want_logr {
        return r;
    }
    let lq0 = diag_logpdf_d(r.xdot, r.mu, OFF_LOGSIG);
    let logq = lq0 - ld_t - ld_f;
    let lpd = model_log_dyn(parent, x);
    let lpo = model_log_obs(x, y);
    r.logr = lpd + lpo - logq;
    return r;
}

fn model_propose_weigh(parent: V, y: V, eps: V, x: ptr<function, V>) -> f32 {
    let r = prop_fwd(parent, y, eps, true);
    *x = r.x;
    return r.logr;
}

// The backward of the weight's density terms log p(y | x) + log p(x | parent) (the whole
// log r for the bootstrap DPF) from the stored x: adds their dL/dx to gx, returns their
// dL/dparent and adds the parameter gradient (propose_weigh_bwd_dens.wgsl).
fn model_bwd_dens(parent: V, y: V, x: V, gx: ptr<function, V>, glogr: f32) -> V {
    var gparent: V;
    let fo = log_obs_fwd(x, y);
    log_obs_bwd_inner(x, y, fo, glogr, gx, true);
    if !NF_BOOTSTRAP {
        let fd = log_dyn_fwd(parent, x);
        log_dyn_bwd_inner(parent, x, fd, glogr, gx, &gparent, true);
    }
    return gparent;
}

// The backward through the draw x = F(T(mu(parent) + sigma eps); y) and log q, given the total
// dL/dx (after model_bwd_dens) and dL/dlog r: returns `gparent_in` plus the draw's dL/dparent
// and adds the parameter gradient (propose_weigh_bwd_draw.wgsl).
fn model_bwd_draw(parent: V, y: V, eps: V, gx_in: V, glogr: f32, gparent_in: V) -> V {
    let f = prop_fwd(parent, y, eps, false);
    var gx = gx_in;
    var gparent = gparent_in;
    var g_xdot: V;
    var gmu: V;
    var glogsig: V;
    var none: V;
    if !NF_BOOTSTRAP {
        // log q = lq0 - ldT - ldF, and d log r / d log q = -1
        let glq = -glogr;
        var gy: V;
        nfl_fwd_bwd_1(f.rec1, &gx, -glq, &gy, true);
        nfl_fwd_bwd_0(f.rec0, &gx, -glq, &none, true);
        g_xdot = gx;
        diag_logpdf_bwd_d(f.xdot, f.mu, OFF_LOGSIG, glq, &g_xdot, &gmu, &glogsig);
    } else {
        nfl_fwd_bwd_0(f.rec0, &gx, 0.0, &none, true);
        g_xdot = gx;
    }
    // xdot = mu + exp(log sigma) * eps
#unroll i D
    gmu[{i}] += g_xdot[{i}];
    glogsig[{i}] += g_xdot[{i}] * exp(par(OFF_LOGSIG + {i}u)) * eps[{i}];
#end
    for (var i = 0u; i < D; i++) {
        gadd(GOFF_LOGSIG + i, glogsig[i]);
    }
    pmv_a_bwd(parent, gmu, &gparent, true);
    return gparent;
}
