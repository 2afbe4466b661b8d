//! WGSL for the NF-DPF's flows, generated for one model's shapes (the include "model_gen",
//! after preprocess::GEN_MARK in the header; lib/nf.wgsl composes the model).
//!
//! Why generated: a software adapter (lavapipe) runs each SIMD lane's access to a private array
//! at a run-time index, and each storage load at a non-constant offset, as a loop over the
//! lanes. The generic loops over layers, units and inputs did that for every multiply-add of
//! the coupling MLPs. Here every private-array index is a literal, so the arrays stay in
//! registers, and the parameters (a uniform binding where they fit, lib/params) are read at
//! offsets that are the same for every lane. The layers are not fully unrolled either: each
//! coupling's last hidden layer and its output layer are one loop over the hidden units, whose
//! body is unrolled over the layer's inputs and outputs. Fully straight-line products (about
//! 300 KB of WGSL per kernel at d = 10) compiled in seconds on Mesa 22 but did not finish in 30
//! minutes on Mesa 25 (LLVM's coroutine splitting, which llvmpipe runs on every compute kernel,
//! on one enormous block). With the loop every kernel is under 100 KB; on Mesa 25 the forward
//! compiles in about 3 s and the backward's two kernels (density terms, draw) in about 36 s and
//! 17 s, most of it for their gradient update sites (BENCHMARKS.md, "Mesa 25"). The arithmetic is the CPU's, in its
//! order (bias first, then the units in order; the input adjoint sums over the units in
//! order), and the backward reuses the forward's coupling outputs (FR records).
//!
//! Per flow f (0 = dynamic T, 1 = proposal F, 2 = measurement G; a missing flow gets stubs that
//! are never called) and coupling layer l:
//! - `nfl_st_f_l(keep, ctx) -> St`: the layer's MLP input, hidden activations, s, tanh(s/3), t;
//! - `nfl_bwd_f_l(st, gout, want) -> WV`: dL/d(MLP input), adding the parameter gradient
//!   through `gadd` (a bias) and `gadd4` (four slots of a weight row, GradLayout) when `want`;
//! - `nfl_fwd_f`, `nfl_inv_f`, `nfl_fwd_bwd_f`, `nfl_inv_bwd_f`: the whole flow and its inverse
//!   with their backward passes (signatures as in lib/nf.wgsl).
use crate::model::nf_dpf::NfDpf;
use crate::model::realnvp::{Coupling, Flow};
use std::fmt::Write;

/// The NF part of the model header's constants (parameter offsets, array sizes); the caller has
/// declared D, M, MAXV and DB. The functions (`nf_functions`) follow preprocess::GEN_MARK.
pub fn nf_header(nf: &NfDpf, g: &GradLayout) -> String {
    let s = &nf.spec;
    let (d, m) = (s.d, s.m);
    // the last hidden layer's activations are never stored: the generated coupling computes
    // them one unit at a time inside its loop (coupling_st, coupling_bwd)
    let stored = &s.hidden[..s.hidden.len().saturating_sub(1)];
    let nact = stored.iter().sum::<usize>().max(1);
    let half = d.max(m).div_ceil(2);
    // widest MLP input, stored hidden layer or output
    let maxw = stored
        .iter()
        .cloned()
        .chain([half + d.max(m), 2 * half])
        .max()
        .unwrap();
    format!(
        "const NP: u32 = {}u;\nconst HAS_PARAMS: bool = true;\nconst NF_BOOTSTRAP: bool = {};\n\
         const OFF_AMAT: u32 = {}u;\nconst OFF_ABIAS: u32 = {}u;\nconst OFF_LOGSIG: u32 = {}u;\n\
         const OFF_CMAT: u32 = {}u;\nconst OFF_CBIAS: u32 = {}u;\nconst OFF_LOGS: u32 = {}u;\n\
         const NACT: u32 = {nact}u;\nconst MAXW: u32 = {maxw}u;\nconst NL: u32 = {}u;\n\
         const NPG: u32 = {}u;\nconst GOFF_LOGSIG: u32 = {}u;\nconst GOFF_LOGS: u32 = {}u;\n",
        nf.layout.len,
        s.bootstrap,
        nf.off_a_mat,
        nf.off_a_bias,
        nf.off_logsig,
        nf.off_c_mat,
        nf.off_c_bias,
        nf.off_logs,
        s.layers,
        g.len,
        g.slot[nf.off_logsig],
        g.slot[nf.off_logs],
    )
}

