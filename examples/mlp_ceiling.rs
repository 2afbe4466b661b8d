//! Writes the NF-DPF's coupling arithmetic as small stand-alone kernels, one per way a WGSL
//! kernel can read the weights and sum their gradients, to measure what an adapter does with
//! them (BENCHMARKS.md, "What limits lavapipe on the NF-DPF"):
//!
//!   cargo run --release --example mlp_ceiling -- /tmp/ceil
//!   N=10000 CHUNK=1250 cargo run --release --example kernel_time /tmp/ceil/*.wgsl
//!
//! Every kernel runs, per particle, ten coupling MLPs of the d = 10 model's shape (5 inputs,
//! 32 hidden units, 10 outputs: 16 weights per hidden unit), feeding each coupling's outputs
//! into the next one's inputs so nothing is optimised away. Forward kernels do the products
//! (960 flops per coupling, 9,600 per particle, against the forward filter's 10,640 per
//! particle-step). The `fb_` kernels add each coupling's backward: the forward recomputed, the
//! hidden and input adjoints, and the 16 weight-gradient terms per unit summed over the
//! thread's particles and added into a gradient slice (3,200 flops per coupling, 32,000 per
//! particle, against the filter's 41,280 per particle-step forward+backward). The hidden
//! activation is `0.5 a` (the `_tanh` variants add the clamped tanh the flows use), so the
//! kernels differ only in where the weights come from and how their gradients are summed. A
//! header comment tells kernel_time the particles per thread and the flops per particle, so it
//! prints GFLOP/s. The `shuffle` kernels assume 8-lane subgroups (llvmpipe on AVX2).
use std::fmt::Write;

const COUPLINGS: usize = 10;
const HIDDEN: usize = 32;
const INPUTS: usize = 5;
const OUTPUTS: usize = 10;
/// Weights per hidden unit: 5 input weights, the bias, 10 output weights (the output biases
/// are constants here).
const PER_UNIT: usize = 16;
/// Gradient slots per slice (the weights of the ten couplings).
const NPG: usize = COUPLINGS * HIDDEN * PER_UNIT;
/// Gradient slices of the `fb_` kernels (kernel_time allocates ceil(B N / CHUNK) of NPG:
/// CHUNK = 1250 at N = 1e4, B = 32 gives 256).
const SLICES: usize = 256;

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
    /// each lane reads a different weight of the unit (two reads for 16 weights on 8 lanes)
    /// and `subgroupShuffle` with a constant lane hands every lane each weight
    Shuffle,
    /// literals in the source: what the arithmetic costs without any weight reads (trained
    /// weights would need a compile per parameter update)
    Literal,
}

/// How a backward kernel sums its weight gradients.
#[derive(Clone, Copy, PartialEq)]
enum Grads {
    /// forward only
    None,
    /// over the thread's particles, then one update per weight and thread into its slice
    Thread,
    /// over the thread's particles, then `subgroupAdd`, one update per weight and subgroup
    Subgroup,
}

struct Variant {
    weights: Weights,
    /// particles per thread (one per vector component)
    ppt: usize,
    /// the hidden loop written out with constant indices instead of a loop
    unrolled: bool,
    tanh: bool,
    grads: Grads,
}

impl Variant {
    /// The kernel's file name, e.g. `uniform_loop_8pt_tanh`, `fb_shuffle_8pt_subgroup`.
    fn name(&self) -> String {
        let weights = match self.weights {
            Weights::Uniform => "uniform",
            Weights::UniformVec4 => "uniform_vec4",
            Weights::Storage => "storage",
            Weights::Workgroup => "workgroup_vec4",
            Weights::Shuffle => "shuffle",
            Weights::Literal => "literal",
        };
        let mut n = match self.grads {
            Grads::None if self.unrolled => format!("{weights}_unrolled"),
            Grads::None => format!("{weights}_loop"),
            _ => format!("fb_{weights}"),
        };
        if self.ppt > 1 {
            n += &format!("_{}pt", self.ppt);
        }
        if self.tanh {
            n += "_tanh";
        }
        match self.grads {
            Grads::Thread => n += "_thread",
            Grads::Subgroup => n += "_subgroup",
            Grads::None => {}
        }
        n
    }
}

