//! Experiments: sweeps over methods, labelled ratios, lambdas and seeds, with resume.
pub mod linear;
pub mod maze;
pub mod model_file;
pub mod store;
pub mod sweep;
pub mod types;
