//! Embeds the WGSL sources (src/gpu/shaders.rs). The unit test
//! `gpu::shaders::tests::every_stage_validates` checks every stage with naga for each model
//! variant; naga is not a build dependency, so the build compiles it once (for wgpu).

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
    let mut files = BTreeMap::new();
    collect(&root, &root, &mut files);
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
