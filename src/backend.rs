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
}

impl Default for BackendArgs {
    fn default() -> Self {
        BackendArgs {
            backend: BackendChoice::Auto,
            adapter: None,
        }
    }
}

/// Build the backend; `quiet` suppresses the one-line message naming it.
pub fn make(args: &BackendArgs, quiet: bool) -> Result<Box<dyn Backend>, String> {
    match args.backend {
        BackendChoice::Cpu => Ok(Box::new(CpuBackend::<f32>::new())),
        BackendChoice::Gpu => make_gpu(args, quiet),
        BackendChoice::Auto => match make_gpu(args, quiet) {
            Ok(b) => Ok(b),
            Err(e) => {
                if !quiet {
                    eprintln!("note: no GPU path ({e}); using the CPU path");
                }
                Ok(Box::new(CpuBackend::<f32>::new()))
            }
        },
    }
}

fn make_gpu(_args: &BackendArgs, _quiet: bool) -> Result<Box<dyn Backend>, String> {
    Err("this build has no GPU backend".into())
}
