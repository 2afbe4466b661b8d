//! The CPU path's tests, in one binary: the blocked NF-DPF, checkpointing, finite-difference
//! gradients, the Kalman oracle, the RNG's known answers, training, dataset formats.
#[path = "../common/mod.rs"]
mod common;

mod blocked;
mod checkpoint;
mod formats;
mod gradients;
mod oracle;
mod rng;
mod training;
