//! The maze DPF: a bootstrap particle filter over poses (x, y, omega) with the
//! odometry motion model, soft resampling and the learnt cosine likelihood, run over a block of
//! trajectories, with the supervised, ELBO, pseudo-likelihood and auto-encoder losses and their
//! exact gradient.
//!
//! On the CPU path a block is a problem of the filter driver (`filter::loss_and_grad`,
//! `filter::forward_with_clouds` on `cpu::CpuBackend`) whose model is
//! `filter_model::MazeFilter` (`run_block_driver`). Bootstrap proposal: particles move by the
//! fixed motion model, so they do not depend on the parameters; the gradient flows through the
//! log-weights only. With the per-particle stage (motion, state encoder, cosine likelihood,
//! their backward) on the GPU path (a `Stage`: the workspace's own `gpu::maze::MazeGpu`,
//! `Workspace::gpu`, or a member of a `maze::group::MazeGroup` sharing one multi-run
//! dispatch, `run_block_on`), the block runs through this module's own filter loop
//! (`run_filter`, over `cpu::resample` and `cpu::normalise`), whose CPU branch is the
//! reference the driver path is tested against bit for bit; `propose_particle` and the
//! model's per-stage functions are the GPU stage's CPU twin.
use super::geometry::{wrap_angle, Maze};
use super::model::{CosHead, DecCache, MazeNet, MazeNorm, ObsCache, StateCache};
use super::model::{ENC, FEAT, IMG};
use super::prof::{self, Dir, Part};
use super::sim::{motion_model, MazeDataset, MOTION_NOISE_STD};
use crate::cpu::{normalise, resample};
use crate::gpu::maze::{MazeGpu, MazeLayout, MazeStep, PosNorm};
use crate::real::Real;
use crate::rng::{Rng, STREAM_PRIOR, STREAM_PROPOSAL};
use rand::{Rng as _, SeedableRng};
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
    /// Run the per-particle stage on the GPU path (`gpu::maze`, through `Workspace::gpu`):
    /// where the filter runs, not part of a model, so not saved with one.
    #[serde(skip)]
    pub gpu: bool,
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
            gpu: false,
            loglik_scale: 1.0,
        }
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
    /// Effective sample size 1 / sum w^2 of the normalised weights per (trajectory, step).
    pub ess: Vec<f64>,
}

/// Reusable buffers of a block.
#[derive(Debug, Default)]
pub struct Workspace<F> {
    obs: ObsCache<F>,
    st: StateCache<F>,
    dec: DecCache<F>,
    head: CosHead<F>,
    /// Observation index per group of N rows (t, b), and the cosines and dL/dlog r of all
    /// rows, for the fused head's backward.
    groups: Vec<usize>,
    cos: Vec<F>,
    glogr: Vec<F>,
    /// The per-particle stage (motion, state encoder, cosine likelihood and their backward)
    /// on the GPU path when set; the CPU runs the rest of the filter around it.
    pub gpu: Option<MazeGpu>,
}

/// Workspaces kept between calls (one per concurrent block), so the large buffers are not
/// allocated and faulted in again at every gradient step.
pub struct WorkspacePool<F>(std::sync::Mutex<Vec<Workspace<F>>>);

impl<F: Real> Default for WorkspacePool<F> {
    fn default() -> Self {
        WorkspacePool(std::sync::Mutex::new(Vec::new()))
    }
}

impl<F: Real> WorkspacePool<F> {
    /// Runs `f` with a workspace from the pool (a new one when all are in use).
    pub fn with<R>(&self, f: impl FnOnce(&mut Workspace<F>) -> R) -> R {
        let mut ws = self.0.lock().unwrap().pop().unwrap_or_default();
        let r = f(&mut ws);
        self.0.lock().unwrap().push(ws);
        r
    }

    /// Runs `f` with a workspace whose GPU stage is there when `cfg.gpu` asks for it (made on
    /// the default adapter the first time) and gone otherwise.
    pub fn with_cfg<R>(
        &self,
        cfg: &DpfConfig,
        f: impl FnOnce(&mut Workspace<F>) -> Result<R, String>,
    ) -> Result<R, String> {
        self.with(|ws| {
            if !cfg.gpu {
                ws.gpu = None;
            } else if ws.gpu.is_none() {
                let g = MazeGpu::new(&crate::gpu::GpuOptions::default())
                    .map_err(|e| format!("the maze DPF's GPU stage: {e}"))?;
                ws.gpu = Some(g);
            }
            f(ws)
        })
    }
}

/// The state encoder's slice of a model's parameter vector as the GPU stage takes it: the
/// layout description it is handed (`gpu::maze::MazeLayout`) and where the slice starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SeSlice {
    pub layout: MazeLayout,
    pub offset: usize,
    /// The model's parameter count.
    n_params: usize,
}

impl SeSlice {
    /// `net`'s state encoder; an error unless its entries se.fc0.w .. se.fc3.b are one slice
    /// laid out as the description says (contiguous, in that order, weights [out][in]), so the
    /// kernels' offsets address the model's parameters.
    pub fn of(net: &MazeNet) -> Result<SeSlice, String> {
        let widths = std::array::from_fn(|k| {
            if k == 0 {
                net.se[0].n_in
            } else {
                net.se[k - 1].n_out
            }
        });
        let layout = MazeLayout { widths, enc: ENC };
        let first = net
            .layout
            .get("se.fc0.w")
            .ok_or("the maze model has no se.fc0.w")?
            .offset;
        for (k, (w, b)) in layout.offsets().into_iter().enumerate() {
            let (i, o) = (widths[k], widths[k + 1]);
            for (name, off, shape) in [
                (format!("se.fc{k}.w"), w, vec![o, i]),
                (format!("se.fc{k}.b"), b, vec![o]),
            ] {
                let e = net.layout.get(&name).ok_or_else(|| {
                    format!("the maze model has no {name} (the GPU stage's layout needs it)")
                })?;
                if e.offset != first + off {
                    return Err(format!(
                        "{name} is {} floats after se.fc0.w in the maze model, and the GPU \
                         stage's layout puts it at {off}",
                        e.offset as i64 - first as i64
                    ));
                }
                if e.shape != shape {
                    return Err(format!(
                        "{name} has shape {:?} in the maze model, and the GPU stage's layout \
                         {shape:?}",
                        e.shape
                    ));
                }
            }
        }
        Ok(SeSlice {
            layout,
            offset: first,
            n_params: net.n_params(),
        })
    }

