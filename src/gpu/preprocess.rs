//! The tiny WGSL preprocessor of the runtime (pipelines) and the stages' validation test:
//! a line `#include "name"` is replaced by the text the resolver returns for `name`, each name
//! at most once per expansion (so shared libraries can include each other freely).
//!
//! Lines between `#unroll k BOUND` and `#end` are repeated for k = 0 .. BOUND - 1 (BOUND an
//! integer or a `const NAME: u32 = <n>u;` of the expanded source), with `{k}`, `{k/n}`, `{k%n}`,
//! `{k*n}` and `{k+n}` replaced by the value. Software adapters (lavapipe) keep small private
//! arrays in registers only when every index is a constant, and run loops over them several
//! times slower than straight-line code, so the per-dimension loops are unrolled here.
use std::collections::{HashMap, HashSet};

/// Marks where a model header's generated functions start (src/gpu/nfgen.rs). "model_header"
/// (included by every stage) is the text before it: constants only, since the functions use
/// the model stages' `par` and `gadd`; "model_gen" (pulled in with "model") is the rest.
pub const GEN_MARK: &str = "// @model_gen: functions generated for the model (src/gpu/nfgen.rs)\n";

/// (constants, generated functions) of a model header.
pub fn split_header(header: &str) -> (&str, &str) {
    match header.find(GEN_MARK) {
        Some(i) => (&header[..i], &header[i + GEN_MARK.len()..]),
        None => (header, ""),
    }
}

/// The includes generated from a model header, shared by the runtime and the validation
/// test: "model_header" and "model_gen" (the header's two parts, `split_header`),
/// "model" (both, then `model_impl`), "lib/params", "lib/gacc_bwd" and the
/// "lib/pvec_*" accessors. `None` for
/// any other name (a file; "lib/mulwide" depends on the adapter).
pub fn header_include(inc: &str, header: &str, model_impl: &str) -> Option<String> {
    match inc {
        "model_header" => Some(split_header(header).0.to_string()),
        "model_gen" => Some(split_header(header).1.to_string()),
        "model" => Some(format!(
            "#include \"model_header\"\n#include \"model_gen\"\n#include \"{model_impl}\"\n"
        )),
        "lib/params" => Some(params_decl(header)),
        // the backward's gradient updates: summed over subgroups where the header says so
        "lib/gacc_bwd" => Some(
            if header.contains("const SG_GRADS: bool = true;") {
                "#include \"lib/gacc_sg.wgsl\"\n"
            } else {
                "#include \"lib/gacc_thread.wgsl\"\n"
            }
            .to_string(),
        ),
        "lib/pvec_fwd" | "lib/pvec_bwd" | "lib/pvec_rbwd" | "lib/pvec_rtail" | "lib/pvec_fused" => {
            particle_vectors(header, inc)
        }
        _ => None,
    }
}

/// Expand `#include "..."` lines recursively; `resolve` maps an include name to its text.
pub fn expand(
    name: &str,
    src: &str,
    resolve: &dyn Fn(&str) -> Option<String>,
) -> Result<String, String> {
    let mut seen = HashSet::new();
    let mut out = String::new();
    expand_into(name, src, resolve, &mut seen, &mut out, 0)?;
    Ok(drop_unused_consts(&unroll(name, &out)?))
}

/// The source without its top-level one-line `const` declarations that nothing else names
/// (repeated, for constants only other unused constants name). Every stage includes the whole
/// model header, so without this a stage's text, and with it the driver's shader-cache key,
/// would change with constants the stage never reads (RWG and RBP follow N on software
/// adapters), and the same kernel would be compiled again for each.
pub fn drop_unused_consts(src: &str) -> String {
    let is_ident = |c: char| c.is_ascii_alphanumeric() || c == '_';
    let decl = |line: &str| -> Option<String> {
        let rest = line.strip_prefix("const ")?;
        if !line.trim_end().ends_with(';') {
            return None;
        }
        let name: String = rest.chars().take_while(|&c| is_ident(c)).collect();
        (!name.is_empty()).then_some(name)
    };
    let mut lines: Vec<&str> = src.lines().collect();
    loop {
        let mut uses: HashMap<&str, usize> = HashMap::new();
        for line in &lines {
            for w in line.split(|c: char| !is_ident(c)).filter(|w| !w.is_empty()) {
                *uses.entry(w).or_default() += 1;
            }
        }
        let before = lines.len();
        lines.retain(|l| decl(l).is_none_or(|n| uses.get(n.as_str()).copied().unwrap_or(0) > 1));
        if lines.len() == before {
            break;
        }
    }
    let mut out = lines.join("\n");
    if src.ends_with('\n') {
        out.push('\n');
    }
    out
}

