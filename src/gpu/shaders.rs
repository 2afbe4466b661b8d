//! The WGSL sources (embedded by build.rs) and their expansion with a generated model header.
//! The test `every_stage_validates` checks every stage with naga, as wgpu does when it
//! creates a kernel.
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

#[cfg(test)]
mod tests {
    use super::*;
    use wgpu::naga;

    /// Every stage, expanded against each stand-in model header of lib/defaults (the known
    /// model; the NF-DPF with its parameters in a uniform and subgroup-summed gradients; the
    /// bootstrap NF-DPF with storage parameters and per-thread slices; the maze stages against
    /// the maze DPF's state encoder header and one of other widths) and both Philox wide
    /// multiplies, parses and validates: a WGSL error fails here, naming the stage and
    /// variant, rather than in a user's run.
    #[test]
    fn every_stage_validates() {
        let stand_in = |f: &str| source(f).expect("stand-in header").to_string();
        let variants = [
            (
                "known",
                stand_in("lib/defaults/known_header.wgsl"),
                "lib/known.wgsl",
            ),
            ("nf", stand_in("lib/defaults/nf_header.wgsl"), "lib/nf.wgsl"),
            (
                "nf-bootstrap",
                stand_in("lib/defaults/nf_boot_header.wgsl"),
                "lib/nf.wgsl",
            ),
        ];
        let maze = |widths: [usize; 5]| super::super::maze::MazeLayout {
            widths,
            enc: widths[4],
        };
        let maze_variants = [
            ("maze", maze([4, 16, 32, 64, 128]).header(), ""),
            ("maze-other", maze([4, 8, 12, 4, 20]).header(), ""),
        ];
        let mulwide = [
            ("u16", false, naga::valid::Capabilities::empty()),
            ("u64", true, naga::valid::Capabilities::SHADER_INT64),
        ];
        let mut errors = Vec::new();
        let mut checked = 0;
        for (file, _) in SOURCES.iter().filter(|(k, _)| !k.starts_with("lib/")) {
            let stage = file.trim_end_matches(".wgsl");
            // the maze model's stages (gpu/maze.rs) include its header, not a model's
            let vs = if stage.starts_with("maze_") {
                &maze_variants[..]
            } else {
                &variants[..]
            };
            for ((vname, header, imp), (mname, int64, caps)) in
                vs.iter().flat_map(|v| mulwide.iter().map(move |m| (v, m)))
            {
                // each model's backward stages (gpu/backend.rs): the fused one and the
                // one-kernel propose_weigh_bwd for the known model, the two halves for the NF-DPF
                let known = *vname == "known";
                let only_known = ["propose_resample_bwd", "propose_weigh_bwd"];
                let only_nf = ["propose_weigh_bwd_dens", "propose_weigh_bwd_draw"];
                if (only_known.contains(&stage) && !known) || (only_nf.contains(&stage) && known) {
                    continue;
                }
                let full = match expand(stage, header, imp, *int64) {
                    Ok(s) => s,
                    Err(e) => {
                        errors.push(format!("{stage} [{vname}, {mname}]: {e}"));
                        continue;
                    }
                };
                let module = match naga::front::wgsl::parse_str(&full) {
                    Ok(m) => m,
                    Err(e) => {
                        errors.push(format!(
                            "{stage} [{vname}, {mname}]:\n{}",
                            e.emit_to_string(&full)
                        ));
                        continue;
                    }
                };
                // subgroup operations: the NF stand-in's backward sums its updates over
                // subgroups (lib/gacc_sg.wgsl)
                let caps = *caps | naga::valid::Capabilities::SUBGROUP;
                let mut v = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps);
                if let Err(e) = v.validate(&module) {
                    errors.push(format!(
                        "{stage} [{vname}, {mname}]:\n{}",
                        e.emit_to_string(&full)
                    ));
                }
                checked += 1;
            }
        }
        assert!(
            errors.is_empty(),
            "WGSL validation failed:\n{}",
            errors.join("\n\n")
        );
        // every stage file at least once (a filter bug must not make this pass vacuously)
        assert!(
            checked
                >= SOURCES
                    .iter()
                    .filter(|(k, _)| !k.starts_with("lib/"))
                    .count()
        );
    }
}
