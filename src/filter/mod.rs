//! The filter driver of DESIGN section 2, written once against the `Backend` stages.
//!
//! Forward: init_particles, then per step resample (ESS test + soft systematic), propose_weigh,
//! normalise. Backward walks the steps in reverse through the stages' `_bwd` twins.
use crate::model::Model;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, thiserror::Error)]
pub enum FilterError {
    #[error("numerical failure at step {step}, trajectory {traj}: {what}")]
    Numerical {
        step: usize,
        traj: usize,
        what: String,
    },
    #[error("invalid filter input: {0}")]
    Input(String),
    #[error("backend: {0}")]
    Backend(String),
}

pub type Result<T> = std::result::Result<T, FilterError>;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct FilterConfig {
    /// Particles per trajectory.
    pub n: usize,
    /// Resample when ESS < kappa N (kappa >= 1: every step; 0: never).
    pub kappa: f64,
    /// Soft-resampling mixture weight (1 = plain systematic resampling).
    pub alpha: f64,
    /// Seed of the filter noise.
    pub seed: u64,
    /// Block length of the pseudo-likelihood.
    pub pl_block: usize,
}

impl Default for FilterConfig {
    fn default() -> Self {
        FilterConfig {
            n: 100,
            kappa: 0.5,
            alpha: 0.5,
            seed: 0,
            pl_block: 10,
        }
    }
}

/// Distribution of the particles at t = 0.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub enum Prior {
    Gaussian { mean: Vec<f64>, std: Vec<f64> },
    Uniform { lo: Vec<f64>, hi: Vec<f64> },
}

impl Prior {
    pub fn standard_normal(d: usize) -> Self {
        Prior::Gaussian {
            mean: vec![0.0; d],
            std: vec![1.0; d],
        }
    }
    /// The per-dimension min/max box of the given states ([..][d] flattened).
    pub fn uniform_box(states: &[f32], d: usize) -> Self {
        let mut lo = vec![f64::INFINITY; d];
        let mut hi = vec![f64::NEG_INFINITY; d];
        for s in states.chunks(d) {
            for k in 0..d {
                lo[k] = lo[k].min(s[k] as f64);
                hi[k] = hi[k].max(s[k] as f64);
            }
        }
        Prior::Uniform { lo, hi }
    }
    pub fn dim(&self) -> usize {
        match self {
            Prior::Gaussian { mean, .. } => mean.len(),
            Prior::Uniform { lo, .. } => lo.len(),
        }
    }
}

/// One filtering problem: a model, its parameters, B trajectories of T observations.
#[derive(Clone, Debug)]
pub struct Problem<'a> {
    pub model: &'a Model,
    pub params: &'a [f64],
    /// Observations [B][T][m], flattened.
    pub obs: &'a [f32],
    pub b: usize,
    pub t: usize,
    pub cfg: FilterConfig,
    pub prior: Prior,
}

impl Problem<'_> {
    pub fn validate(&self) -> Result<()> {
        let (d, m) = (self.model.d(), self.model.m());
        if self.cfg.n == 0 {
            return Err(FilterError::Input(
                "particle count must be at least 1, got 0".into(),
            ));
        }
        if self.t == 0 {
            return Err(FilterError::Input(
                "trajectory length T must be at least 1, got 0".into(),
            ));
        }
        if self.b == 0 {
            return Err(FilterError::Input(
                "at least one trajectory is needed, got 0".into(),
            ));
        }
        if self.obs.len() != self.b * self.t * m {
            return Err(FilterError::Input(format!(
                "observations hold {} values, expected B x T x m = {} x {} x {} = {}",
                self.obs.len(),
                self.b,
                self.t,
                m,
                self.b * self.t * m
            )));
        }
        if self.params.len() != self.model.n_params() {
            return Err(FilterError::Input(format!(
                "parameter vector has {} values, the model's layout needs {}",
                self.params.len(),
                self.model.n_params()
            )));
        }
        if let Some(i) = self.params.iter().position(|v| !v.is_finite()) {
            return Err(FilterError::Input(format!(
                "parameter {} is {} (not finite)",
                self.model.layout().name_of(i),
                self.params[i]
            )));
        }
        if self.prior.dim() != d {
            return Err(FilterError::Input(format!(
                "prior has dimension {}, the model's state has {d}",
                self.prior.dim()
            )));
        }
        if !(0.0..=1.0).contains(&self.cfg.alpha) {
            return Err(FilterError::Input(format!(
                "alpha must lie in [0, 1], got {}",
                self.cfg.alpha
            )));
        }
        if self.cfg.kappa < 0.0 || self.cfg.kappa.is_nan() {
            return Err(FilterError::Input(format!(
                "kappa must be >= 0, got {}",
                self.cfg.kappa
            )));
        }
        if self.cfg.pl_block == 0 {
            return Err(FilterError::Input(
                "PL block length must be at least 1".into(),
            ));
        }
        Ok(())
    }
}

