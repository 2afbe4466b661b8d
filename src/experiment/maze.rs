//! Experiment 2 (paper section 5.2): robot localisation in a maze from images and odometry,
//! the five methods over labelled ratios, lambdas and seeds as a sweep (`experiment::sweep`:
//! per-run files, resume, shards, report only), and the reference lines (the untrained filter,
//! dead reckoning).
use super::model_file::{DataRecord, MazeModelFile, Provenance};
use super::sweep::{self, SweepOptions, SweepOutcome};
pub use super::types::MazeRunKey;
use crate::backend::SharedBackend;
use crate::backend::{BackendChoice, BackendOptions};
use crate::maze::dpf::DpfConfig;
use crate::maze::model::{MazeNet, MazeNorm};
use crate::maze::train::{
    self as mtrain, dead_reckoning, label_mask, metrics, MazeCurvePoint, MazeMethod, MazeMetrics,
    MazeRecipe, MazeTrainConfig, EVAL_SEED,
};
use crate::maze::{simulate, Maze, MazeDataset, SimOptions};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct MazeConfig {
    /// Bundled maze (nav01, nav02, nav03); ignored when `data` is given.
    pub maze: String,
    /// A data file (`sdpf simulate maze`) instead of simulating.
    pub data: Option<PathBuf>,
    /// Train, validation and test trajectories (simulated), or the split proportions of `data`.
    pub split: [usize; 3],
    /// Steps per trajectory (simulated data).
    pub steps: usize,
    /// Seed of the simulated data set (one data set for all runs).
    pub data_seed: u64,
    pub ratios: Vec<f64>,
    pub seeds: Vec<u64>,
    pub methods: Vec<MazeMethod>,
    pub lambdas: Vec<f64>,
    pub particles: usize,
    pub epochs: usize,
    /// Trajectories per gradient step.
    pub batch: usize,
    pub lr: f64,
    pub ae_weight: f64,
    pub dropout: f64,
    pub kappa: f64,
    pub alpha: f64,
    pub pl_block: usize,
    /// Where the filter runs: `Cpu`, or `Gpu` (`DpfConfig::backend`); kept as
    /// `gpu: true/false` in files.
    #[serde(default = "cpu", rename = "gpu", with = "crate::backend::gpu_flag")]
    pub backend: BackendChoice,
    /// The GPU path's adapter: the first whose name contains this (`None`: the default one).
    /// Where the filter runs, not what it computes, so not part of the fingerprint.
    #[serde(skip)]
    pub adapter: Option<String>,
    /// The CPU path's gradient checkpointing (keep every K-th step of the tape; 0: all) and
    /// either path's memory bound on a block's filter: how the filter runs, not what it
    /// computes (the same values), so not part of the fingerprint.
    #[serde(skip)]
    pub checkpoint_every: usize,
    #[serde(skip)]
    pub tape_memory_gb: Option<f64>,
    /// Particles of the test evaluation (the untrained filter's and each trained run's), when
    /// not `particles`: the field evaluates a filter trained with few particles with many.
    #[serde(default)]
    pub test_particles: Option<usize>,
    /// Training choices beyond the paper's recipe (subsequences, pretraining, the mixture
    /// NLL, learning-rate decay).
    #[serde(default)]
    pub recipe: MazeRecipe,
    /// Scale of the measurement log-likelihood (`DpfConfig::loglik_scale`).
    #[serde(default = "crate::maze::dpf::one")]
    pub loglik_scale: f64,
}

/// The serde default of `MazeConfig::backend`.
fn cpu() -> BackendChoice {
    BackendChoice::Cpu
}

impl MazeConfig {
    /// The paper's setting: nav01, 2000 x 100 steps split 900:100:1000, 100 particles, seven
    /// ratios, 20 seeds, Adam 1e-3.
    pub fn paper() -> Self {
        MazeConfig {
            maze: "nav01".into(),
            data: None,
            split: [900, 100, 1000],
            steps: 100,
            data_seed: 0,
            ratios: vec![0.001, 0.005, 0.01, 0.05, 0.1, 0.5, 1.0],
            seeds: (0..20).collect(),
            methods: MazeMethod::ALL.to_vec(),
            lambdas: vec![0.01, 0.1, 1.0],
            particles: 100,
            epochs: 50,
            batch: 8,
            lr: 1e-3,
            ae_weight: 0.1,
            dropout: 0.2,
            kappa: 0.5,
            alpha: 0.5,
            pl_block: 10,
            backend: BackendChoice::Cpu,
            adapter: None,
            checkpoint_every: 0,
            tape_memory_gb: None,
            test_particles: None,
            recipe: MazeRecipe::default(),
            loglik_scale: 1.0,
        }
    }

