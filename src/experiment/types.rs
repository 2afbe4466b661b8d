//! The keys of the experiments' runs, and the records the linear sweep writes
//! (`results.json`) and the summary its report draws from.
use crate::maze::train::MazeMethod;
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

/// One training run of the maze sweep.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct MazeRunKey {
    pub method: MazeMethod,
    pub ratio: f64,
    /// 0 for the methods without an unsupervised term.
    pub lambda: f64,
    pub seed: u64,
}

impl MazeRunKey {
    /// A file-name-safe id, unique within a sweep.
    pub fn id(&self) -> String {
        format!(
            "{}-r{:e}-l{:e}-s{}",
            self.method.key(),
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
    let mut out: Vec<Selected> = super::sweep::select_lambda(
        runs,
        |r| (r.key.dim, r.key.method, r.key.ratio),
        |r| r.key.lambda,
        |r| r.key.seed,
        |r| r.best_val_rmse,
        |v| mean_std(v).0,
    )
    .into_iter()
    .map(|c| {
        let (dim, method, ratio) = c.group;
        let test_rmse: Vec<f64> = c.chosen.iter().map(|r| r.test_rmse).collect();
        let (mean, std) = mean_std(&test_rmse);
        Selected {
            dim,
            method,
            ratio,
            lambda: c.lambda,
            val_by_lambda: c.val_by_lambda,
            seeds: c.chosen.iter().map(|r| r.key.seed).collect(),
            test_rmse,
            mean,
            std,
        }
    })
    .collect();
    out.sort_by(|a, b| {
        (a.dim, a.method as u8, a.ratio)
            .partial_cmp(&(b.dim, b.method as u8, b.ratio))
            .unwrap()
    });
    out
}