/// The stages of DESIGN section 4. A backend owns the tape (particles, ancestors, log-weights,
/// resampling decisions per step); stages are addressed by step index. Host-side values
/// (estimates, losses, gradients) cross the interface as f64.
pub trait Backend {
    fn name(&self) -> String;
    /// Allocate the tape and upload the problem.
    fn setup(&mut self, p: &Problem) -> Result<()>;
    /// Step 0: particles from the prior, log W = -log N.
    fn init_particles(&mut self) -> Result<()>;
    /// Step t >= 1: ESS test on log W_{t-1}, soft systematic resampling where it fires.
    fn resample(&mut self, t: usize) -> Result<()>;
    /// Step t: propose x_t from the chosen ancestors and compute log r.
    fn propose_weigh(&mut self, t: usize) -> Result<()>;
    /// Step t: log W_t, log Zhat_t and the estimate.
    fn normalise(&mut self, t: usize) -> Result<()>;
    /// Estimates [B][T][d], log Zhat [B][T], and how many (b, t) resampled.
    fn read_forward(&mut self) -> Result<ForwardOut>;
    /// The particles [B][N][d] and normalised log-weights log W [B][N] of step t >= 1, read
    /// right after `normalise(t)`, where the backend can (`sdpf filter --particles-out`).
    fn read_particles(&mut self, _t: usize) -> Result<(Vec<f64>, Vec<f64>)> {
        Err(FilterError::Input(format!(
            "the {} backend cannot read particle clouds; use --backend cpu",
            self.name()
        )))
    }

    /// Start the backward pass with dL/dxhat [B][T][d] and dL/dlog Zhat [B][T]; zero the gradient.
    fn begin_backward(&mut self, dxhat: &[f64], dlogz: &[f64]) -> Result<()>;
    fn normalise_bwd(&mut self, t: usize) -> Result<()>;
    /// Always followed by resample_bwd(t): a backend may defer this stage's work into it (the
    /// GPU path does for models without parameters, one kernel for both).
    fn propose_weigh_bwd(&mut self, t: usize) -> Result<()>;
    fn resample_bwd(&mut self, t: usize) -> Result<()>;
    /// L_PL (value) with `coef` x its parameter gradient added to the gradient accumulator.
    fn loss_pl(&mut self, coef: f64) -> Result<f64>;
    /// The accumulated parameter gradient (sum of the per-particle parts, reduced
    /// deterministically); after `setup_runs`, [R][n_params] run-major.
    fn read_grads(&mut self) -> Result<Vec<f64>>;

    /// Whether the stages carry a run axis (`setup_runs`, `loss_pl_runs`). Without one the
    /// batched drivers run the runs one after another through `setup`.
    fn has_run_axis(&self) -> bool {
        false
    }
    /// Allocate the tape for R runs side by side (B = R x B_r trajectories, run-major) and
    /// upload each run's parameters, observations, prior and filter key.
    fn setup_runs(&mut self, _runs: &Runs) -> Result<()> {
        Err(FilterError::Backend(format!(
            "{} has no run axis: train the runs one after another",
            self.name()
        )))
    }
    /// Per-run L_PL with `coefs[r]` x run r's parameter gradient added to run r's accumulator.
    fn loss_pl_runs(&mut self, coefs: &[f64]) -> Result<Vec<f64>> {
        match coefs {
            [c] => Ok(vec![self.loss_pl(*c)?]),
            _ => Err(FilterError::Backend(format!(
                "{} has no run axis: got {} PL coefficients, expected 1",
                self.name(),
                coefs.len()
            ))),
        }
    }

    /// Number this pass's trajectories from `traj0` in the RNG addresses, so a problem run in
    /// groups of trajectories draws the same noise as run whole.
    fn set_traj_offset(&mut self, traj0: usize);
    /// Number the trajectories of every pass from `k` on top of the pass's own offset: a
    /// problem that is one block of a larger batch draws the noise the block draws there. A
    /// backend without it refuses k > 0.
    fn set_traj_base(&mut self, k: usize) -> Result<()> {
        if k == 0 {
            Ok(())
        } else {
            Err(FilterError::Backend(format!(
                "{} cannot number trajectories from {k}",
                self.name()
            )))
        }
    }
    /// A custom model's own loss terms of the last backward pass (`CustomStage::model_losses`);
    /// empty for the built-in models.
    fn model_losses(&self) -> Vec<f64> {
        self.model_losses_runs()
            .into_iter()
            .next()
            .unwrap_or_default()
    }
    /// `model_losses` of each run of the last pass (after `setup_runs`); empty for the
    /// built-in models.
    fn model_losses_runs(&self) -> Vec<Vec<f64>> {
        vec![]
    }
    /// The most trajectories of `p` one pass can hold (device buffer limits, memory budget);
    /// the driver runs larger problems in groups.
    fn max_trajectories(&mut self, _p: &Problem) -> usize {
        usize::MAX
    }
    /// Whether the passes set up from now on keep every step for a backward pass (the
    /// default). The forward-only drivers (`forward`, `forward_runs`) turn it off for their
    /// passes: a backend may then hold only the two steps a forward step reads and no backward
    /// buffers, and `max_trajectories` may grow accordingly. The stages of a backward pass
    /// after a pass set up without the tape are an error.
    fn set_keep_tape(&mut self, _keep: bool) {}

