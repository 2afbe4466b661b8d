//! The maze DPF as a custom model of the filter driver (`model::custom`): the driver and the
//! CPU backend run the tape, soft resampling and normalisation; this model supplies the
//! particles' start (uniform over the free space), the bootstrap proposal with the odometry
//! motion model, the learnt cosine likelihood (the fused head, `CosHead`) and the estimate's
//! features (x, y, cos, sin).
//!
//! Observations: per (trajectory, step) the raw image (1728 pixel values 0..255, exact in f32,
//! so the f64 path sees the same numbers) and the odometry (3 values); the stage's setup
//! encodes every image of the pass (the observation-encoding hook).
//!
//! The GPU path (`gpu::maze_tape`, a pass set up `on_device`): the tape, resampling,
//! normalisation, the proposal, the state encoder, the cosine likelihood and their backward run
//! on the device in f32 from what `device_inputs` hands it (each run's state-encoder slice and
//! normalisation, every step's odometry and observation encodings); the observation encoder,
//! the auto-encoder, the mixture NLL's per-particle terms, the PL and the gradient's host part
//! stay here.
//!
//! Step numbering: the maze weighs its first image at the start particles. As the driver's
//! step 1 that is the identity proposal (with kappa < 1 nothing resamples uniform weights), and
//! the model numbers its draws from its first observation (`step_offset` 1), as its data
//! numbers the steps (the GPU stage draws at the same addresses).
use super::geometry::{wrap_angle, Maze};
use super::model::{CosHead, DecCache, MazeNet, MazeNorm, ObsCache, StateCache, ENC, FEAT, IMG};
use super::sim::{motion_model, MOTION_NOISE_STD};
use crate::model::device::{DeviceInputs, MazeLayout, PosNorm};
use crate::model::{CustomModel, CustomRef, CustomStage, Layout};
use crate::real::Real;
use crate::rng::{Rng, STREAM_PRIOR, STREAM_PROPOSAL};
use rand::{Rng as _, SeedableRng};
use std::sync::Arc;

/// Values per observation: the image, then the odometry.
pub const OBS_LEN: usize = IMG + 3;

/// The maze DPF's filter for the driver.
#[derive(Debug)]
pub struct MazeFilter {
    pub net: MazeNet,
    pub norm: MazeNorm,
    pub maze: Maze,
    /// The free space's clearance from the walls (the simulator's).
    pub clearance: f32,
    /// `DpfConfig::loglik_scale`.
    pub loglik_scale: f64,
    /// Dropout on the observation encoder's features: the rate, and the seed of the masks
    /// (`None`: no dropout, as in evaluation).
    pub dropout: (f64, Option<u64>),
    /// Trajectories of the whole batch this pass is a block of (the PL's and the auto-encoder's
    /// normalisers).
    pub b_all: usize,
    /// Weight of the auto-encoder loss (0: not computed).
    pub ae_weight: f64,
    /// The supervised loss as the particles' Gaussian-mixture NLL at the true poses instead of
    /// the estimate's MSE (`LossWeights::nll_std`).
    pub nll: Option<Nll>,
    /// Start particles around each trajectory's true first pose [B] with these standard
    /// deviations (x, y, heading), for training on subsequences; `None`: uniform over the free
    /// space (global localisation).
    pub start: Option<([f32; 3], Vec<[f32; 3]>)>,
}

/// The mixture NLL's settings and the block's labels.
#[derive(Clone, Debug)]
pub struct Nll {
    /// Standard deviations (position, heading).
    pub std: [f64; 2],
    /// The supervised term's weight and the labelled steps of the whole batch.
    pub w: f64,
    pub n_lab: usize,
    /// The true pose of each labelled (trajectory, step) of the block, [B][T].
    pub labels: Vec<Option<[f32; 3]>>,
}

impl MazeFilter {
    pub fn into_model(self) -> crate::model::Model {
        crate::model::Model::Custom(crate::model::CustomRef(Arc::new(self)))
    }
}