    /// Under 20 minutes on a 2-core CPU, with the study's recipe (EXPERIMENTS.md, "What makes
    /// the maze filter localise"): 600 / 50 / 200 trajectories of 100 steps, 50 training and
    /// 1000 test particles, two ratios, one seed, one lambda, 8 epochs of batches of 4, 2000
    /// measurement-model pretraining steps, log-likelihood scale 3, cosine decay to 1e-5.
    pub fn reduced() -> Self {
        MazeConfig {
            split: [600, 50, 200],
            ratios: vec![0.01, 1.0],
            seeds: vec![0],
            lambdas: vec![0.1],
            particles: 50,
            epochs: 8,
            batch: 4,
            test_particles: Some(1000),
            recipe: MazeRecipe {
                pretrain_steps: 2000,
                lr_min: Some(1e-5),
                ..MazeRecipe::default()
            },
            loglik_scale: 3.0,
            ..Self::paper()
        }
    }

    /// What the reduced default gives up against the paper preset, in words.
    pub fn reduction(&self) -> String {
        let p = Self::paper();
        format!(
            "{} of {} training trajectories ({} validation, {} test), {} of {} ratios, {} of {} \
             seeds, {} of {} lambdas, N = {} of {} in training ({} at test), {} of {} epochs on \
             batches of {}",
            self.split[0],
            p.split[0],
            self.split[1],
            self.split[2],
            self.ratios.len(),
            p.ratios.len(),
            self.seeds.len(),
            p.seeds.len(),
            self.lambdas.len(),
            p.lambdas.len(),
            self.particles,
            p.particles,
            self.test_particles.unwrap_or(self.particles),
            self.epochs,
            p.epochs,
            self.batch
        )
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.particles == 0 {
            return Err("particle count must be at least 1, got 0".into());
        }
        if self.test_particles == Some(0) {
            return Err("--test-particles must be at least 1, got 0".into());
        }
        if let Some(r) = self.ratios.iter().find(|&&r| !(r > 0.0 && r <= 1.0)) {
            return Err(format!("labelled ratios must lie in (0, 1], got {r}"));
        }
        if self.ratios.is_empty() || self.seeds.is_empty() || self.methods.is_empty() {
            return Err("at least one ratio, seed and method are needed".into());
        }
        if self.methods.iter().any(|m| m.uses_lambda()) && self.lambdas.is_empty() {
            return Err("methods with an unsupervised term need at least one lambda".into());
        }
        if let Some(l) = self.lambdas.iter().find(|&&l| !(l.is_finite() && l >= 0.0)) {
            return Err(format!("lambdas must be finite and non-negative, got {l}"));
        }
        if !(self.loglik_scale > 0.0 && self.loglik_scale.is_finite()) {
            return Err(format!(
                "--loglik-scale must be positive, got {}",
                self.loglik_scale
            ));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(format!("learning rate must be positive, got {}", self.lr));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(format!("dropout must lie in [0, 1), got {}", self.dropout));
        }
        if !(self.ae_weight >= 0.0 && self.ae_weight.is_finite()) {
            return Err(format!(
                "auto-encoder weight must be non-negative, got {}",
                self.ae_weight
            ));
        }
        if let Some(m) = self.recipe.lr_min {
            if !(m >= 0.0 && m <= self.lr) {
                return Err(format!(
                    "--lr-min must lie in [0, lr = {}], got {m}",
                    self.lr
                ));
            }
        }
        if self.epochs == 0 || self.batch == 0 {
            return Err("epochs and batch must be at least 1".into());
        }
        if self.split[0] == 0 || self.split[1] == 0 || self.split[2] == 0 {
            return Err(format!(
                "train, validation and test need at least one trajectory each, got {:?}",
                self.split
            ));
        }
        if self.data.is_none() && self.steps == 0 {
            return Err("trajectories need at least one step".into());
        }
        Ok(())
    }