    /// Stop the gradient through the particles' states every `k` steps in the following
    /// backward passes (truncated backpropagation through time: dL/dx_t is not carried into
    /// x_{t-1} where t - 1 is a multiple of k; the log-weights' gradient still is); 0: the whole
    /// chain. Both paths have it; a backend without it refuses k > 0.
    fn set_grad_window(&mut self, k: usize) -> Result<()> {
        if k == 0 {
            Ok(())
        } else {
            Err(FilterError::Input(format!(
                "the {} backend has no truncated backward pass (--bptt {k}); use --backend cpu \
                 or --bptt 0",
                self.name()
            )))
        }
    }

    /// Device time per stage since the last reset (name, seconds, dispatches), where the
    /// backend measures it (the GPU path with timestamp queries and profiling on).
    fn stage_times(&mut self) -> Vec<(String, f64, usize)> {
        vec![]
    }
    fn reset_stage_times(&mut self) {}
}

/// One run of a batch: its own parameters, observations [B_r][T][m], prior and filter seed,
/// and, for a custom model that holds a run's own data (labels, masks), its own model of the
/// batch's shape (`None`: the batch's model).
#[derive(Clone, Debug)]
pub struct Run<'a> {
    pub params: &'a [f64],
    pub obs: &'a [f32],
    pub prior: Prior,
    pub seed: u64,
    pub model: Option<&'a Model>,
}

/// R independent runs of one model shape, filtered side by side: every run has B_r = `b`
/// trajectories of `t` steps and the filter settings `cfg` (whose seed is replaced by each
/// run's own). Run r alone is `problem(r)`; side by side it draws the same noise.
#[derive(Clone, Debug)]
pub struct Runs<'a> {
    pub model: &'a Model,
    pub b: usize,
    pub t: usize,
    pub cfg: FilterConfig,
    pub runs: Vec<Run<'a>>,
}

impl<'a> Runs<'a> {
    /// Run `r` as a problem of its own.
    pub fn problem(&self, r: usize) -> Problem<'a> {
        let run = &self.runs[r];
        Problem {
            model: run.model.unwrap_or(self.model),
            params: run.params,
            obs: run.obs,
            b: self.b,
            t: self.t,
            cfg: FilterConfig {
                seed: run.seed,
                ..self.cfg.clone()
            },
            prior: run.prior.clone(),
        }
    }

    pub fn validate(&self) -> Result<()> {
        if self.runs.is_empty() {
            return Err(FilterError::Input(
                "a batch needs at least one run, got 0".into(),
            ));
        }
        for r in 0..self.runs.len() {
            if let Some(m) = self.runs[r].model {
                let same = m.d() == self.model.d()
                    && m.m() == self.model.m()
                    && m.n_params() == self.model.n_params()
                    && m.est_dim() == self.model.est_dim();
                if !matches!((m, self.model), (Model::Custom(_), Model::Custom(_))) || !same {
                    return Err(FilterError::Input(format!(
                        "run {r}: a run's own model must be a custom model of the batch's \
                         shape, got {} for {}",
                        m.name(),
                        self.model.name()
                    )));
                }
            }
            self.problem(r)
                .validate()
                .map_err(|e| FilterError::Input(format!("run {r}: {e}")))?;
        }
        Ok(())
    }
}

#[derive(Clone, Debug, Default)]
pub struct ForwardOut {
    /// Estimates [B][T][Model::est_dim()]: the weighted mean of the particles, or of a custom
    /// model's features.
    pub xhat: Vec<f64>,
    pub logz: Vec<f64>,
    pub resampled: usize,
}

impl ForwardOut {
    /// Append the next trajectories' output (a later group of the same problem).
    fn append(&mut self, o: ForwardOut) {
        self.xhat.extend(o.xhat);
        self.logz.extend(o.logz);
        self.resampled += o.resampled;
    }

    /// Sum over t of log Zhat_t per trajectory: log of the likelihood estimate.
    pub fn log_lik(&self, b: usize, t: usize) -> Vec<f64> {
        (0..b)
            .map(|i| self.logz[i * t..(i + 1) * t].iter().sum())
            .collect()
    }
}

/// Labelled states for the MSE: `mask[b*T + t]` says whether state (b, t) is labelled.
#[derive(Clone, Debug)]
pub struct Labels<'a> {
    pub states: &'a [f32],
    pub mask: &'a [bool],
}

/// What to differentiate: L = w_mse L_MSE + w_elbo L_ELBO + w_pl L_PL.
#[derive(Clone, Debug, Default)]
pub struct LossSpec<'a> {
    pub labels: Option<Labels<'a>>,
    pub w_mse: f64,
    pub w_elbo: f64,
    pub w_pl: f64,
    /// The problem is a share of a larger batch: the MSE and ELBO divide by the batch's
    /// counts, so the shares of the batch's problems sum to its losses and gradient.
    pub batch: Option<BatchShare>,
}

