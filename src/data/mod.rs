//! Data: simulators, the exact Kalman filter, dataset files.
pub mod dataset;
pub mod estimates;
pub mod formats;
pub mod kalman;
pub mod linear;
pub mod npy;

pub use dataset::{Dataset, DatasetError};
