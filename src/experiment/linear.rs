//! Experiment 1 of the paper: DPF, SDPF-ELBO and SDPF-PL on the linear-Gaussian model over
//! labelled ratios, lambda chosen on validation, repeated over seeds. Each finished run is saved
//! at once under `<out>/runs/`, so an interrupted sweep resumes without redoing any.
use super::store::RunStore;
use super::types::{select, RunKey, RunResult, SweepReport};
use crate::backend::{self, BackendChoice, BackendOptions};
use crate::data::kalman;
use crate::data::linear::{simulate, LinearSpec};
use crate::filter::{rmse, FilterConfig, Prior};
use crate::model::{KnownLinear, Model, NfDpf, NfDpfSpec, Proposal};
use crate::train::{self, Method, TrainConfig, TrainRun};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct LinearConfig {
    pub dims: Vec<usize>,
    pub ratios: Vec<f64>,
    pub seeds: Vec<u64>,
    pub methods: Vec<Method>,
    pub lambdas: Vec<f64>,
    pub particles: usize,
    pub iterations: usize,
    pub lr: f64,
    pub val_every: usize,
    pub patience: usize,
    pub trajectories: usize,
    pub steps: usize,
    pub kappa: f64,
    pub alpha: f64,
    pub hidden: Vec<usize>,
    pub layers: usize,
    /// Gradient-norm clip of every run (`TrainConfig::clip`; 0: off).
    #[serde(default)]
    pub clip: f64,
    /// Learning-rate warm-up iterations of every run (`TrainConfig::warmup`).
    #[serde(default)]
    pub warmup: usize,
    /// Training trajectories per mini-batch of every run (`TrainConfig::batch`; 0: all).
    #[serde(default)]
    pub batch: usize,
    /// Truncated backpropagation through time of every run (`TrainConfig::bptt`; 0: off).
    #[serde(default)]
    pub bptt: usize,
}

impl LinearConfig {
    /// The paper's setting (section 5.1): d = 10 (also 2 and 5), 50 trajectories of 100 steps,
    /// seven ratios, lambda from 1e3 .. 1e-6, 20 seeds.
    pub fn paper() -> Self {
        LinearConfig {
            dims: vec![10, 5, 2],
            ratios: vec![0.001, 0.005, 0.01, 0.05, 0.1, 0.5, 1.0],
            seeds: (0..20).collect(),
            methods: vec![Method::Dpf, Method::SdpfPl, Method::SdpfElbo],
            lambdas: (-6..=3).rev().map(|e| 10f64.powi(e)).collect(),
            particles: 100,
            iterations: 1000,
            lr: 1e-3,
            val_every: 20,
            patience: 10,
            trajectories: 50,
            steps: 100,
            kappa: 0.5,
            alpha: 0.5,
            hidden: vec![32],
            layers: 2,
            // what `sdpf train` defaults to: the settings that made training at d = 10 stable
            // (EXPERIMENTS.md, "Training at d = 10 with every step labelled")
            clip: 10.0,
            warmup: 50,
            batch: 0,
            bptt: 0,
        }
    }

