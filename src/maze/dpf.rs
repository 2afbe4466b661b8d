//! The maze DPF: a bootstrap particle filter over poses (x, y, omega) with the
//! odometry motion model, soft resampling and the learnt cosine likelihood, run over a block of
//! trajectories, with the supervised, ELBO, pseudo-likelihood and auto-encoder losses and their
//! exact gradient.
//!
//! A block is a problem of the filter driver (`filter::loss_and_grad`,
//! `filter::forward_with_clouds`) whose model is `filter_model::MazeFilter`, on the CPU
//! backend or, on the GPU path, on a `GpuBackend` (`Workspace::gpu`) that keeps the tape,
//! resampling, normalisation, the proposal and the weights on the device (`gpu::maze_tape`);
//! `run_blocks` passes R runs' blocks through the driver's run axis at once. Bootstrap
//! proposal: particles move by the fixed motion model, so they do not depend on the
//! parameters; the gradient flows through the log-weights only. `propose_particle` and the
//! model's per-stage functions are the GPU kernels' CPU twin.
use super::model::{MazeNet, MazeNorm};
use super::sim::MazeDataset;
use crate::backend::SharedBackend;
use crate::filter::Backend;
use crate::real::Real;
use serde::{Deserialize, Serialize};

/// Filter settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DpfConfig {
    /// Particles per trajectory.
    pub particles: usize,
    /// Resample when ESS < kappa N (>= 1: every step).
    pub kappa: f64,
    /// Soft-resampling mixture weight (1 = plain systematic resampling).
    pub alpha: f64,
    /// Block length of the pseudo-likelihood.
    pub pl_block: usize,
    /// Dropout rate on the observation encoder's flattened features while training.
    pub dropout: f64,
    /// Where the filter runs: on the GPU path (a `GpuBackend` in `Workspace::gpu`, on
    /// `backend.adapter`, its memory bounded by `backend.tape_memory_gb`) where
    /// `backend.backend` is `Gpu`, else on the CPU path (with `backend.checkpoint_every` and
    /// `backend.tape_memory_gb`). Not part of a model, so not saved with one.
    #[serde(skip)]
    pub backend: crate::backend::BackendOptions,
    /// The measurement log-likelihood is this times the cosine score -ln(1e-8 + 1 - cos): a
    /// temperature on how sharply the weights tell particles apart (1: Wen et al.'s).
    #[serde(default = "one")]
    pub loglik_scale: f64,
}

/// The serde default of a scale.
pub(crate) fn one() -> f64 {
    1.0
}

impl Default for DpfConfig {
    fn default() -> Self {
        DpfConfig {
            particles: 100,
            kappa: 0.5,
            alpha: 0.5,
            pl_block: 10,
            dropout: 0.2,
            backend: crate::backend::BackendOptions {
                backend: crate::backend::BackendChoice::Cpu,
                ..Default::default()
            },
            loglik_scale: 1.0,
        }
    }
}

impl DpfConfig {
    /// Whether the filter runs on the GPU path.
    pub fn on_gpu(&self) -> bool {
        self.backend.backend.is_gpu()
    }
}

/// Weights of the loss terms: L = sup L_sup + elbo L_ELBO + pl L_PL + ae L_AE.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LossWeights {
    pub sup: f64,
    pub elbo: f64,
    pub pl: f64,
    pub ae: f64,
    /// The supervised term as the negative log of a Gaussian mixture over the particles at
    /// the true pose, with these (position, heading) standard deviations; `None`: the squared
    /// error of the estimate (the paper's).
    #[serde(default)]
    pub nll_std: Option<[f64; 2]>,
}

/// Loss values (each already divided by its whole-batch normaliser; a block's share sums).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LossParts {
    pub sup: f64,
    pub elbo: f64,
    pub pl: f64,
    pub ae: f64,
    pub total: f64,
}

impl LossParts {
    pub fn add(&mut self, o: &LossParts) {
        self.sup += o.sup;
        self.elbo += o.elbo;
        self.pl += o.pl;
        self.ae += o.ae;
        self.total += o.total;
    }
}

/// One block of trajectories of a data set, and the normalisers of the whole batch it is part
/// of (so that block shares of losses and gradients sum to the batch's).
#[derive(Clone, Copy, Debug)]
pub struct Block<'a> {
    pub data: &'a MazeDataset,
    /// Trajectory indices into `data`.
    pub trajs: &'a [usize],
    /// Label mask over all of `data` (index i * t_len + t), for the supervised loss.
    pub mask: Option<&'a [bool]>,
    /// Trajectories in the whole batch.
    pub b_all: usize,
    /// Labelled steps in the whole batch.
    pub n_lab_all: usize,
    /// Seed of the filter noise (initial particles, resampling, motion noise).
    pub seed: u64,
    /// Offset of this block's trajectories in the random streams.
    pub traj0: usize,
    /// Seed of the dropout masks; `None`: no dropout (evaluation).
    pub dropout_seed: Option<u64>,
    /// Initial particles around each trajectory's true first pose with these standard
    /// deviations (x, y, heading), for training on subsequences; `None`: uniform over the
    /// free space (global localisation).
    pub init_std: Option<[f32; 3]>,
}

/// What a block's filter produced.
#[derive(Clone, Debug, Default)]
pub struct BlockOut {
    pub loss: LossParts,
    /// Estimates (x, y, omega) per (trajectory of the block, step).
    pub xhat: Vec<[f64; 3]>,
    /// Particles per step [t][b][i] and their normalised log-weights, when kept.
    pub particles: Vec<Vec<[f32; 3]>>,
    pub log_weights: Vec<Vec<f32>>,
    /// Effective sample size 1 / sum w^2 of the normalised weights per (trajectory, step): of
    /// a forward pass, or of a gradient pass that keeps its clouds (empty otherwise).
    pub ess: Vec<f64>,
}

/// What a block keeps between calls: the GPU path's backend when set (its tape and kernels
/// kept for the next block of the shape). The CPU path's buffers and backends are pooled
/// (`filter_model::{take,give}_pooled`).
#[derive(Default)]
pub struct Workspace {
    pub gpu: Option<SharedBackend>,
    /// The options `gpu` was made with (`DpfConfig::backend`).
    pub opts: crate::backend::BackendOptions,
}