fn main() {
    let dir = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "mlp_ceiling".into());
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{dir}: {e}"));
    let v = |weights, ppt, unrolled, tanh, grads| Variant {
        weights,
        ppt,
        unrolled,
        tanh,
        grads,
    };
    use Grads as G;
    use Weights as W;
    let variants = [
        v(W::Uniform, 1, false, false, G::None),
        v(W::Uniform, 1, false, true, G::None),
        v(W::UniformVec4, 1, false, false, G::None),
        v(W::UniformVec4, 1, true, false, G::None),
        v(W::Uniform, 2, false, false, G::None),
        v(W::Uniform, 4, false, false, G::None),
        v(W::Uniform, 8, false, false, G::None),
        v(W::Uniform, 16, false, false, G::None),
        v(W::Storage, 1, false, false, G::None),
        v(W::Workgroup, 1, false, false, G::None),
        v(W::Shuffle, 1, false, false, G::None),
        v(W::Shuffle, 4, false, false, G::None),
        v(W::Shuffle, 8, false, false, G::None),
        v(W::Shuffle, 8, false, true, G::None),
        v(W::Literal, 1, true, false, G::None),
        v(W::Uniform, 1, false, false, G::Thread),
        v(W::Uniform, 8, false, false, G::Thread),
        v(W::Shuffle, 8, false, false, G::Thread),
        v(W::Shuffle, 8, false, false, G::Subgroup),
    ];
    for var in &variants {
        let path = format!("{dir}/{}.wgsl", var.name());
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
        Weights::Shuffle => format!("w{i}"),
        Weights::Literal => {
            let k: usize = u.parse().expect("literal weights are unrolled");
            format!(
                "{:.4}",
                0.01 + ((base + k * PER_UNIT + i) % 97) as f32 * 0.003
            )
        }
    }
}