    /// The state encoder's parameters in the model's whole vector `p`.
    pub fn params<'a, F>(&self, p: &'a [F]) -> Result<&'a [F], String> {
        if p.len() != self.n_params {
            return Err(format!(
                "the maze model's parameter vector holds {} values, expected {}",
                p.len(),
                self.n_params
            ));
        }
        Ok(&p[self.offset..self.offset + self.layout.nse()])
    }

    /// The state encoder's gradient `g` as one over all the model's parameters (zero outside
    /// the state encoder).
    pub fn scatter(&self, g: &[f32]) -> Vec<f64> {
        debug_assert_eq!(g.len(), self.layout.nse(), "one state encoder's gradient");
        let mut out = vec![0.0; self.n_params];
        for (o, &v) in out[self.offset..self.offset + self.layout.nse()]
            .iter_mut()
            .zip(g)
        {
            *o = v as f64;
        }
        out
    }
}

/// The GPU stage's feature normalisation of `norm`.
pub fn pos_norm(norm: &MazeNorm) -> PosNorm {
    PosNorm {
        mean: norm.pos_mean,
        scale: norm.pos_scale,
    }
}

/// The per-particle stage as the filter calls it, for one run: on the run's own `MazeGpu`, or
/// as one member of a group whose runs share one multi-run dispatch (`maze::group`).
pub trait Stage {
    /// Shape B x N and the parameters (the model's whole vector) of the block that starts.
    fn begin(
        &mut self,
        net: &MazeNet,
        p: &[f32],
        norm: &MazeNorm,
        b: usize,
        n: usize,
    ) -> Result<(), String>;
    /// Step t's propose_weigh: x_t [B][N][3] and log r [B][N].
    fn forward(
        &mut self,
        t: usize,
        seed: u64,
        traj0: usize,
        step: &MazeStep,
    ) -> Result<(Vec<f32>, Vec<f32>), String>;
    /// Clears the parameter gradient.
    fn begin_backward(&mut self) -> Result<(), String>;
    /// One step's backward from x_t, its observation encodings and dL/dlog r: dL/do [B][ENC].
    fn backward_step(&mut self, x: &[f32], oenc: &[f32], glogr: &[f32])
        -> Result<Vec<f32>, String>;
    /// The state encoder's gradient since `begin_backward`, over all parameters.
    fn grads(&mut self, net: &MazeNet) -> Result<Vec<f64>, String>;
}

impl Stage for MazeGpu {
    fn begin(
        &mut self,
        net: &MazeNet,
        p: &[f32],
        norm: &MazeNorm,
        b: usize,
        n: usize,
    ) -> Result<(), String> {
        let se = SeSlice::of(net)?;
        self.setup(&se.layout, b, n).map_err(|e| e.to_string())?;
        self.set_params(se.params(p)?, pos_norm(norm))
            .map_err(|e| e.to_string())
    }
    fn forward(
        &mut self,
        t: usize,
        seed: u64,
        traj0: usize,
        step: &MazeStep,
    ) -> Result<(Vec<f32>, Vec<f32>), String> {
        self.propose_weigh(t, seed, traj0, step, false)
            .map_err(|e| e.to_string())?;
        self.read_x_logr().map_err(|e| e.to_string())
    }
    fn begin_backward(&mut self) -> Result<(), String> {
        MazeGpu::begin_backward(self).map_err(|e| e.to_string())
    }
    fn backward_step(
        &mut self,
        x: &[f32],
        oenc: &[f32],
        glogr: &[f32],
    ) -> Result<Vec<f32>, String> {
        self.load_step(x, oenc).map_err(|e| e.to_string())?;
        self.propose_weigh_bwd(glogr).map_err(|e| e.to_string())?;
        self.read_go().map_err(|e| e.to_string())
    }
    fn grads(&mut self, net: &MazeNet) -> Result<Vec<f64>, String> {
        let se = SeSlice::of(net)?;
        let g = self.read_grads().map_err(|e| e.to_string())?;
        Ok(se.scatter(&g))
    }
}

/// Per-step filter tape.
struct Tape<F> {
    x: Vec<F>,
    f4: Vec<F>,
    lwt: Vec<F>,
    logr: Vec<F>,
    cos: Vec<F>,
    lw: Vec<F>,
    logz: Vec<F>,
    xh4: Vec<F>,
    anc: Vec<u32>,
    flag: Vec<u32>,
}

/// An angle difference wrapped to [-pi, pi), in f64.
pub(super) fn wrap64(a: f64) -> f64 {
    use std::f64::consts::PI;
    (a + PI).rem_euclid(2.0 * PI) - PI
}

/// The bootstrap proposal of particle (b, i) at step t >= 1 from its ancestor's pose: the
/// motion model with the step's odometry plus noise from Philox stream `STREAM_PROPOSAL` at
/// (t, b, i), heading wrapped (the GPU twin is shaders/lib/maze.wgsl's mz_move).
pub fn propose_particle(
    rng: &Rng,
    t: usize,
    b: usize,
    i: usize,
    parent: [f32; 3],
    action: [f32; 3],
) -> [f32; 3] {
    let mut z = [0f32; 3];
    let mv = motion_model(parent, action);
    rng.normals(STREAM_PROPOSAL, t as u32, b as u32, i as u32, &mut z);
    [
        mv[0] + MOTION_NOISE_STD[0] * z[0],
        mv[1] + MOTION_NOISE_STD[1] * z[1],
        wrap_angle(mv[2] + MOTION_NOISE_STD[2] * z[2]),
    ]
}

/// Uniform over the maze's free space (`clearance` from the walls), uniform heading, by
/// rejection on addressable draws (so a particle's start does not depend on the others).
pub(super) fn start_free(m: &Maze, clearance: f32, rng: &Rng, b: usize, i: usize) -> [f32; 3] {
    for attempt in 0..10_000u32 {
        let u = rng.uniform4(STREAM_PRIOR, attempt, 0, b as u32, i as u32);
        let p = [u[0] * m.width, u[1] * m.height];
        if m.is_free(p, clearance) {
            return [
                p[0],
                p[1],
                wrap_angle((u[2] * 2.0 - 1.0) * std::f32::consts::PI),
            ];
        }
    }
    [m.width / 2.0, m.height / 2.0, 0.0]
}

/// Around the trajectory's true first pose `s0` with standard deviations `sd`, heading
/// wrapped (training on subsequences).
pub(super) fn start_around(s0: [f32; 3], sd: [f32; 3], rng: &Rng, b: usize, i: usize) -> [f32; 3] {
    let mut z = [0f32; 3];
    rng.normals(STREAM_PRIOR, 1, b as u32, i as u32, &mut z);
    [
        s0[0] + sd[0] * z[0],
        s0[1] + sd[1] * z[1],
        wrap_angle(s0[2] + sd[2] * z[2]),
    ]
}