/// Workspaces kept between calls (one per concurrent block), so a GPU backend is made once.
#[derive(Default)]
pub struct WorkspacePool(std::sync::Mutex<Vec<Workspace>>);

impl WorkspacePool {
    /// Runs `f` with a workspace from the pool (a new one when all are in use).
    pub fn with<R>(&self, f: impl FnOnce(&mut Workspace) -> R) -> R {
        let mut ws = self.0.lock().unwrap().pop().unwrap_or_default();
        let r = f(&mut ws);
        self.0.lock().unwrap().push(ws);
        r
    }

    /// Runs `f` with a workspace whose GPU backend is there when `cfg` runs on the GPU path
    /// (made with `cfg.backend` the first time) and gone otherwise.
    pub fn with_cfg<R>(
        &self,
        cfg: &DpfConfig,
        f: impl FnOnce(&mut Workspace) -> Result<R, String>,
    ) -> Result<R, String> {
        self.with(|ws| {
            if !cfg.on_gpu() {
                ws.gpu = None;
            } else if ws.gpu.is_none() || ws.opts != cfg.backend {
                ws.gpu = Some(crate::backend::gpu_shared(&cfg.backend)?);
                ws.opts = cfg.backend.clone();
            }
            f(ws)
        })
    }
}

/// Runs the filter over a block and returns its losses; when `grad` is given, adds the
/// gradient of the weighted loss to it. `keep` keeps the particle clouds (for pictures). With
/// `stage` (a workspace's GPU backend) the filter runs on the GPU path in f32, otherwise on a
/// pooled CPU backend in F: through the filter driver (`filter::loss_and_grad`,
/// `filter::forward_with_clouds`), the model `filter_model::MazeFilter`.
#[allow(clippy::too_many_arguments)]
pub fn run_block<F: Real>(
    net: &MazeNet,
    p: &[F],
    norm: &MazeNorm,
    cfg: &DpfConfig,
    blk: &Block,
    w: &LossWeights,
    grad: Option<&mut [F]>,
    keep: bool,
    stage: Option<SharedBackend>,
) -> Result<BlockOut, String> {
    let (bk, t_len, n) = (blk.trajs.len(), blk.data.t_len, cfg.particles);
    if n == 0 {
        return Err("particle count must be at least 1, got 0".into());
    }
    if bk == 0 || t_len == 0 {
        return Err("a block needs at least one trajectory of at least one step".into());
    }
    let mut out = BlockOut::default();
    let clouds = if grad.is_some() || *w != LossWeights::default() {
        let (loss, g, xhat, ess, clouds) =
            loss_grad_driver_keep(net, p, norm, cfg, blk, w, keep, stage)?;
        (out.loss, out.xhat, out.ess) = (loss, xhat, ess);
        if let Some(gp) = grad {
            for (a, v) in gp.iter_mut().zip(g) {
                *a += v;
            }
        }
        clouds
    } else {
        let (xhat, ess, clouds) = forward_driver_clouds(net, p, norm, cfg, blk, keep, stage)?;
        (out.xhat, out.ess) = (xhat, ess);
        clouds
    };
    if let Some(c) = clouds {
        let bn = c.b * c.n;
        for s in 0..c.steps.len() {
            out.particles.push(
                c.particles[s * bn * 3..(s + 1) * bn * 3]
                    .chunks(3)
                    .map(|v| [v[0] as f32, v[1] as f32, v[2] as f32])
                    .collect(),
            );
            out.log_weights.push(
                c.log_weights[s * bn..(s + 1) * bn]
                    .iter()
                    .map(|&v| v as f32)
                    .collect(),
            );
        }
    }
    Ok(out)
}

/// Gradient passes of R runs' blocks side by side: one block per run, every block of one shape
/// (trajectories, steps, first trajectory in the batch) with the run's parameters `ps[r]`,
/// block `blks[r]` and weights `ws[r]`, in one pass of the driver's run axis
/// (`filter::loss_and_grad_runs`) on `stage` (the GPU path's backend, its kernels dispatched
/// once per step for all runs) or a CPU backend. Each run's losses and gradient are those of
/// `run_block` alone; a run whose filter fails numerically gets its own error.
#[allow(clippy::type_complexity)]
pub fn run_blocks<F: Real>(
    net: &MazeNet,
    ps: &[&[F]],
    norm: &MazeNorm,
    cfg: &DpfConfig,
    blks: &[Block],
    ws: &[LossWeights],
    stage: Option<SharedBackend>,
) -> Result<Vec<Result<(LossParts, Vec<F>), String>>, String> {
    let nr = blks.len();
    if nr == 0 || ps.len() != nr || ws.len() != nr {
        return Err(format!(
            "runs side by side need one parameter vector, block and weighting each: got {}, {nr} \
             and {}",
            ps.len(),
            ws.len()
        ));
    }
    let (bk, t_len, n) = (blks[0].trajs.len(), blks[0].data.t_len, cfg.particles);
    if n == 0 {
        return Err("particle count must be at least 1, got 0".into());
    }
    if bk == 0 || t_len == 0 {
        return Err("a block needs at least one trajectory of at least one step".into());
    }
    if let Some(r) = blks
        .iter()
        .position(|b| (b.trajs.len(), b.data.t_len, b.traj0) != (bk, t_len, blks[0].traj0))
    {
        return Err(format!(
            "runs side by side need one block shape: run 0 has {bk} trajectories of {t_len} \
             steps from {}, run {r} {} of {} from {}",
            blks[0].traj0,
            blks[r].trajs.len(),
            blks[r].data.t_len,
            blks[r].traj0
        ));
    }
    let dbs: Vec<DriverBlock> = (0..nr)
        .map(|r| DriverBlock::new(net, ps[r], norm, cfg, &blks[r], &ws[r]))
        .collect();
    let specs: Vec<_> = (0..nr).map(|r| dbs[r].spec(&blks[r], &ws[r])).collect();
    let runs = crate::filter::Runs {
        model: &dbs[0].model,
        b: bk,
        t: t_len,
        cfg: dbs[0].cfg.clone(),
        runs: dbs
            .iter()
            .map(|db| crate::filter::Run {
                params: &db.params,
                obs: &db.obs,
                prior: db.prior.clone(),
                seed: db.cfg.seed,
                model: Some(&db.model),
            })
            .collect(),
    };
    let res = with_backend::<F, _>(blks[0].traj0, stage.as_ref(), &cfg.backend, |be| {
        crate::filter::loss_and_grad_runs(be, &runs, &specs)
    })?
    .map_err(|e| e.to_string())?;
    Ok(res
        .into_iter()
        .enumerate()
        .map(|(r, x)| {
            let (lv, g, out) = x.map_err(|e| e.to_string())?;
            let loss = loss_parts(&lv, &out, &blks[r], &ws[r]);
            Ok((loss, g.iter().map(|&v| F::c(v)).collect()))
        })
        .collect())
}

