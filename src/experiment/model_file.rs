//! Model files: a trained model's parameters with what made it (`Provenance`, format 2), for
//! both kinds of model. `ModelFile` holds an NF-DPF or the known linear model (`sdpf train
//! --model-out`, read by `sdpf filter --model`); `MazeModelFile` holds a maze DPF (the maze
//! sweep's `models/ID.json`, read by `sdpf render maze --model`). Files without a `format`
//! field are format 1, without provenance; both loaders read them.
use super::types::MazeRunKey;
use crate::data::Dataset;
use crate::maze::dpf::DpfConfig;
use crate::maze::model::{MazeNet, MazeNorm};
use crate::model::Model;
use crate::train::job::Outcome;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The model file format this sdpf writes and the newest it reads. Format 1 (files without a
/// `format` field) has no provenance; format 2 adds it.
pub const MODEL_FORMAT: u32 = 2;

fn format_one() -> u32 {
    1
}

/// A data file a model was trained or validated on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DataRecord {
    /// `train` or `valid`.
    pub role: String,
    pub file: String,
    /// SHA-256 of the file's bytes (as `sha256sum` prints it).
    pub sha256: String,
    pub bytes: u64,
    pub trajectories: usize,
    pub steps: usize,
    pub labels: usize,
}

impl DataRecord {
    /// The record of a linear-Gaussian data file.
    pub fn of(role: &str, path: &Path, data: &Dataset) -> Result<DataRecord, String> {
        DataRecord::of_file(role, path, data.n_traj, data.t, data.n_labels())
    }

    /// The record of any data file: its name and hash, and what the model used of it.
    pub fn of_file(
        role: &str,
        path: &Path,
        trajectories: usize,
        steps: usize,
        labels: usize,
    ) -> Result<DataRecord, String> {
        use sha2::Digest;
        let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let hash = sha2::Sha256::digest(&bytes);
        Ok(DataRecord {
            role: role.to_string(),
            file: path.display().to_string(),
            sha256: hash.iter().map(|b| format!("{b:02x}")).collect(),
            bytes: bytes.len() as u64,
            trajectories,
            steps,
            labels,
        })
    }
}

/// What made a model: the sdpf version, the command line, every training setting, the data
/// (file names and content hashes) and the final validation (and test) metrics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    pub sdpf_version: String,
    /// The command line; empty for a model a sweep trained (a run's result does not depend on
    /// the command that started or resumed its sweep: `settings` say what made it).
    pub command: Vec<String>,
    /// The effective settings: `sdpf train`'s configuration (the keys of `--config`), or a
    /// sweep's settings of the run (those its result depends on) and its key.
    pub settings: serde_json::Value,
    pub data: Vec<DataRecord>,
    pub metrics: serde_json::Value,
}

impl Provenance {
    /// This sdpf's provenance of a model trained with `settings` on `data`.
    pub fn new(
        command: Vec<String>,
        settings: serde_json::Value,
        data: Vec<DataRecord>,
        metrics: serde_json::Value,
    ) -> Provenance {
        Provenance {
            sdpf_version: env!("CARGO_PKG_VERSION").into(),
            command,
            settings,
            data,
            metrics,
        }
    }
}

/// A model file's JSON, refused where its format is newer than this sdpf reads.
fn read_json(path: &Path, what: &str) -> Result<serde_json::Value, String> {
    let f = path.display();
    let s = std::fs::read_to_string(path).map_err(|e| format!("{f}: {e}"))?;
    let v: serde_json::Value =
        serde_json::from_str(&s).map_err(|e| format!("{f}: not a {what}: {e}"))?;
    let format = v.get("format").and_then(|x| x.as_u64()).unwrap_or(1);
    if format > MODEL_FORMAT as u64 {
        let by = v
            .pointer("/provenance/sdpf_version")
            .and_then(|x| x.as_str())
            .map(|s| format!("sdpf {s}"))
            .unwrap_or_else(|| "a newer sdpf".into());
        return Err(format!(
            "{f}: model file format {format} (written by {by}) is newer than this sdpf {} \
             reads (formats up to {MODEL_FORMAT}); open it with {by} or later",
            env!("CARGO_PKG_VERSION")
        ));
    }
    Ok(v)
}

/// A saved model: its description, parameter layout and values, and what made it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ModelFile {
    #[serde(default = "format_one")]
    pub format: u32,
    pub model: Model,
    pub layout: crate::model::Layout,
    pub params: Vec<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub provenance: Option<Provenance>,
}