    /// The default (`cargo run --release`): Experiment 1 at the paper's d = 10, all seven ratios,
    /// the three methods, 3 seeds and 5 lambdas (231 runs), sized for under 15 minutes on a
    /// 2-core CPU (EXPERIMENTS.md, "The default"). The lambdas {1e3, 10, 1, 1e-1, 1e-6} were
    /// chosen from a sweep over {1e3, 1e2, 10, 1, 1e-1, 1e-2, 1e-6}: each (method, ratio)'s
    /// choice there is inside this grid or at the paper's bounds 1e3 and 1e-6. Reduced from the
    /// paper preset in particles (32), iterations (85), mini-batches (8 of the 30 training
    /// trajectories), seeds and lambdas; stabilised as in the d = 10 study (clip 10, initial
    /// A = 0.5 I, the flows' expansion bound) with a shorter warm-up that truncated
    /// backpropagation through time (10 steps) makes safe with every step labelled. It runs
    /// without a numerical-failure recovery.
    pub fn reduced() -> Self {
        LinearConfig {
            dims: vec![10],
            seeds: vec![0, 1, 2],
            lambdas: vec![1e3, 10.0, 1.0, 1e-1, 1e-6],
            particles: 32,
            iterations: 85,
            lr: 5e-3,
            val_every: 10,
            patience: 0,
            clip: 10.0,
            warmup: 20,
            batch: 8,
            bptt: 10,
            ..Self::paper()
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        for &r in &self.ratios {
            train::label_mask(1, 1, r, 0)?;
        }
        if !(self.clip.is_finite() && self.clip >= 0.0) {
            return Err(format!(
                "--clip must be a finite number >= 0, got {}",
                self.clip
            ));
        }
        if self.dims.contains(&0) {
            return Err("--dims: every dimension must be at least 1".into());
        }
        if self.particles == 0 {
            return Err("--particles must be at least 1, got 0".into());
        }
        if self.seeds.is_empty()
            || self.methods.is_empty()
            || self.ratios.is_empty()
            || self.dims.is_empty()
        {
            return Err("the sweep is empty: give at least one dim, ratio, seed and method".into());
        }
        if self.methods.iter().any(|m| m.uses_lambda()) && self.lambdas.is_empty() {
            return Err("--lambdas: the semi-supervised methods need at least one lambda".into());
        }
        if self.trajectories < 5 {
            return Err(format!(
                "--trajectories must be at least 5 for the 3:1:1 split, got {}",
                self.trajectories
            ));
        }
        Ok(())
    }

    /// Every run of the sweep, in a fixed order.
    pub fn runs(&self) -> Vec<RunKey> {
        let mut v = Vec::new();
        for &dim in &self.dims {
            for &seed in &self.seeds {
                for &method in &self.methods {
                    for &ratio in &self.ratios {
                        let lams: Vec<f64> = if method.uses_lambda() {
                            self.lambdas.clone()
                        } else {
                            vec![0.0]
                        };
                        for lambda in lams {
                            v.push(RunKey {
                                dim,
                                method,
                                ratio,
                                lambda,
                                seed,
                            });
                        }
                    }
                }
            }
        }
        v
    }

    /// What makes a finished run reusable: everything but the sweep's axes.
    fn run_fingerprint(&self) -> serde_json::Value {
        serde_json::json!({
            "particles": self.particles, "iterations": self.iterations, "lr": self.lr,
            "val_every": self.val_every, "patience": self.patience, "trajectories": self.trajectories,
            "steps": self.steps, "kappa": self.kappa, "alpha": self.alpha, "hidden": self.hidden,
            "layers": self.layers, "clip": self.clip, "warmup": self.warmup,
            "batch": self.batch, "bptt": self.bptt,
            "growth": crate::model::realnvp::GROWTH_BOUND,
        })
    }
}

/// One seed's data: train/validation/test splits, the prior box and the Kalman test RMSE.
pub struct SeedData {
    pub parts: Vec<crate::data::Dataset>,
    pub prior: Prior,
    pub kalman_test_rmse: f64,
}

pub fn seed_data(cfg: &LinearConfig, dim: usize, seed: u64) -> SeedData {
    let data = simulate(&LinearSpec {
        d: dim,
        t: cfg.steps,
        trajectories: cfg.trajectories,
        seed,
    });
    let parts = data.split(&[3, 1, 1]);
    let prior = Prior::uniform_box(parts[0].full_states().unwrap(), dim);
    let km = KnownLinear::paper(dim, Proposal::Bootstrap);
    let kf = kalman::filter_std_prior(&km, &parts[2]);
    let kalman_test_rmse = rmse(&kf.means, parts[2].full_states().unwrap());
    SeedData {
        parts,
        prior,
        kalman_test_rmse,
    }
}

/// A finished run saved by an earlier (possibly interrupted) sweep with the same settings.
fn load_done(store: &RunStore, key: &RunKey) -> Option<RunResult> {
    store.load::<RunResult>(&key.id()).filter(|r| r.key == *key)
}

/// Train one run and measure it on the test split.
pub fn run_one(
    cfg: &LinearConfig,
    key: &RunKey,
    sd: &SeedData,
    bk: &mut dyn crate::filter::Backend,
) -> Result<RunResult, String> {
    run_batch(cfg, std::slice::from_ref(key), &[sd], bk)?
        .pop()
        .unwrap()
}

/// The model of a run's dimension and the run's training settings.
fn run_setup(cfg: &LinearConfig, key: &RunKey) -> (NfDpf, TrainConfig) {
    let mut spec = NfDpfSpec::new(key.dim, key.dim);
    spec.hidden = cfg.hidden.clone();
    spec.layers = cfg.layers;
    let tc = TrainConfig {
        method: key.method,
        ratio: key.ratio,
        lambda: key.lambda,
        iterations: cfg.iterations,
        lr: cfg.lr,
        batch: cfg.batch,
        filter: FilterConfig {
            n: cfg.particles,
            kappa: cfg.kappa,
            alpha: cfg.alpha,
            seed: key.seed,
            pl_block: 10,
        },
        val_every: cfg.val_every,
        patience: cfg.patience,
        seed: key.seed,
        clip: cfg.clip,
        warmup: cfg.warmup,
        bptt: cfg.bptt,
        ..Default::default()
    };
    (NfDpf::new(spec), tc)
}

/// Train runs of one dimension side by side (`train::train_runs`: one batched pass per
/// iteration on a backend with a run axis) and measure each on its test split. `sds[i]` is the
/// seed data of `keys[i]`. Each run's result is what it would be trained alone; `seconds` is the
/// batch's wall time shared out equally over its runs.
pub fn run_batch(
    cfg: &LinearConfig,
    keys: &[RunKey],
    sds: &[&SeedData],
    bk: &mut dyn crate::filter::Backend,
) -> Result<Vec<Result<RunResult, String>>, String> {
    let Some(k0) = keys.first() else {
        return Ok(vec![]);
    };
    if let Some(k) = keys.iter().find(|k| k.dim != k0.dim) {
        return Err(format!(
            "runs {} and {} have different dimensions and cannot train side by side",
            k0.id(),
            k.id()
        ));
    }
    let (nf, _) = run_setup(cfg, k0);
    let model = Model::Nf(nf.clone());
    let runs: Vec<TrainRun> = keys
        .iter()
        .zip(sds)
        .map(|(key, sd)| TrainRun {
            params: nf.init_params(key.seed).iter().map(|&v| v as f64).collect(),
            train: &sd.parts[0],
            val: &sd.parts[1],
            prior: &sd.prior,
            cfg: run_setup(cfg, key).1,
        })
        .collect();
    let what = match keys {
        [k] => format!("run {}", k.id()),
        _ => format!("batch of {} runs from {}", keys.len(), k0.id()),
    };
    let t0 = std::time::Instant::now();
    let trained = train::train_runs(bk, &model, runs.clone(), &mut |_, _, _, _| {})
        .map_err(|e| format!("{what}: {e}"))?;
    // the test split of every run that trained, side by side as well
    let ok: Vec<usize> = (0..keys.len()).filter(|&i| trained[i].is_ok()).collect();
    let items: Vec<(&[f64], &crate::data::Dataset, &Prior, u64)> = ok
        .iter()
        .map(|&i| {
            let res = trained[i].as_ref().unwrap();
            (
                &res.best_params[..],
                &sds[i].parts[2],
                &sds[i].prior,
                keys[i].seed.wrapping_add(0x7e57),
            )
        })
        .collect();
    let test_cfg = FilterConfig {
        seed: 0,
        ..runs[0].cfg.filter.clone()
    };
    let tests = train::evaluate_runs(bk, &model, &items, &test_cfg)
        .map_err(|e| format!("{what} (test): {e}"))?;
    let mut test_of = vec![None; keys.len()];
    for (&i, t) in ok.iter().zip(tests) {
        test_of[i] = Some(t);
    }
    let seconds = t0.elapsed().as_secs_f64() / keys.len() as f64;
    Ok(keys
        .iter()
        .zip(trained)
        .zip(test_of)
        .map(|((key, tr), te)| {
            let res = tr.map_err(|e| format!("run {}: {e}", key.id()))?;
            let test_rmse = te
                .unwrap()
                .map_err(|e| format!("run {} (test): {e}", key.id()))?;
            Ok(RunResult {
                key: key.clone(),
                initial_val_rmse: res.initial_val_rmse,
                best_val_rmse: res.best_val_rmse,
                best_iter: res.best_iter,
                test_rmse,
                labels: res.labels,
                iterations_run: res.iterations_run,
                seconds,
                recoveries: res.recoveries,
                curve: res.curve,
            })
        })
        .collect())
}

/// Runs trained side by side by default on a backend with a run axis (the GPU path); see
/// EXPERIMENTS.md, "Batched runs on the GPU path".
pub const GPU_BATCH_RUNS: usize = 16;

/// How a sweep trains its runs on a backend: runs side by side and runs at once.
#[derive(Clone, Debug)]
pub struct Batching {
    /// Runs of one dimension trained side by side (`SweepOptions::batch_runs`).
    pub batch_runs: usize,
    /// Runs at once, each on its own thread (`SweepOptions::workers`).
    pub workers: usize,
    /// The backend's name.
    pub backend: String,
}

/// The batching of a sweep on `be` (made here, naming its adapter): `batch_runs` where given,
/// else GPU_BATCH_RUNS on a hardware GPU and 1 on a software adapter (measured slower batched)
/// or the CPU path; on the CPU path one run per core at a time.
pub fn choose_batching(be: &BackendOptions, batch_runs: Option<usize>) -> Result<Batching, String> {
    let bk = backend::make(be, false)?;
    let k = match batch_runs {
        Some(k) => k,
        None if bk.has_run_axis() && !backend::software_adapter(be) => GPU_BATCH_RUNS,
        None => 1,
    };
    let workers = if !bk.has_run_axis() && k == 1 {
        rayon::current_num_threads()
    } else {
        1
    };
    Ok(Batching {
        batch_runs: k,
        workers,
        backend: bk.name(),
    })
}

/// Progress of a sweep: (runs done, runs total, the run just finished or reused).
pub type Progress<'a> = dyn FnMut(usize, usize, &RunResult, bool) + 'a;

/// Run (or resume) the sweep, saving each run as it finishes; returns the report.
pub fn run_sweep(
    cfg: &LinearConfig,
    out: &Path,
    be: &BackendOptions,
    progress: &mut Progress,
) -> Result<SweepReport, String> {
    run_sweep_batched(cfg, out, be, 1, progress)
}

/// One of `n` disjoint slices of a sweep's runs (1-based `k`): run i of `LinearConfig::runs`
/// belongs to slice i mod n + 1, so every slice gets a share of each dimension and method.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub k: usize,
    pub n: usize,
}