    /// Every run: DBPF and DBPF-vanilla once per (ratio, seed), the others once per lambda.
    pub fn runs(&self) -> Vec<MazeRunKey> {
        let mut v = Vec::new();
        for &method in &self.methods {
            for &ratio in &self.ratios {
                let lambdas = if method.uses_lambda() {
                    self.lambdas.clone()
                } else {
                    vec![0.0]
                };
                for &lambda in &lambdas {
                    for &seed in &self.seeds {
                        v.push(MazeRunKey {
                            method,
                            ratio,
                            lambda,
                            seed,
                        });
                    }
                }
            }
        }
        v
    }

    /// The settings a run's result depends on besides its key.
    fn fingerprint(&self) -> serde_json::Value {
        let mut f = serde_json::json!({
            "maze": self.maze, "data": self.data, "split": self.split, "steps": self.steps,
            "data_seed": self.data_seed, "particles": self.particles, "epochs": self.epochs,
            "batch": self.batch, "lr": self.lr, "ae_weight": self.ae_weight,
            "dropout": self.dropout, "kappa": self.kappa, "alpha": self.alpha,
            "pl_block": self.pl_block,
        });
        // only where set, so stores written without it still resume
        if let Some(n) = self.test_particles {
            f["test_particles"] = n.into();
        }
        if self.loglik_scale != 1.0 {
            f["loglik_scale"] = self.loglik_scale.into();
        }
        if !self.recipe.is_default() {
            f["recipe"] = serde_json::to_value(&self.recipe).expect("recipe serialises");
        }
        f
    }

    fn train_config(&self, key: &MazeRunKey) -> MazeTrainConfig {
        MazeTrainConfig {
            epochs: self.epochs,
            batch: self.batch,
            lr: self.lr,
            ae_weight: self.ae_weight,
            lambda: key.lambda,
            seed: key.seed,
            dpf: self.dpf(),
            block: self
                .batch
                .div_ceil(rayon::current_num_threads().max(1))
                .max(1),
            recipe: self.recipe.clone(),
        }
    }

    /// The filter of the test evaluation: `dpf()` with `test_particles` where set.
    pub fn test_dpf(&self) -> DpfConfig {
        DpfConfig {
            particles: self.test_particles.unwrap_or(self.particles),
            ..self.dpf()
        }
    }