impl CustomModel for MazeFilter {
    fn name(&self) -> String {
        format!("maze-dpf ({})", self.maze.name)
    }
    fn d(&self) -> usize {
        3
    }
    fn m(&self) -> usize {
        OBS_LEN
    }
    fn layout(&self) -> Layout {
        self.net.layout.clone()
    }
    fn feat_dim(&self) -> usize {
        4
    }
    fn step_offset(&self) -> usize {
        1
    }
    /// The paper's MSE of the estimate: position in step lengths, heading wrapped.
    fn sup_term(&self, f: &[f64], st: &[f32], w: f64, n_lab: usize, df: &mut [f64]) -> f64 {
        let unit = self.norm.step_len as f64;
        let h = [f[0], f[1], f[2], f[3]];
        let e = pose_error(h, [st[0], st[1], st[2]], unit);
        if w != 0.0 {
            let k = 2.0 * w / n_lab as f64;
            for (d, v) in df.iter_mut().zip(pose_error_grad(h, e, unit, k)) {
                *d += v;
            }
        }
        (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]) / n_lab as f64
    }
    fn stage_f32(self: Arc<Self>) -> Box<dyn CustomStage<f32>> {
        Box::new(RunsStage::<f32>::new(vec![self]))
    }
    fn stage_f64(self: Arc<Self>) -> Box<dyn CustomStage<f64>> {
        Box::new(RunsStage::<f64>::new(vec![self]))
    }
    fn stage_runs_f32(&self, runs: &[CustomRef]) -> Result<Box<dyn CustomStage<f32>>, String> {
        Ok(Box::new(RunsStage::<f32>::new(of_runs(runs)?)))
    }
    fn stage_runs_f64(&self, runs: &[CustomRef]) -> Result<Box<dyn CustomStage<f64>>, String> {
        Ok(Box::new(RunsStage::<f64>::new(of_runs(runs)?)))
    }
}

/// The runs' maze models.
fn of_runs(runs: &[CustomRef]) -> Result<Vec<Arc<MazeFilter>>, String> {
    let ms = runs
        .iter()
        .enumerate()
        .map(|(r, c)| {
            c.downcast::<MazeFilter>()
                .ok_or_else(|| format!("run {r}: {} is not a maze DPF", c.0.name()))
        })
        .collect::<Result<Vec<_>, String>>()?;
    Ok(ms)
}

/// One pass: the encodings of every observation, the fused head prepared for them, and the
/// state encoder's activations of every step's particles.
struct Stage<F: Real> {
    /// The model whose pass this is (its network, settings and labels).
    m: Arc<MazeFilter>,
    /// The NLL's value per (trajectory, step) of the last backward pass.
    nll_val: Vec<f64>,
    p: Vec<F>,
    obs: ObsCache<F>,
    st: StateCache<F>,
    head: CosHead<F>,
    /// Observation index per group of N rows, rows (step, trajectory, particle).
    groups: Vec<usize>,
    /// Odometry per (trajectory, step).
    act: Vec<[f32; 3]>,
    /// Cosines, scaled log r and dL/dlog r of every row, and the PL's dL/dlog r (empty
    /// without PL).
    cos: Vec<F>,
    logr: Vec<F>,
    du: Vec<F>,
    pl: Vec<F>,
    /// cos and sin of every row's heading.
    cs: Vec<F>,
    dec: DecCache<F>,
    ae: f64,
    /// On the GPU path's tape: dL/dlog r and dL/do between `finish_device` and
    /// `finish_device_end`.
    gl_dev: Vec<F>,
    ge_dev: Vec<F>,
    /// The pass's first trajectory in the problem, its trajectories, steps and particles, and
    /// whether a backward pass follows (without: one step's rows, reused).
    b0: usize,
    taped: bool,
    b: usize,
    t_len: usize,
    n: usize,
}

/// A stage's large buffers, kept between passes so that they are not allocated and faulted
/// in again at every block (one block's state-encoder activations are some 20 MB).
#[derive(Default)]
struct Bufs<F> {
    obs: ObsCache<F>,
    st: StateCache<F>,
    head: CosHead<F>,
    dec: DecCache<F>,
    groups: Vec<usize>,
    cos: Vec<F>,
    logr: Vec<F>,
    du: Vec<F>,
    pl: Vec<F>,
    cs: Vec<F>,
}

type Pool = std::sync::Mutex<Vec<Box<dyn std::any::Any + Send>>>;

fn pool() -> &'static Pool {
    static POOL: std::sync::OnceLock<Pool> = std::sync::OnceLock::new();
    POOL.get_or_init(Pool::default)
}