impl Shard {
    /// "K/N" with 1 <= K <= N.
    pub fn parse(s: &str) -> Result<Shard, String> {
        let bad = || format!("--shard: expected K/N with 1 <= K <= N (e.g. 3/8), got {s:?}");
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let (k, n): (usize, usize) = (
            k.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if k == 0 || k > n {
            return Err(bad());
        }
        Ok(Shard { k, n })
    }

    pub fn owns(&self, run_index: usize) -> bool {
        run_index % self.n == self.k - 1
    }
}

/// How a sweep runs: runs side by side, which slice of the runs, or no training at all.
#[derive(Clone, Copy, Debug)]
pub struct SweepOptions {
    /// Up to this many unfinished runs of one dimension trained side by side (`run_batch`).
    pub batch_runs: usize,
    /// On a backend without a run axis (the CPU path) with `batch_runs` 1: train this many runs
    /// at once, each on its own backend in its own thread; on the CPU path each worker computes
    /// on that one thread (`CpuBackend::inline_stages`). A run's result does not depend on it.
    /// Small runs (d = 10, N = 32, 8 trajectories) leave the cores idle between the stages of
    /// one run and pay a hand-off to the pool per stage; one run per core avoids both.
    pub workers: usize,
    /// Train only this slice's runs (the others are not touched).
    pub shard: Option<Shard>,
    /// Train nothing: report over the finished runs present in the folder.
    pub report_only: bool,
}

/// The report of a sweep and how many of its runs it covers (fewer than all for a shard or a
/// report over a folder with runs missing).
pub struct SweepOutcome {
    pub report: SweepReport,
    pub total: usize,
    pub missing: usize,
}

/// `run_sweep` training up to `batch_runs` unfinished runs of one dimension side by side
/// (`run_batch`); finished runs are saved at once, so a resumed sweep rebuilds its batches from
/// the unfinished runs only.
pub fn run_sweep_batched(
    cfg: &LinearConfig,
    out: &Path,
    be: &BackendOptions,
    batch_runs: usize,
    progress: &mut Progress,
) -> Result<SweepReport, String> {
    let opts = SweepOptions {
        batch_runs,
        workers: 1,
        shard: None,
        report_only: false,
    };
    Ok(run_sweep_with(cfg, out, be, opts, progress)?.report)
}

/// The sweep with its options: a shard trains its slice of the runs into `out`'s layout (runs
/// of other slices or earlier sweeps in the folder are reused as usual); `report_only` trains
/// nothing and reports over the finished runs present, so shards run anywhere merge into one
/// report. The report covers the runs present (of the slice, for a shard).
pub fn run_sweep_with(
    cfg: &LinearConfig,
    out: &Path,
    be: &BackendOptions,
    opts: SweepOptions,
    progress: &mut Progress,
) -> Result<SweepOutcome, String> {
    cfg.validate()?;
    let batch_runs = opts.batch_runs;
    if batch_runs == 0 {
        return Err("--batch-runs must be at least 1, got 0".into());
    }
    if opts.report_only && !out.join("runs").is_dir() {
        return Err(format!(
            "--report-only: {} holds no runs/ folder (nothing to report)",
            out.display()
        ));
    }
    let store = RunStore::new(out, cfg.run_fingerprint())?;
    let all_keys = cfg.runs();
    let keys: Vec<RunKey> = all_keys
        .iter()
        .enumerate()
        .filter(|(i, _)| opts.shard.is_none_or(|s| s.owns(*i)))
        .map(|(_, k)| k.clone())
        .collect();
    let total = keys.len();
    let t0 = std::time::Instant::now();
    let path = backend::resolve(be, true, None);
    let (mut bk, backend_name) = if opts.report_only {
        (None, "none (report only)".to_string())
    } else {
        let bk = backend::build(be, path, true)?;
        let name = bk.name();
        (Some(bk), name)
    };
    let mut kalman_rows = Vec::new();
    let mut seed_sets: Vec<((usize, u64), SeedData)> = Vec::new();
    for key in &keys {
        let sk = (key.dim, key.seed);
        if !seed_sets.iter().any(|(k, _)| *k == sk) {
            let sd = seed_data(cfg, key.dim, key.seed);
            kalman_rows.push((key.dim, key.seed, sd.kalman_test_rmse));
            seed_sets.push((sk, sd));
        }
    }
    let sd_of = |key: &RunKey| {
        &seed_sets
            .iter()
            .find(|(k, _)| *k == (key.dim, key.seed))
            .unwrap()
            .1
    };
    let mut results: Vec<Option<RunResult>> = vec![None; total];
    let mut done = 0;
    let mut pending: Vec<usize> = Vec::new();
    for (i, key) in keys.iter().enumerate() {
        if let Some(r) = load_done(&store, key) {
            done += 1;
            progress(done, total, &r, true);
            results[i] = Some(r);
        } else if !opts.report_only {
            pending.push(i);
        }
    }
    if opts.report_only && done == 0 {
        return Err(format!(
            "--report-only: none of the sweep's {total} runs is finished in {} (same flags as \
             the sweep that wrote them?)",
            out.display()
        ));
    }
    let parallel = opts.workers > 1
        && batch_runs == 1
        && pending.len() > 1
        && bk.as_ref().is_some_and(|b| !b.has_run_axis());
    if parallel {
        let on_cpu = path == BackendChoice::Cpu;
        let next = AtomicUsize::new(0);
        let stop = AtomicBool::new(false);
        let (tx, rx) = std::sync::mpsc::channel::<(usize, Result<RunResult, String>)>();
        let mut first_err: Option<String> = None;
        std::thread::scope(|sc| {
            for _ in 0..opts.workers.min(pending.len()) {
                let tx = tx.clone();
                let (next, stop, pending, keys, sd_of) = (&next, &stop, &pending, &keys, &sd_of);
                sc.spawn(move || {
                    let work = || {
                        let mut wbk = if on_cpu {
                            backend::make_cpu_inline(be)
                        } else {
                            match backend::build(be, path, true) {
                                Ok(b) => b,
                                Err(e) => {
                                    let _ = tx.send((usize::MAX, Err(e)));
                                    return;
                                }
                            }
                        };
                        while !stop.load(Ordering::Relaxed) {
                            let j = next.fetch_add(1, Ordering::Relaxed);
                            let Some(&i) = pending.get(j) else { break };
                            let key = std::slice::from_ref(&keys[i]);
                            let r = run_batch(cfg, key, &[sd_of(&keys[i])], wbk.as_mut())
                                .and_then(|mut v| v.pop().unwrap());
                            if tx.send((i, r)).is_err() {
                                break;
                            }
                        }
                    };
                    // on the CPU path each worker computes its runs on one thread of its own
                    // (flushing denormals), with no per-stage hand-off to a shared pool
                    if on_cpu {
                        crate::fpmode::flushing_pool(1, "sdpf-run").install(work)
                    } else {
                        work()
                    }
                });
            }
            drop(tx);
            for (i, r) in rx {
                // saved before any error is reported, so a rerun resumes after it
                match r.and_then(|r| store.save(&r.key.id(), &r).map(|_| r)) {
                    Ok(r) => {
                        done += 1;
                        progress(done, total, &r, false);
                        results[i] = Some(r);
                    }
                    Err(e) => {
                        stop.store(true, Ordering::Relaxed);
                        first_err.get_or_insert(e);
                    }
                }
            }
        });
        if let Some(e) = first_err {
            return Err(e);
        }
        pending = vec![];
    }
    // consecutive unfinished runs of one dimension, up to batch_runs at a time
    let mut batches: Vec<Vec<usize>> = Vec::new();
    for i in pending {
        match batches.last_mut() {
            Some(b) if b.len() < batch_runs && keys[b[0]].dim == keys[i].dim => b.push(i),
            _ => batches.push(vec![i]),
        }
    }
    for batch in batches {
        let bkeys: Vec<RunKey> = batch.iter().map(|&i| keys[i].clone()).collect();
        let sds: Vec<&SeedData> = bkeys.iter().map(sd_of).collect();
        let mut first_err = None;
        let bk = bk.as_mut().expect("a backend whenever runs are pending");
        for (&i, r) in batch.iter().zip(run_batch(cfg, &bkeys, &sds, bk.as_mut())?) {
            match r {
                Ok(r) => {
                    // saved before any error is reported, so a rerun resumes after it
                    store.save(&r.key.id(), &r)?;
                    done += 1;
                    progress(done, total, &r, false);
                    results[i] = Some(r);
                }
                Err(e) => {
                    first_err.get_or_insert(e);
                }
            }
        }
        if let Some(e) = first_err {
            return Err(e);
        }
    }
    let missing = results.iter().filter(|r| r.is_none()).count();
    let results: Vec<RunResult> = results.into_iter().flatten().collect();
    let selected = select(&results);
    Ok(SweepOutcome {
        report: SweepReport {
            experiment: "linear".into(),
            config: serde_json::to_value(cfg).unwrap(),
            backend: backend_name,
            version: env!("CARGO_PKG_VERSION").into(),
            wall_seconds: t0.elapsed().as_secs_f64(),
            runs: results,
            selected,
            kalman_test_rmse: kalman_rows,
        },
        total,
        missing,
    })
}
