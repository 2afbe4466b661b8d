// The known linear-Gaussian model (src/model/known_linear.rs), reading its f32 matrices from the
// stage's `par` accessor; offsets K_* come from the generated model header. It has no
// parameters, so its parameter-gradient hooks do nothing.
alias V = array<f32, MAXV>;

fn k_mv(off: u32, rows: u32, cols: u32, v: V) -> V {
    var vv = v;
    var out: V;
    for (var r = 0u; r < rows; r++) {
        var acc = 0.0;
        for (var c = 0u; c < cols; c++) {
            acc += par(off + r * cols + c) * vv[c];
        }
        out[r] = acc;
    }
    return out;
}

fn k_mv_b(off: u32, rows: u32, cols: u32, v: V, bias: V) -> V {
    var vv = v;
    var bb = bias;
    var out: V;
    for (var r = 0u; r < rows; r++) {
        var acc = bb[r];
        for (var c = 0u; c < cols; c++) {
            acc += par(off + r * cols + c) * vv[c];
        }
        out[r] = acc;
    }
    return out;
}

fn k_logpdf(x: V, mu: V, prec: u32, n: u32, ld: u32, cst: u32) -> f32 {
    var xx = x;
    var mm = mu;
    var q = 0.0;
    for (var i = 0u; i < n; i++) {
        let di = xx[i] - mm[i];
        for (var j = 0u; j < n; j++) {
            q += di * par(prec + i * n + j) * (xx[j] - mm[j]);
        }
    }
    return -0.5 * q - 0.5 * par(ld) - par(cst);
}

// g * d/dx log N(x; mu, P^-1) = -g P (x - mu).
fn k_logpdf_grad_x(x: V, mu: V, prec: u32, n: u32, g: f32) -> V {
    var xx = x;
    var mm = mu;
    var out: V;
    for (var i = 0u; i < n; i++) {
        var acc = 0.0;
        for (var j = 0u; j < n; j++) {
            acc += par(prec + i * n + j) * (xx[j] - mm[j]);
        }
        out[i] = 0.0 - g * acc;
    }
    return out;
}

fn model_log_obs(x: V, y: V) -> f32 {
    let mu = k_mv(K_B, M, D, x);
    return k_logpdf(y, mu, K_RPREC, M, K_RLD, K_MCONST);
}

fn model_log_dyn(parent: V, x: V) -> f32 {
    let mu = k_mv(K_A, D, D, parent);
    return k_logpdf(x, mu, K_QPREC, D, K_QLD, K_DCONST);
}

fn model_log_obs_bwd(x: V, y: V, g: f32, gbase: u32) {}

fn model_log_dyn_bwd(parent: V, x: V, g: f32, gbase: u32) {}

fn model_propose_weigh(parent: V, y: V, eps: V, x: ptr<function, V>) -> f32 {
    if KNOWN_OPTIMAL {
        let noise = k_mv(K_OPTL, D, D, eps);
        let ky = k_mv_b(K_OPTK, D, M, y, noise);
        *x = k_mv_b(K_OPTM, D, D, parent, ky);
        let mu = k_mv(K_H, M, D, parent);
        return k_logpdf(y, mu, K_SPREC, M, K_SLD, K_MCONST);
    }
    let noise = k_mv(K_LQ, D, D, eps);
    let xx = k_mv_b(K_A, D, D, parent, noise);
    *x = xx;
    return model_log_obs(xx, y);
}

// Returns dL/dparent given dL/dx and dL/dlog r.
fn model_propose_weigh_bwd(parent: V, y: V, eps: V, gx_in: V, glogr: f32, gbase: u32) -> V {
    var gx = gx_in;
    var gp: V;
    if KNOWN_OPTIMAL {
        for (var r = 0u; r < D; r++) {
            for (var c = 0u; c < D; c++) {
                gp[c] += par(K_OPTM + r * D + c) * gx[r];
            }
        }
        let mu = k_mv(K_H, M, D, parent);
        var gmu = k_logpdf_grad_x(mu, y, K_SPREC, M, glogr);
        for (var r = 0u; r < M; r++) {
            for (var c = 0u; c < D; c++) {
                gp[c] += par(K_H + r * D + c) * gmu[r];
            }
        }
        return gp;
    }
    var x: V;
    _ = model_propose_weigh(parent, y, eps, &x);
    let mu = k_mv(K_B, M, D, x);
    var gmu = k_logpdf_grad_x(mu, y, K_RPREC, M, glogr);
    for (var r = 0u; r < M; r++) {
        for (var c = 0u; c < D; c++) {
            gx[c] += par(K_B + r * D + c) * gmu[r];
        }
    }
    for (var r = 0u; r < D; r++) {
        for (var c = 0u; c < D; c++) {
            gp[c] += par(K_A + r * D + c) * gx[r];
        }
    }
    return gp;
}