/// Where each parameter's gradient goes in a GPU gradient slice (gacc, [chunk][len]). The
/// generated coupling backward loops over the units of the MLP's last hidden layer, and for
/// unit u adds the weight gradient of u's row of the layer before (its inputs) and of u's
/// column of the output layer. So every hidden-layer weight matrix is stored row by row, each
/// row's inputs rounded up to 4 slots, and every output-layer matrix that follows a hidden layer
/// column by column (transposed), each column's outputs rounded up to 4: either way one unit's
/// updates go as whole vec4s (`gadd4`: a quarter of the storage updates, each a loop over the
/// SIMD lanes on llvmpipe). Matrices start at multiples of 4 slots (zero padding); every other
/// parameter keeps its order, packed. `len` is a multiple of 4 too. The host reads parameter
/// p's gradient from `slot[p]` (GpuBackend::read_grads).
pub struct GradLayout {
    pub slot: Vec<usize>,
    pub len: usize,
}

pub fn grad_layout(nf: &NfDpf) -> GradLayout {
    let np = nf.layout.len;
    // (offset, inputs, outputs, transposed) of every coupling MLP's weight matrix, in
    // parameter order
    let mut mats: Vec<(usize, usize, usize, bool)> = flows(nf)
        .into_iter()
        .flatten()
        .flat_map(|f| f.layers.iter())
        .flat_map(|c| {
            let m = &c.mlp;
            let nh = m.n_layers() - 1;
            (0..m.n_layers())
                .map(move |k| (m.w_off[k], m.dims[k], m.dims[k + 1], k == nh && nh > 0))
        })
        // the dynamic mean A and measurement mean C, row by row (pmv_fns)
        .chain([
            (nf.off_a_mat, nf.spec.d, nf.spec.d, false),
            (nf.off_c_mat, nf.spec.d, nf.spec.m, false),
        ])
        .collect();
    mats.sort_unstable();
    let mut slot = vec![usize::MAX; np];
    let (mut p, mut cur) = (0usize, 0usize);
    let mut next = mats.iter().peekable();
    while p < np {
        match next.peek() {
            Some(&&(w, ni, no, tr)) if w == p => {
                next.next();
                cur = cur.next_multiple_of(4);
                if tr {
                    let no4 = no.next_multiple_of(4);
                    for o in 0..no {
                        for i in 0..ni {
                            slot[w + o * ni + i] = cur + i * no4 + o;
                        }
                    }
                    cur += ni * no4;
                } else {
                    let ni4 = ni.next_multiple_of(4);
                    for o in 0..no {
                        for i in 0..ni {
                            slot[w + o * ni + i] = cur + o * ni4 + i;
                        }
                    }
                    cur += no * ni4;
                }
                p += no * ni;
            }
            _ => {
                slot[p] = cur;
                cur += 1;
                p += 1;
            }
        }
    }
    GradLayout {
        slot,
        len: cur.next_multiple_of(4),
    }
}

/// The model's flows: 0 = dynamic T, 1 = proposal F (absent for the bootstrap), 2 = measurement G.
fn flows(nf: &NfDpf) -> [Option<&Flow>; 3] {
    [Some(&nf.flow_t), nf.flow_f.as_ref(), Some(&nf.flow_g)]
}

/// The generated functions for `nf`.
pub fn nf_functions(nf: &NfDpf, g: &GradLayout) -> String {
    let hid = &nf.spec.hidden;
    // activation offsets of each hidden layer in St.acts
    let mut hoff = vec![0usize; hid.len()];
    for k in 1..hid.len() {
        hoff[k] = hoff[k - 1] + hid[k - 1];
    }
    let (d, m) = (nf.spec.d, nf.spec.m);
    let mut s = diag_fns("d", d) + &diag_fns("m", m);
    s.push_str(&pmv_fns("a", d, d, nf.off_a_mat, nf.off_a_bias, g));
    s.push_str(&pmv_fns("c", m, d, nf.off_c_mat, nf.off_c_bias, g));
    for (f, flow) in flows(nf).into_iter().enumerate() {
        match flow {
            Some(flow) => {
                for (l, c) in flow.layers.iter().enumerate() {
                    s.push_str(&coupling_st(f, l, c, &hoff));
                    s.push_str(&coupling_bwd(f, l, c, &hoff, g));
                }
                s.push_str(&flow_fns(f, flow));
            }
            None => s.push_str(&stubs(f)),
        }
    }
    s
}