    pub fn dpf(&self) -> DpfConfig {
        DpfConfig {
            particles: self.particles,
            kappa: self.kappa,
            alpha: self.alpha,
            pl_block: self.pl_block,
            dropout: self.dropout,
            backend: BackendOptions {
                backend: self.backend,
                adapter: self.adapter.clone(),
                checkpoint_every: self.checkpoint_every,
                tape_memory_gb: self.tape_memory_gb,
                profile: false,
            },
            loglik_scale: self.loglik_scale,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct MazeRunResult {
    pub key: MazeRunKey,
    pub initial_val: MazeMetrics,
    pub best_val: MazeMetrics,
    pub best_epoch: usize,
    pub test: MazeMetrics,
    /// Test position RMSE over trajectories at each step.
    #[serde(default)]
    pub test_pos_by_step: Vec<f64>,
    /// Mean over test trajectories of the weights' effective sample size at each step (how
    /// sharply the likelihood tells the particles apart: N for uniform weights, 1 for one).
    #[serde(default)]
    pub test_ess_by_step: Vec<f64>,
    pub labels: usize,
    pub seconds: f64,
    pub curve: Vec<MazeCurvePoint>,
}

/// The lambda chosen for one (method, ratio) and the test metrics over seeds at it.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct MazeSelected {
    pub method: MazeMethod,
    pub ratio: f64,
    pub lambda: f64,
    /// Mean over seeds of the best validation position RMSE per lambda tried.
    pub val_by_lambda: Vec<(f64, f64)>,
    pub test_pos_rmse: Vec<f64>,
    pub test_heading_rmse: Vec<f64>,
    /// Over steps t >= T / 2, and at the last step.
    #[serde(default)]
    pub test_pos_rmse_late: Vec<f64>,
    #[serde(default)]
    pub test_pos_rmse_last: Vec<f64>,
    #[serde(default)]
    pub test_heading_rmse_last: Vec<f64>,
    pub seeds: Vec<u64>,
}

/// Everything `results.json` holds and the report draws from.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MazeReport {
    pub experiment: String,
    pub config: MazeConfig,
    pub backend: String,
    pub version: String,
    pub wall_seconds: f64,
    pub runs: Vec<MazeRunResult>,
    pub selected: Vec<MazeSelected>,
    /// The untrained filter (each seed's initialisation) on the test split: (seed, metrics).
    pub untrained_test: Vec<(u64, MazeMetrics)>,
    /// Dead reckoning from the true start pose with the noisy odometry.
    pub dead_reckoning_test: MazeMetrics,
    pub dead_reckoning_val: MazeMetrics,
    /// Dead reckoning's test position RMSE at each step.
    #[serde(default)]
    pub dead_reckoning_test_by_step: Vec<f64>,
}

/// Choose lambda per (method, ratio) by the mean best validation position RMSE over seeds
/// (non-finite values count as worst).
pub fn select(runs: &[MazeRunResult]) -> Vec<MazeSelected> {
    let mean = |v: &[f64]| {
        if v.iter().any(|x| !x.is_finite()) {
            f64::INFINITY
        } else {
            v.iter().sum::<f64>() / v.len().max(1) as f64
        }
    };
    sweep::select_lambda(
        runs,
        |r| (r.key.method, r.key.ratio),
        |r| r.key.lambda,
        |r| r.key.seed,
        |r| r.best_val.pos_rmse,
        mean,
    )
    .into_iter()
    .map(|c| {
        let ((method, ratio), at) = (c.group, &c.chosen);
        MazeSelected {
            method,
            ratio,
            lambda: c.lambda,
            test_pos_rmse: at.iter().map(|r| r.test.pos_rmse).collect(),
            test_heading_rmse: at.iter().map(|r| r.test.heading_rmse).collect(),
            test_pos_rmse_late: at.iter().map(|r| r.test.pos_rmse_late).collect(),
            test_pos_rmse_last: at.iter().map(|r| r.test.pos_rmse_last).collect(),
            test_heading_rmse_last: at.iter().map(|r| r.test.heading_rmse_last).collect(),
            seeds: at.iter().map(|r| r.key.seed).collect(),
            val_by_lambda: c.val_by_lambda,
        }
    })
    .collect()
}

/// The train, validation and test splits of a configuration.
pub fn load_data(cfg: &MazeConfig) -> Result<(MazeDataset, MazeDataset, MazeDataset), String> {
    let d = match &cfg.data {
        Some(p) => MazeDataset::load(p).map_err(|e| e.to_string())?,
        None => {
            let maze = Maze::load(&cfg.maze).map_err(|e| e.to_string())?;
            let n: usize = cfg.split.iter().sum();
            simulate(&maze, n, cfg.steps, cfg.data_seed, SimOptions::default())
        }
    };
    let parts = d.split_with(cfg.split);
    if parts.0.n_traj == 0 || parts.1.n_traj == 0 || parts.2.n_traj == 0 {
        return Err(format!(
            "the data set's {} trajectories split {:?} leave an empty part ({} / {} / {})",
            d.n_traj, cfg.split, parts.0.n_traj, parts.1.n_traj, parts.2.n_traj
        ));
    }
    Ok(parts)
}

/// Progress of a sweep: (runs done, runs total, the run just finished or reused, reused).
pub type Progress<'a> = sweep::Progress<'a, MazeRunResult>;

/// Run (or resume) the sweep in `out`, saving each run as it finishes, and the trained model
/// of every run at the largest ratio and first seed to `out/models/ID.json`.
pub fn run_sweep(
    cfg: &MazeConfig,
    out: &Path,
    progress: &mut Progress,
) -> Result<MazeReport, String> {
    run_sweep_with(cfg, out, 1, progress)
}

/// `run_sweep` training up to `batch_runs` consecutive unfinished runs side by side (all runs
/// share the data, the maze and the shapes). On the GPU path the group trains in lock step
/// (`maze::train::train_runs`): each training block is one pass of the driver's run axis over
/// the runs still training, its kernels dispatched once per filter step for all of them, and
/// validation and test use the pool's one-run backends. On the CPU path each run trains on its
/// own thread. Every run's result is the one it gets alone: a run's arithmetic does not
/// depend on what trains beside it.
pub fn run_sweep_with(
    cfg: &MazeConfig,
    out: &Path,
    batch_runs: usize,
    progress: &mut Progress,
) -> Result<MazeReport, String> {
    Ok(run_sweep_opts(cfg, out, SweepOptions::batched(batch_runs), progress)?.report)
}

/// The sweep with its options (`sweep::run`; `workers` is not used: runs side by side are
/// `batch_runs`): a shard trains its slice of the runs, `report_only` trains nothing and
/// reports over the finished runs present.
pub fn run_sweep_opts(
    cfg: &MazeConfig,
    out: &Path,
    opts: SweepOptions,
    progress: &mut Progress,
) -> Result<SweepOutcome<MazeReport>, String> {
    if opts.batch_runs == 0 {
        return Err("--batch-runs must be at least 1, got 0".into());
    }
    cfg.validate()?;
    let t0 = std::time::Instant::now();
    let (train, val, test) = load_data(cfg)?;
    // every ratio must label at least one training step
    for &r in &cfg.ratios {
        label_mask(train.n_traj, train.t_len, r, 0)?;
    }
    // the recipe against the data now, not in the first run after the untrained evaluation
    cfg.recipe.check(train.t_len)?;
    let norm = MazeNorm::from_train(&train);
    let mut exp = MazeSweep {
        cfg,
        out,
        models: out.join("models"),
        norm,
        net: MazeNet::new(),
        dpf: cfg.test_dpf(),
        block: cfg
            .batch
            .div_ceil(rayon::current_num_threads().max(1))
            .max(1),
        run_axis: cfg
            .backend
            .capabilities(&BackendOptions::default())
            .run_axis,
        untrained: Vec::new(),
        train,
        val,
        test,
    };
    let swept = sweep::run(&mut exp, out, opts, progress)?;
    let selected = select(&swept.runs);
    let (val, test) = (&exp.val, &exp.test);
    Ok(SweepOutcome {
        report: MazeReport {
            experiment: "maze".into(),
            config: cfg.clone(),
            backend: swept.backend,
            version: env!("CARGO_PKG_VERSION").into(),
            wall_seconds: t0.elapsed().as_secs_f64(),
            runs: swept.runs,
            selected,
            untrained_test: exp.untrained,
            dead_reckoning_test: metrics(&dead_reckoning(test), test),
            dead_reckoning_val: metrics(&dead_reckoning(val), val),
            dead_reckoning_test_by_step: mtrain::pos_rmse_by_step(&dead_reckoning(test), test),
        },
        total: swept.total,
        missing: swept.missing,
    })
}

/// Experiment 2 as a sweep (`sweep::Experiment`): its configuration, the data and network
/// every run shares, and the untrained filter's test metrics.
struct MazeSweep<'a> {
    cfg: &'a MazeConfig,
    out: &'a Path,
    models: PathBuf,
    train: MazeDataset,
    val: MazeDataset,
    test: MazeDataset,
    norm: MazeNorm,
    net: MazeNet,
    /// The filter of the test evaluation.
    dpf: DpfConfig,
    block: usize,
    /// The path trains several runs in one pass (the GPU path): a group of runs side by side
    /// trains in lock step on one backend (`train_together`).
    run_axis: bool,
    untrained: Vec<(u64, MazeMetrics)>,
}

