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
    Box::new(cpu_backend(args))
}

fn cpu_backend(args: &BackendArgs) -> CpuBackend<f32> {
    let mut bk = CpuBackend::<f32>::new().with_checkpoint_every(args.checkpoint_every);
    if let Some(gb) = args.tape_memory_gb {
        bk = bk.with_memory_budget((gb * 1e9) as usize);
    }
    bk
}

/// The CPU path for one of several runs at once, each on its own thread: its stages run on the
/// calling thread and the pool it is in (`CpuBackend::inline_stages`; the caller runs it inside
/// a `fpmode::flushing_pool`).
pub fn make_cpu_inline(args: &BackendArgs) -> Box<dyn Backend> {
    Box::new(cpu_backend(args).inline_stages())
}

/// What a command will run, for `--backend auto` on a software adapter.
#[derive(Clone, Copy, Debug)]
pub struct Workload {
    /// A model with learnt parameters (NF-DPF, bootstrap DPF); false for the known model.
    pub learnt: bool,
    /// Particles per trajectory.
    pub particles: usize,
    /// Trajectories filtered together.
    pub trajectories: usize,
}

/// Particles x trajectories from which `auto` takes lavapipe for the known model, given at least
/// SOFTWARE_GPU_MIN_TRAJECTORIES trajectories (the CPU path otherwise). Measured with Mesa
/// 25.0.7 on 2 cores (BENCHMARKS.md, "Choosing the path on a software adapter").
pub const SOFTWARE_GPU_MIN_PARTICLES: usize = 3_200;
/// One trajectory runs lavapipe's per-trajectory stages in one workgroup: 0.06-0.3x the CPU
/// path at N = 1e2 and 1e4 (1.2x at N = 1e3).
pub const SOFTWARE_GPU_MIN_TRAJECTORIES: usize = 2;

/// Whether `auto` takes a software adapter (lavapipe, llvmpipe) for this workload: measured on
/// Mesa 25 (BENCHMARKS.md), lavapipe runs the known model 1.5-3x faster than the CPU path from
/// 3,200 particles in a pass over several trajectories, and the NF-DPF's forward+backward at
/// about half its speed, so a model with learnt parameters takes the CPU path there.
pub fn software_takes_gpu(w: &Workload) -> bool {
    !w.learnt
        && w.trajectories >= SOFTWARE_GPU_MIN_TRAJECTORIES
        && w.particles * w.trajectories >= SOFTWARE_GPU_MIN_PARTICLES
}

/// Build the backend; `quiet` suppresses the one-line message naming it. `auto` on a software
/// adapter takes the CPU path (the workload is not known here; `make_for` decides by it).
pub fn make(args: &BackendArgs, quiet: bool) -> Result<Box<dyn Backend>, String> {
    make_for(args, quiet, None)
}

/// As `make`, with `auto` on a software adapter decided by the workload (software_takes_gpu).
pub fn make_for(
    args: &BackendArgs,
    quiet: bool,
    work: Option<Workload>,
) -> Result<Box<dyn Backend>, String> {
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
                Ok(ctx) if ctx.info.device_type == wgpu::DeviceType::Cpu => {
                    if work.as_ref().is_some_and(software_takes_gpu) {
                        if !quiet {
                            eprintln!("note: the only adapter is a software one ({}); it runs the known model faster than the CPU path at this size (BENCHMARKS.md), using it (--backend cpu forces the CPU path)", ctx.summary());
                        }
                        return make_gpu(args, true);
                    }
                    if !quiet {
                        eprintln!("note: the only adapter is a software one ({}); the CPU path is faster there for this model and size, using it (--backend gpu forces the adapter)", ctx.summary());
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
