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
//! Step numbering: the maze weighs its first image at the start particles. As the driver's
//! step 1 that is the identity proposal (with kappa < 1 nothing resamples uniform weights), and
//! the model numbers its draws from its first observation (`step_offset` 1), as `maze::dpf`
//! does, so both give the same numbers bit for bit.
use super::dpf::{
    dropout_mask, lineage_pl, mixture_lse, pose_error, pose_error_grad, propose_particle,
    start_around, start_free,
};
use super::geometry::Maze;
use super::model::{CosHead, DecCache, MazeNet, MazeNorm, ObsCache, StateCache, ENC, FEAT, IMG};
use crate::model::{CustomModel, CustomStage, Layout};
use crate::real::Real;
use crate::rng::Rng;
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
    fn stage_f32(&self) -> Box<dyn CustomStage<f32>> {
        Box::new(Stage::<f32>::new(self))
    }
    fn stage_f64(&self) -> Box<dyn CustomStage<f64>> {
        Box::new(Stage::<f64>::new(self))
    }
}

/// One pass: the encodings of every observation, the fused head prepared for them, and the
/// state encoder's activations of every step's particles.
struct Stage<F: Real> {
    net: MazeNet,
    norm: MazeNorm,
    maze: Maze,
    clearance: f32,
    scale: f64,
    dropout: (f64, Option<u64>),
    b_all: usize,
    ae_weight: f64,
    nll: Option<Nll>,
    start: Option<([f32; 3], Vec<[f32; 3]>)>,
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
    fn new(m: &MazeFilter) -> Self {
        let b = take_pooled::<Bufs<F>>().unwrap_or_default();
        Stage {
            net: m.net.clone(),
            norm: m.norm.clone(),
            maze: m.maze.clone(),
            clearance: m.clearance,
            scale: m.loglik_scale,
            dropout: m.dropout,
            b_all: m.b_all,
            ae_weight: m.ae_weight,
            nll: m.nll.clone(),
            start: m.start.clone(),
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
            b: 0,
            t_len: 0,
            n: 0,
        }
    }
}