/// A batch's trajectories and labelled steps in all (`LossSpec::batch`).
#[derive(Clone, Copy, Debug)]
pub struct BatchShare {
    pub b_all: usize,
    pub n_lab: usize,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct LossValues {
    pub mse: f64,
    pub elbo: f64,
    /// NaN when not computed (w_pl = 0).
    pub pl: f64,
    pub total: f64,
    /// A custom model's own loss terms, unweighted and summed over the passes
    /// (`CustomStage::model_losses`; not in `total`); empty for the built-in models.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub model: Vec<f64>,
}

/// Run the forward filter and check for numerical failure. Problems with more trajectories
/// than the backend holds in one pass run in groups (same noise, same results). The backend
/// keeps no tape for a backward pass (`Backend::set_keep_tape`): memory independent of T.
pub fn forward<B: Backend + ?Sized>(bk: &mut B, p: &Problem) -> Result<ForwardOut> {
    bk.set_keep_tape(false);
    let r = forward_grouped(bk, p);
    bk.set_keep_tape(true);
    r
}

/// `Ok` when the current pass kept its tape, else the error a backend gives for `what` (a
/// backward or PL pass) after a forward-only pass. Shared by the backends.
pub fn need_tape(taped: bool, what: &str) -> Result<()> {
    if taped {
        Ok(())
    } else {
        Err(FilterError::Backend(format!(
            "{what} needs the tape, which this forward-only pass did not keep \
             (Backend::set_keep_tape; filter::loss_and_grad keeps it)"
        )))
    }
}

/// `forward` with the whole tape kept, for tools and tests that inspect the stages' buffers
/// afterwards.
pub fn forward_taped<B: Backend + ?Sized>(bk: &mut B, p: &Problem) -> Result<ForwardOut> {
    bk.set_keep_tape(true);
    forward_grouped(bk, p)
}

fn forward_grouped<B: Backend + ?Sized>(bk: &mut B, p: &Problem) -> Result<ForwardOut> {
    p.validate()?;
    let gs = bk.max_trajectories(p).clamp(1, p.b);
    let mut all = ForwardOut::default();
    for g0 in (0..p.b).step_by(gs) {
        let sub = group(p, g0, gs);
        bk.set_traj_offset(g0);
        let out = forward_pass(bk, &sub).map_err(|e| shift_traj(e, g0));
        bk.set_traj_offset(0);
        all.append(out?);
    }
    Ok(all)
}

/// Trajectories g0 .. g0 + gs of a problem.
fn group<'a>(p: &Problem<'a>, g0: usize, gs: usize) -> Problem<'a> {
    let bg = gs.min(p.b - g0);
    let m = p.model.m();
    Problem {
        obs: &p.obs[g0 * p.t * m..(g0 + bg) * p.t * m],
        b: bg,
        ..p.clone()
    }
}

/// A group's error with the trajectory numbered in the whole problem.
fn shift_traj(e: FilterError, g0: usize) -> FilterError {
    match e {
        FilterError::Numerical { step, traj, what } => FilterError::Numerical {
            step,
            traj: traj + g0,
            what,
        },
        e => e,
    }
}

/// A numerical failure in a run-axis pass of R runs of `b` trajectories, named by its run and
/// the trajectory within it (as the run alone would name it).
fn in_run(e: FilterError, b: usize) -> FilterError {
    match e {
        FilterError::Numerical { step, traj, what } if b > 0 => FilterError::Numerical {
            step,
            traj: traj % b,
            what: format!("run {} of the pass: {what}", traj / b),
        },
        e => e,
    }
}

/// The weighted particle clouds of some steps of a forward pass.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Clouds {
    /// The steps (0-based, as the estimates' t), ascending.
    pub steps: Vec<usize>,
    pub b: usize,
    pub n: usize,
    pub d: usize,
    /// [S][B][N][d].
    pub particles: Vec<f64>,
    /// [S][B][N] normalised log-weights.
    pub log_weights: Vec<f64>,
}

/// `forward` that also reads the particle clouds of the 0-based `steps` (those at or beyond T
/// are an error), in one pass over all trajectories (no grouping).
pub fn forward_with_clouds<B: Backend + ?Sized>(
    bk: &mut B,
    p: &Problem,
    steps: &[usize],
) -> Result<(ForwardOut, Clouds)> {
    p.validate()?;
    let mut steps = steps.to_vec();
    steps.sort_unstable();
    steps.dedup();
    if let Some(&s) = steps.iter().find(|&&s| s >= p.t) {
        return Err(FilterError::Input(format!(
            "particle step {s} is beyond the data's {} steps (0..{})",
            p.t,
            p.t - 1
        )));
    }
    bk.set_keep_tape(false);
    bk.setup(p)?;
    bk.init_particles()?;
    let mut clouds = Clouds {
        steps: steps.clone(),
        b: p.b,
        n: p.cfg.n,
        d: p.model.d(),
        ..Default::default()
    };
    for t in 1..=p.t {
        bk.resample(t)?;
        bk.propose_weigh(t)?;
        bk.normalise(t)?;
        if steps.binary_search(&(t - 1)).is_ok() {
            let (x, lw) = bk.read_particles(t)?;
            clouds.particles.extend(x);
            clouds.log_weights.extend(lw);
        }
    }
    let out = bk.read_forward()?;
    check_forward(&out, p)?;
    Ok((out, clouds))
}