/// `diag_logpdf_{sfx}(x, mu, logs)`: log N(x; mu, diag exp(logs)^2) over the first n entries,
/// and its backward `diag_logpdf_bwd_{sfx}`.
fn diag_fns(sfx: &str, n: usize) -> String {
    let mut s =
        format!("fn diag_logpdf_{sfx}(x: V, mu: V, logs: u32) -> f32 {{\n    var lp = 0.0;\n");
    for i in 0..n {
        writeln!(
            s,
            "    {{\n        let ls = par(logs + {i}u);\n        let z = (x[{i}] - mu[{i}]) * exp(-ls);\n        lp -= 0.5 * z * z + ls + HALF_LOG_2PI;\n    }}"
        )
        .unwrap();
    }
    s.push_str("    return lp;\n}\n");
    writeln!(
        s,
        "fn diag_logpdf_bwd_{sfx}(x: V, mu: V, logs: u32, g: f32, gx: ptr<function, V>, gmu: ptr<function, V>, glogs: ptr<function, V>) {{"
    )
    .unwrap();
    for i in 0..n {
        writeln!(
            s,
            "    {{\n        let inv = exp(-par(logs + {i}u));\n        let z = (x[{i}] - mu[{i}]) * inv;\n        (*gx)[{i}] -= g * z * inv;\n        (*gmu)[{i}] += g * z * inv;\n        (*glogs)[{i}] += g * (z * z - 1.0);\n    }}"
        )
        .unwrap();
    }
    s.push_str("}\n");
    s
}

/// `pmv_{name}(v) = W v + b` for the (rows x cols) matrix at `w` and bias at `b` (the CPU's
/// order: bias first), and `pmv_{name}_bwd(v, g, gv, want)`: the parameter gradient (when
/// `want`) and dL/dv added to gv.
fn pmv_fns(name: &str, rows: usize, cols: usize, w: usize, b: usize, g: &GradLayout) -> String {
    let mut s = format!("fn pmv_{name}(v: V) -> V {{\n    var out: V;\n");
    for r in 0..rows {
        writeln!(
            s,
            "    out[{r}] = {};",
            dense(w, b, cols, r, &|c| format!("v[{c}]"))
        )
        .unwrap();
    }
    s.push_str("    return out;\n}\n");
    // the parameter gradient: a loop over the rows, each row's weights as vec4 updates (its
    // slots are 4-aligned, grad_layout): a few update sites instead of one per weight, which
    // llvmpipe turns into a loop over the SIMD lanes each
    let (gb, gw, c4) = (g.slot[b], g.slot[w], cols.next_multiple_of(4));
    debug_assert!((0..rows).all(|r| g.slot[b + r] == gb + r) && gw % 4 == 0);
    writeln!(
        s,
        "fn pmv_{name}_bwd(v: V, g: V, gv: ptr<function, V>, want: bool) {{\n    if want {{\n        var gg = g;\n        for (var r = 0u; r < {rows}u; r++) {{\n            let gr = gg[r];\n            gadd({gb}u + r, gr);"
    )
    .unwrap();
    for q in 0..c4 / 4 {
        writeln!(
            s,
            "            gadd4({}u + r * {}u, gr * {});",
            gw / 4 + q,
            c4 / 4,
            vec4_of(q, cols, &|c| format!("v[{c}]"))
        )
        .unwrap();
    }
    s.push_str("        }\n    }\n");
    for c in 0..cols {
        let terms: Vec<String> = (0..rows)
            .map(|r| format!("par({}) * g[{r}]", lit(w + r * cols + c)))
            .collect();
        writeln!(s, "    (*gv)[{c}] += {};", terms.join(" + ")).unwrap();
    }
    s.push_str("}\n");
    s
}

fn lit(i: usize) -> String {
    format!("{i}u")
}

/// `par(b) + par(w + i) * in[i] + ...` for output unit `o` of a dense layer with inputs `inp`.
fn dense(w: usize, b: usize, ni: usize, o: usize, inp: &dyn Fn(usize) -> String) -> String {
    let mut e = format!("par({})", lit(b + o));
    for i in 0..ni {
        write!(e, " + par({}) * {}", lit(w + o * ni + i), inp(i)).unwrap();
    }
    e
}

