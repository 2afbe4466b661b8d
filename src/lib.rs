//! sdpf: semi-supervised differentiable particle filters.
pub mod cpu;
pub mod data;
pub mod filter;
pub mod gpu;
pub mod model;
pub mod real;
pub mod rng;
pub mod train;
