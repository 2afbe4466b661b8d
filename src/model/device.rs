//! A custom model's per-particle stage on a device (the GPU path's `gpu::maze::MazeGpu`), as
//! the model's CPU stage calls it: the bootstrap proposal with the odometry motion model, the
//! state features, a dense state encoder and the cosine log-likelihood against each step's
//! observation encodings, and their backward from dL/dlog r.
//!
//! The stage knows the model only as plain data: a `MazeLayout` (the state encoder's layer
//! widths and the encodings' width), the state encoder's parameter slice and a `PosNorm`; it
//! returns that slice's gradient. The model gets a stage from the driver
//! (`backend::device_stage`), so it names no kernel; runs side by side (a run-axis pass of the
//! CPU backend, `filter::loss_and_grad_runs`) call it once per step for all of them.
use std::sync::{Arc, Mutex};

/// Layers of the state encoder the kernels are written for.
pub const LAYERS: usize = 4;

/// The state encoder as the kernels address it: dense layers widths[0] -> widths[1] -> ... ->
/// widths[LAYERS], ReLU after the hidden ones, their parameters one slice of floats, layer by
/// layer each weight matrix ([out][in], row-major) then its bias; the encodings it compares
/// with are `enc` wide.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MazeLayout {
    pub widths: [usize; LAYERS + 1],
    pub enc: usize,
}

impl MazeLayout {
    /// An error unless the kernels can run it: the input is the four features (one vec4), the
    /// output is `enc` wide (the cosine's other side), and every width is a positive multiple
    /// of 4, so each weight row and bias starts at a vec4.
    pub fn check(&self) -> Result<(), String> {
        let bad = |why: String| Err(format!("maze stage layout {self:?}: {why}"));
        if self.widths[0] != 4 {
            return bad("the input must be the 4 state features".into());
        }
        if self.widths[LAYERS] != self.enc {
            return bad(format!(
                "the output must be as wide as the observation encodings ({})",
                self.enc
            ));
        }
        if let Some(w) = self.widths.iter().find(|&&w| w == 0 || w % 4 != 0) {
            return bad(format!("width {w} is not a positive multiple of 4"));
        }
        Ok(())
    }

    /// Offsets in floats of each layer's (weights, bias) in the slice.
    pub fn offsets(&self) -> [(usize, usize); LAYERS] {
        let mut at = 0;
        std::array::from_fn(|k| {
            let (i, o) = (self.widths[k], self.widths[k + 1]);
            let w = at;
            at += o * i + o;
            (w, w + o * i)
        })
    }

    /// Floats of the slice (one gradient slice).
    pub fn nse(&self) -> usize {
        let (_, b) = self.offsets()[LAYERS - 1];
        b + self.widths[LAYERS]
    }

    /// Floats of one run's parameter block: the slice, then the normalisation's vec4.
    pub fn nsp(&self) -> usize {
        self.nse() + 4
    }
}

/// The feature normalisation of one run: positions become (x - mean) / scale.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PosNorm {
    pub mean: [f32; 2],
    pub scale: f32,
}

/// What a custom model's pass hands the GPU path (`CustomStage::device_inputs`) to run its
/// proposal and weights on the device with the tape: the state encoder's layout, each run's
/// parameter slice, normalisation and log-likelihood scale, and every step's odometry and
/// observation encodings, step-major (trajectory rows [R x B], run-major).
#[derive(Clone, Debug)]
pub struct DeviceInputs {
    pub layout: MazeLayout,
    pub slices: Vec<Vec<f32>>,
    pub norms: Vec<PosNorm>,
    pub loglik_scale: Vec<f32>,
    /// [T][R x B][3].
    pub act: Vec<f32>,
    /// [T][R x B][enc].
    pub oenc: Vec<f32>,
}

/// Inputs of one step of the stage, runs one after the other (R = 1 for a one-run stage):
/// trajectory rows are [R x B], run-major.
pub struct MazeStep<'a> {
    /// x_{t-1} [R x B][N][3] (t >= 1), or x_0 itself (t = 0).
    pub x_prev: &'a [f32],
    /// Ancestors [R x B][N] (t >= 1; ignored at t = 0), indices within the trajectory.
    pub anc: &'a [u32],
    /// The step's odometry [R x B][3].
    pub act: &'a [f32],
    /// The step's observation encodings [R x B][enc].
    pub oenc: &'a [f32],
}

/// The stage of R runs side by side (R = 1 alone) as their filter pass calls it: the block
/// begins, each step's forward, then the backward step by step and each run's accumulated
/// gradient. Rows are [R x B], run-major; each run's numbers are those it gets alone.
pub trait DeviceStage: Send {
    /// Shape R x B x N (R = `ses.len()`), the state encoder's layout, and each run's parameter
    /// slice and normalisation, for the block that starts.
    fn begin(
        &mut self,
        lay: &MazeLayout,
        ses: &[&[f32]],
        norms: &[PosNorm],
        b: usize,
        n: usize,
    ) -> Result<(), String>;
    /// Step t's proposal (t >= 1: the motion model from the ancestors, with the noise of run
    /// r's filter seed `seeds[r]` at trajectory `traj0 + b`) and weights: x_t [R x B][N][3],
    /// log r [R x B][N].
    fn forward(
        &mut self,
        t: usize,
        seeds: &[u64],
        traj0: usize,
        step: &MazeStep,
    ) -> Result<(Vec<f32>, Vec<f32>), String>;
    /// Clears the parameter gradients.
    fn begin_backward(&mut self) -> Result<(), String>;
    /// One step's backward from x_t, its observation encodings and dL/dlog r: dL/do
    /// [R x B][enc].
    fn backward_step(&mut self, x: &[f32], oenc: &[f32], glogr: &[f32])
        -> Result<Vec<f32>, String>;
    /// Each run's state encoder slice gradient since `begin_backward`.
    fn grads(&mut self) -> Result<Vec<Vec<f32>>, String>;
}

/// A stage shared by the passes that use it in turn (a model's stage per pass holds a handle).
pub type SharedStage = Arc<Mutex<Box<dyn DeviceStage>>>;

/// `s` as a shared stage.
pub fn shared(s: Box<dyn DeviceStage>) -> SharedStage {
    Arc::new(Mutex::new(s))
}