/// A run's settings for training.
struct RunPlan {
    mask: Vec<bool>,
    tc: MazeTrainConfig,
    start: std::time::Instant,
}

/// One epoch's line of a run's log.
fn log_epoch(log: &mut std::fs::File, pt: &MazeCurvePoint) {
    {
        use std::io::Write;
        // the log is for watching only: a failed write loses nothing
        let _ = writeln!(
            log,
            "epoch {:>4}  train loss {:>10.4}  val position RMSE {:>7.2} \
             (last step {:>7.2})  heading {:.3}  {:>7.1} s",
            pt.epoch,
            pt.train_loss,
            pt.val.pos_rmse,
            pt.val.pos_rmse_last,
            pt.val.heading_rmse,
            pt.seconds
        );
    }
}

impl MazeSweep<'_> {
    /// Train one run and measure it on the test split.
    fn train_one(&self, key: &MazeRunKey) -> Result<MazeRunResult, String> {
        let (plan, mut log) = self.plan(key)?;
        let (net, norm, train) = (&self.net, &self.norm, &self.train);
        let res = mtrain::train(
            net,
            norm,
            train,
            &self.val,
            &plan.mask,
            key.method,
            &plan.tc,
            &mut |pt| log_epoch(&mut log, pt),
        )
        .map_err(|e| format!("run {}: {e}", key.id()))?;
        self.test_run(key, &plan, res)
    }

    /// Train runs in lock step through the driver's run axis on `stage` (the GPU path's
    /// backend, its kernels dispatched once per step for all of them), then test each.
    fn train_together(
        &self,
        keys: &[MazeRunKey],
        stage: SharedBackend,
    ) -> Vec<Result<MazeRunResult, String>> {
        // the runs whose setup failed keep their error; the others train together
        let (mut live, mut logs, mut failed) = (vec![], vec![], vec![]);
        for k in keys {
            match self.plan(k) {
                Ok((p, l)) => {
                    live.push(p);
                    logs.push(l);
                    failed.push(None);
                }
                Err(e) => failed.push(Some(e)),
            }
        }
        let ok: Vec<usize> = (0..keys.len()).filter(|&i| failed[i].is_none()).collect();
        let specs: Vec<mtrain::MazeRunSpec> = ok
            .iter()
            .zip(&live)
            .map(|(&i, p)| mtrain::MazeRunSpec {
                mask: &p.mask,
                method: keys[i].method,
                cfg: p.tc.clone(),
            })
            .collect();
        let res = mtrain::train_runs(
            &self.net,
            &self.norm,
            &self.train,
            &self.val,
            &specs,
            &mut |j, pt| log_epoch(&mut logs[j], pt),
            Some(stage),
        );
        drop(specs);
        // the tests side by side, each on the pool's workspaces
        let tested: Vec<Result<MazeRunResult, String>> = std::thread::scope(|s| {
            let hs: Vec<_> = ok
                .iter()
                .zip(live.iter().zip(res))
                .map(|(&i, (plan, r))| {
                    let key = &keys[i];
                    s.spawn(move || {
                        let r = r.map_err(|e| format!("run {}: {e}", key.id()))?;
                        self.test_run(key, plan, r)
                    })
                })
                .collect();
            hs.into_iter()
                .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
                .collect()
        });
        let mut tested = tested.into_iter();
        failed
            .into_iter()
            .map(|e| match e {
                Some(e) => Err(e),
                None => tested.next().expect("one result per run that trained"),
            })
            .collect()
    }

    /// The options the GPU path's backends are made with.
    fn device_options(&self) -> BackendOptions {
        self.cfg.dpf().backend
    }

    /// A run's label mask and training settings, and its epoch log (one line per epoch, for
    /// following a long run with `tail -f`).
    fn plan(&self, key: &MazeRunKey) -> Result<(RunPlan, std::fs::File), String> {
        let train = &self.train;
        let start = std::time::Instant::now();
        let mask = label_mask(train.n_traj, train.t_len, key.ratio, key.seed)?;
        let tc = self.cfg.train_config(key);
        let log_path = self
            .out
            .join("runs")
            .join(format!("{}.epochs.log", key.id()));
        let log =
            std::fs::File::create(&log_path).map_err(|e| format!("{}: {e}", log_path.display()))?;
        Ok((RunPlan { mask, tc, start }, log))
    }

    /// A trained run measured on the test split; the model of a run at the largest ratio and
    /// first seed is saved.
    fn test_run(
        &self,
        key: &MazeRunKey,
        plan: &RunPlan,
        res: mtrain::MazeTrainResult,
    ) -> Result<MazeRunResult, String> {
        let (cfg, net, norm, test) = (self.cfg, &self.net, &self.norm, &self.test);
        let (mask, start) = (&plan.mask, plan.start);
        let (xhat, ess) = mtrain::estimate_with_ess(
            net,
            &res.params,
            norm,
            test,
            &self.dpf,
            self.block,
            EVAL_SEED,
        )
        .map_err(|e| format!("run {} (test): {e}", key.id()))?;
        let (test_m, by_step) = (metrics(&xhat, test), mtrain::pos_rmse_by_step(&xhat, test));
        let r = MazeRunResult {
            key: *key,
            initial_val: res.curve[0].val,
            best_val: res.best_val,
            best_epoch: res.best_epoch,
            test: test_m,
            test_pos_by_step: by_step,
            test_ess_by_step: mtrain::mean_by_step(&ess, test.t_len),
            labels: mask.iter().filter(|&&m| m).count(),
            seconds: start.elapsed().as_secs_f64(),
            curve: res.curve,
        };
        let max_ratio = cfg.ratios.iter().copied().fold(0.0, f64::max);
        if key.ratio == max_ratio && key.seed == cfg.seeds[0] {
            self.model_file(&r, res.params)?
                .save(&self.models.join(format!("{}.json", key.id())))?;
        }
        Ok(r)
    }

    /// The model file of a trained run, with its provenance: the settings the run depends on
    /// and its key, the data file (where not simulated), the metrics.
    fn model_file(&self, r: &MazeRunResult, params: Vec<f32>) -> Result<MazeModelFile, String> {
        let cfg = self.cfg;
        let mut settings = cfg.fingerprint();
        settings["run"] = serde_json::to_value(r.key).map_err(|e| e.to_string())?;
        let data = match &cfg.data {
            Some(p) => vec![DataRecord::of_file(
                "train",
                p,
                self.train.n_traj,
                self.train.t_len,
                r.labels,
            )?],
            None => vec![],
        };
        let metrics = serde_json::json!({
            "best_val": r.best_val, "best_epoch": r.best_epoch, "test": r.test,
            "labels": r.labels,
        });
        Ok(MazeModelFile::new(
            self.net.clone(),
            self.norm.clone(),
            self.dpf.clone(),
            Some(r.key),
            params,
            Provenance::new(vec![], settings, data, metrics),
        ))
    }
}

