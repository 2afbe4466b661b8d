//! The GPU path: WGSL compute kernels through wgpu (Vulkan first, then GL), one kernel per stage
//! in `shaders/`, shared WGSL in `shaders/lib/` pulled in by a tiny `#include` preprocessor.
//!
//! `GpuBackend::new(&GpuOptions::default())` gives a [`crate::filter::Backend`]; [`info`] and
//! [`adapter_summary`] describe the adapters for `sdpf info` and messages.
//!
//! The driver, by concern: `backend` (GpuBackend, its setup and the `Backend` impl), `header`
//! (the generated WGSL header and the gradient layout), `plan` (workgroups, loop limits,
//! backward chunks, device memory), `tape` (the tape's buffers), `alloc` (allocating them),
//! `dispatch` (a dispatch's parameters and the profiler), `record` (recording and submitting
//! dispatches), `context` (adapter, device, kernel compilation), `nfgen` (the
//! NF-DPF's generated flows), `preprocess` and `shaders` (the WGSL sources), `tuning` (the
//! environment's variables). `maze_tape` runs a custom model's pass (the maze DPF) on the
//! tape with its own kernels beside the generic stages; `maze` holds those kernels' layout
//! header and `maze::MazeGpu`, the maze kernels one step at a time for their stage-by-stage
//! tests and `sdpf bench`'s maze stage rows.
mod alloc;
pub mod backend;
pub mod context;
mod custom;
mod dispatch;
pub mod header;
pub mod maze;
mod maze_tape;
pub mod nfgen;
pub mod plan;
pub mod preprocess;
mod record;
pub mod shaders;
pub mod tape;
pub mod tuning;

pub use backend::{trajectory_loop_bound, Field, GpuBackend, SOFTWARE_LOOP_LIMIT};
pub use context::{adapter_summary, adapter_summary_for, info, FirstDispatch, GpuContext};
pub use tuning::GpuTuning;

/// Errors of the GPU path; each says which stage or step and why.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    #[error("no GPU adapter: {0}")]
    NoAdapter(String),
    #[error("requesting a device from {adapter} failed: {msg}")]
    Device { adapter: String, msg: String },
    #[error("stage {stage} cannot run on {adapter}: {msg}")]
    Stage {
        stage: String,
        adapter: String,
        msg: String,
    },
    #[error("reading back {what} failed: {msg}")]
    Readback { what: String, msg: String },
    #[error("{0}")]
    Usage(String),
}

impl From<GpuError> for crate::filter::FilterError {
    fn from(e: GpuError) -> Self {
        crate::filter::FilterError::Backend(e.to_string())
    }
}

/// How to pick the adapter and what to do with it.
#[derive(Clone, Debug, Default, PartialEq, Eq, Hash)]
pub struct GpuOptions {
    /// "vulkan", "gl", "metal", "dx12" (a comma list is fine); `None` reads `WGPU_BACKEND`, and
    /// without it tries Vulkan first, then GL.
    pub backend: Option<String>,
    /// Pick the first adapter whose name contains this (case-insensitive).
    pub adapter: Option<String>,
    /// Record per-stage timestamp queries (where the adapter supports them).
    pub profile: bool,
    /// Fill every tape buffer with garbage (NaN / 0xDEADBEEF) when it is allocated, so tests
    /// catch kernels that rely on zeroed memory.
    pub fill_garbage: bool,
    /// Run the trajectories in groups small enough that a pass's device memory stays within
    /// this many bytes (the driver splits the problem; the results do not change).
    pub memory_budget: Option<usize>,
    /// Threads per workgroup of the per-trajectory stages (a power of two up to 256); `None`
    /// reads `SDPF_GPU_RWG`, else 256 on hardware GPUs and 8 on software adapters.
    pub trajectory_workgroup: Option<u32>,
    /// Hardware-GPU kernel shapes on any adapter (4 particles per propose_weigh thread, 16
    /// children per resample_bwd block), so tests on lavapipe cover what a GPU runs.
    pub hardware_shapes: bool,
    /// Most particles per backward chunk of a model with parameters (`None`: 16,
    /// plan::SOFTWARE_CHUNK_LEN on a software adapter and MAX_CHUNK_LEN on a hardware GPU).
    pub max_chunk_len: Option<usize>,
    /// Target count of backward chunks per run (`None`: `SDPF_GPU_MAX_CHUNKS`, else 1024);
    /// with `max_chunk_len`, tests force long chunks.
    pub max_chunks: Option<usize>,
    /// Sum the NF-DPF backward's parameter-gradient updates over subgroups before they reach
    /// the gradient slices (lib/gacc_sg.wgsl). `None`: on hardware GPUs with subgroups, off on
    /// software adapters, where the per-thread slices measured faster; `Some(true)` on an
    /// adapter without subgroups is a setup error.
    pub subgroup_grads: Option<bool>,
    /// Keep propose_weigh_bwd and resample_bwd separate for a model without parameters too.
    /// By default such a model runs them as one kernel (propose_resample_bwd.wgsl), which
    /// leaves dL/du and dL/dparent (Field::Du, Field::Gpar) unwritten; the stage tests set this
    /// to read them.
    pub separate_backward: bool,
    /// The environment's overrides (`GpuTuning::env` by default).
    pub tuning: GpuTuning,
}
