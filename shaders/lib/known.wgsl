// The known linear-Gaussian model (src/model/known_linear.rs). The host generates kn_<matrix>
// functions (M v, bias + M v, M^T v, e^T M e) as straight-line code with the model's f32
// matrices folded in and zero entries left out (gpu/header.rs, `known_matrix_fns`): no loads,
// and the diagonal B, Q, R of the paper cost O(d). The model has no parameters, so its
// parameter-gradient hooks do nothing. (V is declared by the header.) Its backward needs x_t
// and, with the optimal proposal only, the parent (propose_resample_bwd skips the load
// otherwise); not the noise.
const MODEL_BWD_USES_NOISE: bool = false;
const MODEL_BWD_USES_PARENT: bool = KNOWN_OPTIMAL;

// Element-wise helpers over all MAXV entries (unrolled: entries past D or M are unused).
fn k_diff(a: V, b: V) -> V {
    var out: V;
#unroll k MAXV
    out[{k}] = a[{k}] - b[{k}];
#end
    return out;
}

fn k_scale(a: V, s: f32) -> V {
    var out: V;
#unroll k MAXV
    out[{k}] = a[{k}] * s;
#end
    return out;
}

fn k_add(a: V, b: V) -> V {
    var out: V;
#unroll k MAXV
    out[{k}] = a[{k}] + b[{k}];
#end
    return out;
}

fn model_log_obs(x: V, y: V) -> f32 {
    let e = k_diff(y, kn_b(x));
    return -0.5 * kn_rprec_quad(e) - 0.5 * KC_RLD - KC_MCONST;
}

fn model_log_dyn(parent: V, x: V) -> f32 {
    let e = k_diff(x, kn_a(parent));
    return -0.5 * kn_qprec_quad(e) - 0.5 * KC_QLD - KC_DCONST;
}

fn model_log_obs_bwd(x: V, y: V, g: f32, gbase: u32) {}

fn model_log_dyn_bwd(parent: V, x: V, g: f32, gbase: u32) {}

fn model_propose_weigh(parent: V, y: V, eps: V, x: ptr<function, V>) -> f32 {
    if KNOWN_OPTIMAL {
        let noise = kn_optl(eps);
        let ky = kn_optk_b(y, noise);
        *x = kn_optm_b(parent, ky);
        let e = k_diff(y, kn_h(parent));
        return -0.5 * kn_sprec_quad(e) - 0.5 * KC_SLD - KC_MCONST;
    }
    let xx = kn_a_b(parent, kn_lq(eps));
    *x = xx;
    return model_log_obs(xx, y);
}

// Returns dL/dparent given x_t, dL/dx_t and dL/dlog r.
fn model_propose_weigh_bwd_x(parent: V, y: V, eps: V, x: V, gx_in: V, glogr: f32, gbase: u32) -> V {
    if KNOWN_OPTIMAL {
        // log r = log N(y; H parent, S): d/dparent = H^T S^-1 (y - H parent); x = M parent + ...
        let e = k_diff(y, kn_h(parent));
        return k_add(kn_optm_t(gx_in), kn_h_t(k_scale(kn_sprec(e), glogr)));
    }
    // log r = log N(y; B x, R): d/dx = B^T R^-1 (y - B x); x = A parent + noise
    let e = k_diff(y, kn_b(x));
    let gx = k_add(gx_in, kn_b_t(k_scale(kn_rprec(e), glogr)));
    return kn_a_t(gx);
}