/// The dropout mask of `n` values from `seed`: a value dropped when a 32-bit draw is below
/// rate x 2^32 (one draw, not two).
pub(super) fn dropout_mask(rate: f64, seed: u64, n: usize, mask: &mut Vec<bool>) {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let drop_below = (rate * 4294967296.0).min(4294967295.0) as u32;
    mask.extend((0..n).map(|_| r.gen::<u32>() >= drop_below));
}

/// The estimate's error against the true pose: position in step lengths `unit`, heading
/// wrapped, from the features h = (x, y, cos, sin).
pub(super) fn pose_error(h: [f64; 4], st: [f32; 3], unit: f64) -> [f64; 3] {
    let om = h[3].atan2(h[2]);
    [
        (h[0] - st[0] as f64) / unit,
        (h[1] - st[1] as f64) / unit,
        wrap64(om - st[2] as f64),
    ]
}

/// k x d|e|^2 / dh of `pose_error` (k = 2 w / labels).
pub(super) fn pose_error_grad(h: [f64; 4], e: [f64; 3], unit: f64, k: f64) -> [f64; 4] {
    let (c, sn) = (h[2], h[3]);
    let r2 = (c * c + sn * sn).max(1e-30);
    [
        k * e[0] / unit,
        k * e[1] / unit,
        k * e[2] * (-sn / r2),
        k * e[2] * (c / r2),
    ]
}

/// The log terms a_i = log W_i + log N(x*; x_i, diag(sp^2, sp^2, sh^2)) (heading difference
/// wrapped) of one trajectory's particles `x` [N][3] with log W `lw`, into `a`, and their
/// logsumexp: the mixture NLL is -lse, and d/du_i of it W_i - exp(a_i - lse).
pub(super) fn mixture_lse<F: Real>(
    x: &[F],
    lw: &[F],
    st: [f32; 3],
    [sp, sh]: [f64; 2],
    a: &mut Vec<f64>,
) -> f64 {
    let c0 = -(2.0 * std::f64::consts::PI * sp * sp).ln()
        - 0.5 * (2.0 * std::f64::consts::PI * sh * sh).ln();
    a.clear();
    a.extend((0..lw.len()).map(|i| {
        let dx = x[i * 3].to64() - st[0] as f64;
        let dy = x[i * 3 + 1].to64() - st[1] as f64;
        let dh = wrap64(x[i * 3 + 2].to64() - st[2] as f64);
        lw[i].to64() + c0 - 0.5 * ((dx * dx + dy * dy) / (sp * sp) + dh * dh / (sh * sh))
    }));
    let m = a.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    m + a.iter().map(|v| (v - m).exp()).sum::<f64>().ln()
}

/// The pseudo-likelihood's sum over trajectories and blocks of `block` steps: each block's
/// lineages traced back from its last step, weighted by their final weight W, scored by log r
/// and the motion model's density (heading wrapped). Per maze step s: particles `x[s]`
/// [B][N][3], log W `lw[s]`, ancestors `anc[s]`, log r `logr[s]`; `act(b, s)` the odometry.
/// `grad(s, row, W)` sees every lineage member (its dL/dlog r is the scale x W).
#[allow(clippy::too_many_arguments)]
pub(super) fn lineage_pl<F: Real>(
    b: usize,
    n: usize,
    block: usize,
    x: &[&[F]],
    lw: &[&[F]],
    anc: &[&[u32]],
    logr: &[&[F]],
    act: &dyn Fn(usize, usize) -> [f32; 3],
    grad: &mut dyn FnMut(usize, usize, f64),
) -> f64 {
    let t_len = x.len();
    let lb = block.max(1);
    let inv_var = MOTION_NOISE_STD.map(|s| 1.0 / (s as f64 * s as f64));
    let log_norm: f64 = MOTION_NOISE_STD
        .iter()
        .map(|&s| -(s as f64).ln() - crate::real::HALF_LOG_2PI)
        .sum();
    let mut lineage = vec![0usize; lb];
    let mut pl = 0.0;
    for bi in 0..b {
        for s0 in (0..t_len).step_by(lb) {
            let te = (s0 + lb).min(t_len) - 1;
            for i in 0..n {
                let wte = lw[te][bi * n + i].to64().exp();
                if wte == 0.0 {
                    continue;
                }
                let mut j = i;
                for s in (s0..=te).rev() {
                    lineage[s - s0] = j;
                    if s > s0 {
                        j = anc[s][bi * n + j] as usize;
                    }
                }
                let mut score = 0.0;
                for s in s0..=te {
                    let jj = bi * n + lineage[s - s0];
                    score += logr[s][jj].to64();
                    grad(s, jj, wte);
                    if s > s0 {
                        let jp = bi * n + lineage[s - 1 - s0];
                        let (xp, xc) = (&x[s - 1][jp * 3..jp * 3 + 3], &x[s][jj * 3..jj * 3 + 3]);
                        let f = motion_model(
                            [
                                xp[0].to64() as f32,
                                xp[1].to64() as f32,
                                xp[2].to64() as f32,
                            ],
                            act(bi, s),
                        );
                        let r = [
                            xc[0].to64() - f[0] as f64,
                            xc[1].to64() - f[1] as f64,
                            wrap64(xc[2].to64() - f[2] as f64),
                        ];
                        score += log_norm
                            - 0.5
                                * (r[0] * r[0] * inv_var[0]
                                    + r[1] * r[1] * inv_var[1]
                                    + r[2] * r[2] * inv_var[2]);
                    }
                }
                pl += wte * score;
            }
        }
    }
    pl
}

/// Runs the filter over a block and returns its losses; when `grad` is given, adds the
/// gradient of the weighted loss to it. `keep` keeps the particle clouds (for pictures). With
/// `ws.gpu` set, the per-particle stage (motion, state encoder, cosine likelihood and their
/// backward) runs on the GPU in f32 and everything else here, around it.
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
    ws: &mut Workspace<F>,
) -> Result<BlockOut, String> {
    let mut gpu = ws.gpu.take();
    let out = run_block_on(
        net,
        p,
        norm,
        cfg,
        blk,
        w,
        grad,
        keep,
        ws,
        gpu.as_mut().map(|g| g as &mut dyn Stage),
    );
    ws.gpu = gpu;
    out
}

