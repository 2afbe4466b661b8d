//! Per-run result files of a sweep (`OUT/runs/ID.json`): each finished run is saved at once
//! with the fingerprint of the settings that produce it, so a sweep started again in the same
//! folder reuses the runs whose settings are unchanged (resume after a kill). Shared by the
//! experiments.
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Serialize, Deserialize)]
struct RunFile<T> {
    fingerprint: serde_json::Value,
    result: T,
}

/// The `runs/` folder of a sweep and the fingerprint its runs must carry.
pub struct RunStore {
    dir: PathBuf,
    fingerprint: serde_json::Value,
}

impl RunStore {
    /// Creates `out/runs` if missing.
    pub fn new(out: &Path, fingerprint: serde_json::Value) -> Result<RunStore, String> {
        let dir = out.join("runs");
        std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        Ok(RunStore { dir, fingerprint })
    }

    fn path(&self, id: &str) -> PathBuf {
        self.dir.join(format!("{id}.json"))
    }

    /// The run saved under `id` with this store's fingerprint, if any (a file that does not
    /// parse, or carries other settings, counts as not done).
    pub fn load<T: DeserializeOwned>(&self, id: &str) -> Option<T> {
        let s = std::fs::read_to_string(self.path(id)).ok()?;
        let f: RunFile<T> = serde_json::from_str(&s).ok()?;
        (f.fingerprint == self.fingerprint).then_some(f.result)
    }

    /// Save a finished run under `id` (written to a temporary file and renamed: a kill leaves
    /// either no file or a whole one).
    pub fn save<T: Serialize>(&self, id: &str, result: &T) -> Result<(), String> {
        let p = self.path(id);
        let tmp = p.with_extension("json.tmp");
        let s = serde_json::to_string(&RunFile {
            fingerprint: self.fingerprint.clone(),
            result,
        })
        .map_err(|e| format!("serialising run {id}: {e}"))?;
        std::fs::write(&tmp, s).map_err(|e| format!("{}: {e}", tmp.display()))?;
        std::fs::rename(&tmp, &p).map_err(|e| format!("{}: {e}", p.display()))
    }
}