/// The `const NAME: u32 = <n>u;` declarations of a source.
fn u32_consts(src: &str) -> HashMap<String, u64> {
    let mut m = HashMap::new();
    for line in src.lines() {
        let Some(rest) = line.trim().strip_prefix("const ") else {
            continue;
        };
        let Some((name, val)) = rest.split_once(": u32 =") else {
            continue;
        };
        let v = val.trim().trim_end_matches(';').trim_end_matches('u');
        if let Ok(v) = v.parse::<u64>() {
            m.insert(name.trim().to_string(), v);
        }
    }
    m
}

/// Expand the `#unroll` blocks (nested blocks allowed).
fn unroll(name: &str, src: &str) -> Result<String, String> {
    let consts = u32_consts(src);
    let lines: Vec<&str> = src.lines().collect();
    let mut out = String::new();
    let mut i = 0;
    while i < lines.len() {
        i = unroll_line(name, &lines, i, &consts, &[], &mut out)?;
    }
    Ok(out)
}

/// Emit line `i` (or the whole block it opens) with the enclosing loop variables substituted;
/// returns the index of the next line.
fn unroll_line(
    name: &str,
    lines: &[&str],
    i: usize,
    consts: &HashMap<String, u64>,
    vars: &[(String, u64)],
    out: &mut String,
) -> Result<usize, String> {
    let t = lines[i].trim();
    if let Some(rest) = t.strip_prefix("#unroll") {
        let mut it = rest.split_whitespace();
        let (Some(var), Some(bound), None) = (it.next(), it.next(), it.next()) else {
            return Err(format!("{name}: malformed unroll: {t}"));
        };
        let n = match bound.parse::<u64>() {
            Ok(n) => n,
            Err(_) => *consts
                .get(bound)
                .ok_or_else(|| format!("{name}: unroll bound {bound} is not a u32 constant"))?,
        };
        // find the matching #end
        let mut depth = 0;
        let mut end = None;
        for (j, l) in lines.iter().enumerate().skip(i + 1) {
            let l = l.trim();
            if l.starts_with("#unroll") {
                depth += 1;
            } else if l == "#end" {
                if depth == 0 {
                    end = Some(j);
                    break;
                }
                depth -= 1;
            }
        }
        let end = end.ok_or_else(|| format!("{name}: #unroll {var} without #end"))?;
        for v in 0..n {
            let mut vs = vars.to_vec();
            vs.push((var.to_string(), v));
            let mut j = i + 1;
            while j < end {
                j = unroll_line(name, lines, j, consts, &vs, out)?;
            }
        }
        return Ok(end + 1);
    }
    if t == "#end" {
        return Err(format!("{name}: #end without #unroll"));
    }
    out.push_str(&substitute(name, lines[i], vars)?);
    out.push('\n');
    Ok(i + 1)
}

/// Replace `{k}`, `{k/n}`, `{k%n}`, `{k*n}`, `{k+n}` for the loop variables in scope (other
/// braces, WGSL's own, are left alone).
fn substitute(name: &str, line: &str, vars: &[(String, u64)]) -> Result<String, String> {
    if vars.is_empty() {
        return Ok(line.to_string());
    }
    let mut out = String::new();
    let mut rest = line;
    while let Some(p) = rest.find('{') {
        out.push_str(&rest[..p]);
        let after = &rest[p + 1..];
        let close = after.find('}');
        let inner = close.map(|c| &after[..c]);
        let val = inner.and_then(|e| {
            let (v, op, n) = match e.find(['/', '%', '*', '+']) {
                Some(k) => (
                    &e[..k],
                    Some(e.as_bytes()[k]),
                    e[k + 1..].trim().parse::<u64>().ok(),
                ),
                None => (e, None, Some(0)),
            };
            let x = vars.iter().rev().find(|(n, _)| n == v.trim())?.1;
            let n = n?;
            Some(match op {
                None => x,
                Some(b'/') if n > 0 => x / n,
                Some(b'%') if n > 0 => x % n,
                Some(b'*') => x * n,
                Some(b'+') => x + n,
                _ => return None,
            })
        });
        match (val, close) {
            (Some(v), Some(c)) => {
                out.push_str(&v.to_string());
                rest = &after[c + 1..];
            }
            _ => {
                if inner.is_some_and(|e| vars.iter().any(|(n, _)| e.trim() == n)) {
                    return Err(format!("{name}: bad placeholder in: {line}"));
                }
                out.push('{');
                rest = after;
            }
        }
    }
    out.push_str(rest);
    Ok(out)
}

