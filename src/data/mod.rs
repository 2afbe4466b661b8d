//! Data: simulators, the exact Kalman filter, dataset files.
pub mod dataset;
pub mod kalman;
pub mod linear;

pub use dataset::{Dataset, DatasetError};