impl sweep::Experiment for MazeSweep<'_> {
    type Key = MazeRunKey;
    type Run = MazeRunResult;
    /// Each group makes its own stage (on the GPU path).
    type Trainer = ();

    fn runs(&self) -> Vec<MazeRunKey> {
        self.cfg.runs()
    }

    fn id(&self, key: &MazeRunKey) -> String {
        key.id()
    }

    fn key_of<'r>(&self, run: &'r MazeRunResult) -> &'r MazeRunKey {
        &run.key
    }

    fn fingerprint(&self) -> serde_json::Value {
        self.cfg.fingerprint()
    }

    fn trainer(&self) -> Result<(), String> {
        Ok(())
    }

    fn trainer_name(&self, _: &()) -> String {
        if self.cfg.backend.is_gpu() {
            crate::backend::gpu_adapter_summary(&self.device_options())
                .map_or_else(|_| "gpu".into(), |a| format!("gpu ({a})"))
        } else {
            "cpu".into()
        }
    }

    /// The models folder and the untrained filter (each seed's initialisation) on the test
    /// split.
    fn prepare(&mut self, _keys: &[MazeRunKey]) -> Result<(), String> {
        let models = &self.models;
        std::fs::create_dir_all(models).map_err(|e| format!("{}: {e}", models.display()))?;
        for &seed in &self.cfg.seeds {
            let p = self.net.init_params(seed);
            let m = mtrain::evaluate(
                &self.net, &p, &self.norm, &self.test, &self.dpf, self.block, EVAL_SEED,
            )?;
            self.untrained.push((seed, m));
        }
        Ok(())
    }

    /// On the CPU path runs may train on threads of their own, a run at a time each.
    fn workers_allowed(&self) -> bool {
        !self.run_axis
    }

    fn worker(
        &self,
        work: &mut sweep::WorkerLoop<MazeRunKey, MazeRunResult>,
    ) -> Result<(), String> {
        work(&mut |key: &MazeRunKey| self.train_one(key));
        Ok(())
    }

    /// With a run axis the group trains in lock step on one stage; otherwise one thread per
    /// run.
    fn train_group(
        &self,
        _: &mut (),
        keys: &[MazeRunKey],
    ) -> Result<Vec<Result<MazeRunResult, String>>, String> {
        if let [key] = keys {
            return Ok(vec![self.train_one(key)]);
        }
        if self.run_axis {
            let stage = crate::backend::gpu_shared(&self.device_options())?;
            return Ok(self.train_together(keys, stage));
        }
        Ok(std::thread::scope(|s| {
            let hs: Vec<_> = keys
                .iter()
                .map(|key| s.spawn(move || self.train_one(key)))
                .collect();
            hs.into_iter()
                .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
                .collect()
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::maze::train::MazeCurvePoint;

    #[test]
    fn presets_and_run_keys() {
        let d = MazeConfig::reduced();
        d.validate().unwrap();
        // one lambda: every method once per (ratio, seed)
        assert_eq!(d.runs().len(), 5 * 2);
        let p = MazeConfig::paper();
        p.validate().unwrap();
        assert_eq!(p.runs().len(), (2 + 3 * 3) * 7 * 20);
        assert_eq!(p.split, [900, 100, 1000]);
        let ids: std::collections::HashSet<String> = p.runs().iter().map(|k| k.id()).collect();
        assert_eq!(ids.len(), p.runs().len(), "run ids are unique");
        let bad = MazeConfig {
            ratios: vec![0.0],
            ..MazeConfig::reduced()
        };
        assert!(bad.validate().unwrap_err().contains("(0, 1]"));
        let bad = MazeConfig {
            particles: 0,
            ..MazeConfig::reduced()
        };
        assert!(bad.validate().unwrap_err().contains("particle count"));
        let bad = MazeConfig {
            test_particles: Some(0),
            ..MazeConfig::reduced()
        };
        assert!(bad.validate().unwrap_err().contains("--test-particles"));
    }

    fn run(method: MazeMethod, lambda: f64, seed: u64, val: f64, test: f64) -> MazeRunResult {
        let m = |p| MazeMetrics {
            pos_rmse: p,
            heading_rmse: 1.0,
            ..Default::default()
        };
        MazeRunResult {
            key: MazeRunKey {
                method,
                ratio: 0.1,
                lambda,
                seed,
            },
            initial_val: m(500.0),
            best_val: m(val),
            best_epoch: 1,
            test: m(test),
            test_pos_by_step: vec![],
            test_ess_by_step: vec![],
            labels: 1,
            seconds: 0.0,
            curve: vec![MazeCurvePoint {
                epoch: 0,
                train_loss: 0.0,
                val: m(500.0),
                seconds: 0.0,
            }],
        }
    }

    #[test]
    fn lambda_is_chosen_by_mean_validation_and_nan_is_worst() {
        let runs = vec![
            run(MazeMethod::SdbpfPl, 0.1, 0, 200.0, 210.0),
            run(MazeMethod::SdbpfPl, 0.1, 1, 220.0, 230.0),
            run(MazeMethod::SdbpfPl, 1.0, 0, 190.0, 180.0),
            run(MazeMethod::SdbpfPl, 1.0, 1, f64::NAN, 170.0),
            run(MazeMethod::Dbpf, 0.0, 0, 300.0, 310.0),
        ];
        let sel = select(&runs);
        let pl = sel
            .iter()
            .find(|s| s.method == MazeMethod::SdbpfPl)
            .unwrap();
        assert_eq!(pl.lambda, 0.1);
        assert_eq!(pl.test_pos_rmse, vec![210.0, 230.0]);
        assert_eq!(pl.seeds, vec![0, 1]);
        let d = sel.iter().find(|s| s.method == MazeMethod::Dbpf).unwrap();
        assert_eq!((d.lambda, d.test_pos_rmse.clone()), (0.0, vec![310.0]));
    }
}
