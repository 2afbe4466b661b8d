//! Training the maze DPF: the five methods, Adam over mini-batches of trajectories (blocks of
//! each batch in parallel), validation after every epoch with the best parameters kept, and
//! the evaluation metrics (position RMSE in maze units, heading RMSE in radians).
use super::dpf::{run_block, run_blocks, Block, DpfConfig, LossParts, LossWeights, WorkspacePool};
use super::model::{MazeNet, MazeNorm};
use super::sim::{motion_model, MazeDataset};
use crate::train::Adam;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The five methods of the paper's Experiment 2.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum MazeMethod {
    /// Supervised + auto-encoder.
    Dbpf,
    /// Supervised only.
    DbpfVanilla,
    /// Supervised + lambda x ELBO + auto-encoder.
    SdbpfElbo,
    /// Supervised + lambda x PL + auto-encoder.
    SdbpfPl,
    /// Supervised + lambda x PL.
    SdbpfPlVanilla,
}

impl MazeMethod {
    pub const ALL: [MazeMethod; 5] = [
        MazeMethod::Dbpf,
        MazeMethod::DbpfVanilla,
        MazeMethod::SdbpfElbo,
        MazeMethod::SdbpfPl,
        MazeMethod::SdbpfPlVanilla,
    ];
    pub fn name(&self) -> &'static str {
        match self {
            MazeMethod::Dbpf => "DBPF",
            MazeMethod::DbpfVanilla => "DBPF-vanilla",
            MazeMethod::SdbpfElbo => "SDBPF-ELBO",
            MazeMethod::SdbpfPl => "SDBPF-PL",
            MazeMethod::SdbpfPlVanilla => "SDBPF-PL-vanilla",
        }
    }
    /// The command-line spelling.
    pub fn key(&self) -> &'static str {
        match self {
            MazeMethod::Dbpf => "dbpf",
            MazeMethod::DbpfVanilla => "dbpf-vanilla",
            MazeMethod::SdbpfElbo => "sdbpf-elbo",
            MazeMethod::SdbpfPl => "sdbpf-pl",
            MazeMethod::SdbpfPlVanilla => "sdbpf-pl-vanilla",
        }
    }
    pub fn uses_lambda(&self) -> bool {
        matches!(
            self,
            MazeMethod::SdbpfElbo | MazeMethod::SdbpfPl | MazeMethod::SdbpfPlVanilla
        )
    }
    pub fn uses_ae(&self) -> bool {
        matches!(
            self,
            MazeMethod::Dbpf | MazeMethod::SdbpfElbo | MazeMethod::SdbpfPl
        )
    }
    /// The loss weights for a given lambda and auto-encoder weight.
    pub fn weights(&self, lambda: f64, ae: f64) -> LossWeights {
        LossWeights {
            sup: 1.0,
            elbo: if *self == MazeMethod::SdbpfElbo {
                lambda
            } else {
                0.0
            },
            pl: if matches!(self, MazeMethod::SdbpfPl | MazeMethod::SdbpfPlVanilla) {
                lambda
            } else {
                0.0
            },
            ae: if self.uses_ae() { ae } else { 0.0 },
            nll_std: None,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MazeTrainConfig {
    pub epochs: usize,
    /// Trajectories per gradient step.
    pub batch: usize,
    pub lr: f64,
    /// Weight of the auto-encoder loss (methods with AE).
    pub ae_weight: f64,
    pub lambda: f64,
    /// Seed of the initialisation, the batch order, the filter noise and the dropout masks.
    pub seed: u64,
    pub dpf: DpfConfig,
    /// Trajectories per parallel block (memory: about 10 MB per trajectory of 100 steps and
    /// 100 particles while training).
    pub block: usize,
    /// How the filter is trained beyond the paper's recipe (all off by default).
    #[serde(default)]
    pub recipe: MazeRecipe,
}

/// Training choices beyond the paper's recipe (full trajectories, the MSE of the estimate, a
/// constant learning rate); the default is the paper's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MazeRecipe {
    /// Train on a random subsequence of this many steps of every trajectory, drawn anew each
    /// epoch, its particles started around the true pose of its first step (`window_init_std`);
    /// 0: whole trajectories from global localisation.
    pub window: usize,
    /// Standard deviations (x, y, heading) of the initial particles of a subsequence.
    pub window_init_std: [f32; 3],
    /// Adam steps of measurement-model pretraining on (image, pose) pairs before the
    /// end-to-end training (`maze::pretrain`); 0: none.
    pub pretrain_steps: usize,
    /// Supervised loss: the negative log of a Gaussian mixture over the particles with these
    /// standard deviations (position, heading) instead of the MSE of the estimate.
    pub nll_std: Option<[f64; 2]>,
    /// Cosine decay of the learning rate from `lr` to this over the training; `None`: constant.
    pub lr_min: Option<f64>,
}

impl Default for MazeRecipe {
    fn default() -> Self {
        MazeRecipe {
            window: 0,
            window_init_std: [30.0, 30.0, 0.3],
            pretrain_steps: 0,
            nll_std: None,
            lr_min: None,
        }
    }
}

impl MazeRecipe {
    pub fn is_default(&self) -> bool {
        *self == MazeRecipe::default()
    }
    /// An error naming the bad setting, for training trajectories of `t_len` steps.
    pub fn check(&self, t_len: usize) -> Result<(), String> {
        if self.window > t_len {
            return Err(format!(
                "subsequence length {} exceeds the training trajectories' {t_len} steps",
                self.window
            ));
        }
        if let Some([a, b]) = self.nll_std {
            if !(a > 0.0 && b > 0.0 && a.is_finite() && b.is_finite()) {
                return Err(format!(
                    "mixture NLL standard deviations must be positive, got {a}, {b}"
                ));
            }
        }
        if self.window_init_std.iter().any(|v| v.is_nan() || *v < 0.0) {
            return Err(format!(
                "subsequence start standard deviations must be non-negative, got {:?}",
                self.window_init_std
            ));
        }
        Ok(())
    }
    /// One line naming the choices that differ from the paper's recipe.
    pub fn describe(&self) -> String {
        let mut v = Vec::new();
        if self.window > 0 {
            let s = self.window_init_std;
            v.push(format!(
                "{}-step subsequences (start std {} {} {})",
                self.window, s[0], s[1], s[2]
            ));
        }
        if self.pretrain_steps > 0 {
            v.push(format!(
                "{} measurement-model pretraining steps",
                self.pretrain_steps
            ));
        }
        if let Some([a, b]) = self.nll_std {
            v.push(format!("mixture NLL supervision (std {a}, {b})"));
        }
        if let Some(m) = self.lr_min {
            v.push(format!("cosine learning-rate decay to {m}"));
        }
        if v.is_empty() {
            "the paper's recipe".into()
        } else {
            v.join(", ")
        }
    }
}

impl Default for MazeTrainConfig {
    fn default() -> Self {
        MazeTrainConfig {
            epochs: 10,
            batch: 8,
            lr: 1e-3,
            ae_weight: 0.1,
            lambda: 1.0,
            seed: 0,
            dpf: DpfConfig::default(),
            block: 4,
            recipe: MazeRecipe::default(),
        }
    }
}

/// Position RMSE (Euclidean, maze units) and heading RMSE (wrapped, radians) over all steps,
/// over the second half of the steps (t >= T / 2, where a filter that localises has converged
/// and dead reckoning has drifted) and at the last step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MazeMetrics {
    pub pos_rmse: f64,
    pub heading_rmse: f64,
    #[serde(default)]
    pub pos_rmse_late: f64,
    #[serde(default)]
    pub pos_rmse_last: f64,
    #[serde(default)]
    pub heading_rmse_last: f64,
}

