//! The WGSL header of a setup: the model's constants and generated code (`model_header`; the
//! known model's matrices as straight-line functions, `known_matrix_fns`; the NF-DPF's from
//! nfgen), the constants of the setup's shape (`shape_header`), and the GPU's gradient layout
//! (`grad_layout`). The header goes in front of every stage's WGSL (preprocess).
use super::nfgen::GradLayout;
use crate::model::{Model, Proposal};
use crate::real::HALF_LOG_2PI;
use std::collections::HashMap;

/// The GPU's gradient slots for `model`'s parameters (nfgen::GradLayout; models without
/// flows keep the parameters' own order).
pub fn grad_layout(model: &Model) -> GradLayout {
    match model {
        Model::Nf(nf) => super::nfgen::grad_layout(nf),
        _ => GradLayout {
            slot: (0..model.n_params()).collect(),
            len: model.n_params(),
        },
    }
}

/// The NF-DPF's model implementation (the "model" include after the generated header).
pub(super) const NF_IMPL: &str = "lib/nf.wgsl";

/// The generated model header (WGSL constants), the model implementation file, the f32
/// contents of the parameter/constant buffer, and the generated functions that go after
/// preprocess::GEN_MARK (nfgen; none for the known model, whose matrix helpers read no
/// parameters and so sit in the header itself).
/// `grad` is the model's gradient layout (`grad_layout`), which the NF header and backward
/// address.
pub(super) fn model_header(
    model: &Model,
    params: &[f64],
    grad: &GradLayout,
) -> (String, &'static str, Vec<f32>, String) {
    let (d, m) = (model.d(), model.m());
    let mut h = format!(
        "const D: u32 = {d}u;\nconst M: u32 = {m}u;\nconst MAXV: u32 = {}u;\nconst DB: u32 = {}u;\n",
        d.max(m),
        d.div_ceil(4)
    );
    match model {
        Model::Known(k) => {
            h.push_str("const NP: u32 = 0u;\nconst HAS_PARAMS: bool = false;\n");
            h.push_str("alias V = array<f32, MAXV>;\n");
            h.push_str(&format!(
                "const KNOWN_OPTIMAL: bool = {};\n",
                k.proposal == Proposal::Optimal
            ));
            let der: HashMap<&str, Vec<f64>> = k.derived().into_iter().collect();
            // everything the kernels need is folded into the WGSL (no parameter buffer): the
            // scalars as constants, the matrices as straight-line functions below; a storage
            // load costs a per-lane loop on software adapters
            for (name, v) in [
                ("RLD", der["r_logdet"][0]),
                ("QLD", der["q_logdet"][0]),
                ("SLD", der["s_logdet"][0]),
                ("DCONST", d as f64 * HALF_LOG_2PI),
                ("MCONST", m as f64 * HALF_LOG_2PI),
            ] {
                h.push_str(&format!("const KC_{name}: f32 = {:e}f;\n", v as f32));
            }
            for (name, mat, rows, cols) in [
                ("a", &k.a, d, d),
                ("lq", &der["lq"], d, d),
                ("b", &k.b, m, d),
                ("rprec", &der["r_prec"], m, m),
                ("qprec", &der["q_prec"], d, d),
                ("optl", &der["opt_l"], d, d),
                ("optk", &der["opt_k"], d, m),
                ("optm", &der["opt_m"], d, d),
                ("h", &der["h"], m, d),
                ("sprec", &der["s_prec"], m, m),
            ] {
                h.push_str(&known_matrix_fns(name, mat, rows, cols));
            }
            (h, "lib/known.wgsl", Vec::new(), String::new())
        }
        Model::Custom(_) => unreachable!("GpuBackend::setup refuses custom models"),
        Model::Nf(nf) => {
            h.push_str(&super::nfgen::nf_header(nf, grad));
            (
                h,
                NF_IMPL,
                params.iter().map(|&v| v as f32).collect(),
                super::nfgen::nf_functions(nf, grad),
            )
        }
    }
}

