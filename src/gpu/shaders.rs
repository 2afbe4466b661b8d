//! The WGSL sources (embedded by build.rs, which also validated them with naga) and their
//! expansion with a generated model header.
use super::preprocess;

include!(concat!(env!("OUT_DIR"), "/shaders.rs"));

pub fn source(name: &str) -> Option<&'static str> {
    SOURCES.iter().find(|(n, _)| *n == name).map(|(_, s)| *s)
}

/// The expanded source of `shaders/<stage>.wgsl`. `header`'s constants replace the
/// "model_header" include, and "model" pulls in those, the header's generated functions
/// (preprocess::split_header) and `model_impl` (e.g. "lib/nf.wgsl"). `int64`: the
/// adapter has SHADER_INT64, so "lib/mulwide" (Philox's 32x32 -> 64 products) is one u64
/// multiply instead of four 16-bit ones.
pub fn expand(stage: &str, header: &str, model_impl: &str, int64: bool) -> Result<String, String> {
    let file = format!("{stage}.wgsl");
    let src = source(&file).ok_or_else(|| format!("no shader {file}"))?;
    let resolve = |inc: &str| -> Option<String> {
        match inc {
            "model_header" => Some(preprocess::split_header(header).0.to_string()),
            "model_gen" => Some(preprocess::split_header(header).1.to_string()),
            "model" => Some(format!(
                "#include \"model_header\"\n#include \"model_gen\"\n#include \"{model_impl}\"\n"
            )),
            "lib/pvec_fwd" | "lib/pvec_bwd" | "lib/pvec_rbwd" | "lib/pvec_rtail"
            | "lib/pvec_fused" => preprocess::particle_vectors(header, inc),
            "lib/params" => Some(preprocess::params_decl(header)),
            "lib/mulwide" => source(preprocess::mulwide_file(int64)).map(str::to_string),
            other => source(other).map(str::to_string),
        }
    };
    preprocess::expand(&file, src, &resolve)
}