fn forward_pass<B: Backend + ?Sized>(bk: &mut B, p: &Problem) -> Result<ForwardOut> {
    bk.setup(p)?;
    bk.init_particles()?;
    for t in 1..=p.t {
        bk.resample(t)?;
        bk.propose_weigh(t)?;
        bk.normalise(t)?;
    }
    let out = bk.read_forward()?;
    check_forward(&out, p)?;
    Ok(out)
}

/// The first (step, trajectory) whose log Zhat or estimate is not finite, as an error.
pub fn check_forward(out: &ForwardOut, p: &Problem) -> Result<()> {
    let d = p.model.est_dim();
    for t in 0..p.t {
        for b in 0..p.b {
            let lz = out.logz[b * p.t + t];
            if !lz.is_finite() {
                let what = if lz == f64::NEG_INFINITY {
                    "all particle weights are -inf (log Zhat = -inf)".to_string()
                } else {
                    format!("log Zhat = {lz}")
                };
                return Err(FilterError::Numerical {
                    step: t + 1,
                    traj: b,
                    what,
                });
            }
            let xh = &out.xhat[(b * p.t + t) * d..(b * p.t + t + 1) * d];
            if let Some(k) = xh.iter().position(|v| !v.is_finite()) {
                return Err(FilterError::Numerical {
                    step: t + 1,
                    traj: b,
                    what: format!("estimate coordinate {k} is {}", xh[k]),
                });
            }
        }
    }
    Ok(())
}

/// MSE over the labelled (b, t), and its gradient with respect to the estimates.
pub fn mse_loss(xhat: &[f64], labels: &Labels, d: usize, scale: f64, dxhat: &mut [f64]) -> f64 {
    let n_lab = labels.mask.iter().filter(|&&m| m).count();
    mse_part(xhat, labels, d, scale, n_lab, dxhat, None)
}

/// The labelled squared errors of some trajectories over `n_lab` labels in all, and their
/// gradient (scaled by `scale`).
/// A custom model's estimates are its features and its supervised term its own
/// (`CustomModel::sup_term`, already divided by `n_lab`).
fn mse_part(
    xhat: &[f64],
    labels: &Labels,
    d: usize,
    scale: f64,
    n_lab: usize,
    dxhat: &mut [f64],
    custom: Option<&crate::model::CustomRef>,
) -> f64 {
    if n_lab == 0 {
        return 0.0;
    }
    let fd = custom.map_or(d, |c| c.0.feat_dim());
    let mut l = 0.0;
    for (k, _) in labels.mask.iter().enumerate().filter(|(_, &m)| m) {
        let (f, st) = (k * fd..(k + 1) * fd, &labels.states[k * d..(k + 1) * d]);
        match custom {
            Some(c) => {
                l +=
                    c.0.sup_term(&xhat[f.clone()], st, scale, n_lab, &mut dxhat[f])
            }
            None => {
                for j in 0..d {
                    let e = xhat[k * d + j] - st[j] as f64;
                    l += e * e;
                    dxhat[k * d + j] += scale * 2.0 * e / n_lab as f64;
                }
            }
        }
    }
    match custom {
        Some(_) => l,
        None => l / n_lab as f64,
    }
}

/// Forward, losses and the gradient of the weighted loss with respect to the parameters.
/// Problems with more trajectories than the backend holds in one pass run in groups: each
/// group's forward and backward in turn, with the losses' normalisers of the whole problem, so
/// the losses and gradient are those of the whole problem (up to summation order).
pub fn loss_and_grad<B: Backend + ?Sized>(
    bk: &mut B,
    p: &Problem,
    loss: &LossSpec,
) -> Result<(LossValues, Vec<f64>, ForwardOut)> {
    p.validate()?;
    check_labels(p, loss)?;
    bk.set_keep_tape(true);
    let (b_all, n_lab) = normalisers(p, loss);
    let gs = bk.max_trajectories(p).clamp(1, p.b);
    let mut lv = LossValues::default();
    let mut grad = vec![0.0; p.model.n_params()];
    let mut all = ForwardOut::default();
    for g0 in (0..p.b).step_by(gs) {
        let sub = group(p, g0, gs);
        bk.set_traj_offset(g0);
        let r =
            group_loss_and_grad(bk, &sub, b_all, g0, loss, n_lab).map_err(|e| shift_traj(e, g0));
        bk.set_traj_offset(0);
        add_part((&mut lv, &mut grad, &mut all), r?);
    }
    set_total(&mut lv, loss);
    check_grads(&grad, p)?;
    Ok((lv, grad, all))
}

