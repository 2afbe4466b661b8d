//! sdpf: semi-supervised differentiable particle filters.
pub mod rng;