/// The reads that start a hidden unit's body (vec4 loads, or the lane reads and shuffles).
fn unit_reads(s: &mut String, var: &Variant, c: usize, u: &str) {
    match var.weights {
        Weights::UniformVec4 | Weights::Workgroup => {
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
        Weights::Shuffle => {
            let base = c * HIDDEN * PER_UNIT;
            let _ = writeln!(
                s,
                "            let wa = par({base}u + {u} * 16u + sl);\n            \
                 let wb = par({base}u + {u} * 16u + 8u + sl);"
            );
            for j in 0..PER_UNIT {
                let (src, lane) = if j < 8 { ("wa", j) } else { ("wb", j - 8) };
                let _ = writeln!(s, "            let w{j} = subgroupShuffle({src}, {lane}u);");
            }
        }
        _ => {}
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
    let backward = var.grads != Grads::None;
    let mut s = String::new();
    let per_coupling = if backward {
        // the forward's products, then the recomputed pre-activation, the hidden and input
        // adjoints and the weight-gradient terms
        HIDDEN * 2 * (4 * INPUTS + 3 * OUTPUTS)
    } else {
        HIDDEN * 2 * (INPUTS + OUTPUTS)
    };
    let _ = writeln!(
        s,
        "// kernel_time: particles_per_thread={} flops_per_particle={}",
        var.ppt,
        COUPLINGS * per_coupling
    );
    s.push_str("struct P { a: array<vec4<u32>, 7> }\n@group(0) @binding(0) var<uniform> prm: P;\n");
    if backward {
        // kernel_time sizes `gacc` from this
        let _ = writeln!(s, "const NPG: u32 = {NPG}u;");
    }
    let nvec = NPG / 4;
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
    if backward {
        let _ = writeln!(
            s,
            "@group(0) @binding({}) var<storage, read_write> gacc: array<f32>;",
            xb + 1
        );
    }
    if var.weights == Weights::Workgroup {
        let _ = writeln!(s, "var<workgroup> wsh: array<vec4<f32>, {nvec}>;");
    }
    s.push_str(
        "@compute @workgroup_size(64)\nfn main(@builtin(global_invocation_id) id: vec3<u32>, \
         @builtin(local_invocation_index) li: u32, @builtin(workgroup_id) wid: vec3<u32>",
    );
    if var.weights == Weights::Shuffle || var.grads == Grads::Subgroup {
        s.push_str(", @builtin(subgroup_invocation_id) sl: u32, @builtin(subgroup_id) sgid: u32");
    }
    s.push_str(") {\n    let g = id.x;\n");
    match var.grads {
        Grads::Thread => {
            let _ = writeln!(s, "    let slice = (g % {SLICES}u) * {NPG}u;");
        }
        Grads::Subgroup => {
            let _ = writeln!(
                s,
                "    let slice = ((wid.x * 8u + sgid) % {SLICES}u) * {NPG}u;"
            );
        }
        Grads::None => {}
    }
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
    let units: Vec<String> = if var.unrolled {
        (0..HIDDEN).map(|u| u.to_string()).collect()
    } else {
        vec!["u".to_string()]
    };
    // the hidden activations h{k} of unit u (the forward, and the backward's recomputation)
    let hidden = |s: &mut String, c: usize, u: &str| {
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
        }
    };
    for c in 0..COUPLINGS {
        s.push_str("    {\n");
        for o in 0..OUTPUTS {
            for k in 0..ng {
                let _ = writeln!(s, "        var o{o}_{k}: {f} = {f}(0.1);");
            }
        }
        if !var.unrolled {
            let _ = writeln!(s, "        for (var u = 0u; u < {HIDDEN}u; u++) {{");
        }
        for u in &units {
            s.push_str("        {\n");
            unit_reads(&mut s, var, c, u);
            hidden(&mut s, c, u);
            for k in 0..ng {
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
        // the backward, with the outputs standing in for their adjoints
        if backward {
            for i in 0..INPUTS {
                for k in 0..ng {
                    let _ = writeln!(s, "        var gi{i}_{k}: {f} = {f}(0.0);");
                }
            }
            let _ = writeln!(s, "        for (var u = 0u; u < {HIDDEN}u; u++) {{");
            unit_reads(&mut s, var, c, "u");
            hidden(&mut s, c, "u");
            for k in 0..ng {
                let gout: Vec<String> = (0..OUTPUTS)
                    .map(|o| format!("o{o}_{k} * {}", weight(var, c, "u", INPUTS + 1 + o)))
                    .collect();
                let _ = writeln!(s, "            let gp{k} = 0.5 * ({});", gout.join(" + "));
                for i in 0..INPUTS {
                    let _ = writeln!(
                        s,
                        "            gi{i}_{k} += gp{k} * {};",
                        weight(var, c, "u", i)
                    );
                }
            }
            // the unit's 16 weight-gradient terms summed over the thread's particles
            let base = c * HIDDEN * PER_UNIT;
            let writer = var.grads == Grads::Subgroup;
            if writer {
                s.push_str("            var gs: array<f32, 16>;\n");
            }
            for j in 0..PER_UNIT {
                let term = |k: usize| match j {
                    j if j < INPUTS => format!("gp{k} * i{j}_{k}"),
                    j if j == INPUTS => format!("gp{k}"),
                    j => format!("h{k} * o{}_{k}", j - INPUTS - 1),
                };
                let sum: Vec<String> = (0..ng).map(term).collect();
                let mut e = format!("({})", sum.join(" + "));
                if width > 1 {
                    e = format!("dot({e}, {f}(1.0))");
                }
                if writer {
                    let _ = writeln!(s, "            gs[{j}] = subgroupAdd({e});");
                } else {
                    let _ = writeln!(
                        s,
                        "            gacc[slice + {base}u + u * 16u + {j}u] += {e};"
                    );
                }
            }
            if writer {
                let _ = writeln!(
                    s,
                    "            if sl == 0u {{\n                \
                     for (var j = 0u; j < 16u; j++) {{ gacc[slice + {base}u + u * 16u + j] += gs[j]; }}\n            \
                     }}"
                );
            }
            s.push_str("        }\n");
        }
        for i in 0..INPUTS {
            for k in 0..ng {
                let feed = if backward {
                    format!("gi{i}_{k}")
                } else {
                    format!("o{}_{k}", i + INPUTS)
                };
                let _ = writeln!(
                    s,
                    "        i{i}_{k} = i{i}_{k} * (1.0 + 0.01 * o{i}_{k}) + 0.01 * {feed};"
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
