//! Experiments: sweeps over methods, labelled ratios, lambdas and seeds, with resume.
pub mod linear;
pub mod types;