/// The input of layer k of a coupling MLP as WGSL, for `base` = "r" (forward) or "st" (a
/// recorded St): the MLP input for k = 0, else hidden layer k - 1's stored activations.
fn layer_in(base: &str, k: usize, hoff: &[usize]) -> Box<dyn Fn(usize) -> String> {
    let base = base.to_string();
    if k == 0 {
        Box::new(move |i| format!("{base}.inp[{i}]"))
    } else {
        let o = hoff[k - 1];
        Box::new(move |i| format!("{base}.acts[{}]", o + i))
    }
}

/// The head of the loop over the last hidden layer's units: `for (var u ...) {` and unit u's
/// activation `h = tanh(b_u + W_u . in)` for the layer with weights at `w`, biases at `b`,
/// `ni` inputs `inp` and `hw` units (coupling_st and coupling_bwd share it).
fn unit_loop_head(
    w: usize,
    b: usize,
    ni: usize,
    hw: usize,
    inp: &dyn Fn(usize) -> String,
) -> String {
    let dot: Vec<String> = (0..ni)
        .map(|i| format!("par({w}u + u * {ni}u + {i}u) * {}", inp(i)))
        .collect();
    format!(
        "    for (var u = 0u; u < {hw}u; u++) {{\n        let h = tanh_safe(par({b}u + u) + {});\n",
        dot.join(" + ")
    )
}

/// The forward of coupling layer l of flow f (`nfl_st_f_l`). Hidden layers before the last
/// are straight-line code into St.acts; the last hidden layer and the output layer are one
/// loop over the last hidden layer's units (unit u's activation, then its contribution to
/// every output), so the code grows with the layer widths' sum, not their product: the
/// straight-line products made kernels that Mesa 25's LLVM did not finish compiling in 30
/// minutes. Each output sums its bias, then the units in order, as on the CPU.
fn coupling_st(f: usize, l: usize, c: &Coupling, hoff: &[usize]) -> String {
    let m = &c.mlp;
    let (na, nb, nc) = (c.ia.len(), c.ib.len(), c.ctx);
    let nh = m.n_layers() - 1;
    let mut s = format!("fn nfl_st_{f}_{l}(keep: V, ctx: V) -> St {{\n    var r: St;\n");
    for (k, &i) in c.ia.iter().enumerate() {
        writeln!(s, "    r.inp[{k}] = keep[{i}];").unwrap();
    }
    for k in 0..nc {
        writeln!(s, "    r.inp[{}] = ctx[{k}];", na + k).unwrap();
    }
    for k in 0..nh.saturating_sub(1) {
        let (ni, no) = (m.dims[k], m.dims[k + 1]);
        let inp = layer_in("r", k, hoff);
        for o in 0..no {
            writeln!(
                s,
                "    r.acts[{}] = tanh_safe({});",
                hoff[k] + o,
                dense(m.w_off[k], m.b_off[k], ni, o, &*inp)
            )
            .unwrap();
        }
    }
    let nout = 2 * nb;
    let (wo, bo) = (m.w_off[nh], m.b_off[nh]);
    if nh == 0 {
        let inp = layer_in("r", 0, hoff);
        for j in 0..nout {
            writeln!(s, "    let o{j} = {};", dense(wo, bo, m.dims[0], j, &*inp)).unwrap();
        }
    } else {
        let k = nh - 1;
        let (ni, hw) = (m.dims[k], m.dims[nh]);
        let inp = layer_in("r", k, hoff);
        for j in 0..nout {
            writeln!(s, "    var o{j} = par({}u);", bo + j).unwrap();
        }
        s.push_str(&unit_loop_head(m.w_off[k], m.b_off[k], ni, hw, &*inp));
        for j in 0..nout {
            writeln!(s, "        o{j} += par({}u + u) * h;", wo + j * hw).unwrap();
        }
        s.push_str("    }\n");
    }
    // the log-scale's bound: the coupling's `up` for expansion, SCALE_BOUND for contraction
    let up = format!("{:?}", c.up as f32);
    for j in 0..nb {
        writeln!(
            s,
            "    let b{j} = select(SCALE_BOUND, {up}, o{j} > 0.0);\n    r.th[{j}] = tanh_safe(o{j} / b{j});\n    r.s[{j}] = b{j} * r.th[{j}];\n    r.t[{j}] = o{};",
            nb + j
        )
        .unwrap();
    }
    s.push_str("    return r;\n}\n");
    s
}

