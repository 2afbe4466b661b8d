//! Models defined outside this layer (an application's, such as the maze DPF of `sdpf::maze`),
//! run by the filter driver through the CPU path's stages: the driver and the backend keep the
//! tape, resampling, normalisation and the estimate; the model supplies the initial particles,
//! the proposal with its log-weights and the estimate's features, as a stage per pass.
//!
//! The CPU path is generic over the scalar (f32 for runs, f64 for gradient checks), so a model
//! hands out one stage per scalar (`stage_f32`, `stage_f64`) rather than one generic method,
//! which a trait object cannot have.
use super::params::Layout;
use crate::real::Real;
use crate::rng::Rng;
use std::sync::Arc;

/// An application's model.
pub trait CustomModel: Send + Sync + std::fmt::Debug {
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
    fn stage_f32(&self) -> Box<dyn CustomStage<f32>>;
    fn stage_f64(&self) -> Box<dyn CustomStage<f64>>;
}

/// One pass of a custom model over B trajectories of T steps with N particles each.
pub trait CustomStage<F: Real>: Send {
    /// The pass's parameters and observations [B][T][m] (trajectory-major).
    fn setup(&mut self, p: &[F], obs: &[F], b: usize, t_len: usize, n: usize)
        -> Result<(), String>;
    /// x_0 of particle i of trajectory b (the RNG numbers trajectories from the pass's
    /// offset).
    fn init(&self, rng: &Rng, b: usize, i: usize, x: &mut [F]);
    /// Step t >= 1: x_t [B][N][d] from the ancestors `anc` [B][N] into x_{t-1}, and log r [B][N].
    #[allow(clippy::too_many_arguments)]
    fn propose_weigh(
        &mut self,
        rng: &Rng,
        t: usize,
        x_prev: &[F],
        anc: &[u32],
        x: &mut [F],
        logr: &mut [F],
    ) -> Result<(), String>;
    /// The estimate's features of the particles `x` [rows][d] into `f` [rows][feat_dim].
    fn features(&self, x: &[F], f: &mut [F]);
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
            Box::new(self.0.stage_f32())
        } else {
            Box::new(self.0.stage_f64())
        };
        *s.downcast::<Box<dyn CustomStage<F>>>()
            .unwrap_or_else(|_| panic!("custom models run in f32 or f64"))
    }
}
