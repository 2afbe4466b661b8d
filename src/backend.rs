//! Backend selection for the commands: `--backend auto|gpu|cpu` (`BackendChoice`), resolved
//! once into the CPU or the GPU path (`resolve`) and built (`build`, `make_for`).
use crate::cpu::CpuBackend;
use crate::filter::Backend;

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum BackendChoice {
    /// The GPU path when an adapter exists, else the CPU path (with a message).
    Auto,
    Gpu,
    Cpu,
}

impl BackendChoice {
    /// `Auto` as the GPU path where there is an adapter, else the CPU path (the maze DPF's
    /// filter, `sdpf bench`'s maze rows); `Gpu` and `Cpu` as they are.
    pub fn or_any_adapter(self) -> BackendChoice {
        match self {
            BackendChoice::Auto if crate::gpu::adapter_summary().is_ok() => BackendChoice::Gpu,
            BackendChoice::Auto => BackendChoice::Cpu,
            c => c,
        }
    }

    /// Whether this is the GPU path (`Auto` is not, until resolved).
    pub fn is_gpu(self) -> bool {
        self == BackendChoice::Gpu
    }

    /// What this resolved path (`Cpu` or `Gpu`, as `resolve` returns) offers a sweep's
    /// scheduling; `Auto` reads as the GPU path.
    pub fn capabilities(self, args: &BackendOptions) -> Capabilities {
        match self {
            BackendChoice::Cpu => Capabilities {
                run_axis: false,
                software_adapter: false,
                inline_stages: true,
            },
            _ => Capabilities {
                run_axis: true,
                software_adapter: software_adapter(args),
                inline_stages: false,
            },
        }
    }

    /// "cpu", "gpu" or "auto".
    pub fn name(self) -> &'static str {
        match self {
            BackendChoice::Auto => "auto",
            BackendChoice::Gpu => "gpu",
            BackendChoice::Cpu => "cpu",
        }
    }
}

/// What a resolved path offers the scheduling of a sweep's runs (`experiment::sweep`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Capabilities {
    /// Several runs train in one batched pass (`Backend::has_run_axis`: the GPU path).
    pub run_axis: bool,
    /// The GPU path's adapter is a software one (lavapipe, llvmpipe): its kernels run on the
    /// CPU and batching runs side by side does not pay (EXPERIMENTS.md).
    pub software_adapter: bool,
    /// A backend computes its stages on the thread that calls it (`cpu_inline`, the CPU
    /// path): runs on separate threads each take a core.
    pub inline_stages: bool,
}

/// A `BackendChoice` kept as the boolean `gpu` in files (the maze sweep's configuration):
/// `true` for the GPU path, `false` for the CPU path.
pub mod gpu_flag {
    use super::BackendChoice;
    pub fn serialize<S: serde::Serializer>(c: &BackendChoice, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bool(c.is_gpu())
    }
    pub fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<BackendChoice, D::Error> {
        let gpu = <bool as serde::Deserialize>::deserialize(d)?;
        Ok(if gpu {
            BackendChoice::Gpu
        } else {
            BackendChoice::Cpu
        })
    }
}

/// Options shared by every command that filters or trains.
#[derive(Clone, Debug, PartialEq)]
pub struct BackendOptions {
    /// Which path runs the filter.
    pub backend: BackendChoice,
    /// Pick the adapter whose name contains this text (GPU path).
    pub adapter: Option<String>,
    /// Gradient checkpointing: keep every K-th step of the tape and recompute the rest in the
    /// backward pass (0: keep all).
    pub checkpoint_every: usize,
    /// Keep the filter's memory under this many GB: the CPU path chooses checkpoint intervals,
    /// the GPU path runs the trajectories in groups that fit.
    pub tape_memory_gb: Option<f64>,
    /// Per-stage device timing on the GPU path (timestamp queries); set by `sdpf bench`.
    pub profile: bool,
}

impl Default for BackendOptions {
    fn default() -> Self {
        BackendOptions {
            backend: BackendChoice::Auto,
            adapter: None,
            checkpoint_every: 0,
            tape_memory_gb: None,
            profile: false,
        }
    }
}

/// Build the backend; `quiet` suppresses the one-line message naming it.
fn make_cpu(args: &BackendOptions) -> Box<dyn Backend> {
    Box::new(cpu_backend::<f32>(args))
}