/// WGSL for one known-model matrix as straight-line code: kn_NAME(v) = M v, kn_NAME_b(v, bias)
/// = bias + M v (the CPU's summation order), kn_NAME_t(v) = M^T v and, when square,
/// kn_NAME_quad(e) = e^T M e. Entries are f32 literals; exact zeros are left out.
fn known_matrix_fns(name: &str, mat: &[f64], rows: usize, cols: usize) -> String {
    let lit = |x: f64| format!("{:e}f", x as f32);
    let nz = |r: usize, c: usize| (mat[r * cols + c] as f32 != 0.0).then(|| lit(mat[r * cols + c]));
    let mut s = String::new();
    let body = |bias: bool| -> String {
        let mut b = String::from("    var o: V;\n");
        for r in 0..rows {
            let mut terms: Vec<String> = if bias {
                vec![format!("bias[{r}]")]
            } else {
                vec![]
            };
            terms.extend((0..cols).filter_map(|c| nz(r, c).map(|a| format!("{a} * v[{c}]"))));
            if terms.is_empty() {
                terms.push("0.0".into());
            }
            b.push_str(&format!("    o[{r}] = {};\n", terms.join(" + ")));
        }
        b + "    return o;\n"
    };
    s.push_str(&format!("fn kn_{name}(v: V) -> V {{\n{}}}\n", body(false)));
    s.push_str(&format!(
        "fn kn_{name}_b(v: V, bias: V) -> V {{\n{}}}\n",
        body(true)
    ));
    let mut t = String::from("    var o: V;\n");
    for c in 0..cols {
        let terms: Vec<String> = (0..rows)
            .filter_map(|r| nz(r, c).map(|a| format!("{a} * v[{r}]")))
            .collect();
        let e = if terms.is_empty() {
            "0.0".to_string()
        } else {
            terms.join(" + ")
        };
        t.push_str(&format!("    o[{c}] = {e};\n"));
    }
    s.push_str(&format!(
        "fn kn_{name}_t(v: V) -> V {{\n{t}    return o;\n}}\n"
    ));
    if rows == cols {
        let terms: Vec<String> = (0..rows)
            .flat_map(|i| (0..cols).map(move |j| (i, j)))
            .filter_map(|(i, j)| nz(i, j).map(|a| format!("e[{i}] * {a} * e[{j}]")))
            .collect();
        let e = if terms.is_empty() {
            "0.0".to_string()
        } else {
            terms.join(" + ")
        };
        s.push_str(&format!(
            "fn kn_{name}_quad(e: V) -> f32 {{\n    return {e};\n}}\n"
        ));
    }
    s
}

/// The constants of a setup's shape that follow the model header in the WGSL.
pub(super) struct ShapeConsts {
    /// Threads per workgroup of the per-trajectory stages (`plan::trajectory_workgroup`).
    pub rwg: u32,
    /// Particles per propose_weigh thread (`plan::propose_ppt`).
    pub ppt: usize,
    /// Children per resample_bwd block (`plan::resample_bwd_block`).
    pub rbp: usize,
    /// Whether the parameters are bound as a uniform (lib/params) rather than storage.
    pub par_uniform: bool,
    /// The parameter buffer's length in vec4s (at least 1).
    pub npv: usize,
    /// Runs side by side.
    /// One run (`const ONE_RUN: bool`): its parameters' offsets are constants (lib/params).
    pub one_run: bool,
    /// The backward's gradient updates summed over subgroups (lib/gacc_sg.wgsl).
    pub sg_grads: bool,
}

/// The whole header of a setup: the model header (`model_header`'s string), the shape's
/// constants, then, after preprocess::GEN_MARK, the generated functions `gen` (if any).
pub(super) fn shape_header(model: String, gen: &str, c: &ShapeConsts) -> String {
    let mut header = model;
    header.push_str(&format!("const RWG: u32 = {}u;\n", c.rwg));
    header.push_str(&format!(
        "const PPT: u32 = {}u;\nconst RBP: u32 = {}u;\n",
        c.ppt, c.rbp
    ));
    header.push_str(&format!(
        "const PAR_UNIFORM: bool = {};\nconst NPV: u32 = {}u;\nconst ONE_RUN: bool = {};\n\
         const SG_GRADS: bool = {};\n",
        c.par_uniform, c.npv, c.one_run, c.sg_grads
    ));
    if !gen.is_empty() {
        header.push_str(super::preprocess::GEN_MARK);
        header.push_str(gen);
    }
    header
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shape_header_appends_the_shape_constants_then_the_generated_code() {
        let c = ShapeConsts {
            rwg: 8,
            ppt: 4,
            rbp: 128,
            par_uniform: false,
            npv: 1,
            one_run: false,
            sg_grads: false,
        };
        let want = "H\nconst RWG: u32 = 8u;\nconst PPT: u32 = 4u;\nconst RBP: u32 = 128u;\n\
                    const PAR_UNIFORM: bool = false;\nconst NPV: u32 = 1u;\nconst ONE_RUN: bool = false;\n\
                    const SG_GRADS: bool = false;\n";
        assert_eq!(shape_header("H\n".into(), "", &c), want);
        let gen = shape_header("H\n".into(), "fn g() {}\n", &c);
        assert_eq!(
            gen,
            format!("{want}{}fn g() {{}}\n", crate::gpu::preprocess::GEN_MARK)
        );
    }
}