/// A CPU backend in the scalar F, kept between blocks (`filter_model::{take,give}_pooled`).
struct PooledBackend<F>(
    Box<dyn Backend + Send>,
    crate::backend::BackendOptions,
    std::marker::PhantomData<F>,
);

/// Runs `f` with the GPU path's backend `gpu` when given, else a CPU backend, for a block
/// whose trajectories start at `traj0` in the random streams. CPU backends are kept between
/// blocks, so their tapes are not allocated and faulted in again at every gradient step; they
/// have a run axis (for `run_blocks`), which the one-problem drivers of `run_block` do not use.
fn with_backend<F: Real, R>(
    traj0: usize,
    gpu: Option<&SharedBackend>,
    opts: &crate::backend::BackendOptions,
    f: impl FnOnce(&mut dyn Backend) -> R,
) -> Result<R, String> {
    use super::filter_model::{give_pooled, take_pooled};
    if let Some(g) = gpu {
        let mut be = g
            .lock()
            .map_err(|_| "the GPU path's backend was poisoned by a panic".to_string())?;
        be.set_traj_base(traj0).map_err(|e| e.to_string())?;
        return Ok(f(be.as_mut()));
    }
    // a pooled backend of other options (checkpointing, memory bound) is made again
    let mut be = take_pooled::<PooledBackend<F>>()
        .filter(|b| b.1 == *opts)
        .unwrap_or_else(|| {
            PooledBackend(
                crate::backend::cpu_inline_runs::<F>(opts),
                opts.clone(),
                std::marker::PhantomData,
            )
        });
    be.0.set_traj_base(traj0).map_err(|e| e.to_string())?;
    let r = f(be.0.as_mut());
    give_pooled(be);
    Ok(r)
}

/// The block as a problem of the filter driver (`filter_model::MazeFilter`): observations
/// (raw image, odometry) [B][T][1731], the maze's start box as the prior, the block's labels.
struct DriverBlock {
    model: crate::model::Model,
    params: Vec<f64>,
    obs: Vec<f32>,
    states: Vec<f32>,
    mask: Vec<bool>,
    cfg: crate::filter::FilterConfig,
    prior: crate::filter::Prior,
}

impl DriverBlock {
    fn new<F: Real>(
        net: &MazeNet,
        p: &[F],
        norm: &MazeNorm,
        cfg: &DpfConfig,
        blk: &Block,
        w: &LossWeights,
    ) -> DriverBlock {
        use super::filter_model::{MazeFilter, OBS_LEN};
        let data = blk.data;
        let (bk, t_len) = (blk.trajs.len(), data.t_len);
        let mut obs = Vec::with_capacity(bk * t_len * OBS_LEN);
        let (mut states, mut mask) = (vec![], vec![]);
        for &tr in blk.trajs {
            for t in 0..t_len {
                obs.extend(data.image(tr, t).iter().map(|&v| v as f32));
                obs.extend(data.action(tr, t));
                states.extend(data.state(tr, t));
                mask.push(blk.mask.is_some_and(|m| m[tr * t_len + t]));
            }
        }
        let model = MazeFilter {
            net: net.clone(),
            norm: norm.clone(),
            maze: data.maze.clone(),
            clearance: data.options.clearance,
            loglik_scale: cfg.loglik_scale,
            dropout: (cfg.dropout, blk.dropout_seed),
            b_all: blk.b_all,
            ae_weight: w.ae,
            nll: w.nll_std.map(|std| super::filter_model::Nll {
                std,
                w: w.sup,
                n_lab: blk.n_lab_all,
                labels: mask
                    .iter()
                    .zip(states.chunks(3))
                    .map(|(&m, s)| m.then(|| [s[0], s[1], s[2]]))
                    .collect(),
            }),
            start: blk
                .init_std
                .map(|sd| (sd, blk.trajs.iter().map(|&tr| data.state(tr, 0)).collect())),
        }
        .into_model();
        let pi = std::f64::consts::PI;
        DriverBlock {
            model,
            params: p.iter().map(|v| v.to64()).collect(),
            obs,
            states,
            mask,
            cfg: crate::filter::FilterConfig {
                n: cfg.particles,
                kappa: cfg.kappa,
                alpha: cfg.alpha,
                seed: blk.seed,
                pl_block: cfg.pl_block,
            },
            // the box the start particles are drawn in; the model keeps those in the free space
            prior: crate::filter::Prior::Uniform {
                lo: vec![0.0, 0.0, -pi],
                hi: vec![data.maze.width as f64, data.maze.height as f64, pi],
            },
        }
    }

    /// The driver's loss specification of the block's weights: the mixture NLL is the model's
    /// own term, the MSE the driver's.
    fn spec(&self, blk: &Block, w: &LossWeights) -> crate::filter::LossSpec<'_> {
        use crate::filter::{BatchShare, Labels, LossSpec};
        let mse = w.nll_std.is_none();
        LossSpec {
            labels: mse.then(|| Labels {
                states: &self.states,
                mask: &self.mask,
            }),
            w_mse: if mse { w.sup } else { 0.0 },
            w_elbo: w.elbo,
            w_pl: w.pl,
            batch: Some(BatchShare {
                b_all: blk.b_all,
                n_lab: blk.n_lab_all,
            }),
        }
    }

    fn problem(&self, b: usize, t: usize) -> crate::filter::Problem<'_> {
        crate::filter::Problem {
            model: &self.model,
            params: &self.params,
            obs: &self.obs,
            b,
            t,
            cfg: self.cfg.clone(),
            prior: self.prior.clone(),
        }
    }
}