/// A value of type T kept by `give_pooled` (`None` when none is free): the blocks' large
/// buffers and backends are reused rather than allocated and faulted in again per block.
pub(super) fn take_pooled<T: Send + 'static>() -> Option<T> {
    let mut p = pool().lock().unwrap();
    let k = p.iter().position(|b| b.is::<T>())?;
    Some(*p.swap_remove(k).downcast::<T>().unwrap())
}

/// Keeps `v` for a later `take_pooled`.
pub(super) fn give_pooled<T: Send + 'static>(v: T) {
    let mut p = pool().lock().unwrap();
    // as many as blocks run at once, in practice; a bound keeps a burst from pinning memory
    if p.len() < 32 {
        p.push(Box::new(v));
    }
}

impl<F: Real> Drop for Stage<F> {
    fn drop(&mut self) {
        let b = Bufs {
            obs: std::mem::take(&mut self.obs),
            st: std::mem::take(&mut self.st),
            head: std::mem::take(&mut self.head),
            dec: std::mem::take(&mut self.dec),
            groups: std::mem::take(&mut self.groups),
            cos: std::mem::take(&mut self.cos),
            logr: std::mem::take(&mut self.logr),
            du: std::mem::take(&mut self.du),
            pl: std::mem::take(&mut self.pl),
            cs: std::mem::take(&mut self.cs),
        };
        give_pooled(b);
    }
}

impl<F: Real> Stage<F> {
    fn new(m: Arc<MazeFilter>) -> Self {
        let b = take_pooled::<Bufs<F>>().unwrap_or_default();
        Stage {
            m,
            nll_val: vec![],
            p: vec![],
            obs: b.obs,
            st: b.st,
            head: b.head,
            groups: b.groups,
            act: vec![],
            cos: b.cos,
            logr: b.logr,
            du: b.du,
            pl: b.pl,
            cs: b.cs,
            dec: b.dec,
            ae: 0.0,
            gl_dev: vec![],
            ge_dev: vec![],
            b0: 0,
            taped: true,
            b: 0,
            t_len: 0,
            n: 0,
        }
    }
}

fn to32<F: Real>(v: &[F]) -> Vec<f32> {
    v.iter().map(|x| x.to64() as f32).collect()
}

impl<F: Real> Stage<F> {
    /// The first of step s's rows in the per-row buffers (0 in a forward-only pass).
    fn row0(&self, s: usize) -> usize {
        if self.taped {
            s * self.b * self.n
        } else {
            0
        }
    }

    /// Step s's observation encodings [B][ENC] in f32.
    fn oenc_at(&self, s: usize) -> Vec<f32> {
        let (e, t_len) = (&self.obs.e, self.t_len);
        (0..self.b)
            .flat_map(|b| {
                let k = b * t_len + s;
                e[k * ENC..(k + 1) * ENC].iter().map(|v| v.to64() as f32)
            })
            .collect()
    }

    /// Step s's odometry [B][3].
    fn act_at(&self, s: usize) -> impl Iterator<Item = f32> + '_ {
        (0..self.b).flat_map(move |b| self.act[b * self.t_len + s])
    }

    /// log r times the log-likelihood scale, kept at rows r0.. for the PL.
    fn scale_and_keep(&mut self, r0: usize, logr: &mut [F]) {
        if self.m.loglik_scale != 1.0 {
            let k = F::c(self.m.loglik_scale);
            logr.iter_mut().for_each(|v| *v *= k);
        }
        self.logr[r0..r0 + logr.len()].copy_from_slice(logr);
    }

    /// Adds step s's dL/do [B][ENC] from the device's backward into `ge` [B][T][ENC].
    fn add_go(&self, s: usize, go: &[f32], ge: &mut [F]) {
        for bi in 0..self.b {
            let k = bi * self.t_len + s;
            let row = &mut ge[k * ENC..(k + 1) * ENC];
            for (e, &v) in row.iter_mut().zip(&go[bi * ENC..]) {
                *e += F::f(v);
            }
        }
    }
}

