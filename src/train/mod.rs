//! Training: Adam, fixed label masks, the mini-batch loop with validation, early stopping and
//! the best parameters kept.
use crate::data::Dataset;
use crate::filter::{
    self, Backend, FilterConfig, FilterError, Labels, LossSpec, Prior, Problem, Run, Runs,
};
use crate::model::Model;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

pub mod job;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Method {
    /// MSE on the labelled steps only.
    Dpf,
    /// MSE + lambda x (minus ELBO).
    SdpfElbo,
    /// MSE + lambda x (minus pseudo-likelihood).
    SdpfPl,
}

impl Method {
    pub fn name(&self) -> &'static str {
        match self {
            Method::Dpf => "DPF",
            Method::SdpfElbo => "SDPF-ELBO",
            Method::SdpfPl => "SDPF-PL",
        }
    }
    pub fn uses_lambda(&self) -> bool {
        !matches!(self, Method::Dpf)
    }
}

/// Adam (Kingma and Ba) on the host.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Adam {
    pub lr: f64,
    pub b1: f64,
    pub b2: f64,
    pub eps: f64,
    m: Vec<f64>,
    v: Vec<f64>,
    t: u64,
}

impl Adam {
    pub fn new(n: usize, lr: f64) -> Self {
        Adam {
            lr,
            b1: 0.9,
            b2: 0.999,
            eps: 1e-8,
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
        }
    }
    pub fn step(&mut self, p: &mut [f64], g: &[f64]) {
        self.t += 1;
        let c1 = 1.0 - self.b1.powi(self.t as i32);
        let c2 = 1.0 - self.b2.powi(self.t as i32);
        for i in 0..p.len() {
            self.m[i] = self.b1 * self.m[i] + (1.0 - self.b1) * g[i];
            self.v[i] = self.b2 * self.v[i] + (1.0 - self.b2) * g[i] * g[i];
            p[i] -= self.lr * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + self.eps);
        }
    }
}

/// The fixed label set of DESIGN section 2: round(ratio x steps) (trajectory, step) pairs, at
/// least one, drawn once per seed.
pub fn label_mask(n_traj: usize, t: usize, ratio: f64, seed: u64) -> Result<Vec<bool>, String> {
    if !(ratio > 0.0 && ratio <= 1.0) {
        return Err(format!("labelled ratio must lie in (0, 1], got {ratio}"));
    }
    let total = n_traj * t;
    let k = ((ratio * total as f64).round() as usize).clamp(1, total);
    let mut idx: Vec<usize> = (0..total).collect();
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x01ab_e1ed);
    idx.shuffle(&mut r);
    let mut mask = vec![false; total];
    for &i in &idx[..k] {
        mask[i] = true;
    }
    Ok(mask)
}

/// The labels training uses: the data set's present states, subsampled to round(ratio x present)
/// of them (at least one where any exist), drawn once per seed. On a fully labelled data set this
/// is `label_mask`; a data set without labels gives no labels.
pub fn training_labels(data: &Dataset, ratio: f64, seed: u64) -> Result<Vec<bool>, String> {
    if !(ratio > 0.0 && ratio <= 1.0) {
        return Err(format!("labelled ratio must lie in (0, 1], got {ratio}"));
    }
    let present = data.present();
    let n_present = present.iter().filter(|&&v| v).count();
    if n_present == 0 || ratio == 1.0 {
        return Ok(present);
    }
    let k = ((ratio * n_present as f64).round() as usize).clamp(1, n_present);
    // the same draw as `label_mask`: shuffle every (trajectory, step), keep the first k present
    let mut idx: Vec<usize> = (0..present.len()).collect();
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x01ab_e1ed);
    idx.shuffle(&mut r);
    let mut mask = vec![false; present.len()];
    for &i in idx.iter().filter(|&&i| present[i]).take(k) {
        mask[i] = true;
    }
    Ok(mask)
}

