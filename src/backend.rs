//! Backend selection for the commands: `--backend auto|gpu|cpu`.
use crate::cpu::CpuBackend;
use crate::filter::Backend;

#[derive(
    Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
pub enum BackendChoice {
    /// The GPU path when an adapter exists, else the CPU path (with a message).
    Auto,
    Gpu,
    Cpu,
}

/// Options shared by every command that filters or trains.
#[derive(Clone, Debug, clap::Args)]
pub struct BackendArgs {
    /// Which path runs the filter.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: BackendChoice,
    /// Pick the adapter whose name contains this text (GPU path).
    #[arg(long)]
    pub adapter: Option<String>,
    /// Gradient checkpointing: keep every K-th step of the tape and recompute the rest in the
    /// backward pass (0: keep all).
    #[arg(long, default_value_t = 0)]
    pub checkpoint_every: usize,
    /// Keep the filter's memory under this many GB: the CPU path chooses checkpoint intervals,
    /// the GPU path runs the trajectories in groups that fit.
    #[arg(long)]
    pub tape_memory_gb: Option<f64>,
    /// Per-stage device timing on the GPU path (timestamp queries); set by `sdpf bench`.
    #[arg(skip)]
    pub profile: bool,
}

impl Default for BackendArgs {
    fn default() -> Self {
        BackendArgs {
            backend: BackendChoice::Auto,
            adapter: None,
            checkpoint_every: 0,
            tape_memory_gb: None,
            profile: false,
        }
    }
}

/// Build the backend; `quiet` suppresses the one-line message naming it.
fn make_cpu(args: &BackendArgs) -> Box<dyn Backend> {
    let mut bk = CpuBackend::<f32>::new().with_checkpoint_every(args.checkpoint_every);
    if let Some(gb) = args.tape_memory_gb {
        bk = bk.with_memory_budget((gb * 1e9) as usize);
    }
    Box::new(bk)
}

pub fn make(args: &BackendArgs, quiet: bool) -> Result<Box<dyn Backend>, String> {
    match args.backend {
        BackendChoice::Cpu => Ok(make_cpu(args)),
        BackendChoice::Gpu => make_gpu(args, quiet),
        BackendChoice::Auto => {
            if args.checkpoint_every > 1 {
                if !quiet {
                    eprintln!("note: gradient checkpointing is implemented on the CPU path only; using it");
                }
                return Ok(make_cpu(args));
            }
            match gpu_context(args) {
                // measured (BENCHMARKS.md): on a software adapter (lavapipe, llvmpipe) the CPU
                // path is faster, so `auto` takes the GPU path only on real hardware
                Ok(ctx) if ctx.info.device_type == wgpu::DeviceType::Cpu => {
                    if !quiet {
                        eprintln!("note: the only adapter is a software one ({}); the CPU path is faster there, using it (--backend gpu forces the adapter)", ctx.summary());
                    }
                    Ok(make_cpu(args))
                }
                Ok(_) => make_gpu(args, quiet),
                Err(e) => {
                    if !quiet {
                        eprintln!("note: no GPU path ({e}); using the CPU path");
                    }
                    Ok(make_cpu(args))
                }
            }
        }
    }
}

/// Whether the GPU path's adapter is a software one (lavapipe, llvmpipe): there the kernels run
/// on the CPU and batching runs side by side does not pay (EXPERIMENTS.md).
pub fn software_adapter(args: &BackendArgs) -> bool {
    gpu_context(args).is_ok_and(|c| c.info.device_type == wgpu::DeviceType::Cpu)
}

fn gpu_options(args: &BackendArgs) -> crate::gpu::GpuOptions {
    crate::gpu::GpuOptions {
        adapter: args.adapter.clone(),
        profile: args.profile,
        memory_budget: args.tape_memory_gb.map(|gb| (gb * 1e9) as usize),
        ..Default::default()
    }
}

fn gpu_context(
    args: &BackendArgs,
) -> Result<std::sync::Arc<crate::gpu::context::GpuContext>, String> {
    crate::gpu::context::GpuContext::get(&gpu_options(args)).map_err(|e| e.to_string())
}

fn make_gpu(args: &BackendArgs, quiet: bool) -> Result<Box<dyn Backend>, String> {
    if args.checkpoint_every > 1 {
        return Err(
            "gradient checkpointing (--checkpoint-every) is implemented on the CPU path only: use --backend cpu, or --tape-memory-gb to bound the GPU path's memory by running trajectories in groups".into(),
        );
    }
    let bk = crate::gpu::GpuBackend::new(&gpu_options(args)).map_err(|e| e.to_string())?;
    if !quiet {
        eprintln!("GPU path on {}", bk.context().summary());
    }
    Ok(Box::new(bk))
}
