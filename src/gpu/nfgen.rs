//! Straight-line WGSL for the NF-DPF's flows, generated for one model's shapes (the include
//! "model_gen", after preprocess::GEN_MARK in the header; lib/nf.wgsl composes the model).
//!
//! Why generated: a software adapter (lavapipe) runs each SIMD lane's access to a private array
//! at a run-time index, and each storage load at a non-constant offset, as a loop over the
//! lanes, and llvmpipe ends a kernel's loops after 65535 iterations in all. The generic loops
//! over layers, units and inputs did all three for every multiply-add of the coupling MLPs.
//! Here every index and parameter offset is a literal, so the arrays stay in registers, and the
//! parameters (a uniform binding where they fit, lib/params) load once per SIMD group. The one
//! loop left is over each layer's units in the weight gradient (a vec4 storage update per four
//! weights, whose offset is per thread anyway; unrolled it made the kernel too long to compile). The
//! arithmetic is the loops' own, in their order (the input adjoint of pmv_*_bwd sums a column
//! before adding it), and the backward reuses the forward's coupling outputs (FR records).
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
    let nact = s.hidden.iter().sum::<usize>().max(1);
    let half = d.max(m).div_ceil(2);
    // widest MLP input, hidden layer or output
    let maxw = s
        .hidden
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

/// Where each parameter's gradient goes in a GPU gradient slice (gacc, [chunk][len]): every
/// coupling MLP's weight matrix starts at a multiple of 4 slots and each of its rows takes its
/// inputs rounded up to 4 (zero padding), so a row's updates go as whole vec4s (`gadd4`: a
/// quarter of the storage updates, each a loop over the SIMD lanes on llvmpipe); every other
/// parameter keeps its order, packed. `len` is a multiple of 4 too. The host reads parameter p's
/// gradient from `slot[p]` (GpuBackend::read_grads).
pub struct GradLayout {
    pub slot: Vec<usize>,
    pub len: usize,
}