/// One run's pass; `RunsStage` holds the runs' passes.
impl<F: Real> Stage<F> {
    /// The pass's setup.
    fn setup(&mut self, p: &[F], obs: &[f32], pass: crate::model::Pass) -> Result<(), String> {
        let crate::model::Pass {
            b0,
            b,
            t_len,
            n,
            taped,
            ..
        } = pass;
        if obs.len() != b * t_len * OBS_LEN {
            return Err(format!(
                "maze observations hold {} values, expected {b} x {t_len} x {OBS_LEN}",
                obs.len()
            ));
        }
        (self.b0, self.b, self.t_len, self.n, self.taped) = (b0, b, t_len, n, taped);
        self.p = p.to_vec();
        let o = &mut self.obs;
        o.n = b * t_len;
        crate::nn::ensure(&mut o.x, o.n * IMG);
        self.act.clear();
        let nm = &self.m.norm;
        for (k, y) in obs.chunks(OBS_LEN).enumerate() {
            // `MazeNorm::image` of the u8 image: the values are its integers
            let out = &mut o.x[k * IMG..(k + 1) * IMG];
            for (i, (o, &v)) in out.iter_mut().zip(&y[..IMG]).enumerate() {
                *o = F::f((v - nm.pix_mean[i]) / nm.chan_std[i % 3]);
            }
            let a = &y[IMG..];
            self.act.push([a[0], a[1], a[2]]);
        }
        o.mask.clear();
        o.rate = self.m.dropout.0;
        if let (Some(seed), true) = (self.m.dropout.1, self.m.dropout.0 > 0.0) {
            // the masks of this pass's images in the problem's sequence of them
            dropout_mask(
                self.m.dropout.0,
                seed,
                b0 * t_len * 576,
                o.n * 576,
                &mut o.mask,
            );
        }
        self.m.net.encode_obs(p, o);
        // a forward-only pass keeps one step's rows
        let rows = if taped { t_len * b * n } else { b * n };
        if !pass.on_device {
            // (on the device the particles and the state encoder's work stay there)
            self.st.reserve_fused(rows);
            self.m.net.cos_prepare(p, &o.e, b * t_len, &mut self.head);
            self.groups.clear();
            self.groups
                .extend((0..t_len).flat_map(|t| (0..b).map(move |bi| bi * t_len + t)));
        }
        for v in [&mut self.cos, &mut self.logr, &mut self.du] {
            v.clear();
            v.resize(rows, F::zero());
        }
        self.cs.clear();
        self.cs.resize(rows * 2, F::zero());
        self.pl.clear();
        self.ae = 0.0;
        self.nll_val.clear();
        self.nll_val.resize(b * t_len, 0.0);
        Ok(())
    }

    fn init(&self, rng: &Rng, b: usize, i: usize, x: &mut [F]) {
        let x0 = match &self.m.start {
            Some((sd, starts)) => start_around(starts[self.b0 + b], *sd, rng, b, i),
            None => start_free(&self.m.maze, self.m.clearance, rng, b, i),
        };
        for k in 0..3 {
            x[k] = F::f(x0[k]);
        }
    }

    fn propose_weigh(
        &mut self,
        rng: &Rng,
        t: usize,
        x_prev: &[F],
        anc: &[u32],
        x: &mut [F],
        logr: &mut [F],
    ) -> Result<(), String> {
        let (b, n, s) = (self.b, self.n, t - 1);
        let bn = b * n;
        for bi in 0..b {
            for i in 0..n {
                let r = bi * n + i;
                let j = bi * n + anc[r] as usize;
                if s == 0 {
                    x[r * 3..r * 3 + 3].copy_from_slice(&x_prev[j * 3..j * 3 + 3]);
                } else {
                    let px = [
                        x_prev[j * 3].to64() as f32,
                        x_prev[j * 3 + 1].to64() as f32,
                        x_prev[j * 3 + 2].to64() as f32,
                    ];
                    let a = self.act[bi * self.t_len + s];
                    let v = propose_particle(rng, s, bi, i, px, a);
                    for k in 0..3 {
                        x[r * 3 + k] = F::f(v[k]);
                    }
                }
            }
        }
        let r0 = self.row0(s);
        for r in 0..bn {
            let xr = &x[r * 3..r * 3 + 3];
            let (c, sn) = (xr[2].cos(), xr[2].sin());
            (self.cs[(r0 + r) * 2], self.cs[(r0 + r) * 2 + 1]) = (c, sn);
            let f = &mut self.st.f[(r0 + r) * FEAT..(r0 + r + 1) * FEAT];
            self.m.norm.features_with(xr, c, sn, f);
        }
        let groups = &self.groups[s * b..(s + 1) * b];
        let cos = &mut self.cos[r0..r0 + bn];
        let (net, p) = (&self.m.net, &self.p);
        net.encode_states_cos(p, &mut self.st, &self.head, r0, n, groups, logr, cos);
        self.scale_and_keep(r0, logr);
        Ok(())
    }

