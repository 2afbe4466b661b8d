//! The state of a custom model's pass on the GPU path (`gpu::maze_tape`, which runs it): the
//! model's stage and the device buffers and kernels of the pass's shape.
use super::context::Kernel;
use crate::model::device::MazeLayout;
use crate::model::CustomStage;
use std::sync::Arc;

/// The model's stage and device buffers of a custom pass.
pub(super) struct CustomPass {
    pub(super) stage: Box<dyn CustomStage<f32>>,
    pub(super) bufs: Arc<MazeBufs>,
    /// Parameters per run.
    pub(super) np: usize,
    /// The gradient of the last backward, once read ([R][P]).
    pub(super) grads: Option<Vec<f64>>,
}

/// The device buffers and kernels of a custom pass's shape (kept between passes of one shape).
pub(super) struct MazeBufs {
    pub(super) lay: MazeLayout,
    pub(super) r: usize,
    pub(super) br: usize,
    pub(super) n: usize,
    pub(super) t: usize,
    pub(super) taped: bool,
    /// Chunks per trajectory and particles per chunk of the weights' backward.
    pub(super) ncr: usize,
    pub(super) chunk: usize,
    /// R parameter blocks of `lay.nsp()` floats, `sp_stride` bytes apart.
    pub(super) sp: wgpu::Buffer,
    pub(super) sp_stride: u64,
    pub(super) oenc: wgpu::Buffer,
    pub(super) act: wgpu::Buffer,
    /// [T][B][N] scaled log r, dL/dlog r as the sweep leaves it, and the weights' dL/dlog r.
    pub(super) logr: wgpu::Buffer,
    pub(super) du_all: wgpu::Buffer,
    pub(super) glogr: wgpu::Buffer,
    pub(super) gacc: wgpu::Buffer,
    pub(super) goacc: wgpu::Buffer,
    pub(super) gpart: wgpu::Buffer,
    pub(super) grads: wgpu::Buffer,
    /// Bound as the forward's cosines and state encodings, which only the stage-by-stage
    /// tests write.
    pub(super) unused: [wgpu::Buffer; 2],
    pub(super) kprop: Arc<Kernel>,
    pub(super) kdu: Arc<Kernel>,
    /// Compiled on first use: a forward alone never needs it.
    pub(super) kbwd: std::sync::OnceLock<Arc<Kernel>>,
}
