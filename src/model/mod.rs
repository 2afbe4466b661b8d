//! Models: parameter layout, Gaussian, RealNVP, the NF-DPF, the bootstrap DPF, the known
//! linear-Gaussian model.
pub mod custom;
pub mod device;
pub mod gaussian;
pub mod known_linear;
pub mod mlp;
pub mod nf_dpf;
pub mod params;
pub mod realnvp;

use crate::real::Real;
pub use custom::{CustomModel, CustomRef, CustomStage, Pass};
pub use known_linear::{KnownLinear, Proposal};
pub use nf_dpf::{NfDpf, NfDpfSpec, NfScratch};
pub use params::Layout;
use serde::{Deserialize, Serialize};

/// Every model the filter runs, behind one per-particle interface.
// built once per run, so the variants' size difference does not matter
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub enum Model {
    /// NF-DPF, or the learnable bootstrap DPF when `spec.bootstrap`.
    Nf(NfDpf),
    Known(KnownLinear),
    /// An application's model (`custom`), on the CPU path; not saved in model files.
    #[serde(skip)]
    Custom(CustomRef),
}

pub type Scratch<F> = NfScratch<F>;

impl Model {
    pub fn d(&self) -> usize {
        match self {
            Model::Nf(m) => m.spec.d,
            Model::Known(k) => k.d,
            Model::Custom(c) => c.0.d(),
        }
    }
    /// Width of the estimate: d, or a custom model's features.
    pub fn est_dim(&self) -> usize {
        match self {
            Model::Custom(c) => c.0.feat_dim(),
            _ => self.d(),
        }
    }
    pub fn m(&self) -> usize {
        match self {
            Model::Nf(m) => m.spec.m,
            Model::Known(k) => k.m,
            Model::Custom(c) => c.0.m(),
        }
    }
    pub fn n_params(&self) -> usize {
        match self {
            Model::Nf(m) => m.layout.len,
            Model::Known(_) => 0,
            Model::Custom(c) => c.0.layout().len,
        }
    }
    pub fn layout(&self) -> Layout {
        match self {
            Model::Nf(m) => m.layout.clone(),
            Model::Known(_) => Layout::default(),
            Model::Custom(c) => c.0.layout(),
        }
    }
    pub fn name(&self) -> String {
        match self {
            Model::Nf(m) if m.spec.bootstrap => "bootstrap-dpf".into(),
            Model::Nf(_) => "nf-dpf".into(),
            Model::Known(k) => format!("known-linear/{:?}", k.proposal).to_lowercase(),
            Model::Custom(c) => c.0.name(),
        }
    }

    #[inline]
    pub fn propose_weigh<F: Real>(
        &self,
        p: &[F],
        parent: &[F],
        y: &[F],
        eps: &[F],
        x: &mut [F],
        s: &mut Scratch<F>,
    ) -> F {
        match self {
            Model::Nf(m) => m.propose_weigh(p, parent, y, eps, x, s),
            Model::Known(k) => k.propose_weigh(parent, y, eps, x),
            Model::Custom(_) => unreachable!("custom models run through their stage"),
        }
    }

    /// Backward of `propose_weigh`; `x` is its output x_t (kept on the tape).
    #[allow(clippy::too_many_arguments)]
    #[inline]
    pub fn propose_weigh_bwd<F: Real>(
        &self,
        p: &[F],
        parent: &[F],
        y: &[F],
        eps: &[F],
        x: &[F],
        gx: &[F],
        glogr: F,
        s: &mut Scratch<F>,
        gparent: &mut [F],
        gp: &mut [F],
    ) {
        match self {
            Model::Nf(m) => m.propose_weigh_bwd(p, parent, y, eps, gx, glogr, s, gparent, gp),
            Model::Known(k) => k.propose_weigh_bwd(parent, y, x, gx, glogr, gparent),
            Model::Custom(_) => unreachable!("custom models run through their stage"),
        }
    }

    pub fn log_dyn<F: Real>(&self, p: &[F], parent: &[F], x: &[F], s: &mut Scratch<F>) -> F {
        match self {
            Model::Nf(m) => m.log_dyn(p, parent, x, s),
            Model::Known(k) => k.log_dyn(parent, x),
            Model::Custom(_) => unreachable!("custom models run through their stage"),
        }
    }

    pub fn log_dyn_bwd<F: Real>(
        &self,
        p: &[F],
        parent: &[F],
        x: &[F],
        g: F,
        s: &mut Scratch<F>,
        gp: &mut [F],
    ) {
        if let Model::Nf(m) = self {
            m.log_dyn_bwd(p, parent, x, g, s, gp)
        }
    }

    pub fn log_obs<F: Real>(&self, p: &[F], x: &[F], y: &[F], s: &mut Scratch<F>) -> F {
        match self {
            Model::Nf(m) => m.log_obs(p, x, y, s),
            Model::Known(k) => k.log_obs(x, y),
            Model::Custom(_) => unreachable!("custom models run through their stage"),
        }
    }

    pub fn log_obs_bwd<F: Real>(
        &self,
        p: &[F],
        x: &[F],
        y: &[F],
        g: F,
        s: &mut Scratch<F>,
        gp: &mut [F],
    ) {
        if let Model::Nf(m) = self {
            m.log_obs_bwd(p, x, y, g, s, gp)
        }
    }
}