/// Adds a trajectory group's loss parts, gradient and forward outputs to the whole problem's.
fn add_part(
    (lv, grad, all): (&mut LossValues, &mut [f64], &mut ForwardOut),
    (part, g, out): (LossValues, Vec<f64>, ForwardOut),
) {
    lv.mse += part.mse;
    lv.elbo += part.elbo;
    lv.pl += part.pl;
    lv.model.resize(part.model.len().max(lv.model.len()), 0.0);
    for (a, v) in lv.model.iter_mut().zip(&part.model) {
        *a += v;
    }
    for (a, v) in grad.iter_mut().zip(g) {
        *a += v;
    }
    all.append(out);
}

/// The weighted total; PL (walking every lineage again, and re-materialising checkpointed
/// steps) is only computed when its weight is non-zero, and is NaN otherwise.
fn set_total(lv: &mut LossValues, loss: &LossSpec) {
    lv.total = loss.w_mse * lv.mse + loss.w_elbo * lv.elbo;
    if loss.w_pl != 0.0 {
        lv.total += loss.w_pl * lv.pl;
    } else {
        lv.pl = f64::NAN;
    }
}

/// Labels must cover every (trajectory, step) of the problem.
fn check_labels(p: &Problem, loss: &LossSpec) -> Result<()> {
    let d = p.model.d();
    if let Some(lab) = &loss.labels {
        if lab.mask.len() != p.b * p.t || lab.states.len() != p.b * p.t * d {
            return Err(FilterError::Input(format!(
                "labels hold {} mask entries and {} state values, expected {} and {}",
                lab.mask.len(),
                lab.states.len(),
                p.b * p.t,
                p.b * p.t * d
            )));
        }
    }
    Ok(())
}

/// One group's share: trajectories g0 .. g0 + sub.b of a problem of `b_all`, with `n_lab`
/// labels in all. Returns the group's parts of the (whole-problem) loss values.
fn group_loss_and_grad<B: Backend + ?Sized>(
    bk: &mut B,
    sub: &Problem,
    b_all: usize,
    g0: usize,
    loss: &LossSpec,
    n_lab: usize,
) -> Result<(LossValues, Vec<f64>, ForwardOut)> {
    let out = forward_pass(bk, sub)?;
    let (fd, t) = (sub.model.est_dim(), sub.t);
    let mut dxhat = vec![0.0; sub.b * t * fd];
    let mut dlogz = vec![0.0; sub.b * t];
    let mut lv = seeds(&out, sub, loss, g0, b_all, n_lab, &mut dxhat, &mut dlogz);
    bk.begin_backward(&dxhat, &dlogz)?;
    for s in (1..=t).rev() {
        bk.normalise_bwd(s)?;
        bk.propose_weigh_bwd(s)?;
        bk.resample_bwd(s)?;
    }
    if loss.w_pl != 0.0 {
        let share = pl_share(sub.model, sub.b, b_all);
        lv.pl = share * bk.loss_pl(loss.w_pl * share)?;
    }
    let g = bk.read_grads()?;
    lv.model = bk.model_losses();
    Ok((lv, g, out))
}

/// The factor that makes a pass's PL of `b` trajectories its share of a batch of `b_all`: the
/// backend normalises the built-in models' PL by the pass's B x T; a custom model normalises
/// its own by its batch (1).
fn pl_share(model: &Model, b: usize, b_all: usize) -> f64 {
    match model {
        Model::Custom(_) => 1.0,
        _ => b as f64 / b_all as f64,
    }
}

/// The losses' normalisers: the trajectories and labels of the whole batch the problem is part
/// of (`LossSpec::batch`), or the problem's own.
fn normalisers(p: &Problem, loss: &LossSpec) -> (usize, usize) {
    let n_lab = loss.batch.map_or_else(
        || {
            loss.labels
                .as_ref()
                .map_or(0, |l| l.mask.iter().filter(|&&m| m).count())
        },
        |s| s.n_lab,
    );
    (loss.batch.map_or(p.b, |s| s.b_all), n_lab)
}

/// MSE and ELBO parts and adjoint seeds of trajectories g0 .. g0 + p.b of a problem of `b_all`
/// trajectories with `n_lab` labels in all (the whole problem's normalisers).
#[allow(clippy::too_many_arguments)]
fn seeds(
    out: &ForwardOut,
    p: &Problem,
    loss: &LossSpec,
    g0: usize,
    b_all: usize,
    n_lab: usize,
    dxhat: &mut [f64],
    dlogz: &mut [f64],
) -> LossValues {
    let (d, t) = (p.model.d(), p.t);
    let mut lv = LossValues::default();
    if let Some(lab) = &loss.labels {
        let part = Labels {
            states: &lab.states[g0 * t * d..(g0 + p.b) * t * d],
            mask: &lab.mask[g0 * t..(g0 + p.b) * t],
        };
        let custom = match p.model {
            Model::Custom(c) => Some(c),
            _ => None,
        };
        lv.mse = mse_part(&out.xhat, &part, d, loss.w_mse, n_lab, dxhat, custom);
    }
    let bt = (b_all * t) as f64;
    lv.elbo = -out.logz.iter().sum::<f64>() / bt;
    if loss.w_elbo != 0.0 {
        dlogz.iter_mut().for_each(|v| *v = -loss.w_elbo / bt);
    }
    lv
}