fn cpu_backend<F: crate::real::Real>(args: &BackendOptions) -> CpuBackend<F> {
    let mut bk = CpuBackend::<F>::new().with_checkpoint_every(args.checkpoint_every);
    if let Some(gb) = args.tape_memory_gb {
        bk = bk.with_memory_budget((gb * 1e9) as usize);
    }
    bk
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
pub fn make(args: &BackendOptions, quiet: bool) -> Result<Box<dyn Backend>, String> {
    make_for(args, quiet, None)
}

/// As `make`, with `auto` on a software adapter decided by the workload (software_takes_gpu).
pub fn make_for(
    args: &BackendOptions,
    quiet: bool,
    work: Option<Workload>,
) -> Result<Box<dyn Backend>, String> {
    let (path, announce) = choose(args, quiet, work);
    build(args, path, quiet || !announce)
}

/// The path `make_for` takes: `Cpu` or `Gpu` (`Auto` resolved by the adapters there are, the
/// workload and checkpointing), with the notes on why unless `quiet`.
pub fn resolve(args: &BackendOptions, quiet: bool, work: Option<Workload>) -> BackendChoice {
    choose(args, quiet, work).0
}

/// The backend of a resolved path (`resolve`); `quiet` suppresses the line naming the adapter.
pub fn build(
    args: &BackendOptions,
    path: BackendChoice,
    quiet: bool,
) -> Result<Box<dyn Backend>, String> {
    match path {
        BackendChoice::Cpu => Ok(make_cpu(args)),
        _ => make_gpu(args, quiet),
    }
}

/// The resolved path, and whether building it should name the adapter (not after the note on a
/// software adapter, which names it).
fn choose(args: &BackendOptions, quiet: bool, work: Option<Workload>) -> (BackendChoice, bool) {
    match args.backend {
        BackendChoice::Cpu => (BackendChoice::Cpu, true),
        BackendChoice::Gpu => (BackendChoice::Gpu, true),
        BackendChoice::Auto => {
            if args.checkpoint_every > 1 {
                if !quiet {
                    eprintln!("note: gradient checkpointing is implemented on the CPU path only; using it");
                }
                return (BackendChoice::Cpu, true);
            }
            match gpu_context(args) {
                Ok(ctx) if ctx.info.device_type == wgpu::DeviceType::Cpu => {
                    if work.as_ref().is_some_and(software_takes_gpu) {
                        if !quiet {
                            eprintln!("note: the only adapter is a software one ({}); it runs the known model faster than the CPU path at this size (BENCHMARKS.md), using it (--backend cpu forces the CPU path)", ctx.summary());
                        }
                        return (BackendChoice::Gpu, false);
                    }
                    if !quiet {
                        eprintln!("note: the only adapter is a software one ({}); the CPU path is faster there for this model and size, using it (--backend gpu forces the adapter)", ctx.summary());
                    }
                    (BackendChoice::Cpu, true)
                }
                Ok(_) => (BackendChoice::Gpu, true),
                Err(e) => {
                    if !quiet {
                        eprintln!("note: no GPU path ({e}); using the CPU path");
                    }
                    (BackendChoice::Cpu, true)
                }
            }
        }
    }
}

/// Whether the GPU path's adapter is a software one (lavapipe, llvmpipe): there the kernels run
/// on the CPU and batching runs side by side does not pay (EXPERIMENTS.md).
pub fn software_adapter(args: &BackendOptions) -> bool {
    gpu_context(args).is_ok_and(|c| c.info.device_type == wgpu::DeviceType::Cpu)
}

fn gpu_options(args: &BackendOptions) -> crate::gpu::GpuOptions {
    crate::gpu::GpuOptions {
        adapter: args.adapter.clone(),
        profile: args.profile,
        memory_budget: args.tape_memory_gb.map(|gb| (gb * 1e9) as usize),
        ..Default::default()
    }
}

fn gpu_context(
    args: &BackendOptions,
) -> Result<std::sync::Arc<crate::gpu::context::GpuContext>, String> {
    crate::gpu::context::GpuContext::get(&gpu_options(args)).map_err(|e| e.to_string())
}

/// The GPU path has no gradient checkpointing: an error naming the way to bound its memory.
pub fn gpu_checkpointing(args: &BackendOptions) -> Result<(), String> {
    if args.checkpoint_every > 1 {
        return Err(
            "gradient checkpointing (--checkpoint-every) is implemented on the CPU path only: use --backend cpu, or --tape-memory-gb to bound the GPU path's memory by running trajectories in groups".into(),
        );
    }
    Ok(())
}

fn make_gpu(args: &BackendOptions, quiet: bool) -> Result<Box<dyn Backend>, String> {
    gpu_checkpointing(args)?;
    let bk = crate::gpu::GpuBackend::new(&gpu_options(args)).map_err(|e| e.to_string())?;
    if !quiet {
        eprintln!("GPU path on {}", bk.context().summary());
    }
    Ok(Box::new(bk))
}

/// The CPU path in the scalar F, its stages on the calling thread and the pool it is in
/// (`CpuBackend::inline_stages`), with the options' checkpointing and memory budget: for one of
/// several runs at once, each on its own thread (the caller runs it inside a
/// `fpmode::flushing_pool`), and the maze DPF's blocks (f32 in runs, f64 in gradient checks).
pub fn cpu_inline<F: crate::real::Real>(args: &BackendOptions) -> Box<dyn Backend + Send> {
    Box::new(cpu_backend::<F>(args).inline_stages())
}

/// `cpu_inline` with a run axis (`CpuBackend::with_run_axis`): R runs of a custom model in
/// one pass, so that a device stage the runs share is called once per step for all of them.
pub fn cpu_inline_runs<F: crate::real::Real>(args: &BackendOptions) -> Box<dyn Backend + Send> {
    Box::new(cpu_backend::<F>(args).inline_stages().with_run_axis())
}

/// A backend shared by the passes that use it in turn (the maze DPF's blocks on the GPU path).
pub type SharedBackend = std::sync::Arc<std::sync::Mutex<Box<dyn Backend + Send>>>;

/// The GPU path on the adapter the options choose, for passes that take it in turn (the maze
/// DPF's blocks: its model's stages and tape on the device, R runs side by side on its run
/// axis).
pub fn gpu_shared(args: &BackendOptions) -> Result<SharedBackend, String> {
    gpu_checkpointing(args)?;
    let g = crate::gpu::GpuBackend::new(&gpu_options(args))
        .map_err(|e| format!("the GPU path: {e}"))?;
    let b: Box<dyn Backend + Send> = Box::new(g);
    Ok(std::sync::Arc::new(std::sync::Mutex::new(b)))
}

/// The GPU path's adapter in one line, or why there is none.
pub fn gpu_adapter_summary(args: &BackendOptions) -> Result<String, String> {
    crate::gpu::adapter_summary_for(&gpu_options(args)).map_err(|e| e.to_string())
}
