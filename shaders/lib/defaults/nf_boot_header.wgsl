// Stand-in for the generated model header (validation only), written by
// src/gpu/nfgen.rs's test `stand_in_headers_are_current` (SDPF_BLESS=1 rewrites it).
const D: u32 = 3u;
const M: u32 = 2u;
const MAXV: u32 = 3u;
const DB: u32 = 1u;
const RWG: u32 = 256u;
const PPT: u32 = 4u;
const RBP: u32 = 16u;
const PAR_UNIFORM: bool = false;
const NPV: u32 = 68u;
const ONE_RUN: bool = false;
const SG_GRADS: bool = false;
const NP: u32 = 135u;
const HAS_PARAMS: bool = true;
const NF_BOOTSTRAP: bool = true;
const OFF_AMAT: u32 = 0u;
const OFF_ABIAS: u32 = 9u;
const OFF_LOGSIG: u32 = 12u;
const OFF_CMAT: u32 = 65u;
const OFF_CBIAS: u32 = 71u;
const OFF_LOGS: u32 = 73u;
const NACT: u32 = 1u;
const MAXW: u32 = 5u;
const NL: u32 = 2u;
const NPG: u32 = 192u;
const GOFF_LOGSIG: u32 = 15u;
const GOFF_LOGS: u32 = 110u;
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
    out[0] = par(71u) + par(65u) * v[0] + par(66u) * v[1] + par(67u) * v[2];
    out[1] = par(72u) + par(68u) * v[0] + par(69u) * v[1] + par(70u) * v[2];
    return out;
}
fn pmv_c_bwd(v: V, g: V, gv: ptr<function, V>, want: bool) {
    if want {
        var gg = g;
        for (var r = 0u; r < 2u; r++) {
            let gr = gg[r];
            gadd(108u + r, gr);
            gadd4(25u + r * 1u, gr * vec4<f32>(v[0], v[1], v[2], 0.0));
        }
    }
    (*gv)[0] += par(65u) * g[0] + par(68u) * g[1];
    (*gv)[1] += par(66u) * g[0] + par(69u) * g[1];
    (*gv)[2] += par(67u) * g[0] + par(70u) * g[1];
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
fn nfl_fwd_1(x: ptr<function, V>, ctx: V, rec: ptr<function, FR>) -> f32 {
    return 0.0;
}
fn nfl_inv_1(y: ptr<function, V>, ctx: V, rec: ptr<function, FR>) -> f32 {
    return 0.0;
}
fn nfl_fwd_bwd_1(rec: FR, g: ptr<function, V>, gld: f32, gc: ptr<function, V>, want: bool) {}
fn nfl_inv_bwd_1(rec: FR, g: ptr<function, V>, gld: f32, gc: ptr<function, V>, want: bool) {}
fn nfl_st_2_0(keep: V, ctx: V) -> St {
    var r: St;
    r.inp[0] = keep[0];
    r.inp[1] = ctx[0];
    r.inp[2] = ctx[1];
    r.inp[3] = ctx[2];
    var o0 = par(103u);
    var o1 = par(104u);
    for (var u = 0u; u < 4u; u++) {
        let h = tanh_safe(par(91u + u) + par(75u + u * 4u + 0u) * r.inp[0] + par(75u + u * 4u + 1u) * r.inp[1] + par(75u + u * 4u + 2u) * r.inp[2] + par(75u + u * 4u + 3u) * r.inp[3]);
        o0 += par(95u + u) * h;
        o1 += par(99u + u) * h;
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
        gadd(148u, gout[0]);
        gadd(149u, gout[1]);
    }
    for (var u = 0u; u < 4u; u++) {
        let h = tanh_safe(par(91u + u) + par(75u + u * 4u + 0u) * st.inp[0] + par(75u + u * 4u + 1u) * st.inp[1] + par(75u + u * 4u + 2u) * st.inp[2] + par(75u + u * 4u + 3u) * st.inp[3]);
        let gp = (gout[0] * par(95u + u) + gout[1] * par(99u + u)) * (1.0 - h * h);
        if want {
            gadd(128u + u, gp);
            gadd4(33u + u * 1u, h * vec4<f32>(gout[0], gout[1], 0.0, 0.0));
            gadd4(28u + u * 1u, gp * vec4<f32>(st.inp[0], st.inp[1], st.inp[2], st.inp[3]));
        }
        gi[0] += gp * par(75u + u * 4u + 0u);
        gi[1] += gp * par(75u + u * 4u + 1u);
        gi[2] += gp * par(75u + u * 4u + 2u);
        gi[3] += gp * par(75u + u * 4u + 3u);
    }
    return gi;
}
fn nfl_st_2_1(keep: V, ctx: V) -> St {
    var r: St;
    r.inp[0] = keep[1];
    r.inp[1] = ctx[0];
    r.inp[2] = ctx[1];
    r.inp[3] = ctx[2];
    var o0 = par(133u);
    var o1 = par(134u);
    for (var u = 0u; u < 4u; u++) {
        let h = tanh_safe(par(121u + u) + par(105u + u * 4u + 0u) * r.inp[0] + par(105u + u * 4u + 1u) * r.inp[1] + par(105u + u * 4u + 2u) * r.inp[2] + par(105u + u * 4u + 3u) * r.inp[3]);
        o0 += par(125u + u) * h;
        o1 += par(129u + u) * h;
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
        gadd(188u, gout[0]);
        gadd(189u, gout[1]);
    }
    for (var u = 0u; u < 4u; u++) {
        let h = tanh_safe(par(121u + u) + par(105u + u * 4u + 0u) * st.inp[0] + par(105u + u * 4u + 1u) * st.inp[1] + par(105u + u * 4u + 2u) * st.inp[2] + par(105u + u * 4u + 3u) * st.inp[3]);
        let gp = (gout[0] * par(125u + u) + gout[1] * par(129u + u)) * (1.0 - h * h);
        if want {
            gadd(168u + u, gp);
            gadd4(43u + u * 1u, h * vec4<f32>(gout[0], gout[1], 0.0, 0.0));
            gadd4(38u + u * 1u, gp * vec4<f32>(st.inp[0], st.inp[1], st.inp[2], st.inp[3]));
        }
        gi[0] += gp * par(105u + u * 4u + 0u);
        gi[1] += gp * par(105u + u * 4u + 1u);
        gi[2] += gp * par(105u + u * 4u + 2u);
        gi[3] += gp * par(105u + u * 4u + 3u);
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
