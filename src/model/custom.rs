//! Models defined outside this layer (an application's, such as the maze DPF of `sdpf::maze`),
//! run by the filter driver through the CPU path's stages: the driver and the backend keep the
//! tape, resampling, normalisation and the estimate; the model supplies the initial particles,
//! the proposal with its log-weights and the estimate's features, as a stage per pass.
//!
//! The CPU path is generic over the scalar (f32 for runs, f64 for gradient checks), so a model
//! hands out one stage per scalar (`stage_f32`, `stage_f64`) rather than one generic method,
//! which a trait object cannot have.
//!
//! The run axis: R runs of one model shape filtered side by side (`filter::Runs`, each run's
//! own model holding its own data) go through one stage (`stage_runs_f32` / `_f64`) over
//! R x B trajectories, run-major, so that what the runs share (a device stage) is called once
//! per step for all of them. A stage sees the runs' RNGs (one per run) and per-run parameters,
//! PL weights, gradients and model losses; one run alone is R = 1.
use super::params::Layout;
use crate::real::Real;
use crate::rng::Rng;
use std::sync::Arc;

/// An application's model.
pub trait CustomModel: std::any::Any + Send + Sync + std::fmt::Debug {
    fn name(&self) -> String;
    /// State and observation widths: a problem's observations are [B][T][m].
    fn d(&self) -> usize;
    fn m(&self) -> usize;
    fn layout(&self) -> Layout;
    /// Width of the features whose weighted mean is the estimate (`d` when the estimate is the
    /// particles' own mean; the maze's is (x, y, cos, sin) of a pose).
    fn feat_dim(&self) -> usize;
    /// The driver's step t >= 1 draws its resampling noise at address t - `step_offset()`: a
    /// model that numbers its steps from its first observation, as its data does, says 1.
    fn step_offset(&self) -> usize {
        0
    }
    /// The supervised term of one labelled step: its share of the loss (already divided by
    /// `n_lab`, the labels in the whole batch) and `w` x its gradient with respect to the
    /// estimate's features, added into `dfeat`.
    fn sup_term(&self, feat: &[f64], state: &[f32], w: f64, n_lab: usize, dfeat: &mut [f64])
        -> f64;
    fn stage_f32(self: Arc<Self>) -> Box<dyn CustomStage<f32>>;
    fn stage_f64(self: Arc<Self>) -> Box<dyn CustomStage<f64>>;
    /// One stage for the runs whose models are `runs` (this model's kind, one per run, in run
    /// order), or an error for a model without a run axis.
    fn stage_runs_f32(&self, _runs: &[CustomRef]) -> Result<Box<dyn CustomStage<f32>>, String> {
        Err(format!("{} has no run axis", self.name()))
    }
    fn stage_runs_f64(&self, _runs: &[CustomRef]) -> Result<Box<dyn CustomStage<f64>>, String> {
        Err(format!("{} has no run axis", self.name()))
    }
}

/// The shape of one pass of a custom model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Pass {
    /// The pass's trajectories are b0 .. b0 + b of the problem (the driver runs a problem too
    /// large for one pass in groups of trajectories).
    pub b0: usize,
    /// Trajectories of the pass: `runs` x B_r, run-major.
    pub b: usize,
    pub runs: usize,
    pub t_len: usize,
    pub n: usize,
    /// Whether a backward pass follows; without one a stage may keep one step's work only.
    pub taped: bool,
    /// The GPU path runs the pass's proposal, weights and their backward on the device with
    /// the tape (`CustomStage::device_inputs`): the stage keeps only its host work.
    pub on_device: bool,
}

/// One pass of a custom model over B trajectories of T steps with N particles each (B = R x
/// B_r for R runs side by side, run-major; `rngs` holds each run's RNG, which numbers the run's
/// trajectories from 0 and the pass's offset).
pub trait CustomStage<F: Real>: Send {
    /// The pass's parameters [R][P] and observations [B][T][m] (trajectory-major).
    fn setup(&mut self, p: &[F], obs: &[f32], pass: Pass) -> Result<(), String>;
    /// x_0 of particle i of trajectory b.
    fn init(&self, rngs: &[Rng], b: usize, i: usize, x: &mut [F]);
    /// Step t >= 1: x_t [B][N][d] from the ancestors `anc` [B][N] into x_{t-1}, and log r [B][N].
    #[allow(clippy::too_many_arguments)]
    fn propose_weigh(
        &mut self,
        rngs: &[Rng],
        t: usize,
        x_prev: &[F],
        anc: &[u32],
        x: &mut [F],
        logr: &mut [F],
    ) -> Result<(), String>;
    /// The estimate's features of step t's particles `x` [B][N][d] into `f` [B][N][feat_dim]
    /// (a model may keep them from its proposal).
    fn features(&self, t: usize, x: &[F], f: &mut [F]);