/// What validation measures: the RMSE over the validation data's labelled steps, or, where it
/// has no labels, minus the mean log-likelihood estimate (ELBO) per trajectory.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ValMetric {
    #[default]
    Rmse,
    NegElbo,
}

impl ValMetric {
    pub fn of(data: &Dataset) -> ValMetric {
        if data.n_labels() > 0 {
            ValMetric::Rmse
        } else {
            ValMetric::NegElbo
        }
    }
    pub fn name(&self) -> &'static str {
        match self {
            ValMetric::Rmse => "RMSE",
            ValMetric::NegElbo => "-ELBO",
        }
    }
}

/// The score of a filter's output on `data` by `ValMetric::of(data)` (lower is better).
pub fn score(out: &filter::ForwardOut, data: &Dataset) -> f64 {
    let present = data.present();
    let d = data.d;
    match (ValMetric::of(data), &data.states) {
        (ValMetric::Rmse, Some(s)) => {
            let mut sum = 0.0;
            let mut n = 0usize;
            for (k, _) in present.iter().enumerate().filter(|(_, &p)| p) {
                for j in 0..d {
                    sum += (out.xhat[k * d + j] - s[k * d + j] as f64).powi(2);
                }
                n += d;
            }
            (sum / n as f64).sqrt()
        }
        _ => {
            let ll = out.log_lik(data.n_traj, data.t);
            -ll.iter().sum::<f64>() / ll.len() as f64
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainConfig {
    pub method: Method,
    pub ratio: f64,
    pub lambda: f64,
    pub iterations: usize,
    pub lr: f64,
    /// Trajectories per mini-batch (0: all).
    pub batch: usize,
    pub filter: FilterConfig,
    /// Validate every this many iterations.
    pub val_every: usize,
    /// Stop after this many validations without improvement (0: never).
    pub patience: usize,
    pub seed: u64,
    /// Scale the gradient down to this Euclidean norm when it is longer (0: never).
    #[serde(default)]
    pub clip: f64,
    /// Cosine decay of the learning rate from `lr` to `lr_final x lr` at the last iteration
    /// (1: constant).
    #[serde(default = "one")]
    pub lr_final: f64,
    /// Ramp the learning rate up linearly over the first this many iterations (0: none).
    #[serde(default)]
    pub warmup: usize,
    /// Truncated backpropagation through time: stop the gradient through the particles'
    /// states every this many steps (0: the whole chain; `Backend::set_grad_window`). Through
    /// 100 steps the gradient of the reparameterised chain grows geometrically once the learnt
    /// transition nears the truth's spectral radius (EXPERIMENTS.md).
    #[serde(default)]
    pub bptt: usize,
}

fn one() -> f64 {
    1.0
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            method: Method::SdpfElbo,
            ratio: 1.0,
            lambda: 1.0,
            iterations: 200,
            lr: 0.001,
            batch: 0,
            filter: FilterConfig::default(),
            val_every: 10,
            patience: 0,
            seed: 0,
            clip: 0.0,
            lr_final: 1.0,
            warmup: 0,
            bptt: 0,
        }
    }
}

/// The learning rate of iteration `it` (1-based) of `iters`: a linear ramp over the first
/// `warmup` iterations, then a cosine decay from `lr` to `lr * fin`.
pub fn scheduled_lr(lr: f64, fin: f64, warmup: usize, it: usize, iters: usize) -> f64 {
    let ramp = if it < warmup {
        it as f64 / warmup as f64
    } else {
        1.0
    };
    if fin == 1.0 || iters <= 1 {
        return lr * ramp;
    }
    let f = (it.saturating_sub(1)) as f64 / (iters - 1) as f64;
    ramp * lr * (fin + (1.0 - fin) * 0.5 * (1.0 + (std::f64::consts::PI * f).cos()))
}

/// Scale `g` to Euclidean norm `max` when longer (`max` = 0: unchanged); returns the norm before.
pub fn clip_norm(g: &mut [f64], max: f64) -> f64 {
    let norm = g.iter().map(|v| v * v).sum::<f64>().sqrt();
    if max > 0.0 && norm > max {
        let k = max / norm;
        g.iter_mut().for_each(|v| *v *= k);
    }
    norm
}

/// The `k` parameter blocks with the largest gradient norms, as "name=norm" (for SDPF_TRACE).
fn top_blocks(model: &Model, p: &[f64], g: &[f64], k: usize) -> String {
    let layout = model.layout();
    let mut v: Vec<(f64, &str)> = layout
        .entries
        .iter()
        .map(|e| {
            let b = &g[e.offset..e.offset + e.len()];
            (b.iter().map(|x| x * x).sum::<f64>().sqrt(), e.name.as_str())
        })
        .collect();
    v.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut out: Vec<String> = v
        .iter()
        .take(k)
        .map(|(n, name)| format!("{name}={n:.2e}"))
        .collect();
    // the learnt A's spectral radius (Gelfand: |A^64|^(1/64)): above 1 the reparameterised
    // chain x_t(x_{t-1}) expands, and so does the gradient back through time
    if let Some(e) = layout.entries.iter().find(|e| e.name == "dyn.A") {
        let d = e.shape[0];
        let a = &p[e.offset..e.offset + d * d];
        let mut m: Vec<f64> = (0..d * d)
            .map(|i| (i % (d + 1) == 0) as u8 as f64)
            .collect();
        let mut log_scale = 0.0;
        for _ in 0..64 {
            let mut n = vec![0.0; d * d];
            for i in 0..d {
                for j in 0..d {
                    n[i * d + j] = (0..d).map(|l| a[i * d + l] * m[l * d + j]).sum();
                }
            }
            let f = n.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-300);
            log_scale += f.ln();
            m = n.iter().map(|x| x / f).collect();
        }
        out.push(format!("rho(A)={:.3}", (log_scale / 64.0).exp()));
    }
    out.join(" ")
}