/// `vec4<f32>(e(4q), .., e(4q + 3))` with zeros past n.
fn vec4_of(q: usize, n: usize, e: &dyn Fn(usize) -> String) -> String {
    let a: Vec<String> = (4 * q..4 * q + 4)
        .map(|i| if i < n { e(i) } else { "0.0".into() })
        .collect();
    format!("vec4<f32>({})", a.join(", "))
}

/// Reverse mode of the coupling MLP: from dL/d(out) in `gout` to dL/d(input). The last hidden
/// layer and the output layer are one loop over the hidden units, as in the forward: unit u's
/// activation is recomputed from the layer's input (St keeps no last-layer activations), then
/// dL/d(unit u) from the output adjoints, u's column of the output weights' gradient, u's row
/// of the hidden weights' gradient (both vec4 updates, grad_layout) and u's terms of
/// dL/d(input). Earlier hidden layers are straight-line code from St.acts (with a loop over
/// their units for the weight gradient). The sums run in the CPU's order (Mlp::backward).
fn coupling_bwd(f: usize, l: usize, c: &Coupling, hoff: &[usize], g: &GradLayout) -> String {
    let m = &c.mlp;
    let nh = m.n_layers() - 1;
    let mut s = format!("fn nfl_bwd_{f}_{l}(st: St, gout: WV, want: bool) -> WV {{\n");
    let act = |k: usize, i: usize| -> String { layer_in("st", k, hoff)(i) };
    let nout = m.dims[nh + 1];
    let (wo, bo) = (m.w_off[nh], m.b_off[nh]);
    // the straight-line layers still to do, from `top` down, and the adjoint of `top`'s output
    let (mut gname, top) = if nh == 0 {
        ("gout".to_string(), Some(0))
    } else {
        let k = nh - 1;
        let (ni, hw) = (m.dims[k], m.dims[nh]);
        let (wk, bk) = (m.w_off[k], m.b_off[k]);
        let (gbo, gbk) = (g.slot[bo], g.slot[bk]);
        let (gwo, gwk) = (g.slot[wo], g.slot[wk]);
        let (no4, ni4) = (nout.next_multiple_of(4), ni.next_multiple_of(4));
        debug_assert!((0..nout).all(|o| g.slot[bo + o] == gbo + o));
        debug_assert!((0..hw).all(|o| g.slot[bk + o] == gbk + o));
        debug_assert!(gwo % 4 == 0 && gwk % 4 == 0);
        debug_assert!(nout < 2 || g.slot[wo + hw] == gwo + 1);
        let inp = layer_in("st", k, hoff);
        writeln!(s, "    var gi: WV;").unwrap();
        writeln!(s, "    if want {{").unwrap();
        for j in 0..nout {
            writeln!(s, "        gadd({}u, gout[{j}]);", gbo + j).unwrap();
        }
        s.push_str("    }\n");
        s.push_str(&unit_loop_head(wk, bk, ni, hw, &*inp));
        let gh: Vec<String> = (0..nout)
            .map(|j| format!("gout[{j}] * par({}u + u)", wo + j * hw))
            .collect();
        writeln!(
            s,
            "        let gp = ({}) * (1.0 - h * h);\n        if want {{\n            gadd({gbk}u + u, gp);",
            gh.join(" + ")
        )
        .unwrap();
        for q in 0..no4 / 4 {
            writeln!(
                s,
                "            gadd4({}u + u * {}u, h * {});",
                gwo / 4 + q,
                no4 / 4,
                vec4_of(q, nout, &|j| format!("gout[{j}]"))
            )
            .unwrap();
        }
        for q in 0..ni4 / 4 {
            writeln!(
                s,
                "            gadd4({}u + u * {}u, gp * {});",
                gwk / 4 + q,
                ni4 / 4,
                vec4_of(q, ni, &*inp)
            )
            .unwrap();
        }
        s.push_str("        }\n");
        for i in 0..ni {
            writeln!(s, "        gi[{i}] += gp * par({wk}u + u * {ni}u + {i}u);").unwrap();
        }
        s.push_str("    }\n");
        if k > 0 {
            // through the tanh of the hidden layer before
            for i in 0..ni {
                let a = act(k, i);
                writeln!(s, "    gi[{i}] *= 1.0 - {a} * {a};").unwrap();
            }
        }
        ("gi".to_string(), k.checked_sub(1))
    };
    if let Some(top) = top {
        for k in (0..=top).rev() {
            let (ni, no) = (m.dims[k], m.dims[k + 1]);
            let (w, b) = (m.w_off[k], m.b_off[k]);
            // the weight gradient g_o * a_i: a loop over the units, unrolled over the inputs
            // in fours (the rows' slots are 4-aligned, grad_layout; padding gets zeros)
            let (gb, gw, ni4) = (g.slot[b], g.slot[w], ni.next_multiple_of(4));
            debug_assert!((0..no).all(|o| g.slot[b + o] == gb + o) && gw % 4 == 0);
            writeln!(s, "    if want {{\n        var gv = {gname};").unwrap();
            writeln!(
                s,
                "        for (var o = 0u; o < {no}u; o++) {{\n            let go = gv[o];\n            gadd({} + o, go);\n            let wo = {} + o * {}u;",
                lit(gb),
                lit(gw / 4),
                ni4 / 4
            )
            .unwrap();
            for q in 0..ni4 / 4 {
                writeln!(
                    s,
                    "            gadd4(wo + {}, go * {});",
                    lit(q),
                    vec4_of(q, ni, &|i| act(k, i))
                )
                .unwrap();
            }
            s.push_str("        }\n    }\n");
            writeln!(s, "    var g{k}: WV;").unwrap();
            for i in 0..ni {
                let terms: Vec<String> = (0..no)
                    .map(|o| format!("{gname}[{o}] * par({})", lit(w + o * ni + i)))
                    .collect();
                if k > 0 {
                    let a = act(k, i);
                    writeln!(
                        s,
                        "    g{k}[{i}] = ({}) * (1.0 - {a} * {a});",
                        terms.join(" + ")
                    )
                    .unwrap();
                } else {
                    writeln!(s, "    g{k}[{i}] = {};", terms.join(" + ")).unwrap();
                }
            }
            gname = format!("g{k}");
        }
    }
    writeln!(s, "    return {gname};\n}}").unwrap();
    s
}

