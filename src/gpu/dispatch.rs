//! What a dispatch is recorded with: the per-dispatch parameters (`Params`, a slot each in a
//! ring of uniform slots), the workgroup count over items (`groups`) and the per-stage
//! timestamp profiler (`Profiler`). The recording itself is `record` (`GpuBackend::dispatch`).
use super::context::GpuContext;
use std::collections::HashMap;

/// Per-dispatch parameters; mirrors `struct Params` in shaders/lib/common.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub(super) struct Params {
    pub(super) b: u32,
    pub(super) n: u32,
    pub(super) d: u32,
    pub(super) m: u32,
    pub(super) t: u32,
    pub(super) t_len: u32,
    pub(super) key0: u32,
    pub(super) key1: u32,
    pub(super) nchunks: u32,
    pub(super) chunk: u32,
    pub(super) np: u32,
    pub(super) always: u32,
    pub(super) s0: u32,
    pub(super) te: u32,
    pub(super) lin: u32,
    pub(super) want: u32,
    pub(super) kappa_n: f32,
    pub(super) alpha: f32,
    pub(super) log_inv_n: f32,
    pub(super) coef: f32,
    pub(super) prior_kind: u32,
    pub(super) count: u32,
    /// Trajectories per run (the run axis; = b for one run).
    pub(super) br: u32,
    /// Backward chunks per run.
    pub(super) ncr: u32,
    /// Index of this pass's first trajectory in the whole problem (trajectory groups).
    pub(super) traj0: u32,
    /// 2: the iteration count of loop_budget_spent (lib/common.wgsl).
    pub(super) probe: u32,
    /// The run a per-run dispatch covers (the maze stage: one dispatch per run, its parameter
    /// block bound as a uniform).
    pub(super) run0: u32,
    /// A custom model's `step_offset`: step t draws its resampling noise at t - step_off.
    pub(super) step_off: u32,
}

/// Uniform slots are 256 bytes apart (the largest offset alignment wgpu allows an adapter).
pub(super) const SLOT: usize = 256;
pub(super) const SLOTS: usize = 2048;

/// Threads per workgroup of the kernels dispatched over items (`@workgroup_size(64)`).
const WG: usize = 64;

/// Timestamp queries of the passes recorded since the last submission and the accumulated
/// device seconds and pass count per stage (`GpuOptions::profile`).
pub(super) struct Profiler {
    pub(super) qs: wgpu::QuerySet,
    pub(super) resolve: wgpu::Buffer,
    pub(super) cap: u32,
    pub(super) pending: Vec<&'static str>,
    pub(super) totals: HashMap<&'static str, (f64, usize)>,
    pub(super) period_ns: f64,
}

impl Profiler {
    /// Timestamp queries for up to 2048 passes between submissions.
    pub(super) fn new(ctx: &GpuContext) -> Profiler {
        let cap = 2048u32;
        Profiler {
            qs: ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("stage timestamps"),
                ty: wgpu::QueryType::Timestamp,
                count: 2 * cap,
            }),
            resolve: ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("timestamps"),
                size: 16 * cap as u64,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            }),
            cap,
            pending: vec![],
            totals: HashMap::new(),
            period_ns: ctx.queue.get_timestamp_period() as f64,
        }
    }
}

/// Workgroups of WG threads that cover `n` items.
pub(super) fn groups(n: usize) -> u32 {
    n.div_ceil(WG) as u32
}