/// `run_block` with the per-particle stage on `stage` when given (else on the CPU; `ws.gpu`
/// is not used).
#[allow(clippy::too_many_arguments)]
pub fn run_block_on<F: Real>(
    net: &MazeNet,
    p: &[F],
    norm: &MazeNorm,
    cfg: &DpfConfig,
    blk: &Block,
    w: &LossWeights,
    grad: Option<&mut [F]>,
    keep: bool,
    ws: &mut Workspace<F>,
    stage: Option<&mut dyn Stage>,
) -> Result<BlockOut, String> {
    run_block_with(net, p, norm, cfg, blk, w, grad, keep, ws, stage, false)
}

/// `run_block_on`; `reference`: the CPU path through this module's own filter loop instead
/// of the driver (the tests' reference).
#[allow(clippy::too_many_arguments)]
fn run_block_with<F: Real>(
    net: &MazeNet,
    p: &[F],
    norm: &MazeNorm,
    cfg: &DpfConfig,
    blk: &Block,
    w: &LossWeights,
    grad: Option<&mut [F]>,
    keep: bool,
    ws: &mut Workspace<F>,
    stage: Option<&mut dyn Stage>,
    reference: bool,
) -> Result<BlockOut, String> {
    let data = blk.data;
    let (bk, t_len, n) = (blk.trajs.len(), data.t_len, cfg.particles);
    if n == 0 {
        return Err("particle count must be at least 1, got 0".into());
    }
    if bk == 0 || t_len == 0 {
        return Err("a block needs at least one trajectory of at least one step".into());
    }
    if stage.is_none() && !reference {
        return run_block_driver(net, p, norm, cfg, blk, w, grad, keep);
    }

    // observation encodings of every (b, t), images ordered b-major
    let t0 = prof::start();
    let obs = &mut ws.obs;
    obs.n = bk * t_len;
    crate::nn::ensure(&mut obs.x, obs.n * IMG);
    for (b, &i) in blk.trajs.iter().enumerate() {
        for t in 0..t_len {
            let k = b * t_len + t;
            norm.image(data.image(i, t), &mut obs.x[k * IMG..(k + 1) * IMG]);
        }
    }
    obs.mask.clear();
    obs.rate = cfg.dropout;
    if let (Some(seed), true) = (blk.dropout_seed, cfg.dropout > 0.0) {
        dropout_mask(cfg.dropout, seed, obs.n * 576, &mut obs.mask);
    }
    prof::stop(Part::Filter(Dir::Fwd), 0, t0);
    net.encode_obs(p, obs);
    run_filter(net, p, norm, cfg, blk, w, grad, keep, ws, stage)
}

