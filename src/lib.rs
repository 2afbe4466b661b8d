//! sdpf: semi-supervised differentiable particle filters.
pub mod maze;
pub mod rng;