/// Squared position and wrapped heading errors of one estimate.
fn sq_errors(e: &[f64; 3], s: &[f32; 3]) -> (f64, f64) {
    let p = (e[0] - s[0] as f64).powi(2) + (e[1] - s[1] as f64).powi(2);
    let d = e[2] - s[2] as f64;
    let d = (d + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    (p, d * d)
}

/// Metrics of estimates [traj][t] against the data set's states.
pub fn metrics(xhat: &[[f64; 3]], data: &MazeDataset) -> MazeMetrics {
    assert_eq!(xhat.len(), data.states.len());
    let t_len = data.t_len.max(1);
    let (mut p, mut h) = (0.0, 0.0);
    let (mut pl, mut nl) = (0.0, 0usize);
    let (mut plast, mut hlast) = (0.0, 0.0);
    for (k, (e, s)) in xhat.iter().zip(&data.states).enumerate() {
        let (ep, eh) = sq_errors(e, s);
        p += ep;
        h += eh;
        let t = k % t_len;
        if t >= t_len / 2 {
            pl += ep;
            nl += 1;
        }
        if t == t_len - 1 {
            plast += ep;
            hlast += eh;
        }
    }
    let n = xhat.len().max(1) as f64;
    let nt = (xhat.len() / t_len).max(1) as f64;
    MazeMetrics {
        pos_rmse: (p / n).sqrt(),
        heading_rmse: (h / n).sqrt(),
        pos_rmse_late: (pl / nl.max(1) as f64).sqrt(),
        pos_rmse_last: (plast / nt).sqrt(),
        heading_rmse_last: (hlast / nt).sqrt(),
    }
}

/// The position RMSE over trajectories at each step t (the per-step error curve).
pub fn pos_rmse_by_step(xhat: &[[f64; 3]], data: &MazeDataset) -> Vec<f64> {
    assert_eq!(xhat.len(), data.states.len());
    let sq: Vec<f64> = xhat
        .iter()
        .zip(&data.states)
        .map(|(e, s)| sq_errors(e, s).0)
        .collect();
    mean_by_step(&sq, data.t_len)
        .iter()
        .map(|v| v.sqrt())
        .collect()
}

/// Dead reckoning: the motion model's mean from the true start pose with the noisy odometry.
pub fn dead_reckoning(data: &MazeDataset) -> Vec<[f64; 3]> {
    let mut out = Vec::with_capacity(data.states.len());
    for i in 0..data.n_traj {
        let mut x = data.state(i, 0);
        for t in 0..data.t_len {
            if t > 0 {
                x = motion_model(x, data.action(i, t));
            }
            out.push([x[0] as f64, x[1] as f64, x[2] as f64]);
        }
    }
    out
}

/// The filter's estimates over a whole data set (no dropout), blocks in parallel; the filter
/// noise depends on `seed` and the trajectory index only.
pub fn estimate(
    net: &MazeNet,
    p: &[f32],
    norm: &MazeNorm,
    data: &MazeDataset,
    dpf: &DpfConfig,
    block: usize,
    seed: u64,
) -> Result<Vec<[f64; 3]>, String> {
    Ok(estimate_with_ess(net, p, norm, data, dpf, block, seed)?.0)
}

/// Estimates and effective sample sizes, per (trajectory, step).
type EstimateEss = (Vec<[f64; 3]>, Vec<f64>);

/// `estimate` and the effective sample size of the weights per (trajectory, step).
pub fn estimate_with_ess(
    net: &MazeNet,
    p: &[f32],
    norm: &MazeNorm,
    data: &MazeDataset,
    dpf: &DpfConfig,
    block: usize,
    seed: u64,
) -> Result<EstimateEss, String> {
    let block = block.max(1);
    let idx: Vec<usize> = (0..data.n_traj).collect();
    let parts: Vec<Result<EstimateEss, String>> = idx
        .par_chunks(block)
        .map(|trajs| {
            let blk = Block {
                data,
                trajs,
                mask: None,
                b_all: data.n_traj,
                n_lab_all: 0,
                seed,
                traj0: trajs[0],
                dropout_seed: None,
                init_std: None,
            };
            let w = LossWeights::default();
            POOL.with_cfg(dpf, |ws| {
                let st = ws.gpu.clone();
                run_block(net, p, norm, dpf, &blk, &w, None, false, st).map(|o| (o.xhat, o.ess))
            })
        })
        .collect();
    let mut out = Vec::with_capacity(data.states.len());
    let mut ess = Vec::with_capacity(data.states.len());
    for r in parts {
        let (x, e) = r?;
        out.extend(x);
        ess.extend(e);
    }
    Ok((out, ess))
}

/// The mean over trajectories at each step of per-(trajectory, step) values.
pub fn mean_by_step(v: &[f64], t_len: usize) -> Vec<f64> {
    let t_len = t_len.max(1);
    let mut acc = vec![0.0; t_len];
    for (k, x) in v.iter().enumerate() {
        acc[k % t_len] += x;
    }
    let nt = (v.len() / t_len).max(1) as f64;
    acc.iter().map(|a| a / nt).collect()
}

/// Metrics of the filter on a data set.
pub fn evaluate(
    net: &MazeNet,
    p: &[f32],
    norm: &MazeNorm,
    data: &MazeDataset,
    dpf: &DpfConfig,
    block: usize,
    seed: u64,
) -> Result<MazeMetrics, String> {
    Ok(metrics(
        &estimate(net, p, norm, data, dpf, block, seed)?,
        data,
    ))
}

/// The workspaces of the f32 blocks (evaluation and training).
static POOL: std::sync::LazyLock<WorkspacePool> = std::sync::LazyLock::new(WorkspacePool::default);

/// Seed of the validation and test filter noise (the same for every run, so runs compare).
pub const EVAL_SEED: u64 = 0x5eed_e7a1;

/// The fixed label mask over the training steps; an error when the ratio is outside (0, 1] or
/// labels no step at all.
pub fn label_mask(n_traj: usize, t_len: usize, ratio: f64, seed: u64) -> Result<Vec<bool>, String> {
    if !(ratio > 0.0 && ratio <= 1.0) {
        return Err(format!("labelled ratio must lie in (0, 1], got {ratio}"));
    }
    let total = n_traj * t_len;
    if (ratio * total as f64).round() < 1.0 {
        return Err(format!(
            "labelled ratio {ratio} labels no step of the {total} training steps \
             ({n_traj} trajectories x {t_len}); use a larger ratio or more trajectories"
        ));
    }
    crate::train::label_mask(n_traj, t_len, ratio, seed)
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MazeCurvePoint {
    pub epoch: usize,
    /// Mean training loss over the epoch's batches (0 for epoch 0: before training).
    pub train_loss: f64,
    pub val: MazeMetrics,
    pub seconds: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MazeTrainResult {
    /// The parameters of the epoch with the lowest validation position RMSE.
    pub params: Vec<f32>,
    pub best_epoch: usize,
    pub best_val: MazeMetrics,
    pub curve: Vec<MazeCurvePoint>,
    pub last_loss: LossParts,
}

/// Trains from the initialisation of `cfg.seed`. `on_epoch` sees every validation point
/// (epoch 0 is the untrained model).
#[allow(clippy::too_many_arguments)]
pub fn train(
    net: &MazeNet,
    norm: &MazeNorm,
    train: &MazeDataset,
    val: &MazeDataset,
    mask: &[bool],
    method: MazeMethod,
    cfg: &MazeTrainConfig,
    on_epoch: &mut dyn FnMut(&MazeCurvePoint),
) -> Result<MazeTrainResult, String> {
    let mut tr = Trainer::new(net, norm, train, val, mask, method, cfg)?;
    on_epoch(&tr.curve[0]);
    for _ in 0..cfg.epochs {
        tr.begin_epoch();
        for bi in 0..tr.batches() {
            let parts: Vec<_> = tr
                .blocks(bi)
                .par_iter()
                .map(|blk| {
                    let mut g = vec![0f32; net.n_params()];
                    let o = POOL.with_cfg(&cfg.dpf, |ws| {
                        let (pf, w, st) = (&tr.pf, &tr.w, ws.gpu.clone());
                        run_block(net, pf, norm, &cfg.dpf, blk, w, Some(&mut g), false, st)
                    })?;
                    Ok((o.loss, g))
                })
                .collect();
            tr.apply(parts)?;
        }
        on_epoch(&tr.end_epoch()?);
    }
    Ok(tr.finish())
}

/// A block's losses and gradient, or why there are none.
type BlockGrad = Result<(LossParts, Vec<f32>), String>;

/// One run of `train_runs`: its label mask, method and settings.
pub struct MazeRunSpec<'a> {
    pub mask: &'a [bool],
    pub method: MazeMethod,
    pub cfg: MazeTrainConfig,
}

/// Trains R runs on one data set in lock step, each as `train` would alone: each training
/// block is one pass of the driver's run axis over the runs' blocks (`dpf::run_blocks`), so a
/// device stage (`stage`, the GPU path's) is called once per step for all of them. The runs
/// share the schedule (epochs, batch, block, filter settings) and differ in their masks,
/// methods, weights and seeds. `on_epoch(r, point)` sees run r's validation points. A run that
/// fails stops with its error; the others go on.
pub fn train_runs(
    net: &MazeNet,
    norm: &MazeNorm,
    train: &MazeDataset,
    val: &MazeDataset,
    runs: &[MazeRunSpec],
    on_epoch: &mut dyn FnMut(usize, &MazeCurvePoint),
    stage: Option<crate::backend::SharedBackend>,
) -> Vec<Result<MazeTrainResult, String>> {
    let Some(c0) = runs.first().map(|r| &r.cfg) else {
        return vec![];
    };
    let sched = |c: &MazeTrainConfig| (c.epochs, c.batch.max(1), c.block.max(1), c.dpf.clone());
    if let Some(r) = runs.iter().position(|r| sched(&r.cfg) != sched(c0)) {
        let e = format!(
            "runs in lock step need one schedule (epochs, batch, block, filter settings): run \
             {r}'s differs from run 0's"
        );
        return runs.iter().map(|_| Err(e.clone())).collect();
    }
    // the runs' pretraining (one thread each) and first validation side by side
    let mut ts: Vec<Result<Trainer, String>> = std::thread::scope(|s| {
        let hs: Vec<_> = runs
            .iter()
            .map(|r| s.spawn(move || Trainer::new(net, norm, train, val, r.mask, r.method, &r.cfg)))
            .collect();
        hs.into_iter()
            .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    });
    for (r, t) in ts.iter().enumerate() {
        if let Ok(t) = t {
            on_epoch(r, &t.curve[0]);
        }
    }
    for _ in 0..c0.epochs {
        ts.iter_mut().flatten().for_each(Trainer::begin_epoch);
        let Some(nb) = ts.iter().flatten().next().map(Trainer::batches) else {
            break;
        };
        for bi in 0..nb {
            let alive: Vec<usize> = (0..ts.len()).filter(|&r| ts[r].is_ok()).collect();
            let mut parts: Vec<Vec<BlockGrad>> = vec![vec![]; alive.len()];
            {
                let tr = |r: usize| ts[r].as_ref().unwrap();
                let plans: Vec<Vec<Block>> = alive.iter().map(|&r| tr(r).blocks(bi)).collect();
                let ps: Vec<&[f32]> = alive.iter().map(|&r| &tr(r).pf[..]).collect();
                let ws: Vec<LossWeights> = alive.iter().map(|&r| tr(r).w).collect();
                for k in 0..plans[0].len() {
                    let blks: Vec<Block> = plans.iter().map(|p| p[k]).collect();
                    let dpf = &c0.dpf;
                    match run_blocks(net, &ps, norm, dpf, &blks, &ws, stage.clone()) {
                        Ok(res) => {
                            for (j, x) in res.into_iter().enumerate() {
                                parts[j].push(x);
                            }
                        }
                        // an error of the whole pass (a backward's numerical failure): each
                        // run's block again alone (the same numbers), so only the runs that
                        // fail stop
                        Err(_) if blks.len() > 1 => {
                            for (j, p) in parts.iter_mut().enumerate() {
                                let (pj, bj, wj) = (&ps[j..=j], &blks[j..=j], &ws[j..=j]);
                                let one = run_blocks(net, pj, norm, dpf, bj, wj, stage.clone());
                                p.push(one.and_then(|mut v| v.pop().expect("one run")));
                            }
                        }
                        Err(e) => parts[0].push(Err(e)),
                    }
                }
            }
            for (&r, p) in alive.iter().zip(parts) {
                if let Err(e) = ts[r].as_mut().unwrap().apply(p) {
                    ts[r] = Err(e);
                }
            }
        }
        for (r, t) in ts.iter_mut().enumerate() {
            if let Ok(tr) = t {
                match tr.end_epoch() {
                    Ok(pt) => on_epoch(r, &pt),
                    Err(e) => *t = Err(e),
                }
            }
        }
    }
    ts.into_iter().map(|t| t.map(Trainer::finish)).collect()
}

/// One run's training state between its steps (`train` alone, `train_runs` in lock step).
struct Trainer<'a> {
    net: &'a MazeNet,
    norm: &'a MazeNorm,
    train: &'a MazeDataset,
    val: &'a MazeDataset,
    mask: &'a [bool],
    cfg: &'a MazeTrainConfig,
    w: LossWeights,
    start: std::time::Instant,
    p: Vec<f64>,
    pf: Vec<f32>,
    adam: Adam,
    total_steps: f64,
    best: (usize, MazeMetrics, Vec<f32>),
    curve: Vec<MazeCurvePoint>,
    order: Vec<usize>,
    rng: rand_chacha::ChaCha8Rng,
    last: LossParts,
    step: u64,
    epoch: usize,
    /// This epoch's subsequences and their labels (windowed training).
    owned: Option<(MazeDataset, Vec<bool>)>,
    sum: f64,
    cnt: usize,
}

impl<'a> Trainer<'a> {
    /// Checks the inputs, pretrains and validates the starting point (the curve's epoch 0).
    fn new(
        net: &'a MazeNet,
        norm: &'a MazeNorm,
        train: &'a MazeDataset,
        val: &'a MazeDataset,
        mask: &'a [bool],
        method: MazeMethod,
        cfg: &'a MazeTrainConfig,
    ) -> Result<Self, String> {
        if cfg.dpf.particles == 0 {
            return Err("particle count must be at least 1, got 0".into());
        }
        if train.n_traj == 0 || val.n_traj == 0 {
            return Err("training and validation sets need at least one trajectory each".into());
        }
        if mask.len() != train.n_traj * train.t_len {
            return Err(format!(
                "label mask holds {} entries, the training set has {} steps",
                mask.len(),
                train.n_traj * train.t_len
            ));
        }
        if !mask.iter().any(|&m| m) {
            return Err("the training set has no labelled step".into());
        }
        let rc = &cfg.recipe;
        rc.check(train.t_len)?;
        let start = std::time::Instant::now();
        let mut w = method.weights(cfg.lambda, cfg.ae_weight);
        w.nll_std = rc.nll_std;
        let mut p32 = net.init_params(cfg.seed);
        if rc.pretrain_steps > 0 {
            super::pretrain::pretrain(
                net,
                &mut p32,
                norm,
                train,
                mask,
                cfg.dpf.loglik_scale,
                rc.pretrain_steps,
                cfg.lr,
                cfg.seed,
            )?;
        }
        let p: Vec<f64> = p32.iter().map(|&v| v as f64).collect();
        let adam = Adam::new(p.len(), cfg.lr);
        let total_steps = (cfg.epochs * train.n_traj.div_ceil(cfg.batch.max(1))).max(1) as f64;
        let v0 = evaluate(net, &p32, norm, val, &cfg.dpf, cfg.block, EVAL_SEED)?;
        let curve = vec![MazeCurvePoint {
            epoch: 0,
            train_loss: 0.0,
            val: v0,
            seconds: start.elapsed().as_secs_f64(),
        }];
        Ok(Trainer {
            net,
            norm,
            train,
            val,
            mask,
            cfg,
            w,
            start,
            p,
            best: (0, v0, p32.clone()),
            pf: p32,
            adam,
            total_steps,
            curve,
            order: (0..train.n_traj).collect(),
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x0bad_5eed),
            last: LossParts::default(),
            step: 0,
            epoch: 0,
            owned: None,
            sum: 0.0,
            cnt: 0,
        })
    }

    /// The next epoch's order and, with windows, its subsequences.
    fn begin_epoch(&mut self) {
        self.epoch += 1;
        self.order.shuffle(&mut self.rng);
        let (train, rc) = (self.train, &self.cfg.recipe);
        let windowed = rc.window > 0 && rc.window < train.t_len;
        self.owned = windowed.then(|| {
            use rand::Rng;
            let starts: Vec<usize> = (0..train.n_traj)
                .map(|_| self.rng.gen_range(0..=train.t_len - rc.window))
                .collect();
            let m: Vec<bool> = train
                .window_steps(&starts, rc.window)
                .map(|k| self.mask[k])
                .collect();
            (train.windows(&starts, rc.window), m)
        });
        (self.sum, self.cnt) = (0.0, 0);
    }

    /// Mini-batches per epoch.
    fn batches(&self) -> usize {
        self.train.n_traj.div_ceil(self.cfg.batch.max(1))
    }

    /// The blocks of this epoch's batch `bi`, for the next gradient step.
    fn blocks(&self, bi: usize) -> Vec<Block<'_>> {
        let cfg = self.cfg;
        let (data, mask): (&MazeDataset, &[bool]) = match &self.owned {
            Some((d, m)) => (d, m),
            None => (self.train, self.mask),
        };
        let t_len = data.t_len;
        let init_std = self.owned.is_some().then_some(cfg.recipe.window_init_std);
        let bs = cfg.batch.max(1);
        let batch = &self.order[bi * bs..((bi + 1) * bs).min(self.order.len())];
        let n_lab: usize = batch
            .iter()
            .map(|&i| {
                mask[i * t_len..(i + 1) * t_len]
                    .iter()
                    .filter(|&&m| m)
                    .count()
            })
            .sum();
        let step = self.step + 1;
        batch
            .chunks(cfg.block.max(1))
            .enumerate()
            .map(|(k, trajs)| Block {
                data,
                trajs,
                mask: Some(mask),
                b_all: batch.len(),
                n_lab_all: n_lab,
                seed: cfg.seed.wrapping_mul(1_000_003).wrapping_add(step),
                traj0: k * cfg.block.max(1),
                dropout_seed: Some((cfg.seed << 32) ^ step.wrapping_mul(0x9e37_79b9) ^ k as u64),
                init_std,
            })
            .collect()
    }

    /// The gradient step from the blocks' losses and gradients.
    fn apply(&mut self, parts: Vec<BlockGrad>) -> Result<(), String> {
        let epoch = self.epoch;
        self.step += 1;
        if let Some(lo) = self.cfg.recipe.lr_min {
            let (f, lr) = ((self.step - 1) as f64 / self.total_steps, self.cfg.lr);
            self.adam.lr = lo + 0.5 * (lr - lo) * (1.0 + (std::f64::consts::PI * f).cos());
        }
        let mut grad = vec![0f64; self.p.len()];
        let mut lp = LossParts::default();
        for r in parts {
            let (l, g) = r.map_err(|e| format!("epoch {epoch}: {e}"))?;
            lp.add(&l);
            for (a, v) in grad.iter_mut().zip(g) {
                *a += v as f64;
            }
        }
        if let Some(k) = grad.iter().position(|v| !v.is_finite()) {
            return Err(format!(
                "epoch {epoch}: non-finite gradient of {} (loss {:?})",
                self.net.layout.name_of(k),
                lp
            ));
        }
        if !lp.total.is_finite() {
            return Err(format!("epoch {epoch}: non-finite loss {lp:?}"));
        }
        let (adam, p) = (&mut self.adam, &mut self.p);
        super::prof::timed(super::prof::Part::Adam, 0, || adam.step(p, &grad));
        for (a, &v) in self.pf.iter_mut().zip(&self.p) {
            *a = v as f32;
        }
        self.sum += lp.total;
        self.cnt += 1;
        self.last = lp;
        Ok(())
    }

    /// Validation at the epoch's end; the best parameters so far kept.
    fn end_epoch(&mut self) -> Result<MazeCurvePoint, String> {
        let cfg = self.cfg;
        let v = evaluate(
            self.net, &self.pf, self.norm, self.val, &cfg.dpf, cfg.block, EVAL_SEED,
        )?;
        let pt = MazeCurvePoint {
            epoch: self.epoch,
            train_loss: self.sum / self.cnt.max(1) as f64,
            val: v,
            seconds: self.start.elapsed().as_secs_f64(),
        };
        self.curve.push(pt.clone());
        if v.pos_rmse < self.best.1.pos_rmse {
            self.best = (self.epoch, v, self.pf.clone());
        }
        Ok(pt)
    }

    fn finish(self) -> MazeTrainResult {
        MazeTrainResult {
            params: self.best.2,
            best_epoch: self.best.0,
            best_val: self.best.1,
            curve: self.curve,
            last_loss: self.last,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::maze::{simulate, Maze, SimOptions};

    #[test]
    fn bad_input_is_a_clear_error() {
        assert!(label_mask(10, 10, 0.0, 1).unwrap_err().contains("(0, 1]"));
        assert!(label_mask(10, 10, 1.5, 1).unwrap_err().contains("(0, 1]"));
        assert!(label_mask(2, 10, 0.001, 1)
            .unwrap_err()
            .contains("labels no step"));
        assert_eq!(
            label_mask(10, 10, 0.05, 1)
                .unwrap()
                .iter()
                .filter(|&&m| m)
                .count(),
            5
        );
        let maze = Maze::load("nav01").unwrap();
        let d = simulate(&maze, 2, 3, 1, SimOptions::default());
        let norm = MazeNorm::from_train(&d);
        let net = MazeNet::new();
        let mut cfg = MazeTrainConfig::default();
        cfg.dpf.particles = 0;
        let mask = vec![true; 6];
        let e = train(
            &net,
            &norm,
            &d,
            &d,
            &mask,
            MazeMethod::Dbpf,
            &cfg,
            &mut |_| {},
        );
        assert!(e.unwrap_err().contains("particle count"));
        cfg.dpf.particles = 4;
        let e = train(
            &net,
            &norm,
            &d,
            &d,
            &[false; 6],
            MazeMethod::Dbpf,
            &cfg,
            &mut |_| {},
        );
        assert!(e.unwrap_err().contains("no labelled step"));
    }

    #[test]
    fn dead_reckoning_with_true_odometry_is_exact() {
        let maze = Maze::load("nav01").unwrap();
        let mut d = simulate(&maze, 2, 20, 3, SimOptions::default());
        d.actions = d.actions_true.clone();
        let m = metrics(&dead_reckoning(&d), &d);
        assert!(m.pos_rmse < 1e-2 && m.heading_rmse < 1e-4, "{m:?}");
    }

    /// The all-steps, late-steps and last-step errors and the per-step curve of estimates
    /// whose position error is t at step t (and heading error 0.1 at the last step only).
    #[test]
    fn metrics_over_steps() {
        let maze = Maze::load("nav01").unwrap();
        let d = simulate(&maze, 3, 10, 3, SimOptions::default());
        let xhat: Vec<[f64; 3]> = d
            .states
            .iter()
            .enumerate()
            .map(|(k, s)| {
                let t = k % d.t_len;
                let h = if t == d.t_len - 1 { 0.1 } else { 0.0 };
                [s[0] as f64 + t as f64, s[1] as f64, s[2] as f64 + h]
            })
            .collect();
        let m = metrics(&xhat, &d);
        let rms = |ts: std::ops::Range<usize>| {
            let n = ts.len() as f64;
            (ts.map(|t| (t * t) as f64).sum::<f64>() / n).sqrt()
        };
        let close = |a: f64, b: f64| (a - b).abs() < 1e-3 * b.max(1.0);
        assert!(close(m.pos_rmse, rms(0..10)), "{m:?}");
        assert!(close(m.pos_rmse_late, rms(5..10)), "{m:?}");
        assert!(close(m.pos_rmse_last, 9.0), "{m:?}");
        assert!(close(m.heading_rmse_last, 0.1), "{m:?}");
        assert!(close(m.heading_rmse, (0.01f64 / 10.0).sqrt()), "{m:?}");
        let by = pos_rmse_by_step(&xhat, &d);
        assert_eq!(by.len(), 10);
        for (t, v) in by.iter().enumerate() {
            assert!(close(*v, t as f64), "step {t}: {v}");
        }
    }

    /// A few epochs of supervised training on a small set lower the validation error.
    #[test]
    fn training_lowers_the_validation_error() {
        let (first, best) = train_small(MazeRecipe::default()).unwrap();
        assert!(best < 0.9 * first, "validation RMSE {first} -> {best}");
    }

    /// The same with every recipe option on: 12-step subsequences, pretraining, the mixture
    /// NLL and a decaying learning rate (validation runs on whole trajectories).
    #[test]
    fn training_with_the_recipe_lowers_the_validation_error() {
        let recipe = MazeRecipe {
            window: 12,
            pretrain_steps: 30,
            nll_std: Some([40.0, 0.5]),
            lr_min: Some(1e-4),
            ..MazeRecipe::default()
        };
        let (first, best) = train_small(recipe.clone()).unwrap();
        assert!(best < 0.9 * first, "validation RMSE {first} -> {best}");
        let e = train_small(MazeRecipe {
            window: 61,
            ..recipe
        });
        assert!(e.unwrap_err().contains("subsequence length 61"));
    }

    /// DBPF for 4 epochs on 30 trajectories of 60 steps, 20 particles, every step labelled:
    /// the validation position RMSE before training and at the best epoch.
    fn train_small(recipe: MazeRecipe) -> Result<(f64, f64), String> {
        let maze = Maze::load("nav01").unwrap();
        let d = simulate(&maze, 40, 60, 5, SimOptions::default());
        let (tr, va, _) = d.split_with([30, 10, 0]);
        let norm = MazeNorm::from_train(&tr);
        let net = MazeNet::new();
        let cfg = MazeTrainConfig {
            epochs: 4,
            batch: 2,
            lr: 1e-3,
            dpf: DpfConfig {
                particles: 20,
                ..DpfConfig::default()
            },
            recipe,
            ..MazeTrainConfig::default()
        };
        let mask = label_mask(30, 60, 1.0, 0).unwrap();
        let r = train(
            &net,
            &norm,
            &tr,
            &va,
            &mask,
            MazeMethod::Dbpf,
            &cfg,
            &mut |_| {},
        )?;
        Ok((r.curve[0].val.pos_rmse, r.best_val.pos_rmse))
    }

    /// Runs in lock step (`train_runs`, the driver's run axis on the CPU path) train as each
    /// does alone, bit for bit, over windows, PL and the mixture NLL; a run whose training
    /// fails (a learning rate that blows the parameters up) stops with its error and the others
    /// go on unchanged.
    #[test]
    fn runs_in_lock_step_train_as_alone() {
        let maze = Maze::load("nav01").unwrap();
        let d = simulate(&maze, 10, 16, 5, SimOptions::default());
        let (tr, va, _) = d.split_with([6, 4, 0]);
        let norm = MazeNorm::from_train(&tr);
        let net = MazeNet::new();
        let base = MazeTrainConfig {
            epochs: 2,
            batch: 4,
            block: 2,
            lr: 1e-3,
            lambda: 0.1,
            dpf: DpfConfig {
                particles: 8,
                ..DpfConfig::default()
            },
            recipe: MazeRecipe {
                window: 10,
                lr_min: Some(1e-4),
                ..MazeRecipe::default()
            },
            ..MazeTrainConfig::default()
        };
        let nll = MazeRecipe {
            nll_std: Some([20.0, 0.5]),
            ..base.recipe.clone()
        };
        let masks = [
            label_mask(6, 16, 0.5, 1).unwrap(),
            label_mask(6, 16, 1.0, 2).unwrap(),
            label_mask(6, 16, 0.5, 3).unwrap(),
        ];
        let specs = vec![
            MazeRunSpec {
                mask: &masks[0],
                method: MazeMethod::SdbpfPl,
                cfg: MazeTrainConfig {
                    seed: 1,
                    ..base.clone()
                },
            },
            MazeRunSpec {
                mask: &masks[1],
                method: MazeMethod::Dbpf,
                cfg: MazeTrainConfig {
                    seed: 2,
                    lr: 1e12,
                    ..base.clone()
                },
            },
            MazeRunSpec {
                mask: &masks[2],
                method: MazeMethod::SdbpfElbo,
                cfg: MazeTrainConfig {
                    seed: 3,
                    recipe: nll,
                    ..base.clone()
                },
            },
        ];
        let mut seen = [0usize; 3];
        let got = train_runs(
            &net,
            &norm,
            &tr,
            &va,
            &specs,
            &mut |r, _| seen[r] += 1,
            None,
        );
        for (r, s) in specs.iter().enumerate() {
            let alone = train(&net, &norm, &tr, &va, s.mask, s.method, &s.cfg, &mut |_| {});
            match (&got[r], alone) {
                (Ok(a), Ok(b)) => {
                    assert!(
                        a.params == b.params,
                        "run {r}: parameters differ from alone"
                    );
                    assert_eq!(a.best_epoch, b.best_epoch, "run {r}");
                    let vals = |c: &[MazeCurvePoint]| c.iter().map(|p| p.val).collect::<Vec<_>>();
                    assert_eq!(vals(&a.curve), vals(&b.curve), "run {r}");
                    assert_eq!(format!("{:?}", a.last_loss), format!("{:?}", b.last_loss));
                    assert_eq!(seen[r], 3, "run {r}: epochs 0, 1, 2 seen");
                }
                (Err(a), Err(b)) => assert_eq!(a, &b, "run {r}"),
                (a, b) => panic!("run {r}: side by side {a:?}, alone {b:?}"),
            }
        }
        assert!(got[0].is_ok() && got[2].is_ok());
        assert!(
            got[1].is_err(),
            "the blown-up run fails: {:?}",
            got[1].as_ref().map(|r| r.best_val)
        );
    }

    /// Subsequences hold the steps they name, images and labels included.
    #[test]
    fn windows_take_the_named_steps() {
        let maze = Maze::load("nav01").unwrap();
        let d = simulate(&maze, 3, 10, 3, SimOptions::default());
        let w = d.windows(&[0, 4, 7], 3);
        assert_eq!((w.n_traj, w.t_len), (3, 3));
        for (i, s) in [0usize, 4, 7].into_iter().enumerate() {
            for t in 0..3 {
                assert_eq!(w.state(i, t), d.state(i, s + t));
                assert_eq!(w.action(i, t), d.action(i, s + t));
                assert_eq!(w.image(i, t), d.image(i, s + t));
            }
        }
    }
}
