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
    /// Choose the checkpoint interval automatically to keep the tape under this many GB.
    #[arg(long)]
    pub tape_memory_gb: Option<f64>,
}

impl Default for BackendArgs {
    fn default() -> Self {
        BackendArgs {
            backend: BackendChoice::Auto,
            adapter: None,
            checkpoint_every: 0,
            tape_memory_gb: None,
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
        BackendChoice::Auto => match make_gpu(args, quiet) {
            Ok(b) => Ok(b),
            Err(e) => {
                if !quiet {
                    eprintln!("note: no GPU path ({e}); using the CPU path");
                }
                Ok(make_cpu(args))
            }
        },
    }
}

fn make_gpu(_args: &BackendArgs, _quiet: bool) -> Result<Box<dyn Backend>, String> {
    Err("this build has no GPU backend".into())
}