fn expand_into(
    name: &str,
    src: &str,
    resolve: &dyn Fn(&str) -> Option<String>,
    seen: &mut HashSet<String>,
    out: &mut String,
    depth: usize,
) -> Result<(), String> {
    if depth > 16 {
        return Err(format!("{name}: includes nested deeper than 16"));
    }
    for (ln, line) in src.lines().enumerate() {
        let t = line.trim();
        if let Some(rest) = t.strip_prefix("#include") {
            let inc = rest.trim().trim_matches('"');
            if inc.is_empty() || !rest.trim().starts_with('"') {
                return Err(format!("{name}:{}: malformed include: {t}", ln + 1));
            }
            if !seen.insert(inc.to_string()) {
                continue;
            }
            let text = resolve(inc)
                .ok_or_else(|| format!("{name}:{}: include \"{inc}\" not found", ln + 1))?;
            expand_into(inc, &text, resolve, seen, out, depth + 1)?;
        } else {
            out.push_str(line);
            out.push('\n');
        }
    }
    Ok(())
}

/// The file behind Philox's "lib/mulwide" include: one u64 multiply where the device has
/// SHADER_INT64, 16-bit halves elsewhere.
pub fn mulwide_file(int64: bool) -> &'static str {
    if int64 {
        "lib/mulwide64.wgsl"
    } else {
        "lib/mulwide16.wgsl"
    }
}

/// The "lib/params" include: binding 1, the parameters of every run (run r's from r * NP,
/// PBASE set by the stage), and `par(i)`, parameter i of the current run. Where the header
/// says `const PAR_UNIFORM: bool = true;` they are a uniform array of NPV vec4s: llvmpipe loads
/// a uniform at a constant offset once for all lanes, where a storage load is a loop over the
/// lanes (and the generated flows read thousands of parameters at constant offsets); with one
/// run (`ONE_RUN`) the offset is that constant. Otherwise a storage array.
pub fn params_decl(header: &str) -> String {
    let mut s =
        String::from("// Start of the current run's parameters.\nvar<private> PBASE: u32;\n");
    if header.contains("const PAR_UNIFORM: bool = true;") {
        s.push_str(
            "@group(0) @binding(1) var<uniform> pbuf: array<vec4<f32>, NPV>;\n\
             fn par(i: u32) -> f32 {\n    if ONE_RUN {\n        return pbuf[i >> 2u][i & 3u];\n    }\n\
             \x20   let k = PBASE + i;\n    return pbuf[k >> 2u][k & 3u];\n}\n",
        );
    } else {
        s.push_str(
            "@group(0) @binding(1) var<storage, read_write> pbuf: array<f32>;\n\
             fn par(i: u32) -> f32 {\n    return pbuf[PBASE + i];\n}\n",
        );
    }
    s
}

