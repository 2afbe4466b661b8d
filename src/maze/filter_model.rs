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
use super::dpf::propose_particle;
use super::geometry::{wrap_angle, Maze};
use super::model::{CosHead, MazeNet, MazeNorm, ObsCache, StateCache, FEAT, IMG};
use crate::model::{CustomModel, CustomStage, Layout};
use crate::real::Real;
use crate::rng::{Rng, STREAM_PRIOR};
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
    fn stage_f32(&self) -> Box<dyn CustomStage<f32>> {
        Box::new(Stage::<f32>::new(self))
    }
    fn stage_f64(&self) -> Box<dyn CustomStage<f64>> {
        Box::new(Stage::<f64>::new(self))
    }
}

/// One pass: the encodings of every observation, the fused head prepared for them, and the
/// state encoder's activations of every step's particles.
struct Stage<F> {
    net: MazeNet,
    norm: MazeNorm,
    maze: Maze,
    clearance: f32,
    scale: f64,
    p: Vec<F>,
    obs: ObsCache<F>,
    st: StateCache<F>,
    head: CosHead<F>,
    /// Observation index per group of N rows, rows (step, trajectory, particle).
    groups: Vec<usize>,
    /// Odometry per (trajectory, step).
    act: Vec<[f32; 3]>,
    /// Cosines of every row.
    cos: Vec<F>,
    b: usize,
    t_len: usize,
    n: usize,
}

impl<F: Real> Stage<F> {
    fn new(m: &MazeFilter) -> Self {
        Stage {
            net: m.net.clone(),
            norm: m.norm.clone(),
            maze: m.maze.clone(),
            clearance: m.clearance,
            scale: m.loglik_scale,
            p: vec![],
            obs: ObsCache::default(),
            st: StateCache::default(),
            head: CosHead::default(),
            groups: vec![],
            act: vec![],
            cos: vec![],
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
        for (k, y) in obs.chunks(OBS_LEN).enumerate() {
            // the pixel values are integers, so this is `MazeNorm::image` of the u8 image
            let img: Vec<u8> = y[..IMG].iter().map(|v| v.to64() as u8).collect();
            self.norm.image(&img, &mut o.x[k * IMG..(k + 1) * IMG]);
            let a = &y[IMG..];
            self.act
                .push([a[0].to64() as f32, a[1].to64() as f32, a[2].to64() as f32]);
        }
        o.mask.clear();
        self.net.encode_obs(p, o);
        self.st.reserve_fused(t_len * b * n);
        self.net.cos_prepare(p, &o.e, b * t_len, &mut self.head);
        self.groups.clear();
        self.groups
            .extend((0..t_len).flat_map(|t| (0..b).map(move |bi| bi * t_len + t)));
        self.cos.clear();
        self.cos.resize(t_len * b * n, F::zero());
        Ok(())
    }

    fn init(&self, rng: &Rng, b: usize, i: usize, x: &mut [F]) {
        let m = &self.maze;
        let mut x0 = [m.width / 2.0, m.height / 2.0, 0.0];
        // rejection on addressable draws, so a particle's start does not depend on the others
        for attempt in 0..10_000u32 {
            let u = rng.uniform4(STREAM_PRIOR, attempt, 0, b as u32, i as u32);
            let q = [u[0] * m.width, u[1] * m.height];
            if m.is_free(q, self.clearance) {
                x0 = [
                    q[0],
                    q[1],
                    wrap_angle((u[2] * 2.0 - 1.0) * std::f32::consts::PI),
                ];
                break;
            }
        }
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
            let f = &mut self.st.f[(r0 + r) * FEAT..(r0 + r + 1) * FEAT];
            self.norm.features_with(xr, xr[2].cos(), xr[2].sin(), f);
        }
        let groups = &self.groups[s * b..(s + 1) * b];
        let cos = &mut self.cos[r0..r0 + bn];
        let (net, p) = (&self.net, &self.p);
        net.encode_states_cos(p, &mut self.st, &self.head, r0, n, groups, logr, cos);
        if self.scale != 1.0 {
            let k = F::c(self.scale);
            logr.iter_mut().for_each(|v| *v *= k);
        }
        Ok(())
    }

    fn features(&self, x: &[F], f: &mut [F]) {
        for (xr, fr) in x.chunks(3).zip(f.chunks_mut(4)) {
            fr[0] = xr[0];
            fr[1] = xr[1];
            fr[2] = xr[2].cos();
            fr[3] = xr[2].sin();
        }
    }
}