fn flow_fns(f: usize, flow: &Flow) -> String {
    let nl = flow.layers.len();
    let mut s = String::new();
    // forward and inverse, recording each layer's input and St for the backward
    writeln!(
        s,
        "fn nfl_fwd_{f}(x: ptr<function, V>, ctx: V, rec: ptr<function, FR>) -> f32 {{\n    var ld = 0.0;"
    )
    .unwrap();
    for (l, c) in flow.layers.iter().enumerate() {
        writeln!(
            s,
            "    {{\n        (*rec).ins[{l}] = *x;\n        let st = nfl_st_{f}_{l}(*x, ctx);\n        (*rec).sts[{l}] = st;"
        )
        .unwrap();
        for (j, &i) in c.ib.iter().enumerate() {
            writeln!(
                s,
                "        (*x)[{i}] = (*x)[{i}] * exp(st.s[{j}]) + st.t[{j}];\n        ld += st.s[{j}];"
            )
            .unwrap();
        }
        s.push_str("    }\n");
    }
    s.push_str("    return ld;\n}\n");
    writeln!(
        s,
        "fn nfl_inv_{f}(y: ptr<function, V>, ctx: V, rec: ptr<function, FR>) -> f32 {{\n    var ld = 0.0;"
    )
    .unwrap();
    for l in (0..nl).rev() {
        let c = &flow.layers[l];
        writeln!(
            s,
            "    {{\n        (*rec).ins[{l}] = *y;\n        let st = nfl_st_{f}_{l}(*y, ctx);\n        (*rec).sts[{l}] = st;"
        )
        .unwrap();
        for (j, &i) in c.ib.iter().enumerate() {
            writeln!(
                s,
                "        (*y)[{i}] = ((*y)[{i}] - st.t[{j}]) * exp(-st.s[{j}]);\n        ld -= st.s[{j}];"
            )
            .unwrap();
        }
        s.push_str("    }\n");
    }
    s.push_str("    return ld;\n}\n");

    // backward of the forward: g holds dL/dy on entry, dL/dx on exit
    let fwd_j = |j: usize, i: usize, nb: usize| {
        format!(
            "            let gy = (*g)[{i}];\n            let e = exp(st.s[{j}]);\n            let gs = gy * inp[{i}] * e + gld;\n            (*g)[{i}] = gy * e;\n            gout[{j}] = gs * (1.0 - st.th[{j}] * st.th[{j}]);\n            gout[{}] = gy;\n",
            nb + j
        )
    };
    s.push_str(&flow_bwd(f, "fwd", flow, (0..nl).rev(), &fwd_j));
    // backward of the inverse: g holds dL/dx on entry, dL/dy on exit
    let inv_j = |j: usize, i: usize, nb: usize| {
        format!(
            "            let gx = (*g)[{i}];\n            let e = exp(-st.s[{j}]);\n            let out_b = (inp[{i}] - st.t[{j}]) * e;\n            let gs = -gx * out_b - gld;\n            (*g)[{i}] = gx * e;\n            gout[{j}] = gs * (1.0 - st.th[{j}] * st.th[{j}]);\n            gout[{}] = -gx * e;\n",
            nb + j
        )
    };
    s.push_str(&flow_bwd(f, "inv", flow, 0..nl, &inv_j));
    s
}

