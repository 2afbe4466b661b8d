//! The pieces of `sdpf train` beyond the training loop: the settings of a `--config` file as
//! flags (`config_flags`, `setting_value`), the 3:1:1 split (`split`), the initial particles
//! (`initial_prior`), the result file (`result_json`) and what a run measured (`Outcome`, which
//! the model file's provenance records: `experiment::model_file`).
use super::{TrainConfig, TrainResult, ValMetric};
use crate::data::Dataset;
use crate::filter::Prior;

/// The `--key=value` flags of a `--config` TOML table (a `true` switch as `--key`, `false`
/// left out), in the table's order; `keys` are the flags a key may name (`_` reads as `-`).
pub fn config_flags(table: &toml::Table, keys: &[&str], file: &str) -> Result<Vec<String>, String> {
    let mut flags = vec![];
    for (key, value) in table {
        let flag = key.replace('_', "-");
        if !keys.contains(&flag.as_str()) {
            return Err(format!(
                "{file}: unknown key `{key}`; the keys are the flags of `sdpf train`: {}",
                keys.join(", ")
            ));
        }
        let text = match value {
            toml::Value::Boolean(true) => {
                flags.push(format!("--{flag}"));
                continue;
            }
            toml::Value::Boolean(false) => continue,
            toml::Value::String(v) => v.clone(),
            toml::Value::Integer(v) => v.to_string(),
            toml::Value::Float(v) => v.to_string(),
            other => {
                return Err(format!(
                    "{file}: key `{key}` is {other}; expected a string, number or boolean"
                ))
            }
        };
        flags.push(format!("--{flag}={text}"));
    }
    Ok(flags)
}

/// A flag's effective value as a TOML value: a switch's as a boolean, else an integer, a
/// float or a string, whichever it parses as first.
pub fn setting_value(v: &str, switch: bool) -> toml::Value {
    if switch {
        toml::Value::Boolean(v == "true")
    } else if let Ok(i) = v.parse::<i64>() {
        toml::Value::Integer(i)
    } else if let Ok(x) = v.parse::<f64>() {
        toml::Value::Float(x)
    } else {
        toml::Value::String(v.to_string())
    }
}

/// Training, validation and test parts: `valid` as the validation data (no test part), else
/// `data`'s trajectories split 3:1:1.
pub fn split(
    data: &Dataset,
    data_name: &str,
    valid: Option<(&std::path::Path, Dataset)>,
) -> Result<(Dataset, Dataset, Option<Dataset>), String> {
    match valid {
        Some((vp, va)) => {
            if va.m != data.m || (va.states.is_some() && va.d != data.d) {
                return Err(format!(
                    "{}: dimensions (state d, observation m) = ({}, {}), the training data {} has ({}, {})",
                    vp.display(),
                    va.d,
                    va.m,
                    data_name,
                    data.d,
                    data.m
                ));
            }
            Ok((data.clone(), va, None))
        }
        None => {
            let mut parts = data.split(&[3, 1, 1]);
            if parts.iter().any(|p| p.n_traj == 0) {
                return Err(format!(
                    "{} has {} trajectories: too few for a 3:1:1 train/validation/test split \
                     (give --valid to validate on another file)",
                    data_name, data.n_traj
                ));
            }
            let te = parts.pop();
            let va = parts.pop().unwrap();
            Ok((parts.pop().unwrap(), va, te))
        }
    }
}

/// The initial particles: uniform over the box of the labelled training states (of the whole
/// file where the training part has none); `None` where nothing is labelled.
pub fn initial_prior(tr: &Dataset, data: &Dataset) -> Option<Prior> {
    let labelled = if tr.n_labels() > 0 {
        tr.present_states()
    } else {
        data.present_states()
    };
    (!labelled.is_empty()).then(|| Prior::uniform_box(&labelled, data.d))
}

/// What a training run measured, for its result file and the model's provenance.
pub struct Outcome<'a> {
    pub res: &'a TrainResult,
    pub metric: ValMetric,
    pub test_rmse: Option<f64>,
    pub seconds: f64,
    pub backend: String,
}

/// The result file of a training run.
pub fn result_json(cfg: &TrainConfig, dataset: &str, o: &Outcome) -> serde_json::Value {
    let res = o.res;
    serde_json::json!({
        "method": cfg.method.name(), "ratio": cfg.ratio, "lambda": cfg.lambda, "config": cfg,
        "dataset": dataset, "backend": o.backend, "seconds": o.seconds,
        "initial_val_rmse": res.initial_val_rmse, "best_val_rmse": res.best_val_rmse, "best_iter": res.best_iter,
        "test_rmse": o.test_rmse, "labels": res.labels, "val_metric": o.metric, "curve": res.curve, "recoveries": res.recoveries, "clipped": res.clipped,
        "version": env!("CARGO_PKG_VERSION"),
    })
}
