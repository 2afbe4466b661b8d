// Stand-in for the generated model header (build-time validation only), written by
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
const NRUNS: u32 = 2u;
const NP: u32 = 201u;
const HAS_PARAMS: bool = true;
const NF_BOOTSTRAP: bool = false;
const OFF_AMAT: u32 = 0u;
const OFF_ABIAS: u32 = 9u;
const OFF_LOGSIG: u32 = 12u;
const OFF_CMAT: u32 = 131u;
const OFF_CBIAS: u32 = 137u;
const OFF_LOGS: u32 = 139u;
const NACT: u32 = 4u;
const MAXW: u32 = 5u;
const NL: u32 = 2u;
const NPG: u32 = 236u;
const GOFF_LOGSIG: u32 = 12u;
const GOFF_LOGS: u32 = 168u;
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
        gadd(0u, g[0] * v[0]);
        gadd(1u, g[0] * v[1]);
        gadd(2u, g[0] * v[2]);
        gadd(9u, g[0]);
        gadd(3u, g[1] * v[0]);
        gadd(4u, g[1] * v[1]);
        gadd(5u, g[1] * v[2]);
        gadd(10u, g[1]);
        gadd(6u, g[2] * v[0]);
        gadd(7u, g[2] * v[1]);
        gadd(8u, g[2] * v[2]);
        gadd(11u, g[2]);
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
        gadd(160u, g[0] * v[0]);
        gadd(161u, g[0] * v[1]);
        gadd(162u, g[0] * v[2]);
        gadd(166u, g[0]);
        gadd(163u, g[1] * v[0]);
        gadd(164u, g[1] * v[1]);
        gadd(165u, g[1] * v[2]);
        gadd(167u, g[1]);
    }
    (*gv)[0] += par(131u) * g[0] + par(134u) * g[1];
    (*gv)[1] += par(132u) * g[0] + par(135u) * g[1];
    (*gv)[2] += par(133u) * g[0] + par(136u) * g[1];
}
fn nfl_st_0_0(keep: V, ctx: V) -> St {
    var r: St;
    r.inp[0] = keep[0];
    r.inp[1] = keep[2];
    r.acts[0] = tanh_safe(par(23u) + par(15u) * r.inp[0] + par(16u) * r.inp[1]);
    r.acts[1] = tanh_safe(par(24u) + par(17u) * r.inp[0] + par(18u) * r.inp[1]);
    r.acts[2] = tanh_safe(par(25u) + par(19u) * r.inp[0] + par(20u) * r.inp[1]);
    r.acts[3] = tanh_safe(par(26u) + par(21u) * r.inp[0] + par(22u) * r.inp[1]);
    r.th[0] = tanh_safe((par(35u) + par(27u) * r.acts[0] + par(28u) * r.acts[1] + par(29u) * r.acts[2] + par(30u) * r.acts[3]) / SCALE_BOUND);
    r.s[0] = SCALE_BOUND * r.th[0];
    r.t[0] = par(36u) + par(31u) * r.acts[0] + par(32u) * r.acts[1] + par(33u) * r.acts[2] + par(34u) * r.acts[3];
    return r;
}
fn nfl_bwd_0_0(st: St, gout: WV, want: bool) -> WV {
    if want {
        var gv = gout;
        for (var o = 0u; o < 2u; o++) {
            let go = gv[o];
            gadd(44u + o, go);
            let wo = 9u + o * 1u;
            gadd4(wo + 0u, go * vec4<f32>(st.acts[0], st.acts[1], st.acts[2], st.acts[3]));
        }
    }
    var g1: WV;
    g1[0] = (gout[0] * par(27u) + gout[1] * par(31u)) * (1.0 - st.acts[0] * st.acts[0]);
    g1[1] = (gout[0] * par(28u) + gout[1] * par(32u)) * (1.0 - st.acts[1] * st.acts[1]);
    g1[2] = (gout[0] * par(29u) + gout[1] * par(33u)) * (1.0 - st.acts[2] * st.acts[2]);
    g1[3] = (gout[0] * par(30u) + gout[1] * par(34u)) * (1.0 - st.acts[3] * st.acts[3]);
    if want {
        var gv = g1;
        for (var o = 0u; o < 4u; o++) {
            let go = gv[o];
            gadd(32u + o, go);
            let wo = 4u + o * 1u;
            gadd4(wo + 0u, go * vec4<f32>(st.inp[0], st.inp[1], 0.0, 0.0));
        }
    }
    var g0: WV;
    g0[0] = g1[0] * par(15u) + g1[1] * par(17u) + g1[2] * par(19u) + g1[3] * par(21u);
    g0[1] = g1[0] * par(16u) + g1[1] * par(18u) + g1[2] * par(20u) + g1[3] * par(22u);
    return g0;
}
fn nfl_st_0_1(keep: V, ctx: V) -> St {
    var r: St;
    r.inp[0] = keep[1];
    r.acts[0] = tanh_safe(par(41u) + par(37u) * r.inp[0]);
    r.acts[1] = tanh_safe(par(42u) + par(38u) * r.inp[0]);
    r.acts[2] = tanh_safe(par(43u) + par(39u) * r.inp[0]);
    r.acts[3] = tanh_safe(par(44u) + par(40u) * r.inp[0]);
    r.th[0] = tanh_safe((par(61u) + par(45u) * r.acts[0] + par(46u) * r.acts[1] + par(47u) * r.acts[2] + par(48u) * r.acts[3]) / SCALE_BOUND);
    r.s[0] = SCALE_BOUND * r.th[0];
    r.t[0] = par(63u) + par(53u) * r.acts[0] + par(54u) * r.acts[1] + par(55u) * r.acts[2] + par(56u) * r.acts[3];
    r.th[1] = tanh_safe((par(62u) + par(49u) * r.acts[0] + par(50u) * r.acts[1] + par(51u) * r.acts[2] + par(52u) * r.acts[3]) / SCALE_BOUND);
    r.s[1] = SCALE_BOUND * r.th[1];
    r.t[1] = par(64u) + par(57u) * r.acts[0] + par(58u) * r.acts[1] + par(59u) * r.acts[2] + par(60u) * r.acts[3];
    return r;
}
fn nfl_bwd_0_1(st: St, gout: WV, want: bool) -> WV {
    if want {
        var gv = gout;
        for (var o = 0u; o < 4u; o++) {
            let go = gv[o];
            gadd(84u + o, go);
            let wo = 17u + o * 1u;
            gadd4(wo + 0u, go * vec4<f32>(st.acts[0], st.acts[1], st.acts[2], st.acts[3]));
        }
    }
    var g1: WV;
    g1[0] = (gout[0] * par(45u) + gout[1] * par(49u) + gout[2] * par(53u) + gout[3] * par(57u)) * (1.0 - st.acts[0] * st.acts[0]);
    g1[1] = (gout[0] * par(46u) + gout[1] * par(50u) + gout[2] * par(54u) + gout[3] * par(58u)) * (1.0 - st.acts[1] * st.acts[1]);
    g1[2] = (gout[0] * par(47u) + gout[1] * par(51u) + gout[2] * par(55u) + gout[3] * par(59u)) * (1.0 - st.acts[2] * st.acts[2]);
    g1[3] = (gout[0] * par(48u) + gout[1] * par(52u) + gout[2] * par(56u) + gout[3] * par(60u)) * (1.0 - st.acts[3] * st.acts[3]);
    if want {
        var gv = g1;
        for (var o = 0u; o < 4u; o++) {
            let go = gv[o];
            gadd(64u + o, go);
            let wo = 12u + o * 1u;
            gadd4(wo + 0u, go * vec4<f32>(st.inp[0], 0.0, 0.0, 0.0));
        }
    }
    var g0: WV;
    g0[0] = g1[0] * par(37u) + g1[1] * par(38u) + g1[2] * par(39u) + g1[3] * par(40u);
    return g0;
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
    r.acts[0] = tanh_safe(par(81u) + par(65u) * r.inp[0] + par(66u) * r.inp[1] + par(67u) * r.inp[2] + par(68u) * r.inp[3]);
    r.acts[1] = tanh_safe(par(82u) + par(69u) * r.inp[0] + par(70u) * r.inp[1] + par(71u) * r.inp[2] + par(72u) * r.inp[3]);
    r.acts[2] = tanh_safe(par(83u) + par(73u) * r.inp[0] + par(74u) * r.inp[1] + par(75u) * r.inp[2] + par(76u) * r.inp[3]);
    r.acts[3] = tanh_safe(par(84u) + par(77u) * r.inp[0] + par(78u) * r.inp[1] + par(79u) * r.inp[2] + par(80u) * r.inp[3]);
    r.th[0] = tanh_safe((par(93u) + par(85u) * r.acts[0] + par(86u) * r.acts[1] + par(87u) * r.acts[2] + par(88u) * r.acts[3]) / SCALE_BOUND);
    r.s[0] = SCALE_BOUND * r.th[0];
    r.t[0] = par(94u) + par(89u) * r.acts[0] + par(90u) * r.acts[1] + par(91u) * r.acts[2] + par(92u) * r.acts[3];
    return r;
}
fn nfl_bwd_1_0(st: St, gout: WV, want: bool) -> WV {
    if want {
        var gv = gout;
        for (var o = 0u; o < 2u; o++) {
            let go = gv[o];
            gadd(116u + o, go);
            let wo = 27u + o * 1u;
            gadd4(wo + 0u, go * vec4<f32>(st.acts[0], st.acts[1], st.acts[2], st.acts[3]));
        }
    }
    var g1: WV;
    g1[0] = (gout[0] * par(85u) + gout[1] * par(89u)) * (1.0 - st.acts[0] * st.acts[0]);
    g1[1] = (gout[0] * par(86u) + gout[1] * par(90u)) * (1.0 - st.acts[1] * st.acts[1]);
    g1[2] = (gout[0] * par(87u) + gout[1] * par(91u)) * (1.0 - st.acts[2] * st.acts[2]);
    g1[3] = (gout[0] * par(88u) + gout[1] * par(92u)) * (1.0 - st.acts[3] * st.acts[3]);
    if want {
        var gv = g1;
        for (var o = 0u; o < 4u; o++) {
            let go = gv[o];
            gadd(104u + o, go);
            let wo = 22u + o * 1u;
            gadd4(wo + 0u, go * vec4<f32>(st.inp[0], st.inp[1], st.inp[2], st.inp[3]));
        }
    }
    var g0: WV;
    g0[0] = g1[0] * par(65u) + g1[1] * par(69u) + g1[2] * par(73u) + g1[3] * par(77u);
    g0[1] = g1[0] * par(66u) + g1[1] * par(70u) + g1[2] * par(74u) + g1[3] * par(78u);
    g0[2] = g1[0] * par(67u) + g1[1] * par(71u) + g1[2] * par(75u) + g1[3] * par(79u);
    g0[3] = g1[0] * par(68u) + g1[1] * par(72u) + g1[2] * par(76u) + g1[3] * par(80u);
    return g0;
}
fn nfl_st_1_1(keep: V, ctx: V) -> St {
    var r: St;
    r.inp[0] = keep[1];
    r.inp[1] = ctx[0];
    r.inp[2] = ctx[1];
    r.acts[0] = tanh_safe(par(107u) + par(95u) * r.inp[0] + par(96u) * r.inp[1] + par(97u) * r.inp[2]);
    r.acts[1] = tanh_safe(par(108u) + par(98u) * r.inp[0] + par(99u) * r.inp[1] + par(100u) * r.inp[2]);
    r.acts[2] = tanh_safe(par(109u) + par(101u) * r.inp[0] + par(102u) * r.inp[1] + par(103u) * r.inp[2]);
    r.acts[3] = tanh_safe(par(110u) + par(104u) * r.inp[0] + par(105u) * r.inp[1] + par(106u) * r.inp[2]);
    r.th[0] = tanh_safe((par(127u) + par(111u) * r.acts[0] + par(112u) * r.acts[1] + par(113u) * r.acts[2] + par(114u) * r.acts[3]) / SCALE_BOUND);
    r.s[0] = SCALE_BOUND * r.th[0];
    r.t[0] = par(129u) + par(119u) * r.acts[0] + par(120u) * r.acts[1] + par(121u) * r.acts[2] + par(122u) * r.acts[3];
    r.th[1] = tanh_safe((par(128u) + par(115u) * r.acts[0] + par(116u) * r.acts[1] + par(117u) * r.acts[2] + par(118u) * r.acts[3]) / SCALE_BOUND);
    r.s[1] = SCALE_BOUND * r.th[1];
    r.t[1] = par(130u) + par(123u) * r.acts[0] + par(124u) * r.acts[1] + par(125u) * r.acts[2] + par(126u) * r.acts[3];
    return r;
}
fn nfl_bwd_1_1(st: St, gout: WV, want: bool) -> WV {
    if want {
        var gv = gout;
        for (var o = 0u; o < 4u; o++) {
            let go = gv[o];
            gadd(156u + o, go);
            let wo = 35u + o * 1u;
            gadd4(wo + 0u, go * vec4<f32>(st.acts[0], st.acts[1], st.acts[2], st.acts[3]));
        }
    }
    var g1: WV;
    g1[0] = (gout[0] * par(111u) + gout[1] * par(115u) + gout[2] * par(119u) + gout[3] * par(123u)) * (1.0 - st.acts[0] * st.acts[0]);
    g1[1] = (gout[0] * par(112u) + gout[1] * par(116u) + gout[2] * par(120u) + gout[3] * par(124u)) * (1.0 - st.acts[1] * st.acts[1]);
    g1[2] = (gout[0] * par(113u) + gout[1] * par(117u) + gout[2] * par(121u) + gout[3] * par(125u)) * (1.0 - st.acts[2] * st.acts[2]);
    g1[3] = (gout[0] * par(114u) + gout[1] * par(118u) + gout[2] * par(122u) + gout[3] * par(126u)) * (1.0 - st.acts[3] * st.acts[3]);
    if want {
        var gv = g1;
        for (var o = 0u; o < 4u; o++) {
            let go = gv[o];
            gadd(136u + o, go);
            let wo = 30u + o * 1u;
            gadd4(wo + 0u, go * vec4<f32>(st.inp[0], st.inp[1], st.inp[2], 0.0));
        }
    }
    var g0: WV;
    g0[0] = g1[0] * par(95u) + g1[1] * par(98u) + g1[2] * par(101u) + g1[3] * par(104u);
    g0[1] = g1[0] * par(96u) + g1[1] * par(99u) + g1[2] * par(102u) + g1[3] * par(105u);
    g0[2] = g1[0] * par(97u) + g1[1] * par(100u) + g1[2] * par(103u) + g1[3] * par(106u);
    return g0;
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
    r.acts[0] = tanh_safe(par(157u) + par(141u) * r.inp[0] + par(142u) * r.inp[1] + par(143u) * r.inp[2] + par(144u) * r.inp[3]);
    r.acts[1] = tanh_safe(par(158u) + par(145u) * r.inp[0] + par(146u) * r.inp[1] + par(147u) * r.inp[2] + par(148u) * r.inp[3]);
    r.acts[2] = tanh_safe(par(159u) + par(149u) * r.inp[0] + par(150u) * r.inp[1] + par(151u) * r.inp[2] + par(152u) * r.inp[3]);
    r.acts[3] = tanh_safe(par(160u) + par(153u) * r.inp[0] + par(154u) * r.inp[1] + par(155u) * r.inp[2] + par(156u) * r.inp[3]);
    r.th[0] = tanh_safe((par(169u) + par(161u) * r.acts[0] + par(162u) * r.acts[1] + par(163u) * r.acts[2] + par(164u) * r.acts[3]) / SCALE_BOUND);
    r.s[0] = SCALE_BOUND * r.th[0];
    r.t[0] = par(170u) + par(165u) * r.acts[0] + par(166u) * r.acts[1] + par(167u) * r.acts[2] + par(168u) * r.acts[3];
    return r;
}
fn nfl_bwd_2_0(st: St, gout: WV, want: bool) -> WV {
    if want {
        var gv = gout;
        for (var o = 0u; o < 2u; o++) {
            let go = gv[o];
            gadd(200u + o, go);
            let wo = 48u + o * 1u;
            gadd4(wo + 0u, go * vec4<f32>(st.acts[0], st.acts[1], st.acts[2], st.acts[3]));
        }
    }
    var g1: WV;
    g1[0] = (gout[0] * par(161u) + gout[1] * par(165u)) * (1.0 - st.acts[0] * st.acts[0]);
    g1[1] = (gout[0] * par(162u) + gout[1] * par(166u)) * (1.0 - st.acts[1] * st.acts[1]);
    g1[2] = (gout[0] * par(163u) + gout[1] * par(167u)) * (1.0 - st.acts[2] * st.acts[2]);
    g1[3] = (gout[0] * par(164u) + gout[1] * par(168u)) * (1.0 - st.acts[3] * st.acts[3]);
    if want {
        var gv = g1;
        for (var o = 0u; o < 4u; o++) {
            let go = gv[o];
            gadd(188u + o, go);
            let wo = 43u + o * 1u;
            gadd4(wo + 0u, go * vec4<f32>(st.inp[0], st.inp[1], st.inp[2], st.inp[3]));
        }
    }
    var g0: WV;
    g0[0] = g1[0] * par(141u) + g1[1] * par(145u) + g1[2] * par(149u) + g1[3] * par(153u);
    g0[1] = g1[0] * par(142u) + g1[1] * par(146u) + g1[2] * par(150u) + g1[3] * par(154u);
    g0[2] = g1[0] * par(143u) + g1[1] * par(147u) + g1[2] * par(151u) + g1[3] * par(155u);
    g0[3] = g1[0] * par(144u) + g1[1] * par(148u) + g1[2] * par(152u) + g1[3] * par(156u);
    return g0;
}
fn nfl_st_2_1(keep: V, ctx: V) -> St {
    var r: St;
    r.inp[0] = keep[1];
    r.inp[1] = ctx[0];
    r.inp[2] = ctx[1];
    r.inp[3] = ctx[2];
    r.acts[0] = tanh_safe(par(187u) + par(171u) * r.inp[0] + par(172u) * r.inp[1] + par(173u) * r.inp[2] + par(174u) * r.inp[3]);
    r.acts[1] = tanh_safe(par(188u) + par(175u) * r.inp[0] + par(176u) * r.inp[1] + par(177u) * r.inp[2] + par(178u) * r.inp[3]);
    r.acts[2] = tanh_safe(par(189u) + par(179u) * r.inp[0] + par(180u) * r.inp[1] + par(181u) * r.inp[2] + par(182u) * r.inp[3]);
    r.acts[3] = tanh_safe(par(190u) + par(183u) * r.inp[0] + par(184u) * r.inp[1] + par(185u) * r.inp[2] + par(186u) * r.inp[3]);
    r.th[0] = tanh_safe((par(199u) + par(191u) * r.acts[0] + par(192u) * r.acts[1] + par(193u) * r.acts[2] + par(194u) * r.acts[3]) / SCALE_BOUND);
    r.s[0] = SCALE_BOUND * r.th[0];
    r.t[0] = par(200u) + par(195u) * r.acts[0] + par(196u) * r.acts[1] + par(197u) * r.acts[2] + par(198u) * r.acts[3];
    return r;
}
fn nfl_bwd_2_1(st: St, gout: WV, want: bool) -> WV {
    if want {
        var gv = gout;
        for (var o = 0u; o < 2u; o++) {
            let go = gv[o];
            gadd(232u + o, go);
            let wo = 56u + o * 1u;
            gadd4(wo + 0u, go * vec4<f32>(st.acts[0], st.acts[1], st.acts[2], st.acts[3]));
        }
    }
    var g1: WV;
    g1[0] = (gout[0] * par(191u) + gout[1] * par(195u)) * (1.0 - st.acts[0] * st.acts[0]);
    g1[1] = (gout[0] * par(192u) + gout[1] * par(196u)) * (1.0 - st.acts[1] * st.acts[1]);
    g1[2] = (gout[0] * par(193u) + gout[1] * par(197u)) * (1.0 - st.acts[2] * st.acts[2]);
    g1[3] = (gout[0] * par(194u) + gout[1] * par(198u)) * (1.0 - st.acts[3] * st.acts[3]);
    if want {
        var gv = g1;
        for (var o = 0u; o < 4u; o++) {
            let go = gv[o];
            gadd(220u + o, go);
            let wo = 51u + o * 1u;
            gadd4(wo + 0u, go * vec4<f32>(st.inp[0], st.inp[1], st.inp[2], st.inp[3]));
        }
    }
    var g0: WV;
    g0[0] = g1[0] * par(171u) + g1[1] * par(175u) + g1[2] * par(179u) + g1[3] * par(183u);
    g0[1] = g1[0] * par(172u) + g1[1] * par(176u) + g1[2] * par(180u) + g1[3] * par(184u);
    g0[2] = g1[0] * par(173u) + g1[1] * par(177u) + g1[2] * par(181u) + g1[3] * par(185u);
    g0[3] = g1[0] * par(174u) + g1[1] * par(178u) + g1[2] * par(182u) + g1[3] * par(186u);
    return g0;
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