/// JSON has no NaN: write non-finite numbers as null and read null back as NaN.
pub mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};
    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else {
            s.serialize_none()
        }
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CurvePoint {
    pub iter: usize,
    /// Training loss of this iteration (NaN at iteration 0, before any step).
    #[serde(with = "nan_as_null")]
    pub loss: f64,
    #[serde(with = "nan_as_null")]
    pub val_rmse: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainResult {
    pub best_params: Vec<f64>,
    pub best_val_rmse: f64,
    pub best_iter: usize,
    pub initial_val_rmse: f64,
    pub curve: Vec<CurvePoint>,
    pub iterations_run: usize,
    pub labels: usize,
    /// Numerical failures met during training, each followed by a restart from the best
    /// parameters with half the learning rate.
    pub recoveries: Vec<String>,
    /// Iterations whose gradient was scaled down to `TrainConfig::clip`.
    #[serde(default)]
    pub clipped: usize,
    /// What `best_val_rmse`, `initial_val_rmse` and the curve's `val_rmse` measure.
    #[serde(default)]
    pub val_metric: ValMetric,
}

/// Numerical failures tolerated in one training run before it is reported as failed.
pub const MAX_RECOVERIES: usize = 5;

/// Filter a dataset with fixed noise and return its `score`: the RMSE against its labelled
/// states (all of them on a fully labelled data set), or minus the mean ELBO where it has none.
pub fn evaluate(
    bk: &mut dyn Backend,
    model: &Model,
    params: &[f64],
    data: &Dataset,
    prior: &Prior,
    cfg: &FilterConfig,
) -> Result<f64, FilterError> {
    let pr = Problem {
        model,
        params,
        obs: &data.observations,
        b: data.n_traj,
        t: data.t,
        cfg: cfg.clone(),
        prior: prior.clone(),
    };
    let out = filter::forward(bk, &pr)?;
    Ok(score(&out, data))
}

/// The validation `score` of several runs (each with its own parameters, data set, prior and
/// filter seed), side by side where the backend has a run axis. The data sets must share their
/// shape.
pub fn evaluate_runs(
    bk: &mut dyn Backend,
    model: &Model,
    runs: &[(&[f64], &Dataset, &Prior, u64)],
    cfg: &FilterConfig,
) -> Result<Vec<Result<f64, FilterError>>, FilterError> {
    let Some(&(_, d0, _, _)) = runs.first() else {
        return Ok(vec![]);
    };
    for (r, &(_, ds, _, _)) in runs.iter().enumerate() {
        if (ds.n_traj, ds.t) != (d0.n_traj, d0.t) {
            return Err(FilterError::Input(format!(
                "run {r}: data set {} has {} trajectories of {} steps, run 0's {} has {} of {}",
                ds.name, ds.n_traj, ds.t, d0.name, d0.n_traj, d0.t
            )));
        }
    }
    let rr = Runs {
        model,
        b: d0.n_traj,
        t: d0.t,
        cfg: cfg.clone(),
        runs: runs
            .iter()
            .map(|&(params, ds, prior, seed)| Run {
                params,
                obs: &ds.observations,
                prior: prior.clone(),
                seed,
                model: None,
            })
            .collect(),
    };
    let outs = filter::forward_runs(bk, &rr)?;
    Ok(outs
        .into_iter()
        .zip(runs)
        .map(|(o, &(_, ds, _, _))| o.map(|o| score(&o, ds)))
        .collect())
}

/// Train `model` from `params` on `train` (its present states are the labels, subsampled by the
/// config's ratio and seed: `training_labels`), validating on `val` (`score`). `progress(iter, loss, val)` is called after every iteration.
#[allow(clippy::too_many_arguments)]
pub fn train(
    bk: &mut dyn Backend,
    model: &Model,
    params: Vec<f64>,
    train: &Dataset,
    val: &Dataset,
    prior: &Prior,
    cfg: &TrainConfig,
    progress: &mut dyn FnMut(usize, f64, Option<f64>),
) -> Result<TrainResult, FilterError> {
    let run = TrainRun {
        params,
        train,
        val,
        prior,
        cfg: cfg.clone(),
    };
    let mut res = train_runs(bk, model, vec![run], &mut |_, it, l, v| progress(it, l, v))?;
    res.pop().unwrap()
}

/// One run of `train_runs`: its start, data, prior and configuration.
#[derive(Clone, Debug)]
pub struct TrainRun<'a> {
    pub params: Vec<f64>,
    pub train: &'a Dataset,
    pub val: &'a Dataset,
    pub prior: &'a Prior,
    pub cfg: TrainConfig,
}