impl<F: Real> CustomStage<F> for Stage<F> {
    fn setup(
        &mut self,
        p: &[F],
        obs: &[F],
        b: usize,
        t_len: usize,
        n: usize,
    ) -> Result<(), String> {
        if obs.len() != b * t_len * OBS_LEN {
            return Err(format!(
                "maze observations hold {} values, expected {b} x {t_len} x {OBS_LEN}",
                obs.len()
            ));
        }
        (self.b, self.t_len, self.n) = (b, t_len, n);
        self.p = p.to_vec();
        let o = &mut self.obs;
        o.n = b * t_len;
        crate::nn::ensure(&mut o.x, o.n * IMG);
        self.act.clear();
        let nm = &self.norm;
        for (k, y) in obs.chunks(OBS_LEN).enumerate() {
            // `MazeNorm::image` of the u8 image: the values are its integers
            let out = &mut o.x[k * IMG..(k + 1) * IMG];
            for (i, (o, v)) in out.iter_mut().zip(&y[..IMG]).enumerate() {
                *o = F::f((v.to64() as f32 - nm.pix_mean[i]) / nm.chan_std[i % 3]);
            }
            let a = &y[IMG..];
            self.act
                .push([a[0].to64() as f32, a[1].to64() as f32, a[2].to64() as f32]);
        }
        o.mask.clear();
        o.rate = self.dropout.0;
        if let (Some(seed), true) = (self.dropout.1, self.dropout.0 > 0.0) {
            dropout_mask(self.dropout.0, seed, o.n * 576, &mut o.mask);
        }
        self.net.encode_obs(p, o);
        self.st.reserve_fused(t_len * b * n);
        self.net.cos_prepare(p, &o.e, b * t_len, &mut self.head);
        self.groups.clear();
        self.groups
            .extend((0..t_len).flat_map(|t| (0..b).map(move |bi| bi * t_len + t)));
        let rows = t_len * b * n;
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
        let x0 = match &self.start {
            Some((sd, starts)) => start_around(starts[b], *sd, rng, b, i),
            None => start_free(&self.maze, self.clearance, rng, b, i),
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
        let r0 = s * bn;
        for r in 0..bn {
            let xr = &x[r * 3..r * 3 + 3];
            let (c, sn) = (xr[2].cos(), xr[2].sin());
            (self.cs[(r0 + r) * 2], self.cs[(r0 + r) * 2 + 1]) = (c, sn);
            let f = &mut self.st.f[(r0 + r) * FEAT..(r0 + r + 1) * FEAT];
            self.norm.features_with(xr, c, sn, f);
        }
        let groups = &self.groups[s * b..(s + 1) * b];
        let cos = &mut self.cos[r0..r0 + bn];
        let (net, p) = (&self.net, &self.p);
        net.encode_states_cos(p, &mut self.st, &self.head, r0, n, groups, logr, cos);
        if self.scale != 1.0 {
            let k = F::c(self.scale);
            logr.iter_mut().for_each(|v| *v *= k);
        }
        self.logr[r0..r0 + bn].copy_from_slice(logr);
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
        if let Some(nl) = &self.nll {
            // the mixture NLL at the step's labelled poses; d/du_i of it is W_i - gamma_i
            let mut a = Vec::with_capacity(n);
            for b in 0..self.b {
                let Some(st) = nl.labels[b * self.t_len + s] else {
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

    fn loss_pl(
        &mut self,
        coef: f64,
        block: usize,
        x: &[&[F]],
        lw: &[&[F]],
        anc: &[&[u32]],
    ) -> Result<f64, String> {
        // the driver's step s + 1 is the maze's step s
        let (b, n, t_len) = (self.b, self.n, self.t_len);
        let bn = b * n;
        let pl_scale = -1.0 / (self.b_all * t_len) as f64;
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
        Ok(pl * pl_scale)
    }

    fn finish(&mut self, gp: &mut [F]) -> Result<(), String> {
        let (b, t_len) = (self.b, self.t_len);
        // dL/dlog r: the PL's part, then the backward's, as `maze::dpf` sums them
        let mut gl = std::mem::take(&mut self.du);
        if !self.pl.is_empty() {
            for (g, &v) in gl.iter_mut().zip(&self.pl) {
                *g = v + *g;
            }
        }
        if self.scale != 1.0 {
            let k = F::c(self.scale);
            gl.iter_mut().for_each(|v| *v *= k);
        }
        let mut ge = vec![F::zero(); b * t_len * ENC];
        let (net, p) = (&self.net, &self.p);
        if self.ae_weight != 0.0 {
            let o = &self.obs;
            let count = self.b_all * t_len * IMG;
            self.ae = net.ae_loss(
                p,
                o.n,
                &o.e,
                &o.x,
                count,
                self.ae_weight,
                &mut self.dec,
                gp,
                &mut ge,
            );
        }
        let (st, hd, e) = (&mut self.st, &mut self.head, &self.obs.e);
        net.encode_states_cos_bwd(
            p,
            st,
            hd,
            e,
            self.n,
            &self.groups,
            &self.cos,
            &gl,
            &mut ge,
            gp,
        );
        net.encode_obs_bwd(p, &mut self.obs, &mut ge, gp);
        self.du = gl;
        Ok(())
    }

    fn model_losses(&self) -> Vec<f64> {
        // the NLL summed trajectory by trajectory, step by step, as `maze::dpf` does
        let nll = self
            .nll_val
            .iter()
            .fold(0.0, |a, &v| if v != 0.0 { a + v } else { a });
        vec![nll, self.ae]
    }

    fn features(&self, t: usize, x: &[F], f: &mut [F]) {
        // (x, y) and the cosine and sine the proposal computed for the state features
        let bn = self.b * self.n;
        let cs = &self.cs[(t - 1) * bn * 2..t * bn * 2];
        for ((xr, fr), c) in x.chunks(3).zip(f.chunks_mut(4)).zip(cs.chunks(2)) {
            fr[0] = xr[0];
            fr[1] = xr[1];
            fr[2] = c[0];
            fr[3] = c[1];
        }
    }
}
