//! Writes the NF-DPF's coupling arithmetic as small stand-alone kernels, one per way a WGSL
//! kernel can read the weights, to measure what an adapter does with them (BENCHMARKS.md,
//! "What limits each path"):
//!
//!   cargo run --release --example mlp_ceiling -- /tmp/ceil
//!   cargo run --release --example kernel_time /tmp/ceil/*.wgsl
//!
//! Every kernel runs, per particle, ten coupling MLPs of the d = 10 model's shape (5 inputs,
//! 32 hidden units, 10 outputs: 16 weights per hidden unit, 960 flops per coupling, 9,600 per
//! particle, against the forward filter's 10,640 per particle-step), feeding each coupling's
//! outputs into the next one's inputs so nothing is optimised away. The hidden activation is
//! `0.5 a` (the `_tanh` variant adds the clamped tanh the flows use), so the kernels differ
//! only in where the weights come from. A header comment tells kernel_time the particles per
//! thread and the flops per particle, so it prints GFLOP/s.
use std::fmt::Write;

const COUPLINGS: usize = 10;
const HIDDEN: usize = 32;
const INPUTS: usize = 5;
const OUTPUTS: usize = 10;
/// Weights per hidden unit: 5 input weights, the bias, 10 output weights (the output biases
/// are constants here).
const PER_UNIT: usize = 16;

#[derive(Clone, Copy, PartialEq)]
enum Weights {
    /// `par(i)`, a scalar read of a `var<uniform>` array of vec4 (as src/gpu/nfgen.rs emits)
    Uniform,
    /// four vec4 reads of the uniform array per hidden unit
    UniformVec4,
    /// a `var<storage>` array of f32
    Storage,
    /// copied once per workgroup into `var<workgroup>` memory, read as vec4
    Workgroup,
    /// literals in the source: what the arithmetic costs without any weight reads (trained
    /// weights would need a compile per parameter update)
    Literal,
}

struct Variant {
    name: &'static str,
    weights: Weights,
    /// particles per thread (one per vector component)
    ppt: usize,
    /// the hidden loop written out with constant indices instead of a loop
    unrolled: bool,
    tanh: bool,
}

fn main() {
    let dir = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "mlp_ceiling".into());
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{dir}: {e}"));
    let v = |name, weights, ppt, unrolled, tanh| Variant {
        name,
        weights,
        ppt,
        unrolled,
        tanh,
    };
    let variants = [
        v("uniform_loop", Weights::Uniform, 1, false, false),
        v("uniform_loop_tanh", Weights::Uniform, 1, false, true),
        v("uniform_vec4_loop", Weights::UniformVec4, 1, false, false),
        v(
            "uniform_vec4_unrolled",
            Weights::UniformVec4,
            1,
            true,
            false,
        ),
        v(
            "uniform_loop_2_per_thread",
            Weights::Uniform,
            2,
            false,
            false,
        ),
        v(
            "uniform_loop_4_per_thread",
            Weights::Uniform,
            4,
            false,
            false,
        ),
        v(
            "uniform_loop_8_per_thread",
            Weights::Uniform,
            8,
            false,
            false,
        ),
        v(
            "uniform_loop_16_per_thread",
            Weights::Uniform,
            16,
            false,
            false,
        ),
        v(
            "uniform_loop_4_per_thread_tanh",
            Weights::Uniform,
            4,
            false,
            true,
        ),
        v("storage_loop", Weights::Storage, 1, false, false),
        v("workgroup_vec4_loop", Weights::Workgroup, 1, false, false),
        v("literal_unrolled", Weights::Literal, 1, true, false),
    ];
    for var in &variants {
        let path = format!("{dir}/{}.wgsl", var.name);
        std::fs::write(&path, kernel(var)).unwrap_or_else(|e| panic!("{path}: {e}"));
        println!("{path}");
    }
}

/// The weight with index `i` of coupling `c`'s unit `u` (`u` a WGSL expression when looped).
fn weight(var: &Variant, c: usize, u: &str, i: usize) -> String {
    let base = c * HIDDEN * PER_UNIT;
    match var.weights {
        Weights::Uniform | Weights::Storage => format!("par({base}u + {u} * 16u + {i}u)"),
        Weights::UniformVec4 | Weights::Workgroup => {
            format!("q{}.{}", i / 4, ["x", "y", "z", "w"][i % 4])
        }
        Weights::Literal => {
            let k: usize = u.parse().expect("literal weights are unrolled");
            format!(
                "{:.4}",
                0.01 + ((base + k * PER_UNIT + i) % 97) as f32 * 0.003
            )
        }
    }
}