/// `nfl_{dir}_bwd_f`: the layers in `order`, each from its recorded input and St: `per_j(j, i,
/// nb)` turns dL/d(output x_B[j] = x[i]) into dL/d(input) and the MLP's output adjoint `gout`.
fn flow_bwd(
    f: usize,
    dir: &str,
    flow: &Flow,
    order: impl Iterator<Item = usize>,
    per_j: &dyn Fn(usize, usize, usize) -> String,
) -> String {
    let mut s = format!(
        "fn nfl_{dir}_bwd_{f}(rec: FR, g: ptr<function, V>, gld: f32, gc: ptr<function, V>, want: bool) {{\n"
    );
    for l in order {
        let c = &flow.layers[l];
        writeln!(
            s,
            "    {{\n        let inp = rec.ins[{l}];\n        let st = rec.sts[{l}];\n        var gout: WV;"
        )
        .unwrap();
        for (j, &i) in c.ib.iter().enumerate() {
            writeln!(s, "        {{\n{}        }}", per_j(j, i, c.ib.len())).unwrap();
        }
        s.push_str(&bwd_tail(f, l, c));
    }
    s.push_str("}\n");
    s
}

/// The MLP backward of layer l and the scatter of dL/d(input) to the kept half and context.
fn bwd_tail(f: usize, l: usize, c: &Coupling) -> String {
    let na = c.ia.len();
    let mut s = format!("        let gin = nfl_bwd_{f}_{l}(st, gout, want);\n");
    for (k, &i) in c.ia.iter().enumerate() {
        writeln!(s, "        (*g)[{i}] += gin[{k}];").unwrap();
    }
    for k in 0..c.ctx {
        writeln!(s, "        (*gc)[{k}] += gin[{}];", na + k).unwrap();
    }
    s.push_str("    }\n");
    s
}

fn stubs(f: usize) -> String {
    format!(
        "fn nfl_fwd_{f}(x: ptr<function, V>, ctx: V, rec: ptr<function, FR>) -> f32 {{\n    return 0.0;\n}}\n\
         fn nfl_inv_{f}(y: ptr<function, V>, ctx: V, rec: ptr<function, FR>) -> f32 {{\n    return 0.0;\n}}\n\
         fn nfl_fwd_bwd_{f}(rec: FR, g: ptr<function, V>, gld: f32, gc: ptr<function, V>, want: bool) {{}}\n\
         fn nfl_inv_bwd_{f}(rec: FR, g: ptr<function, V>, gld: f32, gc: ptr<function, V>, want: bool) {{}}\n"
    )
}

