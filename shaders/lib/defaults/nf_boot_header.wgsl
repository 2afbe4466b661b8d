// Stand-in for the generated model header (build-time validation only), written by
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
const NRUNS: u32 = 2u;
const NP: u32 = 135u;
const HAS_PARAMS: bool = true;
const NF_BOOTSTRAP: bool = true;
const OFF_AMAT: u32 = 0u;
const OFF_ABIAS: u32 = 9u;
const OFF_LOGSIG: u32 = 12u;
const OFF_CMAT: u32 = 65u;
const OFF_CBIAS: u32 = 71u;
const OFF_LOGS: u32 = 73u;
const NACT: u32 = 4u;
const MAXW: u32 = 5u;
const NL: u32 = 2u;
const NPG: u32 = 164u;
const GOFF_LOGSIG: u32 = 12u;
const GOFF_LOGS: u32 = 96u;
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
    out[0] = par(71u) + par(65u) * v[0] + par(66u) * v[1] + par(67u) * v[2];
    out[1] = par(72u) + par(68u) * v[0] + par(69u) * v[1] + par(70u) * v[2];
    return out;
}
fn pmv_c_bwd(v: V, g: V, gv: ptr<function, V>, want: bool) {
    if want {
        gadd(88u, g[0] * v[0]);
        gadd(89u, g[0] * v[1]);
        gadd(90u, g[0] * v[2]);
        gadd(94u, g[0]);
        gadd(91u, g[1] * v[0]);
        gadd(92u, g[1] * v[1]);
        gadd(93u, g[1] * v[2]);
        gadd(95u, g[1]);
    }
    (*gv)[0] += par(65u) * g[0] + par(68u) * g[1];
    (*gv)[1] += par(66u) * g[0] + par(69u) * g[1];
    (*gv)[2] += par(67u) * g[0] + par(70u) * g[1];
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
    r.acts[0] = tanh_safe(par(91u) + par(75u) * r.inp[0] + par(76u) * r.inp[1] + par(77u) * r.inp[2] + par(78u) * r.inp[3]);
    r.acts[1] = tanh_safe(par(92u) + par(79u) * r.inp[0] + par(80u) * r.inp[1] + par(81u) * r.inp[2] + par(82u) * r.inp[3]);
    r.acts[2] = tanh_safe(par(93u) + par(83u) * r.inp[0] + par(84u) * r.inp[1] + par(85u) * r.inp[2] + par(86u) * r.inp[3]);
    r.acts[3] = tanh_safe(par(94u) + par(87u) * r.inp[0] + par(88u) * r.inp[1] + par(89u) * r.inp[2] + par(90u) * r.inp[3]);
    r.th[0] = tanh_safe((par(103u) + par(95u) * r.acts[0] + par(96u) * r.acts[1] + par(97u) * r.acts[2] + par(98u) * r.acts[3]) / SCALE_BOUND);
    r.s[0] = SCALE_BOUND * r.th[0];
    r.t[0] = par(104u) + par(99u) * r.acts[0] + par(100u) * r.acts[1] + par(101u) * r.acts[2] + par(102u) * r.acts[3];
    return r;
}
fn nfl_bwd_2_0(st: St, gout: WV, want: bool) -> WV {
    if want {
        var gv = gout;
        for (var o = 0u; o < 2u; o++) {
            let go = gv[o];
            gadd(128u + o, go);
            let wo = 30u + o * 1u;
            gadd4(wo + 0u, go * vec4<f32>(st.acts[0], st.acts[1], st.acts[2], st.acts[3]));
        }
    }
    var g1: WV;
    g1[0] = (gout[0] * par(95u) + gout[1] * par(99u)) * (1.0 - st.acts[0] * st.acts[0]);
    g1[1] = (gout[0] * par(96u) + gout[1] * par(100u)) * (1.0 - st.acts[1] * st.acts[1]);
    g1[2] = (gout[0] * par(97u) + gout[1] * par(101u)) * (1.0 - st.acts[2] * st.acts[2]);
    g1[3] = (gout[0] * par(98u) + gout[1] * par(102u)) * (1.0 - st.acts[3] * st.acts[3]);
    if want {
        var gv = g1;
        for (var o = 0u; o < 4u; o++) {
            let go = gv[o];
            gadd(116u + o, go);
            let wo = 25u + o * 1u;
            gadd4(wo + 0u, go * vec4<f32>(st.inp[0], st.inp[1], st.inp[2], st.inp[3]));
        }
    }
    var g0: WV;
    g0[0] = g1[0] * par(75u) + g1[1] * par(79u) + g1[2] * par(83u) + g1[3] * par(87u);
    g0[1] = g1[0] * par(76u) + g1[1] * par(80u) + g1[2] * par(84u) + g1[3] * par(88u);
    g0[2] = g1[0] * par(77u) + g1[1] * par(81u) + g1[2] * par(85u) + g1[3] * par(89u);
    g0[3] = g1[0] * par(78u) + g1[1] * par(82u) + g1[2] * par(86u) + g1[3] * par(90u);
    return g0;
}
fn nfl_st_2_1(keep: V, ctx: V) -> St {
    var r: St;
    r.inp[0] = keep[1];
    r.inp[1] = ctx[0];
    r.inp[2] = ctx[1];
    r.inp[3] = ctx[2];
    r.acts[0] = tanh_safe(par(121u) + par(105u) * r.inp[0] + par(106u) * r.inp[1] + par(107u) * r.inp[2] + par(108u) * r.inp[3]);
    r.acts[1] = tanh_safe(par(122u) + par(109u) * r.inp[0] + par(110u) * r.inp[1] + par(111u) * r.inp[2] + par(112u) * r.inp[3]);
    r.acts[2] = tanh_safe(par(123u) + par(113u) * r.inp[0] + par(114u) * r.inp[1] + par(115u) * r.inp[2] + par(116u) * r.inp[3]);
    r.acts[3] = tanh_safe(par(124u) + par(117u) * r.inp[0] + par(118u) * r.inp[1] + par(119u) * r.inp[2] + par(120u) * r.inp[3]);
    r.th[0] = tanh_safe((par(133u) + par(125u) * r.acts[0] + par(126u) * r.acts[1] + par(127u) * r.acts[2] + par(128u) * r.acts[3]) / SCALE_BOUND);
    r.s[0] = SCALE_BOUND * r.th[0];
    r.t[0] = par(134u) + par(129u) * r.acts[0] + par(130u) * r.acts[1] + par(131u) * r.acts[2] + par(132u) * r.acts[3];
    return r;
}
fn nfl_bwd_2_1(st: St, gout: WV, want: bool) -> WV {
    if want {
        var gv = gout;
        for (var o = 0u; o < 2u; o++) {
            let go = gv[o];
            gadd(160u + o, go);
            let wo = 38u + o * 1u;
            gadd4(wo + 0u, go * vec4<f32>(st.acts[0], st.acts[1], st.acts[2], st.acts[3]));
        }
    }
    var g1: WV;
    g1[0] = (gout[0] * par(125u) + gout[1] * par(129u)) * (1.0 - st.acts[0] * st.acts[0]);
    g1[1] = (gout[0] * par(126u) + gout[1] * par(130u)) * (1.0 - st.acts[1] * st.acts[1]);
    g1[2] = (gout[0] * par(127u) + gout[1] * par(131u)) * (1.0 - st.acts[2] * st.acts[2]);
    g1[3] = (gout[0] * par(128u) + gout[1] * par(132u)) * (1.0 - st.acts[3] * st.acts[3]);
    if want {
        var gv = g1;
        for (var o = 0u; o < 4u; o++) {
            let go = gv[o];
            gadd(148u + o, go);
            let wo = 33u + o * 1u;
            gadd4(wo + 0u, go * vec4<f32>(st.inp[0], st.inp[1], st.inp[2], st.inp[3]));
        }
    }
    var g0: WV;
    g0[0] = g1[0] * par(105u) + g1[1] * par(109u) + g1[2] * par(113u) + g1[3] * par(117u);
    g0[1] = g1[0] * par(106u) + g1[1] * par(110u) + g1[2] * par(114u) + g1[3] * par(118u);
    g0[2] = g1[0] * par(107u) + g1[1] * par(111u) + g1[2] * par(115u) + g1[3] * par(119u);
    g0[3] = g1[0] * par(108u) + g1[1] * par(112u) + g1[2] * par(116u) + g1[3] * par(120u);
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