fn kernel(var: &Variant) -> String {
    // a thread's particles as `ng` vectors of up to four (8 per thread: two vec4s)
    let width = var.ppt.min(4);
    let ng = var.ppt / width;
    let f = match width {
        1 => "f32".to_string(),
        n => format!("vec{n}<f32>"),
    };
    let mut s = String::new();
    let flops = COUPLINGS * HIDDEN * 2 * (INPUTS + OUTPUTS);
    let _ = writeln!(
        s,
        "// kernel_time: particles_per_thread={} flops_per_particle={flops}",
        var.ppt
    );
    s.push_str("struct P { a: array<vec4<u32>, 7> }\n@group(0) @binding(0) var<uniform> prm: P;\n");
    let nvec = COUPLINGS * HIDDEN * PER_UNIT / 4;
    match var.weights {
        Weights::Storage => s.push_str(
            "@group(0) @binding(1) var<storage, read_write> wbuf: array<f32>;\n\
             fn par(i: u32) -> f32 { return wbuf[i]; }\n",
        ),
        Weights::Literal => {}
        _ => {
            let _ = writeln!(
                s,
                "@group(0) @binding(1) var<uniform> wbuf: array<vec4<f32>, 4096>;\n\
                 fn par(i: u32) -> f32 {{ return wbuf[i >> 2u][i & 3u]; }}"
            );
        }
    }
    let xb = if var.weights == Weights::Literal {
        1
    } else {
        2
    };
    let _ = writeln!(
        s,
        "@group(0) @binding({xb}) var<storage, read_write> x: array<f32>;"
    );
    if var.weights == Weights::Workgroup {
        let _ = writeln!(s, "var<workgroup> wsh: array<vec4<f32>, {nvec}>;");
    }
    s.push_str(
        "@compute @workgroup_size(64)\nfn main(@builtin(global_invocation_id) id: vec3<u32>, \
         @builtin(local_invocation_index) li: u32) {\n    let g = id.x;\n",
    );
    if var.weights == Weights::Workgroup {
        let _ = writeln!(
            s,
            "    for (var k = li; k < {nvec}u; k += 64u) {{ wsh[k] = wbuf[k]; }}\n    workgroupBarrier();"
        );
    }
    // inputs: particle p of the thread reads x[(g * ppt + p) * 5 + i]
    for i in 0..INPUTS {
        for k in 0..ng {
            let comps: Vec<String> = (k * width..(k + 1) * width)
                .map(|p| format!("x[(g * {}u + {p}u) * 5u + {i}u]", var.ppt))
                .collect();
            let _ = writeln!(s, "    var i{i}_{k}: {f} = {f}({});", comps.join(", "));
        }
    }
    let act = |a: &str| {
        if var.tanh {
            format!("tanh(clamp({a}, {f}(-15.0), {f}(15.0)))")
        } else {
            format!("0.5 * {a}")
        }
    };
    for c in 0..COUPLINGS {
        s.push_str("    {\n");
        for o in 0..OUTPUTS {
            for k in 0..ng {
                let _ = writeln!(s, "        var o{o}_{k}: {f} = {f}(0.1);");
            }
        }
        let units: Vec<String> = if var.unrolled {
            (0..HIDDEN).map(|u| u.to_string()).collect()
        } else {
            vec!["u".to_string()]
        };
        if !var.unrolled {
            let _ = writeln!(s, "        for (var u = 0u; u < {HIDDEN}u; u++) {{");
        }
        for u in &units {
            s.push_str("        {\n");
            if matches!(var.weights, Weights::UniformVec4 | Weights::Workgroup) {
                let src = if var.weights == Weights::Workgroup {
                    "wsh"
                } else {
                    "wbuf"
                };
                let base = c * HIDDEN * PER_UNIT / 4;
                for q in 0..4 {
                    let _ = writeln!(
                        s,
                        "            let q{q} = {src}[{base}u + {u} * 4u + {q}u];"
                    );
                }
            }
            for k in 0..ng {
                let dot: Vec<String> = (0..INPUTS)
                    .map(|i| format!("{} * i{i}_{k}", weight(var, c, u, i)))
                    .collect();
                let _ = writeln!(
                    s,
                    "            let a{k} = {} + {};\n            let h{k} = {};",
                    weight(var, c, u, INPUTS),
                    dot.join(" + "),
                    act(&format!("a{k}"))
                );
                for o in 0..OUTPUTS {
                    let _ = writeln!(
                        s,
                        "            o{o}_{k} += {} * h{k};",
                        weight(var, c, u, INPUTS + 1 + o)
                    );
                }
            }
            s.push_str("        }\n");
        }
        if !var.unrolled {
            s.push_str("        }\n");
        }
        for i in 0..INPUTS {
            for k in 0..ng {
                let _ = writeln!(
                    s,
                    "        i{i}_{k} = i{i}_{k} * (1.0 + 0.01 * o{i}_{k}) + 0.01 * o{}_{k};",
                    i + INPUTS
                );
            }
        }
        s.push_str("    }\n");
    }
    let sum: Vec<String> = (0..INPUTS)
        .flat_map(|i| (0..ng).map(move |k| format!("i{i}_{k}")))
        .collect();
    let sum = sum.join(" + ");
    let _ = match width {
        1 => writeln!(s, "    x[g * 5u] = {sum};\n}}"),
        _ => writeln!(
            s,
            "    x[g * {}u * 5u] = dot({sum}, {f}(1.0));\n}}",
            var.ppt
        ),
    };
    s
}
