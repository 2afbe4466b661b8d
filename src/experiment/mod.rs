//! Experiments: sweeps over methods, labelled ratios, lambdas and seeds, with resume.
pub mod linear;
pub mod maze;
pub mod store;
pub mod types;