/// Where one run of `train_runs` stands.
struct RunState<'a> {
    p: Vec<f64>,
    adam: Adam,
    /// The learning rate before the schedule (halved at each recovery).
    lr: f64,
    best: (f64, usize, Vec<f64>),
    initial: f64,
    curve: Vec<CurvePoint>,
    since_best: usize,
    iters: usize,
    recoveries: Vec<String>,
    clipped: usize,
    rng: rand_chacha::ChaCha8Rng,
    states: std::borrow::Cow<'a, [f32]>,
    mask: Vec<bool>,
    n_labels: usize,
    w_elbo: f64,
    w_pl: f64,
    val_seed: u64,
    val_metric: ValMetric,
    done: Option<Result<TrainResult, FilterError>>,
}

impl RunState<'_> {
    /// After a numerical failure: a learnt dynamic model can run away (flows amplify large
    /// states), so go back to the best parameters with half the step size, and say so in the
    /// result.
    fn recover(&mut self, what: &str) {
        self.lr *= 0.5;
        self.recoveries.push(format!(
            "{what}; restarted from the parameters of iteration {} with lr {:.2e}",
            self.best.1, self.lr
        ));
        self.p = self.best.2.clone();
        self.adam = Adam::new(self.p.len(), self.lr);
    }

    fn result(&self) -> TrainResult {
        TrainResult {
            best_params: self.best.2.clone(),
            best_val_rmse: self.best.0,
            best_iter: self.best.1,
            initial_val_rmse: self.initial,
            curve: self.curve.clone(),
            iterations_run: self.iters,
            labels: self.n_labels,
            recoveries: self.recoveries.clone(),
            clipped: self.clipped,
            val_metric: self.val_metric,
        }
    }
}