/// `run_block` after the observation encoder, with the per-particle stage on `gpu` if given.
#[allow(clippy::too_many_arguments)]
fn run_filter<F: Real>(
    net: &MazeNet,
    p: &[F],
    norm: &MazeNorm,
    cfg: &DpfConfig,
    blk: &Block,
    w: &LossWeights,
    grad: Option<&mut [F]>,
    keep: bool,
    ws: &mut Workspace<F>,
    mut gpu: Option<&mut dyn Stage>,
) -> Result<BlockOut, String> {
    let data = blk.data;
    let (bk, t_len, n) = (blk.trajs.len(), data.t_len, cfg.particles);
    let want_grad = grad.is_some();
    let rng = Rng::new(blk.seed).with_traj_offset(blk.traj0);
    let bn = bk * n;
    let obs = &mut ws.obs;
    // one step's observation encodings [B][ENC], for the GPU stage
    let oenc_at = |e: &[F], t: usize| -> Vec<f32> {
        (0..bk)
            .flat_map(|b| {
                let k = b * t_len + t;
                e[k * ENC..(k + 1) * ENC].iter().map(|v| v.to64() as f32)
            })
            .collect()
    };
    let to32 = |v: &[F]| -> Vec<f32> { v.iter().map(|x| x.to64() as f32).collect() };
    if let Some(g) = gpu.as_mut() {
        g.begin(net, &to32(p), norm, bk, n)?;
    }

    let mut tape: Vec<Tape<F>> = Vec::with_capacity(t_len);
    if gpu.is_none() {
        ws.st.reserve_fused(t_len * bn);
        net.cos_prepare(p, &obs.e, bk * t_len, &mut ws.head);
        // groups in row order (t, b): observation b * t_len + t
        ws.groups.clear();
        ws.groups
            .extend((0..t_len).flat_map(|t| (0..bk).map(move |b| b * t_len + t)));
    }
    let lw0 = -F::c(n as f64).ln();
    for t in 0..t_len {
        let t0 = prof::start();
        let mut s = Tape {
            x: vec![F::zero(); bn * 3],
            f4: vec![F::zero(); bn * 4],
            lwt: vec![lw0; bn],
            logr: vec![F::zero(); bn],
            cos: vec![F::zero(); bn],
            lw: vec![F::zero(); bn],
            logz: vec![F::zero(); bk],
            xh4: vec![F::zero(); bk * 4],
            anc: vec![0; bn],
            flag: vec![0; bk],
        };
        if t == 0 {
            for (b, &tr) in blk.trajs.iter().enumerate() {
                for i in 0..n {
                    let x0 = match blk.init_std {
                        Some(sd) => start_around(data.state(tr, 0), sd, &rng, b, i),
                        None => start_free(&data.maze, data.options.clearance, &rng, b, i),
                    };
                    for k in 0..3 {
                        s.x[(b * n + i) * 3 + k] = F::f(x0[k]);
                    }
                }
            }
        } else {
            let prev = &tape[t - 1];
            resample::run(
                &rng,
                t,
                n,
                cfg.kappa,
                cfg.alpha,
                &prev.lw,
                &mut s.anc,
                &mut s.lwt,
                &mut s.flag,
            );
            // (on the GPU path the kernel moves the particles, below)
            let cpu_trajs = if gpu.is_none() { blk.trajs } else { &[] };
            for (b, &tr) in cpu_trajs.iter().enumerate() {
                let a = data.action(tr, t);
                for i in 0..n {
                    let j = b * n + s.anc[b * n + i] as usize;
                    let px = [
                        prev.x[j * 3].to64() as f32,
                        prev.x[j * 3 + 1].to64() as f32,
                        prev.x[j * 3 + 2].to64() as f32,
                    ];
                    let x = propose_particle(&rng, t, b, i, px, a);
                    let o = (b * n + i) * 3;
                    for k in 0..3 {
                        s.x[o + k] = F::f(x[k]);
                    }
                }
            }
        }
        prof::stop(Part::Filter(Dir::Fwd), 0, t0);
        if let Some(g) = gpu.as_mut() {
            // motion (t >= 1), state encoder and cosine likelihood on the device
            let x_prev = to32(if t == 0 { &s.x } else { &tape[t - 1].x });
            let act: Vec<f32> = blk
                .trajs
                .iter()
                .flat_map(|&tr| data.action(tr, t))
                .collect();
            let oenc = oenc_at(&obs.e, t);
            let step = MazeStep {
                x_prev: &x_prev,
                anc: &s.anc,
                act: &act,
                oenc: &oenc,
            };
            let (x, logr) = g.forward(t, blk.seed, blk.traj0, &step)?;
            s.x.iter_mut().zip(&x).for_each(|(a, &v)| *a = F::f(v));
            s.logr
                .iter_mut()
                .zip(&logr)
                .for_each(|(a, &v)| *a = F::f(v));
        }
        // state features and encodings, rows (t, b, i)
        let t0 = prof::start();
        let r0 = t * bn;
        for r in 0..bn {
            let xr = &s.x[r * 3..r * 3 + 3];
            s.f4[r * 4] = xr[0];
            s.f4[r * 4 + 1] = xr[1];
            s.f4[r * 4 + 2] = xr[2].cos();
            s.f4[r * 4 + 3] = xr[2].sin();
            if gpu.is_none() {
                // the state features share the estimate's cos and sin
                let f = &mut ws.st.f[(r0 + r) * FEAT..(r0 + r + 1) * FEAT];
                norm.features_with(xr, s.f4[r * 4 + 2], s.f4[r * 4 + 3], f);
            }
        }
        prof::stop(Part::Filter(Dir::Fwd), 0, t0);
        if gpu.is_none() {
            let groups = &ws.groups[t * bk..(t + 1) * bk];
            let (logr, cos) = (&mut s.logr, &mut s.cos);
            net.encode_states_cos(p, &mut ws.st, &ws.head, r0, n, groups, logr, cos);
        }
        let t0 = prof::start();
        if cfg.loglik_scale != 1.0 {
            let k = F::c(cfg.loglik_scale);
            s.logr.iter_mut().for_each(|v| *v *= k);
        }
        normalise::run(
            n,
            4,
            &s.lwt,
            &s.logr,
            &s.f4,
            &mut s.lw,
            &mut s.logz,
            &mut s.xh4,
        );
        if let Some(b) = s.logz.iter().position(|v| !v.is_finite()) {
            return Err(format!(
                "numerical failure at step {t}, trajectory {}: log normaliser is {:?}",
                blk.trajs[b],
                s.logz[b].to64()
            ));
        }
        tape.push(s);
        prof::stop(Part::Filter(Dir::Fwd), 0, t0);
    }
    let t0 = prof::start();

    let mut out = BlockOut::default();
    let bt_all = (blk.b_all * t_len) as f64;
    // estimates and the supervised loss
    let unit = norm.step_len as f64;
    let mut dxh4 = vec![vec![F::zero(); bk * 4]; t_len];
    out.xhat = vec![[0.0; 3]; bk * t_len];
    out.ess = vec![0.0; bk * t_len];
    // dL/du of the mixture NLL per step (u: the unnormalised log-weights)
    let mut dnll = if want_grad && w.nll_std.is_some() {
        vec![vec![F::zero(); bn]; t_len]
    } else {
        vec![]
    };
    let mut sup = 0.0;
    // the mixture NLL's log terms per particle, reused over the labelled steps
    let mut a = Vec::with_capacity(if w.nll_std.is_some() { n } else { 0 });
    for (b, &tr) in blk.trajs.iter().enumerate() {
        for t in 0..t_len {
            let h = &tape[t].xh4[b * 4..b * 4 + 4];
            let (c, sn) = (h[2].to64(), h[3].to64());
            let om = sn.atan2(c);
            out.xhat[b * t_len + t] = [h[0].to64(), h[1].to64(), om];
            let lw = &tape[t].lw[b * n..(b + 1) * n];
            out.ess[b * t_len + t] = 1.0 / lw.iter().map(|v| (2.0 * v.to64()).exp()).sum::<f64>();
            let labelled = blk.mask.is_some_and(|m| m[tr * t_len + t]);
            if let (true, true, Some(std)) = (labelled, blk.n_lab_all > 0, w.nll_std) {
                let x = &tape[t].x[b * n * 3..(b + 1) * n * 3];
                let lse = mixture_lse(x, lw, data.state(tr, t), std, &mut a);
                sup += -lse / blk.n_lab_all as f64;
                if want_grad && w.sup != 0.0 {
                    // d/du_i of -logsumexp(u + log N) + logsumexp(u) = W_i - gamma_i
                    let k = w.sup / blk.n_lab_all as f64;
                    let g = &mut dnll[t][b * n..(b + 1) * n];
                    for i in 0..n {
                        g[i] = F::c(k * (lw[i].to64().exp() - (a[i] - lse).exp()));
                    }
                }
            } else if labelled && blk.n_lab_all > 0 {
                let h = [h[0].to64(), h[1].to64(), c, sn];
                let e = pose_error(h, data.state(tr, t), unit);
                sup += (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]) / blk.n_lab_all as f64;
                if want_grad && w.sup != 0.0 {
                    let k = 2.0 * w.sup / blk.n_lab_all as f64;
                    let g = &mut dxh4[t][b * 4..b * 4 + 4];
                    for (g, v) in g.iter_mut().zip(pose_error_grad(h, e, unit, k)) {
                        *g = F::c(v);
                    }
                }
            }
        }
    }
    let elbo = -tape
        .iter()
        .map(|s| s.logz.iter().map(|v| v.to64()).sum::<f64>())
        .sum::<f64>()
        / bt_all;

    // pseudo-likelihood: block lineages traced from the block's last step, weights fixed
    let mut glogr: Vec<Vec<F>> = if want_grad {
        vec![vec![F::zero(); bn]; t_len]
    } else {
        vec![]
    };
    let mut pl = 0.0;
    let pl_scale = -1.0 / bt_all;
    if w.pl != 0.0 {
        let v = |f: fn(&Tape<F>) -> &[F]| tape.iter().map(f).collect::<Vec<&[F]>>();
        let (x, lw, logr) = (v(|s| &s.x), v(|s| &s.lw), v(|s| &s.logr));
        let anc: Vec<&[u32]> = tape.iter().map(|s| &s.anc[..]).collect();
        let act = |b: usize, s: usize| data.action(blk.trajs[b], s);
        let mut grad = |s: usize, jj: usize, wte: f64| {
            if want_grad {
                glogr[s][jj] += F::c(w.pl * pl_scale * wte);
            }
        };
        pl = lineage_pl(bk, n, cfg.pl_block, &x, &lw, &anc, &logr, &act, &mut grad);
        pl *= pl_scale;
    }

    prof::stop(Part::Filter(Dir::Fwd), 0, t0);

    // auto-encoder loss on every image of the block
    let mut ae = 0.0;
    let ae_count = blk.b_all * t_len * IMG;
    let mut ge = vec![F::zero(); if want_grad { bk * t_len * ENC } else { 0 }];
    if w.ae != 0.0 && !want_grad {
        ae = net.ae_loss(
            p,
            obs.n,
            &obs.e,
            &obs.x,
            ae_count,
            0.0,
            &mut ws.dec,
            &mut [],
            &mut [],
        );
    }

    if let Some(gp) = grad {
        if w.ae != 0.0 {
            ae = net.ae_loss(
                p,
                obs.n,
                &obs.e,
                &obs.x,
                ae_count,
                w.ae,
                &mut ws.dec,
                gp,
                &mut ge,
            );
        }
        // backward through time over the weights: normalise, then soft resampling
        let t0 = prof::start();
        let mut dlw = vec![F::zero(); bn];
        let mut dlw_prev = vec![F::zero(); bn];
        let mut du = vec![F::zero(); bn];
        let mut dx4 = vec![F::zero(); bn * 4];
        let zeros = vec![F::zero(); bn];
        let mut dxp = vec![F::zero(); bn];
        let dlogz = vec![F::c(-w.elbo / bt_all); bk];
        for t in (0..t_len).rev() {
            let s = &tape[t];
            normalise::bwd(
                n, 4, &s.lw, &s.f4, &dxh4[t], &dlogz, &mut dx4, &dlw, &mut du,
            );
            if let Some(g) = dnll.get(t) {
                for (a, &v) in du.iter_mut().zip(g) {
                    *a += v;
                }
            }
            for (g, &v) in glogr[t].iter_mut().zip(&du) {
                *g += v;
            }
            if t > 0 {
                resample::bwd(
                    n,
                    1,
                    cfg.alpha,
                    &tape[t - 1].lw,
                    &s.anc,
                    &s.lwt,
                    &s.flag,
                    &du,
                    &zeros,
                    &mut dxp,
                    &mut dlw_prev,
                );
                std::mem::swap(&mut dlw, &mut dlw_prev);
            }
        }
        // cosine likelihood, then the encoders over the whole block
        if cfg.loglik_scale != 1.0 {
            let k = F::c(cfg.loglik_scale);
            glogr.iter_mut().flatten().for_each(|v| *v *= k);
        }
        prof::stop(Part::Filter(Dir::Bwd), 0, t0);
        if let Some(g) = gpu.as_mut() {
            g.begin_backward()?;
            for (t, s) in tape.iter().enumerate() {
                let go = g.backward_step(&to32(&s.x), &oenc_at(&obs.e, t), &to32(&glogr[t]))?;
                for b in 0..bk {
                    let k = b * t_len + t;
                    for (e, &v) in ge[k * ENC..(k + 1) * ENC].iter_mut().zip(&go[b * ENC..]) {
                        *e += F::f(v);
                    }
                }
            }
            let gg = g.grads(net)?;
            for (a, &v) in gp.iter_mut().zip(&gg) {
                *a += F::c(v);
            }
        } else {
            ws.cos.clear();
            ws.cos
                .extend(tape.iter().flat_map(|s| s.cos.iter().copied()));
            ws.glogr.clear();
            ws.glogr.extend(glogr.iter().flatten().copied());
            let (st, hd, e) = (&mut ws.st, &mut ws.head, &ws.obs.e);
            let (groups, cos, gl) = (&ws.groups, &ws.cos, &ws.glogr);
            net.encode_states_cos_bwd(p, st, hd, e, n, groups, cos, gl, &mut ge, gp);
        }
        net.encode_obs_bwd(p, &mut ws.obs, &mut ge, gp);
    }

    out.loss = LossParts {
        sup,
        elbo,
        pl,
        ae,
        total: w.sup * sup + w.elbo * elbo + w.pl * pl + w.ae * ae,
    };
    if keep {
        for s in &tape {
            out.particles.push(
                s.x.chunks(3)
                    .map(|v| [v[0].to64() as f32, v[1].to64() as f32, v[2].to64() as f32])
                    .collect(),
            );
            out.log_weights
                .push(s.lw.iter().map(|v| v.to64() as f32).collect());
        }
    }
    Ok(out)
}