pub fn grad_layout(nf: &NfDpf) -> GradLayout {
    let np = nf.layout.len;
    // (offset, inputs, outputs) of every coupling MLP's weight matrix, in parameter order
    let mut mats: Vec<(usize, usize, usize)> = flows(nf)
        .into_iter()
        .flatten()
        .flat_map(|f| f.layers.iter())
        .flat_map(|c| {
            let m = &c.mlp;
            (0..m.n_layers()).map(|k| (m.w_off[k], m.dims[k], m.dims[k + 1]))
        })
        .collect();
    mats.sort_unstable();
    let mut slot = vec![usize::MAX; np];
    let (mut p, mut cur) = (0usize, 0usize);
    let mut next = mats.iter().peekable();
    while p < np {
        match next.peek() {
            Some(&&(w, ni, no)) if w == p => {
                next.next();
                cur = cur.next_multiple_of(4);
                let ni4 = ni.next_multiple_of(4);
                for o in 0..no {
                    for i in 0..ni {
                        slot[w + o * ni + i] = cur + o * ni4 + i;
                    }
                }
                cur += no * ni4;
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
    writeln!(
        s,
        "fn pmv_{name}_bwd(v: V, g: V, gv: ptr<function, V>, want: bool) {{\n    if want {{"
    )
    .unwrap();
    for r in 0..rows {
        for c in 0..cols {
            writeln!(
                s,
                "        gadd({}, g[{r}] * v[{c}]);",
                lit(g.slot[w + r * cols + c])
            )
            .unwrap();
        }
        writeln!(s, "        gadd({}, g[{r}]);", lit(g.slot[b + r])).unwrap();
    }
    s.push_str("    }\n");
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
    let layer_in = |k: usize| -> Box<dyn Fn(usize) -> String> {
        if k == 0 {
            Box::new(|i| format!("r.inp[{i}]"))
        } else {
            let o = hoff[k - 1];
            Box::new(move |i| format!("r.acts[{}]", o + i))
        }
    };
    for k in 0..nh {
        let (ni, no) = (m.dims[k], m.dims[k + 1]);
        let inp = layer_in(k);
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
    let inp = layer_in(nh);
    let ni = m.dims[nh];
    for j in 0..nb {
        writeln!(
            s,
            "    r.th[{j}] = tanh_safe(({}) / SCALE_BOUND);\n    r.s[{j}] = SCALE_BOUND * r.th[{j}];\n    r.t[{j}] = {};",
            dense(m.w_off[nh], m.b_off[nh], ni, j, &*inp),
            dense(m.w_off[nh], m.b_off[nh], ni, nb + j, &*inp)
        )
        .unwrap();
    }
    s.push_str("    return r;\n}\n");
    s
}

/// Reverse mode of the coupling MLP (lib/nf.wgsl's former mlp_bwd, unrolled): from dL/d(out)
/// in `gout` to dL/d(input); the hidden activations come from the forward's St.
fn coupling_bwd(f: usize, l: usize, c: &Coupling, hoff: &[usize], g: &GradLayout) -> String {
    let m = &c.mlp;
    let nh = m.n_layers() - 1;
    let mut s = format!("fn nfl_bwd_{f}_{l}(st: St, gout: WV, want: bool) -> WV {{\n");
    // g{k}: dL/d(output of layer k) (pre-activation for hidden layers)
    let act = |k: usize, i: usize| -> String {
        if k == 0 {
            format!("st.inp[{i}]")
        } else {
            format!("st.acts[{}]", hoff[k - 1] + i)
        }
    };
    let mut gname = "gout".to_string();
    for k in (0..=nh).rev() {
        let (ni, no) = (m.dims[k], m.dims[k + 1]);
        let (w, b) = (m.w_off[k], m.b_off[k]);
        // the weight gradient g_o * a_i: a loop over the units, unrolled over the inputs in
        // fours. A storage update is a loop over the SIMD lanes on llvmpipe, so one site per
        // four inputs instead of one per weight keeps the kernel small enough to compile in
        // seconds; its offset is not constant either way (each thread has its own slice).
        // The row's slots are 4-aligned (grad_layout), its padding gets zeros.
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
            let a: Vec<String> = (4 * q..4 * q + 4)
                .map(|i| if i < ni { act(k, i) } else { "0.0".into() })
                .collect();
            writeln!(
                s,
                "            gadd4(wo + {}, go * vec4<f32>({}));",
                lit(q),
                a.join(", ")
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

/// The build-time stand-in header of lib/defaults/ for a small NF-DPF (d = 3, m = 2, two
/// coupling layers of width 4): build.rs validates every stage against it.
pub fn stand_in_header(bootstrap: bool) -> String {
    use crate::model::nf_dpf::NfDpfSpec;
    let mut spec = NfDpfSpec::new(3, 2);
    spec.hidden = vec![4];
    spec.bootstrap = bootstrap;
    let nf = NfDpf::new(spec);
    let g = grad_layout(&nf);
    format!(
        "// Stand-in for the generated model header (build-time validation only), written by\n\
         // src/gpu/nfgen.rs's test `stand_in_headers_are_current` (SDPF_BLESS=1 rewrites it).\n\
         const D: u32 = 3u;\nconst M: u32 = 2u;\nconst MAXV: u32 = 3u;\nconst DB: u32 = 1u;\n\
         const RWG: u32 = 256u;\nconst PPT: u32 = 4u;\nconst RBP: u32 = 16u;\n\
         const PAR_UNIFORM: bool = {};\nconst NPV: u32 = {}u;\nconst NRUNS: u32 = 2u;\n{}{}{}",
        // one stand-in binds the parameters as a uniform, the other as storage (lib/params)
        !bootstrap,
        (2 * nf.layout.len).div_ceil(4),
        nf_header(&nf, &g),
        crate::gpu::preprocess::GEN_MARK,
        nf_functions(&nf, &g)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// build.rs validates the stages against lib/defaults/nf*_header.wgsl: they must be what
    /// this generator writes, or a WGSL error in generated code would pass the build.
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
                "{} is stale: run SDPF_STAND_INS_STALE=1 SDPF_BLESS=1 cargo test --lib \
                 stand_in_headers, then build without SDPF_STAND_INS_STALE",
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
            // slots increase with the parameter index (padding only inserts gaps)
            assert!(g.slot.windows(2).all(|w| w[0] < w[1]));
            for f in flows(&nf).into_iter().flatten() {
                for c in &f.layers {
                    let mm = &c.mlp;
                    for k in 0..mm.n_layers() {
                        let (ni, no) = (mm.dims[k], mm.dims[k + 1]);
                        for o in 0..no {
                            assert_eq!(g.slot[mm.w_off[k] + o * ni] % 4, 0);
                        }
                    }
                }
            }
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