    fn propose_weigh_bwd(
        &mut self,
        t: usize,
        x: &[F],
        lw: &[F],
        du: &mut [F],
    ) -> Result<(), String> {
        let (n, bn, s) = (self.n, self.b * self.n, t - 1);
        if let Some(nl) = &self.m.nll {
            // the mixture NLL at the step's labelled poses; d/du_i of it is W_i - gamma_i
            let mut a = Vec::with_capacity(n);
            for b in 0..self.b {
                let Some(st) = nl.labels[(self.b0 + b) * self.t_len + s] else {
                    continue;
                };
                if nl.n_lab == 0 {
                    continue;
                }
                let (xb, lwb) = (&x[b * n * 3..(b + 1) * n * 3], &lw[b * n..(b + 1) * n]);
                let lse = mixture_lse(xb, lwb, st, nl.std, &mut a);
                self.nll_val[b * self.t_len + s] = -lse / nl.n_lab as f64;
                if nl.w != 0.0 {
                    let k = nl.w / nl.n_lab as f64;
                    for i in 0..n {
                        du[b * n + i] += F::c(k * (lwb[i].to64().exp() - (a[i] - lse).exp()));
                    }
                }
            }
        }
        self.du[s * bn..(s + 1) * bn].copy_from_slice(du);
        Ok(())
    }

    fn loss_pl(&mut self, coef: f64, block: usize, x: &[&[F]], lw: &[&[F]], anc: &[&[u32]]) -> f64 {
        // the driver's step s + 1 is the maze's step s
        let (b, n, t_len) = (self.b, self.n, self.t_len);
        let bn = b * n;
        let pl_scale = -1.0 / (self.m.b_all * t_len) as f64;
        let mut g = std::mem::take(&mut self.pl);
        g.clear();
        g.resize(t_len * bn, F::zero());
        let logr: Vec<&[F]> = self.logr.chunks(bn).collect();
        let act = |bi: usize, s: usize| self.act[bi * t_len + s];
        let mut grad =
            |s: usize, jj: usize, wte: f64| g[s * bn + jj] += F::c(coef * pl_scale * wte);
        let pl = lineage_pl(
            b,
            n,
            block,
            &x[1..],
            &lw[1..],
            &anc[1..],
            &logr,
            &act,
            &mut grad,
        );
        self.pl = g;
        pl * pl_scale
    }

    /// The backward's first part: dL/dlog r of every row and the auto-encoder's gradient
    /// (into `gp` and the returned dL/do [B][T][ENC]).
    fn finish_begin(&mut self, gp: &mut [F]) -> (Vec<F>, Vec<F>) {
        let (b, t_len) = (self.b, self.t_len);
        // dL/dlog r: the PL's part, then the backward's (the recorded values' summation order)
        let mut gl = std::mem::take(&mut self.du);
        if !self.pl.is_empty() {
            for (g, &v) in gl.iter_mut().zip(&self.pl) {
                *g = v + *g;
            }
        }
        if self.m.loglik_scale != 1.0 {
            let k = F::c(self.m.loglik_scale);
            gl.iter_mut().for_each(|v| *v *= k);
        }
        let mut ge = vec![F::zero(); b * t_len * ENC];
        let (net, p) = (&self.m.net, &self.p);
        if self.m.ae_weight != 0.0 {
            let o = &self.obs;
            let count = self.m.b_all * t_len * IMG;
            self.ae = net.ae_loss(
                p,
                o.n,
                &o.e,
                &o.x,
                count,
                self.m.ae_weight,
                &mut self.dec,
                gp,
                &mut ge,
            );
        }
        (gl, ge)
    }

