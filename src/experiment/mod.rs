//! Experiments: sweeps over methods, labelled ratios, lambdas and seeds on one engine
//! (`sweep`: the store of finished runs, resume, shards, report only, progress, lambda
//! selection), Experiment 1 (`linear`) and Experiment 2 (`maze`) as its experiments, the run
//! keys and records (`types`), and the model files of both kinds of model (`model_file`).
pub mod linear;
pub mod maze;
pub mod model_file;
pub mod store;
pub mod sweep;
pub mod types;
