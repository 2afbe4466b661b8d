//! Experiment 1 of the paper: DPF, SDPF-ELBO and SDPF-PL on the linear-Gaussian model over
//! labelled ratios, lambda chosen on validation, repeated over seeds. Each finished run is saved
//! at once under `<out>/runs/` (the engine: `experiment::sweep`), so an interrupted sweep resumes
//! without redoing any.
use super::sweep;
pub use super::sweep::{Shard, SweepOptions};
use super::types::{select, RunKey, RunResult, SweepReport};
use crate::backend::{self, BackendChoice, BackendOptions};
use crate::data::kalman;
use crate::data::linear::{simulate, LinearSpec};
use crate::filter::{rmse, FilterConfig, Prior};
use crate::model::{KnownLinear, Model, NfDpf, NfDpfSpec, Proposal};
use crate::train::{self, Method, TrainConfig, TrainRun};
use serde::{Deserialize, Serialize};
use std::path::Path;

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

/// The batching of a sweep on `be` (its path resolved and built here, naming its adapter),
/// from the path's capabilities: `batch_runs` where given, else GPU_BATCH_RUNS with a run axis
/// on a hardware adapter and 1 on a software adapter (measured slower batched) or the CPU
/// path; where stages run inline (the CPU path) one run per core at a time.
pub fn choose_batching(be: &BackendOptions, batch_runs: Option<usize>) -> Result<Batching, String> {
    let path = backend::resolve(be, false, None);
    let bk = backend::build(be, path, false)?;
    let caps = path.capabilities(be);
    let k = match batch_runs {
        Some(k) => k,
        None if caps.run_axis && !caps.software_adapter => GPU_BATCH_RUNS,
        None => 1,
    };
    let workers = if caps.inline_stages && !caps.run_axis && k == 1 {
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

/// Progress of a sweep: (runs done, runs total, the run just finished or reused, reused).
pub type Progress<'a> = sweep::Progress<'a, RunResult>;

/// Run (or resume) the sweep, saving each run as it finishes; returns the report.
pub fn run_sweep(
    cfg: &LinearConfig,
    out: &Path,
    be: &BackendOptions,
    progress: &mut Progress,
) -> Result<SweepReport, String> {
    run_sweep_batched(cfg, out, be, 1, progress)
}

/// The report of a sweep and how many of its runs it covers.
pub type SweepOutcome = sweep::SweepOutcome<SweepReport>;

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
    let opts = SweepOptions::batched(batch_runs);
    Ok(run_sweep_with(cfg, out, be, opts, progress)?.report)
}

/// Experiment 1 as a sweep (`sweep::Experiment`): its configuration, the resolved path and
/// each (dim, seed)'s data.
struct LinearSweep<'a> {
    cfg: &'a LinearConfig,
    be: &'a BackendOptions,
    path: BackendChoice,
    caps: backend::Capabilities,
    seed_sets: Vec<((usize, u64), SeedData)>,
}

impl LinearSweep<'_> {
    fn seed_data_of(&self, key: &RunKey) -> &SeedData {
        &self
            .seed_sets
            .iter()
            .find(|(k, _)| *k == (key.dim, key.seed))
            .unwrap()
            .1
    }
}

impl sweep::Experiment for LinearSweep<'_> {
    type Key = RunKey;
    type Run = RunResult;
    type Trainer = Box<dyn crate::filter::Backend>;

    fn runs(&self) -> Vec<RunKey> {
        self.cfg.runs()
    }

    fn id(&self, key: &RunKey) -> String {
        key.id()
    }

    fn key_of<'r>(&self, run: &'r RunResult) -> &'r RunKey {
        &run.key
    }

    fn fingerprint(&self) -> serde_json::Value {
        self.cfg.run_fingerprint()
    }

    fn trainer(&self) -> Result<Self::Trainer, String> {
        backend::build(self.be, self.path, true)
    }

    fn trainer_name(&self, bk: &Self::Trainer) -> String {
        bk.name()
    }

    fn prepare(&mut self, keys: &[RunKey]) -> Result<(), String> {
        for key in keys {
            let sk = (key.dim, key.seed);
            if !self.seed_sets.iter().any(|(k, _)| *k == sk) {
                self.seed_sets
                    .push((sk, seed_data(self.cfg, key.dim, key.seed)));
            }
        }
        Ok(())
    }

    /// Runs of one dimension train side by side.
    fn together(&self, a: &RunKey, b: &RunKey) -> bool {
        a.dim == b.dim
    }

    fn train_group(
        &self,
        bk: &mut Self::Trainer,
        keys: &[RunKey],
    ) -> Result<Vec<Result<RunResult, String>>, String> {
        let sds: Vec<&SeedData> = keys.iter().map(|k| self.seed_data_of(k)).collect();
        run_batch(self.cfg, keys, &sds, bk.as_mut())
    }

    /// Without a run axis (the CPU path) each run may train on a backend of its own.
    fn workers_allowed(&self) -> bool {
        !self.caps.run_axis
    }

    fn worker(&self, work: &mut sweep::WorkerLoop<RunKey, RunResult>) -> Result<(), String> {
        let mut go = || {
            let mut wbk = if self.caps.inline_stages {
                backend::cpu_inline::<f32>(self.be)
            } else {
                backend::build(self.be, self.path, true)?
            };
            work(&mut |key: &RunKey| {
                run_batch(
                    self.cfg,
                    std::slice::from_ref(key),
                    &[self.seed_data_of(key)],
                    wbk.as_mut(),
                )
                .and_then(|mut v| v.pop().unwrap())
            });
            Ok(())
        };
        // where stages run inline each worker computes its runs on one thread of its own
        // (flushing denormals), with no per-stage hand-off to a shared pool
        if self.caps.inline_stages {
            crate::fpmode::flushing_pool(1, "sdpf-run").install(go)
        } else {
            go()
        }
    }
}

/// The sweep with its options (`sweep::run`): a shard trains its slice of the runs into
/// `out`'s layout (runs of other slices or earlier sweeps in the folder are reused as usual);
/// `report_only` trains nothing and reports over the finished runs present, so shards run
/// anywhere merge into one report. The report covers the runs present (of the slice, for a
/// shard).
pub fn run_sweep_with(
    cfg: &LinearConfig,
    out: &Path,
    be: &BackendOptions,
    opts: SweepOptions,
    progress: &mut Progress,
) -> Result<SweepOutcome, String> {
    cfg.validate()?;
    let t0 = std::time::Instant::now();
    let path = backend::resolve(be, true, None);
    let mut exp = LinearSweep {
        cfg,
        be,
        path,
        caps: path.capabilities(be),
        seed_sets: Vec::new(),
    };
    let swept = sweep::run(&mut exp, out, opts, progress)?;
    let kalman_rows = exp
        .seed_sets
        .iter()
        .map(|((dim, seed), sd)| (*dim, *seed, sd.kalman_test_rmse))
        .collect();
    let selected = select(&swept.runs);
    Ok(SweepOutcome {
        report: SweepReport {
            experiment: "linear".into(),
            config: serde_json::to_value(cfg).unwrap(),
            backend: swept.backend,
            version: env!("CARGO_PKG_VERSION").into(),
            wall_seconds: t0.elapsed().as_secs_f64(),
            runs: swept.runs,
            selected,
            kalman_test_rmse: kalman_rows,
        },
        total: swept.total,
        missing: swept.missing,
    })
}