    /// The state encoder's and the cosine's backward on the CPU.
    fn finish_host(&mut self, gl: &[F], ge: &mut [F], gp: &mut [F]) {
        let (net, p) = (&self.m.net, &self.p);
        {
            let (st, hd, e) = (&mut self.st, &mut self.head, &self.obs.e);
            net.encode_states_cos_bwd(p, st, hd, e, self.n, &self.groups, &self.cos, gl, ge, gp);
        }
    }

    /// The observation encoder's backward, after the state encoder's.
    fn finish_end(&mut self, gl: Vec<F>, mut ge: Vec<F>, gp: &mut [F]) {
        let (net, p) = (&self.m.net, &self.p);
        net.encode_obs_bwd(p, &mut self.obs, &mut ge, gp);
        self.du = gl;
    }

    fn model_losses(&self) -> Vec<f64> {
        // the NLL summed trajectory by trajectory, step by step (unlabelled steps hold 0)
        let nll = self.nll_val.iter().fold(0.0, |a, &v| a + v);
        vec![nll, self.ae]
    }

    fn features(&self, t: usize, x: &[F], f: &mut [F]) {
        // (x, y) and the cosine and sine the proposal computed for the state features
        let bn = self.b * self.n;
        let r0 = self.row0(t - 1);
        let cs = &self.cs[r0 * 2..(r0 + bn) * 2];
        for ((xr, fr), c) in x.chunks(3).zip(f.chunks_mut(4)).zip(cs.chunks(2)) {
            fr[0] = xr[0];
            fr[1] = xr[1];
            fr[2] = c[0];
            fr[3] = c[1];
        }
    }
}

/// The pass of R runs side by side (R = 1 alone), trajectories run-major: each run's work is
/// its own `Stage`'s, each run's rows as it would be alone; on the GPU path the device runs
/// all runs' proposals and weights together from `device_inputs`.
struct RunsStage<F: Real> {
    runs: Vec<Stage<F>>,
    /// Parameters per run, trajectories per run, particles, steps.
    np: usize,
    br: usize,
    n: usize,
    t_len: usize,
    /// On the GPU path: the state encoder's slice (for the gradient's scatter).
    dev_se: Option<SeSlice>,
}

impl<F: Real> RunsStage<F> {
    fn new(ms: Vec<Arc<MazeFilter>>) -> Self {
        RunsStage {
            np: ms[0].net.n_params(),
            runs: ms.into_iter().map(Stage::new).collect(),
            br: 0,
            n: 0,
            t_len: 0,
            dev_se: None,
        }
    }

    /// Run r's part of step s in a buffer of every step's rows, `k` values per run and step
    /// ([T][R][k]: the device's, step-major).
    fn step_run(&self, s: usize, r: usize, k: usize) -> std::ops::Range<usize> {
        let o = (s * self.runs.len() + r) * k;
        o..o + k
    }

    /// Rows of run r in a [R x B_r][N][w] buffer.
    fn rows(&self, r: usize, w: usize) -> std::ops::Range<usize> {
        let k = self.br * self.n * w;
        r * k..(r + 1) * k
    }
}

impl<F: Real> CustomStage<F> for RunsStage<F> {
    fn setup(&mut self, p: &[F], obs: &[f32], pass: crate::model::Pass) -> Result<(), String> {
        let nr = self.runs.len();
        if pass.runs != nr || !pass.b.is_multiple_of(nr) || p.len() != nr * self.np {
            return Err(format!(
                "maze pass of {} runs, {} trajectories and {} parameters for a stage of {nr} \
                 runs of {} parameters",
                pass.runs,
                pass.b,
                p.len(),
                self.np
            ));
        }
        let (br, t_len) = (pass.b / nr, pass.t_len);
        (self.br, self.n, self.t_len) = (br, pass.n, t_len);
        let one = crate::model::Pass {
            b: br,
            runs: 1,
            ..pass
        };
        let per_obs = br * t_len * OBS_LEN;
        if obs.len() != nr * per_obs {
            return Err(format!(
                "maze observations hold {} values, expected {} x {t_len} x {OBS_LEN}",
                obs.len(),
                pass.b
            ));
        }
        for (r, st) in self.runs.iter_mut().enumerate() {
            let pr = &p[r * self.np..(r + 1) * self.np];
            let d = st.setup(pr, &obs[r * per_obs..(r + 1) * per_obs], one);
            d.map_err(|e| if nr > 1 { format!("run {r}: {e}") } else { e })?;
        }
        self.dev_se = None;
        Ok(())
    }