/// Runs `f` with a CPU backend for a block whose trajectories start at `traj0` in the random
/// streams: backends are kept between blocks, so their tapes are not allocated and faulted in
/// again at every gradient step.
fn with_backend<F: Real, R>(
    traj0: usize,
    f: impl FnOnce(&mut crate::cpu::CpuBackend<F>) -> R,
) -> R {
    use super::filter_model::{give_pooled, take_pooled};
    use crate::cpu::CpuBackend;
    let mut be = take_pooled::<CpuBackend<F>>()
        .unwrap_or_else(|| CpuBackend::<F>::new().inline_stages())
        .with_traj_base(traj0);
    let r = f(&mut be);
    give_pooled(be);
    r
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

/// `run_block` on the CPU path: through the filter driver and the CPU backend.
#[allow(clippy::too_many_arguments)]
fn run_block_driver<F: Real>(
    net: &MazeNet,
    p: &[F],
    norm: &MazeNorm,
    cfg: &DpfConfig,
    blk: &Block,
    w: &LossWeights,
    grad: Option<&mut [F]>,
    keep: bool,
) -> Result<BlockOut, String> {
    let mut out = BlockOut::default();
    let clouds = if grad.is_some() || *w != LossWeights::default() {
        let (loss, g, xhat, ess, clouds) = loss_grad_driver_keep(net, p, norm, cfg, blk, w, keep)?;
        (out.loss, out.xhat, out.ess) = (loss, xhat, ess);
        if let Some(gp) = grad {
            for (a, v) in gp.iter_mut().zip(g) {
                *a += v;
            }
        }
        clouds
    } else {
        let (xhat, ess, clouds) = forward_driver_clouds(net, p, norm, cfg, blk, keep)?;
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

/// Poses (x, y, omega) from the estimates' features and the effective sample size
/// 1 / sum W^2 per (trajectory, step), trajectory-major.
fn estimates(
    out: &crate::filter::ForwardOut,
    c: &crate::filter::Clouds,
    bk: usize,
    t_len: usize,
) -> (Vec<[f64; 3]>, Vec<f64>) {
    let n = c.n;
    let mut xhat = Vec::with_capacity(bk * t_len);
    let mut ess = Vec::with_capacity(bk * t_len);
    for b in 0..bk {
        for t in 0..t_len {
            let h = &out.xhat[(b * t_len + t) * 4..];
            xhat.push([h[0], h[1], h[3].atan2(h[2])]);
            let lw = &c.log_weights[(t * bk + b) * n..(t * bk + b + 1) * n];
            ess.push(1.0 / lw.iter().map(|v| (2.0 * v).exp()).sum::<f64>());
        }
    }
    (xhat, ess)
}

/// A block's estimates (x, y, omega) and effective sample sizes per (trajectory, step), no
/// dropout, through the filter driver and the CPU backend (`filter_model::MazeFilter`).
pub fn forward_driver<F: Real>(
    net: &MazeNet,
    p: &[F],
    norm: &MazeNorm,
    cfg: &DpfConfig,
    blk: &Block,
) -> Result<(Vec<[f64; 3]>, Vec<f64>), String> {
    let (x, e, _) = forward_driver_clouds(net, p, norm, cfg, blk, false)?;
    Ok((x, e))
}

/// Estimates, ESS and the particle clouds of every step (`keep`) [T][B][N].
type DriverForward = (Vec<[f64; 3]>, Vec<f64>, Option<crate::filter::Clouds>);

fn forward_driver_clouds<F: Real>(
    net: &MazeNet,
    p: &[F],
    norm: &MazeNorm,
    cfg: &DpfConfig,
    blk: &Block,
    keep: bool,
) -> Result<DriverForward, String> {
    let (bk, t_len) = (blk.trajs.len(), blk.data.t_len);
    let eval = Block {
        dropout_seed: None,
        ..*blk
    };
    let db = DriverBlock::new(net, p, norm, cfg, &eval, &LossWeights::default());
    let steps: Vec<usize> = (0..t_len).collect();
    let (out, clouds) = with_backend(blk.traj0, |be: &mut crate::cpu::CpuBackend<F>| {
        crate::filter::forward_with_clouds(be, &db.problem(bk, t_len), &steps)
    })
    .map_err(|e| e.to_string())?;
    let (xhat, ess) = estimates(&out, &clouds, bk, t_len);
    Ok((xhat, ess, keep.then_some(clouds)))
}

/// A block's losses and the gradient of the weighted loss, through the filter driver and the
/// CPU backend (`filter_model::MazeFilter`); the supervised loss is the MSE of the estimate.
pub fn loss_grad_driver<F: Real>(
    net: &MazeNet,
    p: &[F],
    norm: &MazeNorm,
    cfg: &DpfConfig,
    blk: &Block,
    w: &LossWeights,
) -> Result<(LossParts, Vec<F>), String> {
    let (l, g, ..) = loss_grad_driver_keep(net, p, norm, cfg, blk, w, false)?;
    Ok((l, g))
}

/// `loss_grad_driver`, and the pass's particle clouds of every step when `keep`.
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
) -> Result<DriverGrad<F>, String> {
    use crate::filter::{BatchShare, Labels, LossSpec};
    let (bk, t_len) = (blk.trajs.len(), blk.data.t_len);
    let db = DriverBlock::new(net, p, norm, cfg, blk, w);
    // the mixture NLL is the model's own term; the MSE the driver's
    let mse = w.nll_std.is_none();
    let spec = LossSpec {
        labels: mse.then(|| Labels {
            states: &db.states,
            mask: &db.mask,
        }),
        w_mse: if mse { w.sup } else { 0.0 },
        w_elbo: w.elbo,
        w_pl: w.pl,
        batch: Some(BatchShare {
            b_all: blk.b_all,
            n_lab: blk.n_lab_all,
        }),
    };
    let n = cfg.particles;
    let (r, own, clouds) = with_backend(blk.traj0, |be: &mut crate::cpu::CpuBackend<F>| {
        use crate::filter::Backend;
        let r = crate::filter::loss_and_grad(be, &db.problem(bk, t_len), &spec);
        // the whole tape is still there (no checkpointing): the pass's own clouds
        let clouds = r.is_ok().then(|| {
            let mut c = crate::filter::Clouds {
                steps: (0..t_len).collect(),
                b: bk,
                n,
                d: 3,
                ..Default::default()
            };
            for t in 1..=t_len {
                let (x, lw) = be.read_particles(t).expect("the tape holds every step");
                c.particles.extend(x);
                c.log_weights.extend(lw);
            }
            c
        });
        (r, be.custom_model_losses(), clouds)
    });
    let (lv, g, out) = r.map_err(|e| e.to_string())?;
    // the ELBO summed step by step, as `run_block` does
    let bt_all = (blk.b_all * t_len) as f64;
    let elbo = -(0..t_len)
        .map(|t| (0..bk).map(|b| out.logz[b * t_len + t]).sum::<f64>())
        .sum::<f64>()
        / bt_all;
    let pl = if w.pl != 0.0 { lv.pl } else { 0.0 };
    let (sup, ae) = (if mse { lv.mse } else { own[0] }, own[1]);
    let loss = LossParts {
        sup,
        elbo,
        pl,
        ae,
        total: w.sup * sup + w.elbo * elbo + w.pl * pl + w.ae * ae,
    };
    let c = clouds.expect("a finished pass");
    let (xhat, ess) = estimates(&out, &c, bk, t_len);
    let g = g.iter().map(|&v| F::c(v)).collect();
    Ok((loss, g, xhat, ess, keep.then_some(c)))
}

#[cfg(test)]
mod tests {
    use super::*;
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
        let mut ws = Workspace::default();
        let out = run_block(
            net,
            p,
            norm,
            cfg,
            &blk,
            w,
            if grad { Some(&mut g) } else { None },
            false,
            &mut ws,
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
            gpu: false,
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
            gpu: false,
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
        assert_eq!(se.layout.widths, [FEAT, 16, 32, 64, ENC]);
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

    /// The block through this module's own filter loop.
    #[allow(clippy::too_many_arguments)]
    fn reference<F: Real>(
        net: &MazeNet,
        p: &[F],
        norm: &MazeNorm,
        cfg: &DpfConfig,
        blk: &Block,
        w: &LossWeights,
        grad: Option<&mut [F]>,
        ws: &mut Workspace<F>,
    ) -> BlockOut {
        run_block_with(net, p, norm, cfg, blk, w, grad, false, ws, None, true).unwrap()
    }

    /// The driver's forward over the maze model gives the estimates and effective sample
    /// sizes of `run_block` bit for bit (f32 and f64, a block at a trajectory offset, with
    /// resampling firing).
    #[test]
    fn driver_forward_matches_run_block() {
        let (net, norm, data, p) = tiny();
        for &(kappa, scale) in &[(0.5, 1.0), (0.99, 30.0), (1.0, 3.0)] {
            let cfg = DpfConfig {
                particles: 7,
                kappa,
                loglik_scale: scale,
                dropout: 0.0,
                ..Default::default()
            };
            let trajs = [2usize, 0];
            let blk = Block {
                data: &data,
                trajs: &trajs,
                mask: None,
                b_all: 3,
                n_lab_all: 0,
                seed: 11,
                traj0: 1,
                dropout_seed: None,
                init_std: None,
            };
            let w = LossWeights::default();
            let p32: Vec<f32> = p.iter().map(|&v| v as f32).collect();
            let mut ws = Workspace::<f32>::default();
            let o = reference(&net, &p32, &norm, &cfg, &blk, &w, None, &mut ws);
            let (x, e) = forward_driver(&net, &p32, &norm, &cfg, &blk).unwrap();
            assert_eq!(o.xhat, x, "f32 estimates, kappa {kappa}");
            assert_eq!(o.ess, e, "f32 ESS, kappa {kappa}");
            if (0.9..1.0).contains(&kappa) {
                assert!(e.iter().any(|&v| v < kappa * 7.0), "resampling fires");
            }
            let mut ws = Workspace::<f64>::default();
            let o = reference(&net, &p, &norm, &cfg, &blk, &w, None, &mut ws);
            let (x, e) = forward_driver(&net, &p, &norm, &cfg, &blk).unwrap();
            assert_eq!(o.xhat, x, "f64 estimates, kappa {kappa}");
            assert_eq!(o.ess, e, "f64 ESS, kappa {kappa}");
        }
    }

    /// The driver's loss and gradient over the maze model are `run_block`'s bit for bit (f32
    /// and f64; supervised, ELBO, PL and auto-encoder terms; dropout; resampling firing; a block
    /// of a larger batch at a trajectory offset).
    #[test]
    fn driver_loss_and_gradient_match_run_block() {
        let (net, norm, data, p) = tiny();
        let trajs = [2usize, 0];
        let mask: Vec<bool> = (0..data.n_traj * data.t_len).map(|k| k % 3 != 1).collect();
        let n_lab = trajs
            .iter()
            .map(|&i| {
                mask[i * data.t_len..(i + 1) * data.t_len]
                    .iter()
                    .filter(|&&m| m)
                    .count()
            })
            .sum::<usize>()
            + 3;
        let blk = Block {
            data: &data,
            trajs: &trajs,
            mask: Some(&mask),
            b_all: 3,
            n_lab_all: n_lab,
            seed: 5,
            traj0: 1,
            dropout_seed: Some(77),
            init_std: None,
        };
        let mut cfg = six_particles();
        cfg.kappa = 0.99;
        cfg.loglik_scale = 20.0;
        let weights = [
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
        ];
        let windowed = Block {
            init_std: Some([30.0, 30.0, 0.3]),
            ..blk
        };
        for (w, blk) in weights.iter().flat_map(|w| [(w, &blk), (w, &windowed)]) {
            let blk = *blk;
            let p32: Vec<f32> = p.iter().map(|&v| v as f32).collect();
            let mut g = vec![0f32; p.len()];
            let mut ws = Workspace::<f32>::default();
            let o = reference(&net, &p32, &norm, &cfg, &blk, w, Some(&mut g), &mut ws);
            let (l, gd) = loss_grad_driver(&net, &p32, &norm, &cfg, &blk, w).unwrap();
            assert_eq!(o.loss, l, "f32 losses, {w:?}");
            assert!(g == gd, "f32 gradients, {w:?}");
            assert!(g.iter().any(|&v| v != 0.0));
            let mut g = vec![0f64; p.len()];
            let mut ws = Workspace::<f64>::default();
            let o = reference(&net, &p, &norm, &cfg, &blk, w, Some(&mut g), &mut ws);
            let (l, gd) = loss_grad_driver(&net, &p, &norm, &cfg, &blk, w).unwrap();
            assert_eq!(o.loss, l, "f64 losses, {w:?}");
            assert!(g == gd, "f64 gradients, {w:?}");
        }
    }

    /// The driver path's losses and gradient against values recorded from this module's own
    /// loop (f64; the sums' blocking may differ between CPUs, hence the tolerance), so the
    /// reference survives the loop.
    #[test]
    fn driver_matches_recorded_results() {
        let (net, norm, data, p) = tiny();
        let trajs = [2usize, 0];
        let mask: Vec<bool> = (0..data.n_traj * data.t_len).map(|k| k % 3 != 1).collect();
        let blk = Block {
            data: &data,
            trajs: &trajs,
            mask: Some(&mask),
            b_all: 3,
            n_lab_all: 10,
            seed: 5,
            traj0: 1,
            dropout_seed: Some(77),
            init_std: None,
        };
        let mut cfg = six_particles();
        cfg.kappa = 0.99;
        cfg.loglik_scale = 20.0;
        let w = LossWeights {
            sup: 1.0,
            elbo: 0.3,
            pl: 0.5,
            ae: 0.1,
            nll_std: None,
        };
        let (l, g) = loss_grad_driver(&net, &p, &norm, &cfg, &blk, &w).unwrap();
        // while this module's own loop exists: the recorded values are its values too
        let mut gr = vec![0f64; p.len()];
        let o = reference(
            &net,
            &p,
            &norm,
            &cfg,
            &blk,
            &w,
            Some(&mut gr),
            &mut Workspace::default(),
        );
        assert!(
            o.loss == l && gr == g,
            "the driver path is the loop's, bit for bit"
        );
        let norm2 = g.iter().map(|v| v * v).sum::<f64>().sqrt();
        let weighted: f64 = g
            .iter()
            .enumerate()
            .map(|(i, v)| v * ((i % 97) as f64 - 48.0))
            .sum();
        let want = RECORDED;
        for (name, got, want) in [
            ("sup", l.sup, want[0]),
            ("elbo", l.elbo, want[1]),
            ("pl", l.pl, want[2]),
            ("ae", l.ae, want[3]),
            ("|g|", norm2, want[4]),
            ("g.w", weighted, want[5]),
        ] {
            let err = (got - want).abs() / want.abs().max(1e-300);
            assert!(
                err < 1e-9,
                "{name}: {got:e} against the recorded {want:e} (rel {err:.1e})"
            );
        }
    }

    /// Recorded from `reference` (this module's own loop) for `driver_matches_recorded_results`.
    const RECORDED: [f64; 6] = [
        257.67919204359504,
        -0.6008175959854274,
        1.7584443704723869,
        0.9102054151834159,
        426.92819811296494,
        -32501.02249220819,
    ];
}
