//! Embeds the WGSL sources and validates every stage shader with naga at build time, for each
//! model variant, so a WGSL error fails `cargo build` rather than a user's run.
#[path = "src/gpu/preprocess.rs"]
mod preprocess;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn collect(dir: &Path, root: &Path, out: &mut BTreeMap<String, PathBuf>) {
    for e in std::fs::read_dir(dir).expect("read shaders/") {
        let p = e.unwrap().path();
        if p.is_dir() {
            collect(&p, root, out);
        } else if p.extension().is_some_and(|x| x == "wgsl") {
            let rel = p
                .strip_prefix(root)
                .unwrap()
                .to_string_lossy()
                .replace('\\', "/");
            out.insert(rel, p);
        }
    }
}

fn main() {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap()).join("shaders");
    println!("cargo:rerun-if-changed=shaders");
    println!("cargo:rerun-if-changed=src/gpu/preprocess.rs");
    let mut files = BTreeMap::new();
    collect(&root, &root, &mut files);
    let texts: BTreeMap<String, String> = files
        .iter()
        .map(|(k, p)| (k.clone(), std::fs::read_to_string(p).unwrap()))
        .collect();

    // The "model" include is generated at run time from the model; here each default variant
    // stands in for it so every stage is checked against every model implementation.
    let variants = [
        ("known", "lib/defaults/known_header.wgsl", "lib/known.wgsl"),
        ("nf", "lib/defaults/nf_header.wgsl", "lib/nf.wgsl"),
        (
            "nf-bootstrap",
            "lib/defaults/nf_boot_header.wgsl",
            "lib/nf.wgsl",
        ),
    ];
    let mut errors = Vec::new();
    // Philox's wide multiply both ways: u64 (adapters with SHADER_INT64) and 16-bit halves.
    let mulwide = [
        ("u16", false, naga::valid::Capabilities::empty()),
        ("u64", true, naga::valid::Capabilities::SHADER_INT64),
    ];
    for (stage, src) in texts.iter().filter(|(k, _)| !k.starts_with("lib/")) {
        for ((vname, header, imp), (mname, int64, caps)) in variants
            .iter()
            .flat_map(|v| mulwide.iter().map(move |m| (v, m)))
        {
            // each model's backward stages (gpu/backend.rs): the fused one and the one-kernel
            // propose_weigh_bwd for the known model, the two halves for the NF-DPF
            let known = *vname == "known";
            let only_known = ["propose_resample_bwd.wgsl", "propose_weigh_bwd.wgsl"];
            let only_nf = ["propose_weigh_bwd_dens.wgsl", "propose_weigh_bwd_draw.wgsl"];
            if (only_known.contains(&stage.as_str()) && !known)
                || (only_nf.contains(&stage.as_str()) && known)
            {
                continue;
            }
            // the maze model's stages (gpu/maze.rs) include no model: one variant checks them
            if stage.starts_with("maze_") && !known {
                continue;
            }
            let vname = format!("{vname}, {mname}");
            let resolve = |inc: &str| -> Option<String> {
                match inc {
                    "lib/mulwide" => texts.get(preprocess::mulwide_file(*int64)).cloned(),
                    other => preprocess::header_include(other, texts.get(*header)?, imp)
                        .or_else(|| texts.get(other).cloned()),
                }
            };
            let full = match preprocess::expand(stage, src, &resolve) {
                Ok(s) => s,
                Err(e) => {
                    errors.push(format!("{stage} [{vname}]: {e}"));
                    continue;
                }
            };
            let module = match naga::front::wgsl::parse_str(&full) {
                Ok(m) => m,
                Err(e) => {
                    errors.push(format!("{stage} [{vname}]:\n{}", e.emit_to_string(&full)));
                    continue;
                }
            };
            // subgroup operations: the NF stand-in's backward sums its updates over subgroups
            // (lib/gacc_sg.wgsl)
            let caps = *caps | naga::valid::Capabilities::SUBGROUP;
            let mut v = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps);
            if let Err(e) = v.validate(&module) {
                errors.push(format!("{stage} [{vname}]:\n{}", e.emit_to_string(&full)));
            }
        }
    }
    // SDPF_STAND_INS_STALE=1: build anyway, so that the test stand_in_headers_are_current can
    // rewrite the generated stand-in headers (SDPF_BLESS=1) after the generator changed
    println!("cargo:rerun-if-env-changed=SDPF_STAND_INS_STALE");
    if !errors.is_empty() && std::env::var_os("SDPF_STAND_INS_STALE").is_none() {
        panic!("WGSL validation failed:\n{}", errors.join("\n\n"));
    }
    let mut gen = String::from("/// (name, source) of every file under shaders/.\npub static SOURCES: &[(&str, &str)] = &[\n");
    for (k, p) in &files {
        gen.push_str(&format!(
            "    ({k:?}, include_str!({:?})),\n",
            p.to_string_lossy()
        ));
    }
    gen.push_str("];\n");
    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap()).join("shaders.rs");
    std::fs::write(out, gen).unwrap();
}