/// The stand-in header of lib/defaults/ for a small NF-DPF (d = 3, m = 2, two
/// coupling layers of width 4): gpu::shaders's test `every_stage_validates` checks every stage
/// against it.
pub fn stand_in_header(bootstrap: bool) -> String {
    use crate::model::nf_dpf::NfDpfSpec;
    let mut spec = NfDpfSpec::new(3, 2);
    spec.hidden = vec![4];
    spec.bootstrap = bootstrap;
    let nf = NfDpf::new(spec);
    let g = grad_layout(&nf);
    format!(
        "// Stand-in for the generated model header (validation only), written by\n\
         // src/gpu/nfgen.rs's test `stand_in_headers_are_current` (SDPF_BLESS=1 rewrites it).\n\
         const D: u32 = 3u;\nconst M: u32 = 2u;\nconst MAXV: u32 = 3u;\nconst DB: u32 = 1u;\n\
         const RWG: u32 = 256u;\nconst PPT: u32 = 4u;\nconst RBP: u32 = 16u;\n\
         const PAR_UNIFORM: bool = {};\nconst NPV: u32 = {}u;\nconst ONE_RUN: bool = false;\n\
         const SG_GRADS: bool = {};\n{}{}{}",
        // one stand-in binds the parameters as a uniform, the other as storage (lib/params);
        // one sums the backward's gradient updates over subgroups (lib/gacc_sg.wgsl)
        !bootstrap,
        (2 * nf.layout.len).div_ceil(4),
        !bootstrap,
        nf_header(&nf, &g),
        crate::gpu::preprocess::GEN_MARK,
        nf_functions(&nf, &g)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `every_stage_validates` checks the stages against lib/defaults/nf*_header.wgsl: they must
    /// be what this generator writes, or a WGSL error in generated code would pass it.
    #[test]
    fn stand_in_headers_are_current() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders/lib/defaults");
        for (file, boot) in [("nf_header.wgsl", false), ("nf_boot_header.wgsl", true)] {
            let want = stand_in_header(boot);
            let path = dir.join(file);
            if std::env::var("SDPF_BLESS").is_ok() {
                std::fs::write(&path, &want).unwrap();
            }
            let got = std::fs::read_to_string(&path).unwrap();
            assert!(
                got == want,
                "{} is stale: run SDPF_BLESS=1 cargo test --release --lib stand_in_headers",
                path.display()
            );
        }
    }

    /// Every parameter gets its own slot inside the slice, the weight rows start at multiples
    /// of 4, and everything else keeps the parameters' order.
    #[test]
    fn grad_layout_is_injective_and_aligned() {
        use crate::model::nf_dpf::NfDpfSpec;
        for (d, m, boot) in [(10, 10, false), (3, 2, false), (5, 3, true)] {
            let mut spec = NfDpfSpec::new(d, m);
            spec.bootstrap = boot;
            let nf = NfDpf::new(spec);
            let g = grad_layout(&nf);
            assert_eq!(g.slot.len(), nf.layout.len);
            assert_eq!(g.len % 4, 0);
            let mut seen = vec![false; g.len];
            for &k in &g.slot {
                assert!(k < g.len && !seen[k], "slot {k} of {}", g.len);
                seen[k] = true;
            }
            // hidden-layer weight rows and output-layer weight columns start at multiples of 4
            // and are contiguous; everything else keeps the parameters' order
            let mut in_mat = vec![false; nf.layout.len];
            for f in flows(&nf).into_iter().flatten() {
                for c in &f.layers {
                    let mm = &c.mlp;
                    let nh = mm.n_layers() - 1;
                    for k in 0..mm.n_layers() {
                        let (ni, no, w) = (mm.dims[k], mm.dims[k + 1], mm.w_off[k]);
                        in_mat[w..w + ni * no].iter_mut().for_each(|v| *v = true);
                        if k == nh && nh > 0 {
                            for i in 0..ni {
                                assert_eq!(g.slot[w + i] % 4, 0, "column {i}");
                                for o in 1..no {
                                    assert_eq!(g.slot[w + o * ni + i], g.slot[w + i] + o);
                                }
                            }
                        } else {
                            for o in 0..no {
                                assert_eq!(g.slot[w + o * ni] % 4, 0, "row {o}");
                                for i in 1..ni {
                                    assert_eq!(g.slot[w + o * ni + i], g.slot[w + o * ni] + i);
                                }
                            }
                        }
                    }
                }
            }
            for (w, rows, cols) in [(nf.off_a_mat, d, d), (nf.off_c_mat, m, d)] {
                in_mat[w..w + rows * cols]
                    .iter_mut()
                    .for_each(|v| *v = true);
                for r in 0..rows {
                    assert_eq!(g.slot[w + r * cols] % 4, 0, "mean matrix row {r}");
                    for c in 1..cols {
                        assert_eq!(g.slot[w + r * cols + c], g.slot[w + r * cols] + c);
                    }
                }
            }
            let rest: Vec<usize> = (0..nf.layout.len)
                .filter(|&p| !in_mat[p])
                .map(|p| g.slot[p])
                .collect();
            assert!(rest.windows(2).all(|w| w[0] < w[1]));
            // padding stays small: under 20% at the paper's d = 10
            if d == 10 {
                assert!(
                    g.len < nf.layout.len * 6 / 5,
                    "{} vs {}",
                    g.len,
                    nf.layout.len
                );
                println!("d = 10: {} slots for {} parameters", g.len, nf.layout.len);
            }
        }
    }
}