    fn init(&self, rngs: &[Rng], b: usize, i: usize, x: &mut [F]) {
        let r = b / self.br;
        self.runs[r].init(&rngs[r], b % self.br, i, x);
    }

    fn propose_weigh(
        &mut self,
        rngs: &[Rng],
        t: usize,
        x_prev: &[F],
        anc: &[u32],
        x: &mut [F],
        logr: &mut [F],
    ) -> Result<(), String> {
        for r in 0..self.runs.len() {
            let (r3, r1) = (self.rows(r, 3), self.rows(r, 1));
            let (xr, lr) = (&mut x[r3.clone()], &mut logr[r1.clone()]);
            self.runs[r].propose_weigh(&rngs[r], t, &x_prev[r3], &anc[r1], xr, lr)?;
        }
        Ok(())
    }

    fn features(&self, t: usize, x: &[F], f: &mut [F]) {
        for (r, st) in self.runs.iter().enumerate() {
            st.features(t, &x[self.rows(r, 3)], &mut f[self.rows(r, 4)]);
        }
    }

    fn propose_weigh_bwd(
        &mut self,
        t: usize,
        x: &[F],
        lw: &[F],
        du: &mut [F],
    ) -> Result<(), String> {
        for r in 0..self.runs.len() {
            let (r3, r1) = (self.rows(r, 3), self.rows(r, 1));
            self.runs[r].propose_weigh_bwd(t, &x[r3], &lw[r1.clone()], &mut du[r1])?;
        }
        Ok(())
    }

