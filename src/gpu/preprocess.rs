//! The tiny WGSL preprocessor shared by build.rs (validation) and the runtime (pipelines):
//! a line `#include "name"` is replaced by the text the resolver returns for `name`, each name
//! at most once per expansion (so shared libraries can include each other freely).
use std::collections::HashSet;

/// Expand `#include "..."` lines recursively; `resolve` maps an include name to its text.
pub fn expand(
    name: &str,
    src: &str,
    resolve: &dyn Fn(&str) -> Option<String>,
) -> Result<String, String> {
    let mut seen = HashSet::new();
    let mut out = String::new();
    expand_into(name, src, resolve, &mut seen, &mut out, 0)?;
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
