//! sdpf: semi-supervised differentiable particle filters.
pub mod backend;
pub mod cpu;
pub mod data;
pub mod filter;
pub mod maze;
pub mod model;
pub mod real;
pub mod rng;
pub mod train;
