//! sdpf: semi-supervised differentiable particle filters.
// Numeric kernels index several arrays in lock-step and take many slices; these lints fight that.
#![allow(clippy::needless_range_loop, clippy::too_many_arguments)]
pub mod backend;
pub mod bench;
pub mod cpu;
pub mod data;
pub mod experiment;
pub mod filter;
pub mod fpmode;
pub mod gpu;
pub mod maze;
pub mod model;
pub mod nn;
pub mod real;
pub mod report;
pub mod rng;
pub mod train;
