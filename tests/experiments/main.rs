//! The experiments' tests on the CPU path, in one binary: the linear sweep (store, resume,
//! shards), the maze environment and its DPF, the reports and plots. `sdpf experiment maze` end
//! to end is in tests/gpu/ (it runs both paths).
mod experiment;
mod maze;
mod report;
