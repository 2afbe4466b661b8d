//! The records a sweep writes (`results.json`) and the summary the report draws from.
use crate::train::{CurvePoint, Method};
use serde::{Deserialize, Serialize};

/// One training run of a sweep.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RunKey {
    pub dim: usize,
    pub method: Method,
    pub ratio: f64,
    /// 0 for DPF (no unsupervised term).
    pub lambda: f64,
    pub seed: u64,
}

impl RunKey {
    /// A file-name-safe id, unique within a sweep.
    pub fn id(&self) -> String {
        format!(
            "d{}-{}-r{:e}-l{:e}-s{}",
            self.dim,
            self.method.name().to_lowercase(),
            self.ratio,
            self.lambda,
            self.seed
        )
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunResult {
    pub key: RunKey,
    #[serde(with = "crate::train::nan_as_null")]
    pub initial_val_rmse: f64,
    #[serde(with = "crate::train::nan_as_null")]
    pub best_val_rmse: f64,
    pub best_iter: usize,
    #[serde(with = "crate::train::nan_as_null")]
    pub test_rmse: f64,
    pub labels: usize,
    pub iterations_run: usize,
    pub seconds: f64,
    /// Numerical failures during training and the restarts they caused.
    #[serde(default)]
    pub recoveries: Vec<String>,
    /// Validation RMSE against iteration.
    pub curve: Vec<CurvePoint>,
}

/// The chosen lambda of one (dim, method, ratio) and the test RMSE over seeds at it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Selected {
    pub dim: usize,
    pub method: Method,
    pub ratio: f64,
    pub lambda: f64,
    /// Mean over seeds of the best validation RMSE, per lambda tried: (lambda, mean).
    pub val_by_lambda: Vec<(f64, f64)>,
    pub test_rmse: Vec<f64>,
    #[serde(with = "crate::train::nan_as_null")]
    pub mean: f64,
    #[serde(with = "crate::train::nan_as_null")]
    pub std: f64,
    pub seeds: Vec<u64>,
}

/// Everything needed to redraw the plots.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SweepReport {
    pub experiment: String,
    pub config: serde_json::Value,
    pub backend: String,
    pub version: String,
    pub wall_seconds: f64,
    pub runs: Vec<RunResult>,
    pub selected: Vec<Selected>,
    /// Test RMSE of the exact Kalman filter with the true parameters: (dim, seed, rmse).
    pub kalman_test_rmse: Vec<(usize, u64, f64)>,
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (m, var.sqrt())
}

/// Choose lambda per (dim, method, ratio) by the mean validation RMSE over seeds.
pub fn select(runs: &[RunResult]) -> Vec<Selected> {
    let mut groups: Vec<(usize, Method, f64)> = Vec::new();
    for r in runs {
        let g = (r.key.dim, r.key.method, r.key.ratio);
        if !groups.contains(&g) {
            groups.push(g);
        }
    }
    let mut out = Vec::new();
    for (dim, method, ratio) in groups {
        let in_group: Vec<&RunResult> = runs
            .iter()
            .filter(|r| r.key.dim == dim && r.key.method == method && r.key.ratio == ratio)
            .collect();
        let mut lambdas: Vec<f64> = Vec::new();
        for r in &in_group {
            if !lambdas.contains(&r.key.lambda) {
                lambdas.push(r.key.lambda);
            }
        }
        let val_by_lambda: Vec<(f64, f64)> = lambdas
            .iter()
            .map(|&l| {
                let v: Vec<f64> = in_group
                    .iter()
                    .filter(|r| r.key.lambda == l)
                    .map(|r| r.best_val_rmse)
                    .collect();
                (l, mean_std(&v).0)
            })
            .collect();
        let &(lambda, _) = val_by_lambda
            .iter()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        let mut chosen: Vec<&&RunResult> =
            in_group.iter().filter(|r| r.key.lambda == lambda).collect();
        chosen.sort_by_key(|r| r.key.seed);
        let test_rmse: Vec<f64> = chosen.iter().map(|r| r.test_rmse).collect();
        let (mean, std) = mean_std(&test_rmse);
        out.push(Selected {
            dim,
            method,
            ratio,
            lambda,
            val_by_lambda,
            seeds: chosen.iter().map(|r| r.key.seed).collect(),
            test_rmse,
            mean,
            std,
        });
    }
    out.sort_by(|a, b| {
        (a.dim, a.method as u8, a.ratio)
            .partial_cmp(&(b.dim, b.method as u8, b.ratio))
            .unwrap()
    });
    out
}