/// The block's loss parts from the driver's values: the supervised term is the driver's MSE or
/// the model's mixture NLL, the auto-encoder loss the model's.
fn loss_parts(
    lv: &crate::filter::LossValues,
    out: &crate::filter::ForwardOut,
    blk: &Block,
    w: &LossWeights,
) -> LossParts {
    let (bk, t_len) = (blk.trajs.len(), blk.data.t_len);
    // the ELBO summed step by step, then over trajectories
    let bt_all = (blk.b_all * t_len) as f64;
    let elbo = -(0..t_len)
        .map(|t| (0..bk).map(|b| out.logz[b * t_len + t]).sum::<f64>())
        .sum::<f64>()
        / bt_all;
    let pl = if w.pl != 0.0 { lv.pl } else { 0.0 };
    let own = |k: usize| lv.model.get(k).copied().unwrap_or(0.0);
    let (sup, ae) = (if w.nll_std.is_none() { lv.mse } else { own(0) }, own(1));
    LossParts {
        sup,
        elbo,
        pl,
        ae,
        total: w.sup * sup + w.elbo * elbo + w.pl * pl + w.ae * ae,
    }
}

/// Poses (x, y, omega) from the estimates' features and, from the clouds where given, the
/// effective sample size 1 / sum W^2 per (trajectory, step), trajectory-major.
fn estimates(
    out: &crate::filter::ForwardOut,
    c: Option<&crate::filter::Clouds>,
    bk: usize,
    t_len: usize,
) -> (Vec<[f64; 3]>, Vec<f64>) {
    let mut xhat = Vec::with_capacity(bk * t_len);
    let mut ess = Vec::with_capacity(bk * t_len);
    for b in 0..bk {
        for t in 0..t_len {
            let h = &out.xhat[(b * t_len + t) * 4..];
            xhat.push([h[0], h[1], h[3].atan2(h[2])]);
            if let Some(c) = c {
                let n = c.n;
                let lw = &c.log_weights[(t * bk + b) * n..(t * bk + b + 1) * n];
                ess.push(1.0 / lw.iter().map(|v| (2.0 * v).exp()).sum::<f64>());
            }
        }
    }
    (xhat, ess)
}

/// A block's estimates (x, y, omega), ESS per (trajectory, step), no dropout, and the
/// particle clouds of every step (`keep`) [T][B][N].
type DriverForward = (Vec<[f64; 3]>, Vec<f64>, Option<crate::filter::Clouds>);

fn forward_driver_clouds<F: Real>(
    net: &MazeNet,
    p: &[F],
    norm: &MazeNorm,
    cfg: &DpfConfig,
    blk: &Block,
    keep: bool,
    stage: Option<SharedBackend>,
) -> Result<DriverForward, String> {
    let (bk, t_len) = (blk.trajs.len(), blk.data.t_len);
    let eval = Block {
        dropout_seed: None,
        ..*blk
    };
    let db = DriverBlock::new(net, p, norm, cfg, &eval, &LossWeights::default());
    let steps: Vec<usize> = (0..t_len).collect();
    let (out, clouds) = with_backend::<F, _>(blk.traj0, stage.as_ref(), &cfg.backend, |be| {
        crate::filter::forward_with_clouds(be, &db.problem(bk, t_len), &steps)
    })?
    .map_err(|e| e.to_string())?;
    let (xhat, ess) = estimates(&out, Some(&clouds), bk, t_len);
    Ok((xhat, ess, keep.then_some(clouds)))
}

/// A block's losses, the gradient of the weighted loss, estimates, ESS and the pass's particle
/// clouds of every step when `keep`.
type DriverGrad<F> = (
    LossParts,
    Vec<F>,
    Vec<[f64; 3]>,
    Vec<f64>,
    Option<crate::filter::Clouds>,
);