    // The backward pass. Custom models are bootstrap filters: the particles do not depend on
    // the parameters, so the gradient flows through the log-weights alone.
    /// Step t's dL/dlog r [B][N] (`du`, which the model may add its own per-particle terms of
    /// step t to, given the step's particles `x` and log W `lw`); the parameters' part may
    /// wait for `finish`.
    fn propose_weigh_bwd(
        &mut self,
        t: usize,
        x: &[F],
        lw: &[F],
        du: &mut [F],
    ) -> Result<(), String>;
    /// Each run's pseudo-likelihood over the pass from the tape (per step 0..=T: particles,
    /// log W, ancestors), normalised by the model's own batch size, with `coefs[r]` x its
    /// dL/dlog r kept for `finish`; NaN for a run whose coefficient is 0 (not computed).
    fn loss_pl(
        &mut self,
        coefs: &[f64],
        block: usize,
        x: &[&[F]],
        lw: &[&[F]],
        anc: &[&[u32]],
    ) -> Result<Vec<f64>, String>;
    /// Adds the pass's parameter gradient [R][P] to `grad`.
    fn finish(&mut self, grad: &mut [F]) -> Result<(), String>;
    /// Each run's own loss terms of the last backward pass, unweighted (the maze's: its
    /// particle-mixture NLL and its auto-encoder loss); empty when none.
    fn model_losses(&self) -> Vec<Vec<f64>> {
        vec![]
    }

    // The GPU path (a pass set up with `Pass::on_device`): the device holds the tape and runs
    // the proposal, the weights and their backward from what `device_inputs` returns; the
    // stage keeps its host work (the observation encodings, per-particle backward terms, the
    // PL, the parameters' host part of the gradient).
    /// What the device needs for the pass just set up, or an error for a model without a
    /// device form.
    fn device_inputs(&mut self) -> Result<super::device::DeviceInputs, String> {
        Err("this model has no stages on the GPU path".into())
    }
    /// Whether step t's `propose_weigh_bwd` adds terms (the GPU path then reads the step's
    /// particles, log W and dL/dlog r back for it and writes dL/dlog r again).
    fn host_bwd_at(&self, _t: usize) -> bool {
        true
    }
    /// The device's log r (scaled, as the proposal weighs) of every step [T][B][N], before
    /// `loss_pl` on the GPU path.
    fn set_logr(&mut self, _logr: &[F]) -> Result<(), String> {
        Err("this model has no stages on the GPU path".into())
    }
    /// The backward's host part on the GPU path, from dL/dlog r of every step [T][B][N] as the
    /// device's sweep left it: adds the host's part of the gradient to `grad` [R][P] and
    /// returns dL/dlog r for the device's backward of the weights [T][B][N].
    fn finish_device(&mut self, _du: &[F], _grad: &mut [F]) -> Result<Vec<F>, String> {
        Err("this model has no stages on the GPU path".into())
    }
    /// The rest of the backward from the device's: each run's parameter-slice gradient and
    /// dL/d(observation encoding) [T][B][enc], added into `grad` [R][P].
    fn finish_device_end(
        &mut self,
        _slices: &[Vec<f32>],
        _go: &[f32],
        _grad: &mut [F],
    ) -> Result<(), String> {
        Err("this model has no stages on the GPU path".into())
    }
}

/// A custom model inside `Model`: shared, compared by identity, never serialised.
#[derive(Clone, Debug)]
pub struct CustomRef(pub Arc<dyn CustomModel>);

impl PartialEq for CustomRef {
    fn eq(&self, o: &Self) -> bool {
        Arc::ptr_eq(&self.0, &o.0)
    }
}

impl CustomRef {
    /// The model's stage for the scalar F (f32 or f64).
    pub fn stage<F: Real + 'static>(&self) -> Box<dyn CustomStage<F>> {
        use std::any::{Any, TypeId};
        let s: Box<dyn Any> = if TypeId::of::<F>() == TypeId::of::<f32>() {
            Box::new(self.0.clone().stage_f32())
        } else {
            Box::new(self.0.clone().stage_f64())
        };
        *s.downcast::<Box<dyn CustomStage<F>>>()
            .unwrap_or_else(|_| panic!("custom models run in f32 or f64"))
    }

    /// One stage in the scalar F for the runs whose models are `runs` (this one's kind).
    pub fn stage_runs<F: Real + 'static>(
        &self,
        runs: &[CustomRef],
    ) -> Result<Box<dyn CustomStage<F>>, String> {
        use std::any::{Any, TypeId};
        let s: Box<dyn Any> = if TypeId::of::<F>() == TypeId::of::<f32>() {
            Box::new(self.0.stage_runs_f32(runs)?)
        } else {
            Box::new(self.0.stage_runs_f64(runs)?)
        };
        Ok(*s
            .downcast::<Box<dyn CustomStage<F>>>()
            .unwrap_or_else(|_| panic!("custom models run in f32 or f64")))
    }

    /// The model as its own type, for a model's `stage_runs_*` to read the other runs' models.
    pub fn downcast<T: CustomModel>(&self) -> Option<Arc<T>> {
        let a: Arc<dyn std::any::Any + Send + Sync> = self.0.clone();
        a.downcast::<T>().ok()
    }
}