    fn loss_pl(
        &mut self,
        coefs: &[f64],
        block: usize,
        x: &[&[F]],
        lw: &[&[F]],
        anc: &[&[u32]],
    ) -> Result<Vec<f64>, String> {
        let mut out = Vec::with_capacity(self.runs.len());
        for (r, &coef) in coefs.iter().enumerate() {
            if coef == 0.0 {
                out.push(f64::NAN);
                continue;
            }
            let (r3, r1) = (self.rows(r, 3), self.rows(r, 1));
            // a step the tape holds no such values of (step 0's ancestors) stays empty
            fn cut<'a, T>(v: &[&'a [T]], rg: &std::ops::Range<usize>) -> Vec<&'a [T]> {
                v.iter()
                    .map(|s| if s.is_empty() { *s } else { &s[rg.clone()] })
                    .collect()
            }
            let (xr, lwr, ar) = (cut(x, &r3), cut(lw, &r1), cut(anc, &r1));
            out.push(self.runs[r].loss_pl(coef, block, &xr, &lwr, &ar));
        }
        Ok(out)
    }

    fn finish(&mut self, gp: &mut [F]) -> Result<(), String> {
        let np = self.np;
        let (mut gls, mut ges) = (vec![], vec![]);
        for (r, st) in self.runs.iter_mut().enumerate() {
            let (gl, ge) = st.finish_begin(&mut gp[r * np..(r + 1) * np]);
            gls.push(gl);
            ges.push(ge);
        }
        for (r, st) in self.runs.iter_mut().enumerate() {
            st.finish_host(&gls[r], &mut ges[r], &mut gp[r * np..(r + 1) * np]);
        }
        let it = self.runs.iter_mut().zip(gls.into_iter().zip(ges));
        for (r, (st, (gl, ge))) in it.enumerate() {
            st.finish_end(gl, ge, &mut gp[r * np..(r + 1) * np]);
        }
        Ok(())
    }

    fn model_losses(&self) -> Vec<Vec<f64>> {
        self.runs.iter().map(Stage::model_losses).collect()
    }

    fn device_inputs(&mut self) -> Result<DeviceInputs, String> {
        let se = SeSlice::of(&self.runs[0].m.net)?;
        let slices = self
            .runs
            .iter()
            .map(|st| se.params(&st.p).map(to32))
            .collect::<Result<Vec<_>, String>>()?;
        let rb = self.runs.len() * self.br;
        let (mut act, mut oenc) = (
            Vec::with_capacity(self.t_len * rb * 3),
            Vec::with_capacity(self.t_len * rb * ENC),
        );
        for s in 0..self.t_len {
            for st in &self.runs {
                act.extend(st.act_at(s));
                oenc.extend(st.oenc_at(s));
            }
        }
        self.dev_se = Some(se);
        Ok(DeviceInputs {
            layout: se.layout,
            slices,
            norms: self.runs.iter().map(|st| pos_norm(&st.m.norm)).collect(),
            loglik_scale: self
                .runs
                .iter()
                .map(|st| st.m.loglik_scale as f32)
                .collect(),
            act,
            oenc,
        })
    }

    fn host_bwd_at(&self, t: usize) -> bool {
        // the mixture NLL's terms on a step with a label in some run's block
        self.runs.iter().any(|st| {
            st.m.nll.as_ref().is_some_and(|nl| {
                (0..st.b).any(|b| nl.labels[(st.b0 + b) * st.t_len + t - 1].is_some())
            })
        })
    }

    fn set_logr(&mut self, logr: &[F]) -> Result<(), String> {
        let (bn, rb) = (self.br * self.n, self.runs.len() * self.br * self.n);
        if logr.len() != self.t_len * rb {
            return Err(format!(
                "maze log r holds {} values, expected {} x {rb}",
                logr.len(),
                self.t_len
            ));
        }
        for r in 0..self.runs.len() {
            for s in 0..self.t_len {
                let src = &logr[self.step_run(s, r, bn)];
                self.runs[r].logr[s * bn..(s + 1) * bn].copy_from_slice(src);
            }
        }
        Ok(())
    }

    fn finish_device(&mut self, du: &[F], gp: &mut [F]) -> Result<Vec<F>, String> {
        let (bn, np, nr) = (self.br * self.n, self.np, self.runs.len());
        let rb = nr * bn;
        if du.len() != self.t_len * rb {
            return Err(format!(
                "maze dL/dlog r holds {} values, expected {} x {rb}",
                du.len(),
                self.t_len
            ));
        }
        let mut gl = vec![F::zero(); du.len()];
        for r in 0..nr {
            let rows: Vec<_> = (0..self.t_len).map(|s| self.step_run(s, r, bn)).collect();
            let st = &mut self.runs[r];
            for (s, rg) in rows.iter().enumerate() {
                st.du[s * bn..(s + 1) * bn].copy_from_slice(&du[rg.clone()]);
            }
            let (g, e) = st.finish_begin(&mut gp[r * np..(r + 1) * np]);
            for (s, rg) in rows.into_iter().enumerate() {
                gl[rg].copy_from_slice(&g[s * bn..(s + 1) * bn]);
            }
            (st.gl_dev, st.ge_dev) = (g, e);
        }
        Ok(gl)
    }

    fn finish_device_end(
        &mut self,
        slices: &[Vec<f32>],
        go: &[f32],
        gp: &mut [F],
    ) -> Result<(), String> {
        let (np, nr, br) = (self.np, self.runs.len(), self.br);
        let se = self
            .dev_se
            .ok_or("finish_device_end without device_inputs")?;
        if slices.len() != nr || go.len() != self.t_len * nr * br * ENC {
            return Err(format!(
                "the device's backward returned {} gradients and {} values of dL/do for {nr} \
                 runs of {br} trajectories of {} steps",
                slices.len(),
                go.len(),
                self.t_len
            ));
        }
        for r in 0..nr {
            let rows: Vec<_> = (0..self.t_len)
                .map(|s| self.step_run(s, r, br * ENC))
                .collect();
            let st = &mut self.runs[r];
            let mut ge = std::mem::take(&mut st.ge_dev);
            for (s, rg) in rows.into_iter().enumerate() {
                st.add_go(s, &go[rg], &mut ge);
            }
            let gp = &mut gp[r * np..(r + 1) * np];
            for (a, &v) in gp.iter_mut().zip(&se.scatter(&slices[r])) {
                *a += F::c(v);
            }
            let gl = std::mem::take(&mut st.gl_dev);
            st.finish_end(gl, ge, gp);
        }
        Ok(())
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
pub(super) fn dropout_mask(rate: f64, seed: u64, skip: usize, n: usize, mask: &mut Vec<bool>) {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    // one 32-bit word per mask entry
    r.set_word_pos(skip as u128);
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