fn loss_grad_driver_keep<F: Real>(
    net: &MazeNet,
    p: &[F],
    norm: &MazeNorm,
    cfg: &DpfConfig,
    blk: &Block,
    w: &LossWeights,
    keep: bool,
    stage: Option<SharedBackend>,
) -> Result<DriverGrad<F>, String> {
    let (bk, t_len) = (blk.trajs.len(), blk.data.t_len);
    let db = DriverBlock::new(net, p, norm, cfg, blk, w);
    let spec = db.spec(blk, w);
    let n = cfg.particles;
    let (r, clouds) = with_backend::<F, _>(blk.traj0, stage.as_ref(), &cfg.backend, |be| {
        let r = crate::filter::loss_and_grad(be, &db.problem(bk, t_len), &spec);
        // the whole tape is still there (no checkpointing): the pass's own clouds, read where
        // they are kept (each step a read-back on the GPU path)
        let clouds = (r.is_ok() && keep).then(|| {
            let mut c = crate::filter::Clouds {
                steps: (0..t_len).collect(),
                b: bk,
                n,
                d: 3,
                ..Default::default()
            };
            for t in 1..=t_len {
                let (x, lw) = be.read_particles(t).map_err(|e| e.to_string())?;
                if lw.len() != bk * n {
                    return Err(format!(
                        "the particle clouds need the block's {bk} trajectories in one pass, \
                         and a memory bound ran them in groups: keep the clouds without one"
                    ));
                }
                c.particles.extend(x);
                c.log_weights.extend(lw);
            }
            Ok::<_, String>(c)
        });
        (r, clouds)
    })?;
    let (lv, g, out) = r.map_err(|e| e.to_string())?;
    let clouds = clouds.transpose()?;
    let loss = loss_parts(&lv, &out, blk, w);
    let (xhat, ess) = estimates(&out, clouds.as_ref(), bk, t_len);
    let g = g.iter().map(|&v| F::c(v)).collect();
    Ok((loss, g, xhat, ess, clouds))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::maze::filter_model::SeSlice;
    use crate::maze::model::ENC;
    use crate::maze::{simulate, Maze, SimOptions};

    fn tiny() -> (MazeNet, MazeNorm, MazeDataset, Vec<f64>) {
        let maze = Maze::load("nav01").unwrap();
        let data = simulate(&maze, 3, 5, 7, SimOptions::default());
        let norm = MazeNorm::from_train(&data);
        let net = MazeNet::new();
        let mut p: Vec<f64> = net.init_params(1).iter().map(|&v| v as f64).collect();
        for (i, v) in p.iter_mut().enumerate() {
            *v += 0.01 * ((i as f64) * 0.37).sin();
        }
        (net, norm, data, p)
    }

    /// The loss of trajectories 0 and 2 as a block of a batch of 3, and its gradient.
    fn loss_grad(
        net: &MazeNet,
        norm: &MazeNorm,
        data: &MazeDataset,
        cfg: &DpfConfig,
        w: &LossWeights,
        p: &[f64],
        grad: bool,
        init_std: Option<[f32; 3]>,
    ) -> (f64, Vec<f64>) {
        let mask: Vec<bool> = (0..data.n_traj * data.t_len).map(|k| k % 3 != 1).collect();
        let blk = Block {
            data,
            trajs: &[0, 2],
            mask: Some(&mask),
            b_all: 3,
            n_lab_all: 9,
            seed: 5,
            traj0: 0,
            dropout_seed: Some(11),
            init_std,
        };
        let mut g = vec![0.0; p.len()];
        let out = run_block(
            net,
            p,
            norm,
            cfg,
            &blk,
            w,
            if grad { Some(&mut g) } else { None },
            false,
            None,
        )
        .unwrap();
        (out.loss.total, g)
    }

    fn check(cfg: &DpfConfig, w: &LossWeights) {
        check_with(cfg, w, None)
    }

    fn check_with(cfg: &DpfConfig, w: &LossWeights, init: Option<[f32; 3]>) {
        let (net, norm, data, p) = tiny();
        let (l0, g) = loss_grad(&net, &norm, &data, cfg, w, &p, true, init);
        assert!(l0.is_finite());
        let (l1, _) = loss_grad(&net, &norm, &data, cfg, w, &p, false, init);
        assert_eq!(
            l0, l1,
            "the loss does not depend on whether the gradient is taken"
        );
        let h = 1e-6;
        let mut checked = 0;
        for e in &net.layout.entries {
            for j in 0..3 {
                let k = e.offset + (j * 104_729 + 7) % e.len();
                let (mut a, mut b) = (p.clone(), p.clone());
                a[k] += h;
                b[k] -= h;
                let la = loss_grad(&net, &norm, &data, cfg, w, &a, false, init).0;
                let lb = loss_grad(&net, &norm, &data, cfg, w, &b, false, init).0;
                let fd = (la - lb) / (2.0 * h);
                let tol = 1e-5 * (1.0 + fd.abs().max(g[k].abs()));
                assert!(
                    (fd - g[k]).abs() < tol,
                    "{}: fd {fd} vs {}",
                    net.layout.name_of(k),
                    g[k]
                );
                checked += 1;
            }
        }
        assert!(checked > 60);
    }

    /// Six particles, resampling at every step, dropout 0.2: the finite-difference tests'
    /// filter.
    fn six_particles() -> DpfConfig {
        DpfConfig {
            particles: 6,
            kappa: 1.0,
            alpha: 0.5,
            pl_block: 2,
            dropout: 0.2,
            backend: DpfConfig::default().backend,
            loglik_scale: 1.0,
        }
    }

    /// Supervised + ELBO + AE through soft resampling at every step: the exact gradient.
    #[test]
    fn whole_loss_gradient_matches_finite_differences() {
        let cfg = six_particles();
        let w = LossWeights {
            sup: 1.0,
            elbo: 0.5,
            pl: 0.0,
            ae: 0.3,
            nll_std: None,
        };
        check(&cfg, &w);
    }

    /// The PL's gradient holds the weights fixed; with one particle the weights are 1 and
    /// resampling is the identity, so it is the whole derivative of the PL's value.
    #[test]
    fn pseudo_likelihood_gradient_with_one_particle() {
        let cfg = DpfConfig {
            particles: 1,
            kappa: 1.0,
            alpha: 0.5,
            pl_block: 2,
            dropout: 0.0,
            backend: DpfConfig::default().backend,
            loglik_scale: 1.0,
        };
        let w = LossWeights {
            sup: 0.5,
            elbo: 0.0,
            pl: 1.0,
            ae: 0.0,
            nll_std: None,
        };
        check(&cfg, &w);
        // the scale multiplies log r in the PL's score too
        check(
            &DpfConfig {
                loglik_scale: 2.5,
                ..cfg
            },
            &w,
        );
    }

    /// The mixture NLL as the supervised term (its gradient through the log-weights and soft
    /// resampling), particles started around the true pose as on subsequences.
    #[test]
    fn mixture_nll_gradient_matches_finite_differences() {
        let cfg = six_particles();
        let w = LossWeights {
            sup: 1.0,
            elbo: 0.2,
            pl: 0.0,
            ae: 0.0,
            nll_std: Some([40.0, 0.5]),
        };
        check_with(&cfg, &w, Some([30.0, 30.0, 0.4]));
        // with a sharper likelihood (the scale multiplies log r in the weights)
        let sharp = DpfConfig {
            loglik_scale: 2.5,
            ..cfg
        };
        check_with(&sharp, &w, Some([30.0, 30.0, 0.4]));
    }

    /// The description the GPU stage is handed is the model's state encoder: the kernels
    /// accept it, its offsets are the model's se.fc{k}.{w,b}, the slice and the gradient's
    /// scatter are those entries; a model laid out otherwise is an error, not wrong numbers.
    #[test]
    fn gpu_layout_is_the_models_state_encoder() {
        let net = MazeNet::new();
        let se = SeSlice::of(&net).unwrap();
        se.layout.check().unwrap();
        assert_eq!(
            se.layout.widths,
            [crate::maze::model::FEAT, 16, 32, 64, ENC]
        );
        assert_eq!(se.layout.enc, ENC);
        for (k, (w, b)) in se.layout.offsets().into_iter().enumerate() {
            assert_eq!(se.offset + w, net.se[k].w, "se.fc{k}.w");
            assert_eq!(se.offset + b, net.se[k].b, "se.fc{k}.b");
        }
        let entries = net
            .layout
            .entries
            .iter()
            .filter(|e| e.name.starts_with("se."));
        assert_eq!(se.layout.nse(), entries.map(|e| e.len()).sum::<usize>());
        let p: Vec<f32> = (0..net.n_params()).map(|i| i as f32).collect();
        let slice = se.params(&p).unwrap();
        let g = se.scatter(slice);
        for (i, &v) in g.iter().enumerate() {
            let inside = net.layout.name_of(i).starts_with("se.");
            assert_eq!(
                v,
                if inside { i as f64 } else { 0.0 },
                "{}",
                net.layout.name_of(i)
            );
        }
        assert!(se.params(&p[1..]).is_err());

        let mut missing = net.clone();
        missing.layout.entries.retain(|e| e.name != "se.fc2.b");
        let e = SeSlice::of(&missing).unwrap_err();
        assert!(e.contains("no se.fc2.b"), "{e}");
        let mut moved = net.clone();
        let fc1 = moved
            .layout
            .entries
            .iter_mut()
            .find(|e| e.name == "se.fc1.w");
        fc1.unwrap().offset += 4;
        let e = SeSlice::of(&moved).unwrap_err();
        assert!(e.contains("se.fc1.w is 84 floats after se.fc0.w"), "{e}");
        let mut transposed = net.clone();
        let fc2 = transposed
            .layout
            .entries
            .iter_mut()
            .find(|e| e.name == "se.fc2.w");
        fc2.unwrap().shape = vec![32, 64];
        let e = SeSlice::of(&transposed).unwrap_err();
        assert!(e.contains("se.fc2.w has shape [32, 64]"), "{e}");
    }

    /// Labels at two steps in three of `data`.
    fn label_mask(data: &MazeDataset) -> Vec<bool> {
        (0..data.n_traj * data.t_len).map(|k| k % 3 != 1).collect()
    }

    /// The driver tests' block: `trajs` of a batch of `b_all` trajectories with `n_lab`
    /// labels, at stream offset 1, with dropout; its twin starting around the first poses (as
    /// training on subsequences does); six particles, resampling firing, a sharp likelihood.
    fn driver_fixture<'a>(
        data: &'a MazeDataset,
        trajs: &'a [usize],
        mask: &'a [bool],
        b_all: usize,
        n_lab: usize,
    ) -> (Block<'a>, Block<'a>, DpfConfig) {
        let blk = Block {
            data,
            trajs,
            mask: Some(mask),
            b_all,
            n_lab_all: n_lab,
            seed: 5,
            traj0: 1,
            dropout_seed: Some(77),
            init_std: None,
        };
        let windowed = Block {
            init_std: Some([30.0, 30.0, 0.3]),
            ..blk
        };
        let mut cfg = six_particles();
        cfg.kappa = 0.99;
        cfg.loglik_scale = 20.0;
        (blk, windowed, cfg)
    }

    /// Every loss term; the supervised term alone; with ELBO and AE; with PL and AE; the
    /// mixture NLL with ELBO.
    fn loss_cases() -> [LossWeights; 5] {
        [
            LossWeights {
                sup: 1.0,
                elbo: 0.3,
                pl: 0.5,
                ae: 0.1,
                nll_std: None,
            },
            LossWeights {
                sup: 1.0,
                ..Default::default()
            },
            LossWeights {
                sup: 1.0,
                elbo: 0.3,
                ae: 0.1,
                ..Default::default()
            },
            LossWeights {
                sup: 1.0,
                pl: 0.5,
                ae: 0.1,
                ..Default::default()
            },
            LossWeights {
                sup: 1.0,
                elbo: 0.2,
                nll_std: Some([30.0, 0.4]),
                ..Default::default()
            },
        ]
    }

    /// The driver's checkpointing and trajectory groups run the maze model as any other: a
    /// block's losses and gradient with every 4th step kept (the rest recomputed in the
    /// backward pass), and with a memory budget so small that each pass holds one trajectory
    /// (and checkpoints within it), equal those of one pass over the whole tape (f64; to
    /// 1e-12, for the groups' gradient summed in another order). Every loss term, dropout,
    /// windows, the mixture NLL, resampling firing.
    #[test]
    fn checkpointing_and_trajectory_groups_give_the_whole_pass_results() {
        use crate::backend::{cpu_inline, BackendOptions};
        let (net, norm, data, p) = tiny();
        let trajs = [2usize, 0, 1];
        let mask = label_mask(&data);
        let (blk, windowed, cfg) = driver_fixture(&data, &trajs, &mask, 4, 12);
        let cases = loss_cases();
        let nll = LossWeights {
            pl: 0.4,
            ae: 0.1,
            ..cases[4]
        };
        let weights = [cases[0], nll];
        let run = |opts: &BackendOptions, blk: &Block, w: &LossWeights| {
            let mut be = cpu_inline::<f64>(opts);
            be.set_traj_base(blk.traj0).unwrap();
            let db = DriverBlock::new(&net, &p, &norm, &cfg, blk, w);
            let pr = db.problem(blk.trajs.len(), data.t_len);
            let (lv, g, out) =
                crate::filter::loss_and_grad(be.as_mut(), &pr, &db.spec(blk, w)).unwrap();
            (loss_parts(&lv, &out, blk, w), g)
        };
        let checkpointed = BackendOptions {
            checkpoint_every: 3,
            ..Default::default()
        };
        let grouped = BackendOptions {
            tape_memory_gb: Some(1e-9),
            ..Default::default()
        };
        for (w, blk) in weights.iter().flat_map(|w| [(w, &blk), (w, &windowed)]) {
            let (l0, g0) = run(&BackendOptions::default(), blk, w);
            assert!(l0.pl != 0.0 && l0.ae != 0.0 && l0.sup != 0.0, "{l0:?}");
            let gmax = g0.iter().fold(0f64, |a, v| a.max(v.abs()));
            for (name, opts) in [("checkpointed", &checkpointed), ("grouped", &grouped)] {
                let (l, g) = run(opts, blk, w);
                for (part, a, b) in [
                    ("sup", l.sup, l0.sup),
                    ("elbo", l.elbo, l0.elbo),
                    ("pl", l.pl, l0.pl),
                    ("ae", l.ae, l0.ae),
                ] {
                    let err = (a - b).abs() / b.abs().max(1e-300);
                    assert!(err < 1e-12, "{name} {part}: {a:e} vs {b:e}, {w:?}");
                }
                let err = g
                    .iter()
                    .zip(&g0)
                    .fold(0f64, |a, (x, y)| a.max((x - y).abs()))
                    / gmax;
                assert!(
                    err < 1e-12,
                    "{name} gradient: max err {err:.2e} of |g|, {w:?}"
                );
            }
        }
        // the same options through `run_block` (`DpfConfig::backend`, which `sdpf experiment
        // maze --checkpoint-every / --tape-memory-gb` set); the clouds of a checkpointed pass
        // are the whole pass's, and refused where the block ran in groups
        let block = |cfg: &DpfConfig, keep: bool| {
            let mut g = vec![0.0; p.len()];
            let w = &weights[0];
            run_block(&net, &p, &norm, cfg, &blk, w, Some(&mut g), keep, None).map(|o| (o, g))
        };
        let (o0, g0) = block(&cfg, true).unwrap();
        let l0 = o0.loss;
        for (k, opts) in [&checkpointed, &grouped].into_iter().enumerate() {
            let c = DpfConfig {
                backend: BackendOptions {
                    backend: crate::backend::BackendChoice::Cpu,
                    ..opts.clone()
                },
                ..cfg.clone()
            };
            let (o, g) = block(&c, false).unwrap();
            let l = o.loss;
            assert!(
                (l.total - l0.total).abs() <= 1e-12 * l0.total.abs(),
                "{l:?} vs {l0:?}"
            );
            let gmax = g0.iter().fold(0f64, |a, v| a.max(v.abs()));
            let err = g
                .iter()
                .zip(&g0)
                .fold(0f64, |a, (x, y)| a.max((x - y).abs()))
                / gmax;
            assert!(err < 1e-12, "{opts:?}: gradient max err {err:.2e}");
            if k == 0 {
                let (o, _) = block(&c, true).unwrap();
                assert_eq!(o.particles, o0.particles);
                assert_eq!(o.log_weights, o0.log_weights);
            } else {
                let e = block(&c, true).unwrap_err();
                assert!(e.contains("in one pass"), "{e}");
            }
        }
    }

    /// Runs side by side (`run_blocks`, the driver's run axis): each run's losses and gradient
    /// are those of its block alone, bit for bit, in f64 and f32, with per-run parameters,
    /// seeds, dropout, weights (PL in some runs only, the NLL in one) and starts.
    #[test]
    fn runs_side_by_side_give_the_results_alone() {
        let (net, norm, data, p) = tiny();
        let trajs = [2usize, 0];
        let mask = label_mask(&data);
        let (blk, windowed, cfg) = driver_fixture(&data, &trajs, &mask, 3, 10);
        let cases = loss_cases();
        let p2: Vec<f64> = p
            .iter()
            .enumerate()
            .map(|(i, v)| v + 0.003 * ((i as f64) * 0.11).cos())
            .collect();
        let other = Block {
            seed: 9,
            dropout_seed: Some(78),
            ..blk
        };
        let other_w = Block {
            seed: 10,
            dropout_seed: None,
            ..windowed
        };
        type Set<'a> = (Vec<&'a [f64]>, Vec<Block<'a>>, Vec<LossWeights>);
        let sets: [Set; 2] = [
            (
                vec![&p, &p2, &p],
                vec![blk, other, blk],
                vec![cases[0], cases[1], cases[4]],
            ),
            (
                vec![&p2, &p],
                vec![windowed, other_w],
                vec![cases[2], cases[3]],
            ),
        ];
        for (ps, blks, ws) in &sets {
            let got = run_blocks(&net, ps, &norm, &cfg, blks, ws, None).unwrap();
            let p32: Vec<Vec<f32>> = ps
                .iter()
                .map(|p| p.iter().map(|&v| v as f32).collect())
                .collect();
            let p32r: Vec<&[f32]> = p32.iter().map(|v| &v[..]).collect();
            let got32 = run_blocks(&net, &p32r, &norm, &cfg, blks, ws, None).unwrap();
            for r in 0..blks.len() {
                let mut g = vec![0f64; p.len()];
                let l = run_block(
                    &net,
                    ps[r],
                    &norm,
                    &cfg,
                    &blks[r],
                    &ws[r],
                    Some(&mut g),
                    false,
                    None,
                )
                .unwrap()
                .loss;
                let (lr, gr) = got[r].as_ref().unwrap();
                assert_eq!(format!("{lr:?}"), format!("{l:?}"), "run {r}, {:?}", ws[r]);
                assert!(gr == &g, "run {r}: gradient differs, {:?}", ws[r]);
                let mut g = vec![0f32; p.len()];
                let l = run_block(
                    &net,
                    &p32[r],
                    &norm,
                    &cfg,
                    &blks[r],
                    &ws[r],
                    Some(&mut g),
                    false,
                    None,
                )
                .unwrap()
                .loss;
                let (lr, gr) = got32[r].as_ref().unwrap();
                assert_eq!(
                    format!("{lr:?}"),
                    format!("{l:?}"),
                    "f32 run {r}, {:?}",
                    ws[r]
                );
                assert!(gr == &g, "f32 run {r}: gradient differs, {:?}", ws[r]);
            }
        }
        // a memory bound that holds one trajectory of each run per pass: the run-axis pass in
        // trajectory groups (`loss_and_grad_runs`), with each run's whole normalisers, gives the
        // one pass's losses and gradients (f64, to 1e-12 for the summation order)
        let grouped = DpfConfig {
            backend: crate::backend::BackendOptions {
                backend: crate::backend::BackendChoice::Cpu,
                tape_memory_gb: Some(1e-9),
                ..Default::default()
            },
            ..cfg.clone()
        };
        for (ps, blks, ws) in &sets {
            let one = run_blocks(&net, ps, &norm, &cfg, blks, ws, None).unwrap();
            let got = run_blocks(&net, ps, &norm, &grouped, blks, ws, None).unwrap();
            for (r, (a, b)) in got.iter().zip(&one).enumerate() {
                let ((la, ga), (lb, gb)) = (a.as_ref().unwrap(), b.as_ref().unwrap());
                for (x, y) in [
                    (la.sup, lb.sup),
                    (la.elbo, lb.elbo),
                    (la.pl, lb.pl),
                    (la.ae, lb.ae),
                ] {
                    assert!(
                        (x - y).abs() <= 1e-12 * y.abs().max(1e-300),
                        "run {r}: {la:?} vs {lb:?}"
                    );
                }
                let gmax = gb.iter().fold(0f64, |m, v| m.max(v.abs()));
                let err = ga
                    .iter()
                    .zip(gb)
                    .fold(0f64, |m, (x, y)| m.max((x - y).abs()))
                    / gmax;
                assert!(err < 1e-12, "run {r}: grouped gradient max err {err:.2e}");
                assert!(ga != gb || la.total == lb.total);
            }
        }
        // one shape for all: another block length is an error, not a wrong pass
        let short = [2usize];
        let odd = Block {
            trajs: &short,
            ..blk
        };
        let e = run_blocks(&net, &[&p, &p], &norm, &cfg, &[blk, odd], &cases[..2], None);
        assert!(e.unwrap_err().contains("one block shape"));
    }

    /// The block's losses and gradient (f64) on the configurations of `recorded_cases`, and
    /// the forward's estimates and ESS at three resampling thresholds, against values recorded
    /// from a filter loop of the maze's own (a second implementation of the filter, now
    /// removed, which the driver path matched bit for bit); the tolerance allows for sums
    /// blocked differently on other CPUs. Weighted sums keep the tables short while any
    /// changed entry still shows.
    #[test]
    fn driver_matches_recorded_results() {
        let (net, norm, data, p) = tiny();
        let trajs = [2usize, 0];
        let mask = label_mask(&data);
        let (blk, windowed, cfg) = driver_fixture(&data, &trajs, &mask, 3, 10);
        let weights = loss_cases();
        let close = |what: String, got: f64, want: f64| {
            let err = (got - want).abs() / want.abs().max(1e-300);
            assert!(
                err < 1e-9,
                "{what}: {got:e} against the recorded {want:e} (rel {err:.1e})"
            );
        };
        let cases = weights.iter().flat_map(|w| [(w, &blk), (w, &windowed)]);
        for (k, (w, blk)) in cases.enumerate() {
            let mut g = vec![0f64; p.len()];
            let l = run_block(&net, &p, &norm, &cfg, blk, w, Some(&mut g), false, None)
                .unwrap()
                .loss;
            let norm2 = g.iter().map(|v| v * v).sum::<f64>().sqrt();
            let weighted: f64 = g
                .iter()
                .enumerate()
                .map(|(i, v)| v * ((i % 97) as f64 - 48.0))
                .sum();
            let got = [l.sup, l.elbo, l.pl, l.ae, norm2, weighted];
            let names = ["sup", "elbo", "pl", "ae", "|g|", "g.w"];
            for ((name, got), want) in names.iter().zip(got).zip(RECORDED[k]) {
                close(format!("case {k} ({w:?}) {name}"), got, want);
            }
        }
        for (k, &(kappa, scale)) in [(0.5, 1.0), (0.99, 30.0), (1.0, 3.0)].iter().enumerate() {
            let cfg = DpfConfig {
                particles: 7,
                kappa,
                loglik_scale: scale,
                dropout: 0.0,
                ..Default::default()
            };
            let blk = Block {
                mask: None,
                n_lab_all: 0,
                seed: 11,
                dropout_seed: None,
                ..blk
            };
            let none = LossWeights::default();
            let o = run_block(&net, &p, &norm, &cfg, &blk, &none, None, false, None).unwrap();
            let (x, e) = (o.xhat, o.ess);
            let xs: f64 = x
                .iter()
                .enumerate()
                .map(|(i, h)| (h[0] + 2.0 * h[1] + 100.0 * h[2]) * (1.0 + (i % 7) as f64))
                .sum();
            let es: f64 = e
                .iter()
                .enumerate()
                .map(|(i, v)| v * (1.0 + (i % 5) as f64))
                .sum();
            close(format!("kappa {kappa}: estimates"), xs, RECORDED_FWD[k][0]);
            close(format!("kappa {kappa}: ESS"), es, RECORDED_FWD[k][1]);
            if (0.9..1.0).contains(&kappa) {
                assert!(e.iter().any(|&v| v < kappa * 7.0), "resampling fires");
            }
        }
    }

    /// (sup, elbo, pl, ae, |g|, g.w) per case of `driver_matches_recorded_results`.
    const RECORDED: [[f64; 6]; 10] = [
        [
            257.67919204359504,
            -0.6008175959854274,
            1.7584443704723869,
            0.9102054151834159,
            426.92819811296494,
            -32501.02249220819,
        ],
        [
            3.8453104767429727,
            -0.2419601698724586,
            2.1288965100566406,
            0.9102054151834159,
            48.88752967402048,
            460.02657443745596,
        ],
        [
            257.67919204359504,
            -0.6008175959854274,
            0.0,
            0.0,
            427.71485208558545,
            -33189.18703117989,
        ],
        [
            3.8453104767429727,
            -0.2419601698724586,
            0.0,
            0.0,
            48.864347638447775,
            -366.33722293657564,
        ],
        [
            257.67919204359504,
            -0.6008175959854274,
            0.0,
            0.9102054151834159,
            427.37298092075565,
            -32941.82899284774,
        ],
        [
            3.8453104767429727,
            -0.2419601698724586,
            0.0,
            0.9102054151834159,
            48.49681340407158,
            -68.04845311962838,
        ],
        [
            257.67919204359504,
            -0.6008175959854274,
            1.7584443704723869,
            0.9102054151834159,
            427.1605185147952,
            -32764.896256614935,
        ],
        [
            3.8453104767429727,
            -0.2419601698724586,
            2.1288965100566406,
            0.9102054151834159,
            48.4900115751825,
            145.22207854692047,
        ],
        [
            35.24023697929356,
            -0.6008175959854274,
            0.0,
            0.0,
            5.047982354276434,
            131.47039994150975,
        ],
        [
            6.9977023848601245,
            -0.2419601698724586,
            0.0,
            0.0,
            5.884383806549694,
            128.82560008207028,
        ],
    ];
    /// (weighted sum of the estimates, of the ESS) per resampling threshold.
    const RECORDED_FWD: [[f64; 2]; 3] = [
        [37726.79551268077, 207.58245946965485],
        [51124.10446775626, 93.32916584448986],
        [38232.872487529145, 201.41682245198368],
    ];
}