impl ModelFile {
    pub fn load(path: &Path) -> Result<ModelFile, String> {
        let f = path.display();
        let v = read_json(path, "sdpf model file")?;
        let mf: ModelFile =
            serde_json::from_value(v).map_err(|e| format!("{f}: not a sdpf model file: {e}"))?;
        if mf.params.len() != mf.model.n_params() {
            return Err(format!(
                "{f}: `params` holds {} values, the model needs {}",
                mf.params.len(),
                mf.model.n_params()
            ));
        }
        if mf.layout != mf.model.layout() {
            return Err(format!(
                "{f}: the parameter `layout` does not match the model's: the file was edited or \
                 written for another model version"
            ));
        }
        Ok(mf)
    }

    /// Write as JSON through a temporary file renamed into place.
    pub fn save(&self, path: &Path) -> Result<(), String> {
        let s = serde_json::to_vec(self).map_err(|e| format!("{}: {e}", path.display()))?;
        crate::data::estimates::write_atomic(path, &s)
    }

    /// The model `sdpf train` trained, with its provenance: this version and command line,
    /// the settings, the data files (`DataRecord`) and the metrics.
    pub fn trained(
        model: &Model,
        settings: &toml::Table,
        data: Vec<DataRecord>,
        o: &Outcome,
    ) -> Result<ModelFile, String> {
        let res = o.res;
        Ok(ModelFile {
            format: MODEL_FORMAT,
            layout: model.layout(),
            model: model.clone(),
            params: res.best_params.clone(),
            provenance: Some(Provenance::new(
                std::env::args().collect(),
                serde_json::to_value(settings).map_err(|e| e.to_string())?,
                data,
                serde_json::json!({
                    "val_metric": o.metric, "initial_val": res.initial_val_rmse,
                    "best_val": res.best_val_rmse, "best_iter": res.best_iter,
                    "test_rmse": o.test_rmse, "labels": res.labels,
                    "iterations_run": res.iterations_run,
                }),
            )),
        })
    }
}

/// The `model` field of a maze DPF's file.
pub const MAZE_MODEL_KIND: &str = "maze-dpf";

/// A trained maze DPF as `sdpf render maze --model` reads it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MazeModelFile {
    #[serde(default = "format_one")]
    pub format: u32,
    /// Always "maze-dpf".
    pub model: String,
    pub net: MazeNet,
    pub norm: MazeNorm,
    pub dpf: DpfConfig,
    pub key: Option<MazeRunKey>,
    pub params: Vec<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub provenance: Option<Provenance>,
}

impl MazeModelFile {
    /// A maze DPF of the current format.
    pub fn new(
        net: MazeNet,
        norm: MazeNorm,
        dpf: DpfConfig,
        key: Option<MazeRunKey>,
        params: Vec<f32>,
        provenance: Provenance,
    ) -> MazeModelFile {
        MazeModelFile {
            format: MODEL_FORMAT,
            model: MAZE_MODEL_KIND.into(),
            net,
            norm,
            dpf,
            key,
            params,
            provenance: Some(provenance),
        }
    }

    /// Write as JSON through a temporary file renamed into place.
    pub fn save(&self, path: &Path) -> Result<(), String> {
        let s = serde_json::to_vec(self).map_err(|e| format!("{}: {e}", path.display()))?;
        crate::data::estimates::write_atomic(path, &s)
    }

    /// Reads a model file; a file of another model (for example an Experiment 1 model from
    /// `sdpf train`) is an error that says so.
    pub fn load(path: &Path) -> Result<MazeModelFile, String> {
        let v = read_json(path, "JSON model file")?;
        match v.get("model").and_then(|m| m.as_str()) {
            Some(MAZE_MODEL_KIND) => {}
            other => {
                return Err(format!(
                    "{}: not a maze DPF model file (its \"model\" field is {}; expected \"{MAZE_MODEL_KIND}\")",
                    path.display(),
                    other.map_or("missing".to_string(), |m| format!("\"{m}\""))
                ))
            }
        }
        let f: MazeModelFile =
            serde_json::from_value(v).map_err(|e| format!("{}: {e}", path.display()))?;
        if f.params.len() != f.net.n_params() || f.net != MazeNet::new() {
            return Err(format!(
                "{}: the model holds {} parameters for another architecture (expected {})",
                path.display(),
                f.params.len(),
                MazeNet::new().n_params()
            ));
        }
        Ok(f)
    }
}