/// The first non-finite gradient entry as a numerical failure.
fn check_grads(g: &[f64], p: &Problem) -> Result<()> {
    if let Some(i) = g.iter().position(|v| !v.is_finite()) {
        return Err(FilterError::Numerical {
            step: 0,
            traj: 0,
            what: format!("gradient of {} is {}", p.model.layout().name_of(i), g[i]),
        });
    }
    Ok(())
}

/// Per-run outcome of a batched call: a numerical failure of one run is its own `Err` and leaves
/// the other runs' results as they would be alone.
pub type RunResults<T> = Vec<Result<T>>;

/// Whether an error belongs to one run (numerical) rather than to the whole batch.
fn is_run_error(e: &FilterError) -> bool {
    matches!(e, FilterError::Numerical { .. })
}

/// Run r's slice of a batched forward output.
fn run_slice(out: &ForwardOut, r: usize, b: usize, t: usize, d: usize) -> ForwardOut {
    ForwardOut {
        xhat: out.xhat[r * b * t * d..(r + 1) * b * t * d].to_vec(),
        logz: out.logz[r * b * t..(r + 1) * b * t].to_vec(),
        // the flags are not split per run; the count is of the whole batch
        resampled: out.resampled,
    }
}

/// The forward filter of every run. On a backend with a run axis all runs go in one pass;
/// otherwise one after another.
pub fn forward_runs<B: Backend + ?Sized>(
    bk: &mut B,
    runs: &Runs,
) -> Result<RunResults<ForwardOut>> {
    runs.validate()?;
    if !bk.has_run_axis() {
        return (0..runs.runs.len())
            .map(|r| match forward(bk, &runs.problem(r)) {
                Err(e) if !is_run_error(&e) => Err(e),
                res => Ok(res),
            })
            .collect();
    }
    bk.set_keep_tape(false);
    let r = forward_runs_pass(bk, runs);
    bk.set_keep_tape(true);
    r
}

fn forward_runs_pass<B: Backend + ?Sized>(
    bk: &mut B,
    runs: &Runs,
) -> Result<RunResults<ForwardOut>> {
    bk.setup_runs(runs)?;
    bk.init_particles()?;
    for t in 1..=runs.t {
        bk.resample(t)?;
        bk.propose_weigh(t)?;
        bk.normalise(t)?;
    }
    let out = bk.read_forward()?;
    let d = runs.model.est_dim();
    Ok((0..runs.runs.len())
        .map(|r| {
            let o = run_slice(&out, r, runs.b, runs.t, d);
            check_forward(&o, &runs.problem(r)).map(|_| o)
        })
        .collect())
}

/// `loss_and_grad` of every run with its own loss weights (`losses[r]`, labels [B_r][T]). On a
/// backend with a run axis: one forward and one backward pass over all runs; a run whose forward
/// fails gets zero adjoints (its tape may hold NaN, which stays inside its own trajectories and
/// gradient chunks) and its error. Runs with more trajectories side by side than the backend
/// holds in one pass (`Backend::max_trajectories`) run in trajectory groups, every run's
/// trajectories g0 .. g0 + gs in one pass, with each run's whole normalisers, so values and
/// gradients are those of one pass up to summation order.
pub fn loss_and_grad_runs<B: Backend + ?Sized>(
    bk: &mut B,
    runs: &Runs,
    losses: &[LossSpec],
) -> Result<RunResults<(LossValues, Vec<f64>, ForwardOut)>> {
    let nr = runs.runs.len();
    if losses.len() != nr {
        return Err(FilterError::Input(format!(
            "{} loss specifications for {nr} runs",
            losses.len()
        )));
    }
    if !bk.has_run_axis() {
        runs.validate()?;
        return (0..nr)
            .map(|r| match loss_and_grad(bk, &runs.problem(r), &losses[r]) {
                Err(e) if !is_run_error(&e) => Err(e),
                res => Ok(res),
            })
            .collect();
    }
    runs.validate()?;
    // bad labels are the caller's error, for the whole batch
    for (r, l) in losses.iter().enumerate() {
        check_labels(&runs.problem(r), l)?;
    }
    bk.set_keep_tape(true);
    // each run's whole normalisers, for every group of its trajectories
    let norms: Vec<(usize, usize)> = (0..nr)
        .map(|r| normalisers(&runs.problem(r), &losses[r]))
        .collect();
    let whole = Problem {
        b: nr * runs.b,
        ..runs.problem(0)
    };
    let gs = (bk.max_trajectories(&whole) / nr).clamp(1, runs.b);
    let mut acc: RunResults<(LossValues, Vec<f64>, ForwardOut)> = (0..nr)
        .map(|_| {
            let g = vec![0.0; runs.model.n_params()];
            Ok((LossValues::default(), g, ForwardOut::default()))
        })
        .collect();
    for g0 in (0..runs.b).step_by(gs) {
        let sub = Runs {
            b: gs.min(runs.b - g0),
            runs: (0..nr)
                .map(|r| Run {
                    obs: group(&runs.problem(r), g0, gs).obs,
                    ..runs.runs[r].clone()
                })
                .collect(),
            ..runs.clone()
        };
        bk.set_traj_offset(g0);
        let res = runs_pass(bk, &sub, losses, g0, &norms).map_err(|e| shift_traj(e, g0));
        bk.set_traj_offset(0);
        for (a, x) in acc.iter_mut().zip(res?) {
            match (a.as_mut(), x) {
                (Ok((lv, g, out)), Ok(part)) => add_part((lv, g, out), part),
                (Ok(_), Err(e)) => *a = Err(shift_traj(e, g0)),
                (Err(_), _) => {}
            }
        }
    }
    for (r, a) in acc.iter_mut().enumerate() {
        if let Ok((lv, g, _)) = a {
            set_total(lv, &losses[r]);
            if let Err(e) = check_grads(g, &runs.problem(r)) {
                *a = Err(e);
            }
        }
    }
    Ok(acc)
}