/// The particle-vector accessors, generated for the header's D: the "lib/pvec_fwd" include
/// (propose_weigh: loads of `x_prev`, stores of `x`), "lib/pvec_bwd" (the propose_weigh_bwd
/// stages, lib/propose_bwd.wgsl: loads of `x_prev`, `x`, `dx` and `gpar`, stores of `gpar` and
/// `dx`), "lib/pvec_rbwd" (resample_bwd: loads of
/// `gpar`, stores of `dx_prev`), "lib/pvec_rtail" (resample_bwd_tail: stores of `dx_prev`) and
/// "lib/pvec_fused" (propose_resample_bwd: loads of `x_prev`, `x` and `dx`, stores of
/// `dx_prev`; every kernel that includes one declares exactly its bindings). With D even those
/// bindings are arrays of vec2 (PX) and a particle's D floats move as D / 2 vec2 accesses. On
/// llvmpipe every storage access is a loop over the SIMD lanes, and this took the known model's
/// propose_weigh_bwd from 601 to 444 ms (N = 1e4, B = 32, T = 20, median of 6; BENCHMARKS.md).
/// With D odd a particle's start is not 8-byte aligned, so the accessors stay scalar. `None`
/// (reported as an include not found) for another name or a header without D.
pub fn particle_vectors(header: &str, which: &str) -> Option<String> {
    // the propose kernels hold particles as the model's V; the resample kernels' sums are D
    // floats (resample_bwd and its tail include no model)
    let (loads, stores, load_ty, store_ty): (&[&str], &[&str], &str, &str) = match which {
        "lib/pvec_fwd" => (&["x_prev"], &["x"], "V", "V"),
        "lib/pvec_bwd" => (&["x_prev", "x", "dx", "gpar"], &["gpar", "dx"], "V", "V"),
        "lib/pvec_rbwd" => (&["gpar"], &["dx_prev"], "array<f32, D>", "array<f32, D>"),
        "lib/pvec_rtail" => (&[], &["dx_prev"], "", "array<f32, D>"),
        "lib/pvec_fused" => (&["x_prev", "x", "dx"], &["dx_prev"], "V", "array<f32, D>"),
        _ => return None,
    };
    let d: usize = header
        .lines()
        .find_map(|l| l.strip_prefix("const D: u32 = "))
        .and_then(|r| r.trim_end_matches(';').trim_end_matches('u').parse().ok())?;
    let w = if d.is_multiple_of(2) { 2 } else { 1 };
    let h = d / w;
    let mut s = format!(
        "// generated for D = {d} (gpu/preprocess.rs, particle_vectors)\nalias PX = {};\n",
        if w == 2 { "vec2<f32>" } else { "f32" }
    );
    for name in loads {
        s.push_str(&format!(
            "fn px_load_{name}(g: u32) -> {load_ty} {{\n    var v: {load_ty};\n"
        ));
        for j in 0..h {
            if w == 2 {
                s.push_str(&format!(
                    "    let a{j} = {name}[g * {h}u + {j}u];\n    v[{}] = a{j}.x;\n    v[{}] = a{j}.y;\n",
                    2 * j,
                    2 * j + 1
                ));
            } else {
                s.push_str(&format!("    v[{j}] = {name}[g * {h}u + {j}u];\n"));
            }
        }
        s.push_str("    return v;\n}\n");
    }
    for name in stores {
        s.push_str(&format!("fn px_store_{name}(g: u32, v: {store_ty}) {{\n"));
        for j in 0..h {
            if w == 2 {
                s.push_str(&format!(
                    "    {name}[g * {h}u + {j}u] = vec2<f32>(v[{}], v[{}]);\n",
                    2 * j,
                    2 * j + 1
                ));
            } else {
                s.push_str(&format!("    {name}[g * {h}u + {j}u] = v[{j}];\n"));
            }
        }
        s.push_str("}\n");
    }
    Some(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unused_consts_are_dropped_and_used_ones_kept() {
        let src = "const A: u32 = 4u;\nconst B: u32 = A * 2u;\nconst C: u32 = 1u;\n\
                   const D: u32 = 3u;\nfn f() -> u32 {\n    return C + D_X;\n}\n";
        // B is unused, and with it A; C is used; D only appears inside another name
        assert_eq!(
            drop_unused_consts(src),
            "const C: u32 = 1u;\nfn f() -> u32 {\n    return C + D_X;\n}\n"
        );
        // an indented const (inside a function) and a multi-line one are left alone
        let keep = "fn g() {\n    const K: u32 = 1u;\n}\nconst M = array<u32, 2>(\n    1u, 2u);\n";
        assert_eq!(drop_unused_consts(keep), keep);
    }

    fn run(src: &str) -> Result<String, String> {
        expand("t", src, &|_| None)
    }

    #[test]
    fn unroll_repeats_with_substitution_and_nesting() {
        let src =
            "const D: u32 = 3u;\n#unroll k D\nx[{k}] = z{k/2}[{k%2}] + {k*4} + {k+1};\n#end\n";
        assert_eq!(
            run(src).unwrap(),
            // (D, named only by the unrolled block, goes with it)
            "x[0] = z0[0] + 0 + 1;\nx[1] = z0[1] + 4 + 2;\nx[2] = z1[0] + 8 + 3;\n"
        );
        let nested = "#unroll i 2\n#unroll j 2\na{i}{j} {\n#end\n#end\n";
        assert_eq!(run(nested).unwrap(), "a00 {\na01 {\na10 {\na11 {\n");
        // WGSL braces and unknown names are left alone
        assert_eq!(
            run("#unroll k 1\nfn f() { {q} }\n#end\n").unwrap(),
            "fn f() { {q} }\n"
        );
    }

    #[test]
    fn unroll_errors_name_the_problem() {
        assert!(run("#unroll k NOPE\n#end\n").unwrap_err().contains("NOPE"));
        assert!(run("#unroll k 2\nx\n")
            .unwrap_err()
            .contains("without #end"));
        assert!(run("#end\n").unwrap_err().contains("without #unroll"));
        assert!(run("#unroll k\n#end\n").unwrap_err().contains("malformed"));
    }
}
