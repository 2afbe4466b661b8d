// Stand-in for the generated model header (validation only), written by
// src/gpu/nfgen.rs's test `stand_in_headers_are_current` (SDPF_BLESS=1 rewrites it).
const D: u32 = 3u;
const M: u32 = 2u;
const MAXV: u32 = 3u;
const DB: u32 = 1u;
const RWG: u32 = 256u;
const PPT: u32 = 4u;
const RBP: u32 = 16u;
const PAR_UNIFORM: bool = true;
const NPV: u32 = 101u;
const ONE_RUN: bool = false;
const SG_GRADS: bool = true;
const NP: u32 = 201u;
const HAS_PARAMS: bool = true;
const NF_BOOTSTRAP: bool = false;
const OFF_AMAT: u32 = 0u;
const OFF_ABIAS: u32 = 9u;
const OFF_LOGSIG: u32 = 12u;
const OFF_CMAT: u32 = 131u;
const OFF_CBIAS: u32 = 137u;
const OFF_LOGS: u32 = 139u;
const NACT: u32 = 1u;
const MAXW: u32 = 5u;
const NL: u32 = 2u;
const NPG: u32 = 272u;
const GOFF_LOGSIG: u32 = 15u;
const GOFF_LOGS: u32 = 190u;
// @model_gen: functions generated for the model (src/gpu/nfgen.rs)
fn diag_logpdf_d(x: V, mu: V, logs: u32) -> f32 {
    var lp = 0.0;
    {
        let ls = par(logs + 0u);
        let z = (x[0] - mu[0]) * exp(-ls);
        lp -= 0.5 * z * z + ls + HALF_LOG_2PI;
    }
    {
        let ls = par(logs + 1u);
        let z = (x[1] - mu[1]) * exp(-ls);
        lp -= 0.5 * z * z + ls + HALF_LOG_2PI;
    }
    {
        let ls = par(logs + 2u);
        let z = (x[2] - mu[2]) * exp(-ls);
        lp -= 0.5 * z * z + ls + HALF_LOG_2PI;
    }
    return lp;
}
fn diag_logpdf_bwd_d(x: V, mu: V, logs: u32, g: f32, gx: ptr<function, V>, gmu: ptr<function, V>, glogs: ptr<function, V>) {
    {
        let inv = exp(-par(logs + 0u));
        let z = (x[0] - mu[0]) * inv;
        (*gx)[0] -= g * z * inv;
        (*gmu)[0] += g * z * inv;
        (*glogs)[0] += g * (z * z - 1.0);
    }
    {
        let inv = exp(-par(logs + 1u));
        let z = (x[1] - mu[1]) * inv;
        (*gx)[1] -= g * z * inv;
        (*gmu)[1] += g * z * inv;
        (*glogs)[1] += g * (z * z - 1.0);
    }
    {
        let inv = exp(-par(logs + 2u));
        let z = (x[2] - mu[2]) * inv;
        (*gx)[2] -= g * z * inv;
        (*gmu)[2] += g * z * inv;
        (*glogs)[2] += g * (z * z - 1.0);
    }
}
fn diag_logpdf_m(x: V, mu: V, logs: u32) -> f32 {
    var lp = 0.0;
    {
        let ls = par(logs + 0u);
        let z = (x[0] - mu[0]) * exp(-ls);
        lp -= 0.5 * z * z + ls + HALF_LOG_2PI;
    }
    {
        let ls = par(logs + 1u);
        let z = (x[1] - mu[1]) * exp(-ls);
        lp -= 0.5 * z * z + ls + HALF_LOG_2PI;
    }
    return lp;
}
fn diag_logpdf_bwd_m(x: V, mu: V, logs: u32, g: f32, gx: ptr<function, V>, gmu: ptr<function, V>, glogs: ptr<function, V>) {
    {
        let inv = exp(-par(logs + 0u));
        let z = (x[0] - mu[0]) * inv;
        (*gx)[0] -= g * z * inv;
        (*gmu)[0] += g * z * inv;
        (*glogs)[0] += g * (z * z - 1.0);
    }
    {
        let inv = exp(-par(logs + 1u));
        let z = (x[1] - mu[1]) * inv;
        (*gx)[1] -= g * z * inv;
        (*gmu)[1] += g * z * inv;
        (*glogs)[1] += g * (z * z - 1.0);
    }
}
fn pmv_a(v: V) -> V {
    var out: V;
    out[0] = par(9u) + par(0u) * v[0] + par(1u) * v[1] + par(2u) * v[2];
    out[1] = par(10u) + par(3u) * v[0] + par(4u) * v[1] + par(5u) * v[2];
    out[2] = par(11u) + par(6u) * v[0] + par(7u) * v[1] + par(8u) * v[2];
    return out;
}
fn pmv_a_bwd(v: V, g: V, gv: ptr<function, V>, want: bool) {
    if want {
        var gg = g;
        for (var r = 0u; r < 3u; r++) {
            let gr = gg[r];
            gadd(12u + r, gr);
            gadd4(0u + r * 1u, gr * vec4<f32>(v[0], v[1], v[2], 0.0));
        }
    }
    (*gv)[0] += par(0u) * g[0] + par(3u) * g[1] + par(6u) * g[2];
    (*gv)[1] += par(1u) * g[0] + par(4u) * g[1] + par(7u) * g[2];
    (*gv)[2] += par(2u) * g[0] + par(5u) * g[1] + par(8u) * g[2];
}
fn pmv_c(v: V) -> V {
    var out: V;
    out[0] = par(137u) + par(131u) * v[0] + par(132u) * v[1] + par(133u) * v[2];
    out[1] = par(138u) + par(134u) * v[0] + par(135u) * v[1] + par(136u) * v[2];
    return out;
}
fn pmv_c_bwd(v: V, g: V, gv: ptr<function, V>, want: bool) {
    if want {
        var gg = g;
        for (var r = 0u; r < 2u; r++) {
            let gr = gg[r];
            gadd(188u + r, gr);
            gadd4(45u + r * 1u, gr * vec4<f32>(v[0], v[1], v[2], 0.0));
        }
    }
    (*gv)[0] += par(131u) * g[0] + par(134u) * g[1];
    (*gv)[1] += par(132u) * g[0] + par(135u) * g[1];
    (*gv)[2] += par(133u) * g[0] + par(136u) * g[1];
}
fn nfl_st_0_0(keep: V, ctx: V) -> St {
    var r: St;
    r.inp[0] = keep[0];
    r.inp[1] = keep[2];
    var o0 = par(35u);
    var o1 = par(36u);
    for (var u = 0u; u < 4u; u++) {
        let h = tanh_safe(par(23u + u) + par(15u + u * 2u + 0u) * r.inp[0] + par(15u + u * 2u + 1u) * r.inp[1]);
        o0 += par(27u + u) * h;
        o1 += par(31u + u) * h;
    }
    let b0 = select(SCALE_BOUND, 0.1, o0 > 0.0);
    r.th[0] = tanh_safe(o0 / b0);
    r.s[0] = b0 * r.th[0];
    r.t[0] = o1;
    return r;
}
fn nfl_bwd_0_0(st: St, gout: WV, want: bool) -> WV {
    var gi: WV;
    if want {
        gadd(56u, gout[0]);
        gadd(57u, gout[1]);
    }
    for (var u = 0u; u < 4u; u++) {
        let h = tanh_safe(par(23u + u) + par(15u + u * 2u + 0u) * st.inp[0] + par(15u + u * 2u + 1u) * st.inp[1]);
        let gp = (gout[0] * par(27u + u) + gout[1] * par(31u + u)) * (1.0 - h * h);
        if want {
            gadd(36u + u, gp);
            gadd4(10u + u * 1u, h * vec4<f32>(gout[0], gout[1], 0.0, 0.0));
            gadd4(5u + u * 1u, gp * vec4<f32>(st.inp[0], st.inp[1], 0.0, 0.0));
        }
        gi[0] += gp * par(15u + u * 2u + 0u);
        gi[1] += gp * par(15u + u * 2u + 1u);
    }
    return gi;
}
fn nfl_st_0_1(keep: V, ctx: V) -> St {
    var r: St;
    r.inp[0] = keep[1];
    var o0 = par(61u);
    var o1 = par(62u);
    var o2 = par(63u);
    var o3 = par(64u);
    for (var u = 0u; u < 4u; u++) {
        let h = tanh_safe(par(41u + u) + par(37u + u * 1u + 0u) * r.inp[0]);
        o0 += par(45u + u) * h;
        o1 += par(49u + u) * h;
        o2 += par(53u + u) * h;
        o3 += par(57u + u) * h;
    }
    let b0 = select(SCALE_BOUND, 0.1, o0 > 0.0);
    r.th[0] = tanh_safe(o0 / b0);
    r.s[0] = b0 * r.th[0];
    r.t[0] = o2;
    let b1 = select(SCALE_BOUND, 0.1, o1 > 0.0);
    r.th[1] = tanh_safe(o1 / b1);
    r.s[1] = b1 * r.th[1];
    r.t[1] = o3;
    return r;
}
fn nfl_bwd_0_1(st: St, gout: WV, want: bool) -> WV {
    var gi: WV;
    if want {
        gadd(96u, gout[0]);
        gadd(97u, gout[1]);
        gadd(98u, gout[2]);
        gadd(99u, gout[3]);
    }
    for (var u = 0u; u < 4u; u++) {
        let h = tanh_safe(par(41u + u) + par(37u + u * 1u + 0u) * st.inp[0]);
        let gp = (gout[0] * par(45u + u) + gout[1] * par(49u + u) + gout[2] * par(53u + u) + gout[3] * par(57u + u)) * (1.0 - h * h);
        if want {
            gadd(76u + u, gp);
            gadd4(20u + u * 1u, h * vec4<f32>(gout[0], gout[1], gout[2], gout[3]));
            gadd4(15u + u * 1u, gp * vec4<f32>(st.inp[0], 0.0, 0.0, 0.0));
        }
        gi[0] += gp * par(37u + u * 1u + 0u);
    }
    return gi;
}
fn nfl_fwd_0(x: ptr<function, V>, ctx: V, rec: ptr<function, FR>) -> f32 {
    var ld = 0.0;
    {
        (*rec).ins[0] = *x;
        let st = nfl_st_0_0(*x, ctx);
        (*rec).sts[0] = st;
        (*x)[1] = (*x)[1] * exp(st.s[0]) + st.t[0];
        ld += st.s[0];
    }
    {
        (*rec).ins[1] = *x;
        let st = nfl_st_0_1(*x, ctx);
        (*rec).sts[1] = st;
        (*x)[0] = (*x)[0] * exp(st.s[0]) + st.t[0];
        ld += st.s[0];
        (*x)[2] = (*x)[2] * exp(st.s[1]) + st.t[1];
        ld += st.s[1];
    }
    return ld;
}
fn nfl_inv_0(y: ptr<function, V>, ctx: V, rec: ptr<function, FR>) -> f32 {
    var ld = 0.0;
    {
        (*rec).ins[1] = *y;
        let st = nfl_st_0_1(*y, ctx);
        (*rec).sts[1] = st;
        (*y)[0] = ((*y)[0] - st.t[0]) * exp(-st.s[0]);
        ld -= st.s[0];
        (*y)[2] = ((*y)[2] - st.t[1]) * exp(-st.s[1]);
        ld -= st.s[1];
    }
    {
        (*rec).ins[0] = *y;
        let st = nfl_st_0_0(*y, ctx);
        (*rec).sts[0] = st;
        (*y)[1] = ((*y)[1] - st.t[0]) * exp(-st.s[0]);
        ld -= st.s[0];
    }
    return ld;
}
fn nfl_fwd_bwd_0(rec: FR, g: ptr<function, V>, gld: f32, gc: ptr<function, V>, want: bool) {
    {
        let inp = rec.ins[1];
        let st = rec.sts[1];
        var gout: WV;
        {
            let gy = (*g)[0];
            let e = exp(st.s[0]);
            let gs = gy * inp[0] * e + gld;
            (*g)[0] = gy * e;
            gout[0] = gs * (1.0 - st.th[0] * st.th[0]);
            gout[2] = gy;
        }
        {
            let gy = (*g)[2];
            let e = exp(st.s[1]);
            let gs = gy * inp[2] * e + gld;
            (*g)[2] = gy * e;
            gout[1] = gs * (1.0 - st.th[1] * st.th[1]);
            gout[3] = gy;
        }
        let gin = nfl_bwd_0_1(st, gout, want);
        (*g)[1] += gin[0];
    }
    {
        let inp = rec.ins[0];
        let st = rec.sts[0];
        var gout: WV;
        {
            let gy = (*g)[1];
            let e = exp(st.s[0]);
            let gs = gy * inp[1] * e + gld;
            (*g)[1] = gy * e;
            gout[0] = gs * (1.0 - st.th[0] * st.th[0]);
            gout[1] = gy;
        }
        let gin = nfl_bwd_0_0(st, gout, want);
        (*g)[0] += gin[0];
        (*g)[2] += gin[1];
    }
}
fn nfl_inv_bwd_0(rec: FR, g: ptr<function, V>, gld: f32, gc: ptr<function, V>, want: bool) {
    {
        let inp = rec.ins[0];
        let st = rec.sts[0];
        var gout: WV;
        {
            let gx = (*g)[1];
            let e = exp(-st.s[0]);
            let out_b = (inp[1] - st.t[0]) * e;
            let gs = -gx * out_b - gld;
            (*g)[1] = gx * e;
            gout[0] = gs * (1.0 - st.th[0] * st.th[0]);
            gout[1] = -gx * e;
        }
        let gin = nfl_bwd_0_0(st, gout, want);
        (*g)[0] += gin[0];
        (*g)[2] += gin[1];
    }
    {
        let inp = rec.ins[1];
        let st = rec.sts[1];
        var gout: WV;
        {
            let gx = (*g)[0];
            let e = exp(-st.s[0]);
            let out_b = (inp[0] - st.t[0]) * e;
            let gs = -gx * out_b - gld;
            (*g)[0] = gx * e;
            gout[0] = gs * (1.0 - st.th[0] * st.th[0]);
            gout[2] = -gx * e;
        }
        {
            let gx = (*g)[2];
            let e = exp(-st.s[1]);
            let out_b = (inp[2] - st.t[1]) * e;
            let gs = -gx * out_b - gld;
            (*g)[2] = gx * e;
            gout[1] = gs * (1.0 - st.th[1] * st.th[1]);
            gout[3] = -gx * e;
        }
        let gin = nfl_bwd_0_1(st, gout, want);
        (*g)[1] += gin[0];
    }
}
fn nfl_st_1_0(keep: V, ctx: V) -> St {
    var r: St;
    r.inp[0] = keep[0];
    r.inp[1] = keep[2];
    r.inp[2] = ctx[0];
    r.inp[3] = ctx[1];
    var o0 = par(93u);
    var o1 = par(94u);
    for (var u = 0u; u < 4u; u++) {
        let h = tanh_safe(par(81u + u) + par(65u + u * 4u + 0u) * r.inp[0] + par(65u + u * 4u + 1u) * r.inp[1] + par(65u + u * 4u + 2u) * r.inp[2] + par(65u + u * 4u + 3u) * r.inp[3]);
        o0 += par(85u + u) * h;
        o1 += par(89u + u) * h;
    }
    let b0 = select(SCALE_BOUND, 0.1, o0 > 0.0);
    r.th[0] = tanh_safe(o0 / b0);
    r.s[0] = b0 * r.th[0];
    r.t[0] = o1;
    return r;
}
fn nfl_bwd_1_0(st: St, gout: WV, want: bool) -> WV {
    var gi: WV;
    if want {
        gadd(136u, gout[0]);
        gadd(137u, gout[1]);
    }
    for (var u = 0u; u < 4u; u++) {
        let h = tanh_safe(par(81u + u) + par(65u + u * 4u + 0u) * st.inp[0] + par(65u + u * 4u + 1u) * st.inp[1] + par(65u + u * 4u + 2u) * st.inp[2] + par(65u + u * 4u + 3u) * st.inp[3]);
        let gp = (gout[0] * par(85u + u) + gout[1] * par(89u + u)) * (1.0 - h * h);
        if want {
            gadd(116u + u, gp);
            gadd4(30u + u * 1u, h * vec4<f32>(gout[0], gout[1], 0.0, 0.0));
            gadd4(25u + u * 1u, gp * vec4<f32>(st.inp[0], st.inp[1], st.inp[2], st.inp[3]));
        }
        gi[0] += gp * par(65u + u * 4u + 0u);
        gi[1] += gp * par(65u + u * 4u + 1u);
        gi[2] += gp * par(65u + u * 4u + 2u);
        gi[3] += gp * par(65u + u * 4u + 3u);
    }
    return gi;
}
fn nfl_st_1_1(keep: V, ctx: V) -> St {
    var r: St;
    r.inp[0] = keep[1];
    r.inp[1] = ctx[0];
    r.inp[2] = ctx[1];
    var o0 = par(127u);
    var o1 = par(128u);
    var o2 = par(129u);
    var o3 = par(130u);
    for (var u = 0u; u < 4u; u++) {
        let h = tanh_safe(par(107u + u) + par(95u + u * 3u + 0u) * r.inp[0] + par(95u + u * 3u + 1u) * r.inp[1] + par(95u + u * 3u + 2u) * r.inp[2]);
        o0 += par(111u + u) * h;
        o1 += par(115u + u) * h;
        o2 += par(119u + u) * h;
        o3 += par(123u + u) * h;
    }
    let b0 = select(SCALE_BOUND, 0.1, o0 > 0.0);
    r.th[0] = tanh_safe(o0 / b0);
    r.s[0] = b0 * r.th[0];
    r.t[0] = o2;
    let b1 = select(SCALE_BOUND, 0.1, o1 > 0.0);
    r.th[1] = tanh_safe(o1 / b1);
    r.s[1] = b1 * r.th[1];
    r.t[1] = o3;
    return r;
}
fn nfl_bwd_1_1(st: St, gout: WV, want: bool) -> WV {
    var gi: WV;
    if want {
        gadd(176u, gout[0]);
        gadd(177u, gout[1]);
        gadd(178u, gout[2]);
        gadd(179u, gout[3]);
    }
    for (var u = 0u; u < 4u; u++) {
        let h = tanh_safe(par(107u + u) + par(95u + u * 3u + 0u) * st.inp[0] + par(95u + u * 3u + 1u) * st.inp[1] + par(95u + u * 3u + 2u) * st.inp[2]);
        let gp = (gout[0] * par(111u + u) + gout[1] * par(115u + u) + gout[2] * par(119u + u) + gout[3] * par(123u + u)) * (1.0 - h * h);
        if want {
            gadd(156u + u, gp);
            gadd4(40u + u * 1u, h * vec4<f32>(gout[0], gout[1], gout[2], gout[3]));
            gadd4(35u + u * 1u, gp * vec4<f32>(st.inp[0], st.inp[1], st.inp[2], 0.0));
        }
        gi[0] += gp * par(95u + u * 3u + 0u);
        gi[1] += gp * par(95u + u * 3u + 1u);
        gi[2] += gp * par(95u + u * 3u + 2u);
    }
    return gi;
}
fn nfl_fwd_1(x: ptr<function, V>, ctx: V, rec: ptr<function, FR>) -> f32 {
    var ld = 0.0;
    {
        (*rec).ins[0] = *x;
        let st = nfl_st_1_0(*x, ctx);
        (*rec).sts[0] = st;
        (*x)[1] = (*x)[1] * exp(st.s[0]) + st.t[0];
        ld += st.s[0];
    }
    {
        (*rec).ins[1] = *x;
        let st = nfl_st_1_1(*x, ctx);
        (*rec).sts[1] = st;
        (*x)[0] = (*x)[0] * exp(st.s[0]) + st.t[0];
        ld += st.s[0];
        (*x)[2] = (*x)[2] * exp(st.s[1]) + st.t[1];
        ld += st.s[1];
    }
    return ld;
}
fn nfl_inv_1(y: ptr<function, V>, ctx: V, rec: ptr<function, FR>) -> f32 {
    var ld = 0.0;
    {
        (*rec).ins[1] = *y;
        let st = nfl_st_1_1(*y, ctx);
        (*rec).sts[1] = st;
        (*y)[0] = ((*y)[0] - st.t[0]) * exp(-st.s[0]);
        ld -= st.s[0];
        (*y)[2] = ((*y)[2] - st.t[1]) * exp(-st.s[1]);
        ld -= st.s[1];
    }
    {
        (*rec).ins[0] = *y;
        let st = nfl_st_1_0(*y, ctx);
        (*rec).sts[0] = st;
        (*y)[1] = ((*y)[1] - st.t[0]) * exp(-st.s[0]);
        ld -= st.s[0];
    }
    return ld;
}
fn nfl_fwd_bwd_1(rec: FR, g: ptr<function, V>, gld: f32, gc: ptr<function, V>, want: bool) {
    {
        let inp = rec.ins[1];
        let st = rec.sts[1];
        var gout: WV;
        {
            let gy = (*g)[0];
            let e = exp(st.s[0]);
            let gs = gy * inp[0] * e + gld;
            (*g)[0] = gy * e;
            gout[0] = gs * (1.0 - st.th[0] * st.th[0]);
            gout[2] = gy;
        }
        {
            let gy = (*g)[2];
            let e = exp(st.s[1]);
            let gs = gy * inp[2] * e + gld;
            (*g)[2] = gy * e;
            gout[1] = gs * (1.0 - st.th[1] * st.th[1]);
            gout[3] = gy;
        }
        let gin = nfl_bwd_1_1(st, gout, want);
        (*g)[1] += gin[0];
        (*gc)[0] += gin[1];
        (*gc)[1] += gin[2];
    }
    {
        let inp = rec.ins[0];
        let st = rec.sts[0];
        var gout: WV;
        {
            let gy = (*g)[1];
            let e = exp(st.s[0]);
            let gs = gy * inp[1] * e + gld;
            (*g)[1] = gy * e;
            gout[0] = gs * (1.0 - st.th[0] * st.th[0]);
            gout[1] = gy;
        }
        let gin = nfl_bwd_1_0(st, gout, want);
        (*g)[0] += gin[0];
        (*g)[2] += gin[1];
        (*gc)[0] += gin[2];
        (*gc)[1] += gin[3];
    }
}
fn nfl_inv_bwd_1(rec: FR, g: ptr<function, V>, gld: f32, gc: ptr<function, V>, want: bool) {
    {
        let inp = rec.ins[0];
        let st = rec.sts[0];
        var gout: WV;
        {
            let gx = (*g)[1];
            let e = exp(-st.s[0]);
            let out_b = (inp[1] - st.t[0]) * e;
            let gs = -gx * out_b - gld;
            (*g)[1] = gx * e;
            gout[0] = gs * (1.0 - st.th[0] * st.th[0]);
            gout[1] = -gx * e;
        }
        let gin = nfl_bwd_1_0(st, gout, want);
        (*g)[0] += gin[0];
        (*g)[2] += gin[1];
        (*gc)[0] += gin[2];
        (*gc)[1] += gin[3];
    }
    {
        let inp = rec.ins[1];
        let st = rec.sts[1];
        var gout: WV;
        {
            let gx = (*g)[0];
            let e = exp(-st.s[0]);
            let out_b = (inp[0] - st.t[0]) * e;
            let gs = -gx * out_b - gld;
            (*g)[0] = gx * e;
            gout[0] = gs * (1.0 - st.th[0] * st.th[0]);
            gout[2] = -gx * e;
        }
        {
            let gx = (*g)[2];
            let e = exp(-st.s[1]);
            let out_b = (inp[2] - st.t[1]) * e;
            let gs = -gx * out_b - gld;
            (*g)[2] = gx * e;
            gout[1] = gs * (1.0 - st.th[1] * st.th[1]);
            gout[3] = -gx * e;
        }
        let gin = nfl_bwd_1_1(st, gout, want);
        (*g)[1] += gin[0];
        (*gc)[0] += gin[1];
        (*gc)[1] += gin[2];
    }
}
fn nfl_st_2_0(keep: V, ctx: V) -> St {
    var r: St;
    r.inp[0] = keep[0];
    r.inp[1] = ctx[0];
    r.inp[2] = ctx[1];
    r.inp[3] = ctx[2];
    var o0 = par(169u);
    var o1 = par(170u);
    for (var u = 0u; u < 4u; u++) {
        let h = tanh_safe(par(157u + u) + par(141u + u * 4u + 0u) * r.inp[0] + par(141u + u * 4u + 1u) * r.inp[1] + par(141u + u * 4u + 2u) * r.inp[2] + par(141u + u * 4u + 3u) * r.inp[3]);
        o0 += par(161u + u) * h;
        o1 += par(165u + u) * h;
    }
    let b0 = select(SCALE_BOUND, 0.1, o0 > 0.0);
    r.th[0] = tanh_safe(o0 / b0);
    r.s[0] = b0 * r.th[0];
    r.t[0] = o1;
    return r;
}
fn nfl_bwd_2_0(st: St, gout: WV, want: bool) -> WV {
    var gi: WV;
    if want {
        gadd(228u, gout[0]);
        gadd(229u, gout[1]);
    }
    for (var u = 0u; u < 4u; u++) {
        let h = tanh_safe(par(157u + u) + par(141u + u * 4u + 0u) * st.inp[0] + par(141u + u * 4u + 1u) * st.inp[1] + par(141u + u * 4u + 2u) * st.inp[2] + par(141u + u * 4u + 3u) * st.inp[3]);
        let gp = (gout[0] * par(161u + u) + gout[1] * par(165u + u)) * (1.0 - h * h);
        if want {
            gadd(208u + u, gp);
            gadd4(53u + u * 1u, h * vec4<f32>(gout[0], gout[1], 0.0, 0.0));
            gadd4(48u + u * 1u, gp * vec4<f32>(st.inp[0], st.inp[1], st.inp[2], st.inp[3]));
        }
        gi[0] += gp * par(141u + u * 4u + 0u);
        gi[1] += gp * par(141u + u * 4u + 1u);
        gi[2] += gp * par(141u + u * 4u + 2u);
        gi[3] += gp * par(141u + u * 4u + 3u);
    }
    return gi;
}
fn nfl_st_2_1(keep: V, ctx: V) -> St {
    var r: St;
    r.inp[0] = keep[1];
    r.inp[1] = ctx[0];
    r.inp[2] = ctx[1];
    r.inp[3] = ctx[2];
    var o0 = par(199u);
    var o1 = par(200u);
    for (var u = 0u; u < 4u; u++) {
        let h = tanh_safe(par(187u + u) + par(171u + u * 4u + 0u) * r.inp[0] + par(171u + u * 4u + 1u) * r.inp[1] + par(171u + u * 4u + 2u) * r.inp[2] + par(171u + u * 4u + 3u) * r.inp[3]);
        o0 += par(191u + u) * h;
        o1 += par(195u + u) * h;
    }
    let b0 = select(SCALE_BOUND, 0.1, o0 > 0.0);
    r.th[0] = tanh_safe(o0 / b0);
    r.s[0] = b0 * r.th[0];
    r.t[0] = o1;
    return r;
}
fn nfl_bwd_2_1(st: St, gout: WV, want: bool) -> WV {
    var gi: WV;
    if want {
        gadd(268u, gout[0]);
        gadd(269u, gout[1]);
    }
    for (var u = 0u; u < 4u; u++) {
        let h = tanh_safe(par(187u + u) + par(171u + u * 4u + 0u) * st.inp[0] + par(171u + u * 4u + 1u) * st.inp[1] + par(171u + u * 4u + 2u) * st.inp[2] + par(171u + u * 4u + 3u) * st.inp[3]);
        let gp = (gout[0] * par(191u + u) + gout[1] * par(195u + u)) * (1.0 - h * h);
        if want {
            gadd(248u + u, gp);
            gadd4(63u + u * 1u, h * vec4<f32>(gout[0], gout[1], 0.0, 0.0));
            gadd4(58u + u * 1u, gp * vec4<f32>(st.inp[0], st.inp[1], st.inp[2], st.inp[3]));
        }
        gi[0] += gp * par(171u + u * 4u + 0u);
        gi[1] += gp * par(171u + u * 4u + 1u);
        gi[2] += gp * par(171u + u * 4u + 2u);
        gi[3] += gp * par(171u + u * 4u + 3u);
    }
    return gi;
}
fn nfl_fwd_2(x: ptr<function, V>, ctx: V, rec: ptr<function, FR>) -> f32 {
    var ld = 0.0;
    {
        (*rec).ins[0] = *x;
        let st = nfl_st_2_0(*x, ctx);
        (*rec).sts[0] = st;
        (*x)[1] = (*x)[1] * exp(st.s[0]) + st.t[0];
        ld += st.s[0];
    }
    {
        (*rec).ins[1] = *x;
        let st = nfl_st_2_1(*x, ctx);
        (*rec).sts[1] = st;
        (*x)[0] = (*x)[0] * exp(st.s[0]) + st.t[0];
        ld += st.s[0];
    }
    return ld;
}
fn nfl_inv_2(y: ptr<function, V>, ctx: V, rec: ptr<function, FR>) -> f32 {
    var ld = 0.0;
    {
        (*rec).ins[1] = *y;
        let st = nfl_st_2_1(*y, ctx);
        (*rec).sts[1] = st;
        (*y)[0] = ((*y)[0] - st.t[0]) * exp(-st.s[0]);
        ld -= st.s[0];
    }
    {
        (*rec).ins[0] = *y;
        let st = nfl_st_2_0(*y, ctx);
        (*rec).sts[0] = st;
        (*y)[1] = ((*y)[1] - st.t[0]) * exp(-st.s[0]);
        ld -= st.s[0];
    }
    return ld;
}
fn nfl_fwd_bwd_2(rec: FR, g: ptr<function, V>, gld: f32, gc: ptr<function, V>, want: bool) {
    {
        let inp = rec.ins[1];
        let st = rec.sts[1];
        var gout: WV;
        {
            let gy = (*g)[0];
            let e = exp(st.s[0]);
            let gs = gy * inp[0] * e + gld;
            (*g)[0] = gy * e;
            gout[0] = gs * (1.0 - st.th[0] * st.th[0]);
            gout[1] = gy;
        }
        let gin = nfl_bwd_2_1(st, gout, want);
        (*g)[1] += gin[0];
        (*gc)[0] += gin[1];
        (*gc)[1] += gin[2];
        (*gc)[2] += gin[3];
    }
    {
        let inp = rec.ins[0];
        let st = rec.sts[0];
        var gout: WV;
        {
            let gy = (*g)[1];
            let e = exp(st.s[0]);
            let gs = gy * inp[1] * e + gld;
            (*g)[1] = gy * e;
            gout[0] = gs * (1.0 - st.th[0] * st.th[0]);
            gout[1] = gy;
        }
        let gin = nfl_bwd_2_0(st, gout, want);
        (*g)[0] += gin[0];
        (*gc)[0] += gin[1];
        (*gc)[1] += gin[2];
        (*gc)[2] += gin[3];
    }
}
fn nfl_inv_bwd_2(rec: FR, g: ptr<function, V>, gld: f32, gc: ptr<function, V>, want: bool) {
    {
        let inp = rec.ins[0];
        let st = rec.sts[0];
        var gout: WV;
        {
            let gx = (*g)[1];
            let e = exp(-st.s[0]);
            let out_b = (inp[1] - st.t[0]) * e;
            let gs = -gx * out_b - gld;
            (*g)[1] = gx * e;
            gout[0] = gs * (1.0 - st.th[0] * st.th[0]);
            gout[1] = -gx * e;
        }
        let gin = nfl_bwd_2_0(st, gout, want);
        (*g)[0] += gin[0];
        (*gc)[0] += gin[1];
        (*gc)[1] += gin[2];
        (*gc)[2] += gin[3];
    }
    {
        let inp = rec.ins[1];
        let st = rec.sts[1];
        var gout: WV;
        {
            let gx = (*g)[0];
            let e = exp(-st.s[0]);
            let out_b = (inp[0] - st.t[0]) * e;
            let gs = -gx * out_b - gld;
            (*g)[0] = gx * e;
            gout[0] = gs * (1.0 - st.th[0] * st.th[0]);
            gout[1] = -gx * e;
        }
        let gin = nfl_bwd_2_1(st, gout, want);
        (*g)[1] += gin[0];
        (*gc)[0] += gin[1];
        (*gc)[1] += gin[2];
        (*gc)[2] += gin[3];
    }
}