/// Train several independent runs of one model shape side by side: each iteration filters all
/// unfinished runs' mini-batches in one batched pass (on a backend with a run axis; else one
/// after another) and steps each run's own Adam. Every run keeps its own learning rate, label
/// set, mini-batch order, filter noise, validation curve, best parameters, early stopping and
/// numerical-failure recoveries, exactly as `train` alone would: a failure in one run restarts
/// (or ends) only that run. Runs must share the training-batch size, trajectory length,
/// validation-set shape and filter settings (all but the seed). `progress(run, iter, loss, val)`.
pub fn train_runs(
    bk: &mut dyn Backend,
    model: &Model,
    runs: Vec<TrainRun>,
    progress: &mut dyn FnMut(usize, usize, f64, Option<f64>),
) -> Result<Vec<Result<TrainResult, FilterError>>, FilterError> {
    let Some(r0) = runs.first() else {
        return Ok(vec![]);
    };
    let batch_of = |r: &TrainRun| {
        if r.cfg.batch == 0 {
            r.train.n_traj
        } else {
            r.cfg.batch.min(r.train.n_traj)
        }
    };
    let batch = batch_of(r0);
    let fcfg = FilterConfig {
        seed: 0,
        ..r0.cfg.filter.clone()
    };
    for (i, r) in runs.iter().enumerate() {
        let same_filter = FilterConfig {
            seed: 0,
            ..r.cfg.filter.clone()
        } == fcfg;
        let shape = (batch_of(r), r.train.t, r.val.n_traj, r.val.t, r.cfg.bptt);
        let shape0 = (batch, r0.train.t, r0.val.n_traj, r0.val.t, r0.cfg.bptt);
        if shape != shape0 || !same_filter {
            return Err(FilterError::Input(format!(
                "run {i} cannot train beside run 0: (training batch, T, validation trajectories, \
                 validation T, bptt) = {shape:?} vs {shape0:?}, filter settings {:?} vs {fcfg:?}",
                r.cfg.filter
            )));
        }
    }
    let nr = runs.len();
    let mut st: Vec<RunState> = Vec::with_capacity(nr);
    for r in &runs {
        let cfg = &r.cfg;
        let (w_elbo, w_pl) = match cfg.method {
            Method::Dpf => (0.0, 0.0),
            Method::SdpfElbo => (cfg.lambda, 0.0),
            Method::SdpfPl => (0.0, cfg.lambda),
        };
        let mut done = None;
        let tr = r.train;
        let states = match &tr.states {
            Some(s) => std::borrow::Cow::Borrowed(&s[..]),
            None => std::borrow::Cow::Owned(vec![0.0; tr.n_traj * tr.t * tr.d]),
        };
        let mask = training_labels(tr, cfg.ratio, cfg.seed).unwrap_or_else(|e| {
            done = Some(Err(FilterError::Input(e)));
            vec![false; tr.n_traj * tr.t]
        });
        if cfg.method == Method::Dpf && done.is_none() && !mask.contains(&true) {
            done = Some(Err(FilterError::Input(format!(
                "data set {}: method DPF trains on labels alone and it has none; use sdpf-elbo or \
                 sdpf-pl, whose unsupervised term needs no labels",
                tr.name
            ))));
        }
        st.push(RunState {
            p: r.params.clone(),
            adam: Adam::new(r.params.len(), cfg.lr),
            lr: cfg.lr,
            best: (f64::NAN, 0, r.params.clone()),
            initial: f64::NAN,
            curve: vec![],
            since_best: 0,
            iters: 0,
            recoveries: vec![],
            clipped: 0,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xba7c4),
            states,
            n_labels: mask.iter().filter(|&&m| m).count(),
            mask,
            w_elbo,
            w_pl,
            val_seed: cfg.seed.wrapping_mul(7919).wrapping_add(1),
            val_metric: ValMetric::of(r.val),
            done,
        });
    }
    // validate the runs in `which` with their current parameters: (run, RMSE or error)
    let validate = |bk: &mut dyn Backend,
                    st: &[RunState],
                    which: &[usize]|
     -> Result<Vec<Result<f64, FilterError>>, FilterError> {
        let items: Vec<(&[f64], &Dataset, &Prior, u64)> = which
            .iter()
            .map(|&r| (&st[r].p[..], runs[r].val, runs[r].prior, st[r].val_seed))
            .collect();
        evaluate_runs(bk, model, &items, &fcfg)
    };
    let live: Vec<usize> = (0..nr).filter(|&r| st[r].done.is_none()).collect();
    for (&r, v) in live.iter().zip(validate(bk, &st, &live)?) {
        match v {
            Ok(v) => {
                let s = &mut st[r];
                s.initial = v;
                s.best = (v, 0, s.p.clone());
                s.curve.push(CurvePoint {
                    iter: 0,
                    loss: f64::NAN,
                    val_rmse: v,
                });
            }
            Err(e) => st[r].done = Some(Err(e)),
        }
    }
    let (t, d, m) = (r0.train.t, r0.train.d, r0.train.m);
    bk.set_grad_window(r0.cfg.bptt)?;
    let max_iters = runs.iter().map(|r| r.cfg.iterations).max().unwrap_or(0);
    for it in 1..=max_iters {
        let active: Vec<usize> = (0..nr).filter(|&r| st[r].done.is_none()).collect();
        if active.is_empty() {
            break;
        }
        // each run's mini-batch, drawn from its own RNG as `train` alone draws it
        let mut obs = vec![Vec::with_capacity(batch * t * m); active.len()];
        let mut sts = vec![Vec::with_capacity(batch * t * d); active.len()];
        let mut mks = vec![Vec::with_capacity(batch * t); active.len()];
        for (k, &r) in active.iter().enumerate() {
            let (tr, s) = (runs[r].train, &mut st[r]);
            let mut order: Vec<usize> = (0..tr.n_traj).collect();
            if batch < tr.n_traj {
                order.shuffle(&mut s.rng);
            }
            for &b in &order[..batch] {
                obs[k].extend_from_slice(&tr.observations[b * t * m..(b + 1) * t * m]);
                sts[k].extend_from_slice(&s.states[b * t * d..(b + 1) * t * d]);
                mks[k].extend_from_slice(&s.mask[b * t..(b + 1) * t]);
            }
        }
        let results = {
            let rr = Runs {
                model,
                b: batch,
                t,
                cfg: fcfg.clone(),
                runs: active
                    .iter()
                    .enumerate()
                    .map(|(k, &r)| Run {
                        params: &st[r].p,
                        obs: &obs[k],
                        prior: runs[r].prior.clone(),
                        seed: runs[r]
                            .cfg
                            .seed
                            .wrapping_mul(1_000_003)
                            .wrapping_add(it as u64),
                        model: None,
                    })
                    .collect(),
            };
            let specs: Vec<LossSpec> = active
                .iter()
                .enumerate()
                .map(|(k, &r)| LossSpec {
                    labels: Some(Labels {
                        states: &sts[k],
                        mask: &mks[k],
                    }),
                    w_mse: 1.0,
                    w_elbo: st[r].w_elbo,
                    w_pl: st[r].w_pl,
                    batch: None,
                })
                .collect();
            filter::loss_and_grad_runs(bk, &rr, &specs)?
        };
        let mut to_val: Vec<(usize, f64)> = Vec::new();
        for (&r, res) in active.iter().zip(results) {
            let cfg = &runs[r].cfg;
            let s = &mut st[r];
            let (lv, mut g) = match res {
                Ok((lv, g, _)) => (lv, g),
                Err(FilterError::Numerical { step, traj, what })
                    if s.recoveries.len() < MAX_RECOVERIES =>
                {
                    s.recover(&format!(
                        "iteration {it}: step {step}, trajectory {traj}: {what}"
                    ));
                    progress(r, it, f64::NAN, None);
                    if it == cfg.iterations {
                        s.done = Some(Ok(s.result()));
                    }
                    continue;
                }
                Err(e) => {
                    s.done = Some(Err(e));
                    continue;
                }
            };
            let trace = std::env::var("SDPF_TRACE").is_ok();
            // the parameter blocks with the largest gradients, before clipping
            let top = if trace {
                top_blocks(model, &s.p, &g, 3)
            } else {
                String::new()
            };
            let gn = clip_norm(&mut g, cfg.clip);
            if trace {
                eprintln!(
                    "TRACE run {r} it {it} loss {:.4} gnorm {gn:.3e} lr {:.2e} largest {top}",
                    lv.total, s.adam.lr
                );
            }
            s.adam.lr = scheduled_lr(s.lr, cfg.lr_final, cfg.warmup, it, cfg.iterations);
            s.adam.step(&mut s.p, &g);
            if let Some(i) = s.p.iter().position(|v| !v.is_finite()) {
                s.done = Some(Err(FilterError::Numerical {
                    step: 0,
                    traj: 0,
                    what: format!(
                        "iteration {it}: parameter {} became {} after the Adam step",
                        model.layout().name_of(i),
                        s.p[i]
                    ),
                }));
                continue;
            }
            s.iters = it;
            if it % cfg.val_every.max(1) == 0 || it == cfg.iterations {
                to_val.push((r, lv.total));
            } else {
                progress(r, it, lv.total, None);
            }
        }
        let which: Vec<usize> = to_val.iter().map(|&(r, _)| r).collect();
        let vals = if which.is_empty() {
            vec![]
        } else {
            validate(bk, &st, &which)?
        };
        for (&(r, loss), v) in to_val.iter().zip(vals) {
            let s = &mut st[r];
            match v {
                Ok(v) => {
                    s.curve.push(CurvePoint {
                        iter: it,
                        loss,
                        val_rmse: v,
                    });
                    if v < s.best.0 {
                        s.best = (v, it, s.p.clone());
                        s.since_best = 0;
                    } else {
                        s.since_best += 1;
                    }
                    progress(r, it, loss, Some(v));
                }
                // the validation filter of a run-away model fails as its training filter does
                Err(FilterError::Numerical { step, traj, what })
                    if s.recoveries.len() < MAX_RECOVERIES =>
                {
                    s.recover(&format!(
                        "iteration {it}, validation: step {step}, trajectory {traj}: {what}"
                    ));
                    progress(r, it, loss, None);
                }
                Err(e) => s.done = Some(Err(e)),
            }
        }
        for &r in &active {
            let cfg = &runs[r].cfg;
            let s = &mut st[r];
            if s.done.is_none()
                && (it == cfg.iterations || (cfg.patience > 0 && s.since_best >= cfg.patience))
            {
                s.done = Some(Ok(s.result()));
            }
        }
    }
    // the backend's later backward passes (outside training) see the whole chain again
    bk.set_grad_window(0)?;
    Ok(st
        .into_iter()
        .map(|mut s| s.done.take().unwrap_or_else(|| Ok(s.result())))
        .collect())
}
