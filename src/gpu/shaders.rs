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
            "lib/mulwide" => source(preprocess::mulwide_file(int64)).map(str::to_string),
            other => preprocess::header_include(other, header, model_impl)
                .or_else(|| source(other).map(str::to_string)),
        }
    };
    preprocess::expand(&file, src, &resolve)
}