/// One run-axis pass of `loss_and_grad_runs` over trajectories g0 .. g0 + runs.b of every run,
/// with each run's whole normalisers `norms[r]` (trajectories, labels): each run's loss parts
/// (without the total), gradient and forward outputs, or its own error.
fn runs_pass<B: Backend + ?Sized>(
    bk: &mut B,
    runs: &Runs,
    losses: &[LossSpec],
    g0: usize,
    norms: &[(usize, usize)],
) -> Result<RunResults<(LossValues, Vec<f64>, ForwardOut)>> {
    let nr = runs.runs.len();
    let fw = forward_runs_pass(bk, runs)?;
    // the estimate's width: the particles' or a custom model's features
    let (b, t, d) = (runs.b, runs.t, runs.model.est_dim());
    let mut dxhat = vec![0.0; nr * b * t * d];
    let mut dlogz = vec![0.0; nr * b * t];
    let mut lvs: Vec<Result<LossValues>> = Vec::with_capacity(nr);
    for (r, f) in fw.iter().enumerate() {
        lvs.push(match f {
            Ok(o) => {
                let (b_all, n_lab) = norms[r];
                Ok(seeds(
                    o,
                    &runs.problem(r),
                    &losses[r],
                    g0,
                    b_all,
                    n_lab,
                    &mut dxhat[r * b * t * d..(r + 1) * b * t * d],
                    &mut dlogz[r * b * t..(r + 1) * b * t],
                ))
            }
            Err(e) => Err(e.clone()),
        });
    }
    let backward = |bk: &mut B| -> Result<()> {
        bk.begin_backward(&dxhat, &dlogz)?;
        for s in (1..=t).rev() {
            bk.normalise_bwd(s)?;
            bk.propose_weigh_bwd(s)?;
            bk.resample_bwd(s)?;
        }
        Ok(())
    };
    backward(bk).map_err(|e| in_run(e, b))?;
    // each run's PL as its share of its batch (as in `loss_and_grad`)
    let share: Vec<f64> = (0..nr)
        .map(|r| pl_share(runs.problem(r).model, b, norms[r].0))
        .collect();
    let coefs: Vec<f64> = (0..nr)
        .map(|r| match lvs[r] {
            Ok(_) => losses[r].w_pl * share[r],
            Err(_) => 0.0,
        })
        .collect();
    // PL walks every lineage again: only when some run asks for it (as in `loss_and_grad`)
    let pls = if coefs.iter().any(|&c| c != 0.0) {
        bk.loss_pl_runs(&coefs)?
    } else {
        vec![f64::NAN; nr]
    };
    let g = bk.read_grads()?;
    let own = bk.model_losses_runs();
    let np = runs.model.n_params();
    Ok(fw
        .into_iter()
        .zip(lvs)
        .enumerate()
        .map(|(r, (f, lv))| {
            let (o, mut lv) = (f?, lv?);
            lv.pl = share[r] * pls[r];
            lv.model = own.get(r).cloned().unwrap_or_default();
            Ok((lv, g[r * np..(r + 1) * np].to_vec(), o))
        })
        .collect())
}

/// RMSE = sqrt(mean over (b, t, coordinate) of (x* - xhat)^2).
pub fn rmse(xhat: &[f64], states: &[f32]) -> f64 {
    let s: f64 = xhat
        .iter()
        .zip(states)
        .map(|(a, &b)| (a - b as f64).powi(2))
        .sum();
    (s / xhat.len() as f64).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run-axis pass's numerical failure names the run and the trajectory within it.
    #[test]
    fn run_axis_failures_name_their_run() {
        let e = FilterError::Numerical {
            step: 4,
            traj: 7,
            what: "dL/dparent is NaN".into(),
        };
        match in_run(e, 3) {
            FilterError::Numerical { step, traj, what } => {
                assert_eq!((step, traj), (4, 1));
                assert_eq!(what, "run 2 of the pass: dL/dparent is NaN");
            }
            e => panic!("{e}"),
        }
        let other = in_run(FilterError::Input("bad".into()), 3);
        assert!(matches!(other, FilterError::Input(m) if m == "bad"));
    }
}
