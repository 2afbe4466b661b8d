//! The GPU path's environment variables, read in one place (`GpuTuning::env`, once per process)
//! and passed down in `GpuOptions::tuning`: adapter selection (`WGPU_BACKEND`,
//! `SDPF_NO_ADAPTER`), A/B and tuning overrides of the kernel shapes (`SDPF_GPU_RWG`,
//! `SDPF_GPU_PPT`, `SDPF_GPU_MAX_CHUNKS`, `SDPF_GPU_CHUNK_LEN`, `SDPF_GPU_SG_GRADS`,
//! `SDPF_GPU_PAR_STORAGE`, `SDPF_GPU_INT64`) and diagnostics (`SDPF_GPU_TRACE`,
//! `SDPF_GPU_DUMP`).
use std::sync::OnceLock;

/// What the environment asks of the GPU path. `Default` is the environment's (`env`).
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct GpuTuning {
    /// `WGPU_BACKEND`: the wgpu backends to try (a comma list), when `GpuOptions::backend` is
    /// not given.
    pub wgpu_backend: Option<String>,
    /// `SDPF_NO_ADAPTER=1`: behave as if there were no adapter (tests).
    pub no_adapter: bool,
    /// `SDPF_GPU_RWG`: threads per workgroup of the per-trajectory stages.
    pub trajectory_workgroup: Option<u32>,
    /// `SDPF_GPU_PPT`: particles per propose_weigh thread (at least 1).
    pub propose_ppt: Option<usize>,
    /// `SDPF_GPU_MAX_CHUNKS`: target count of backward chunks per run.
    pub max_chunks: Option<usize>,
    /// `SDPF_GPU_CHUNK_LEN`: most particles per backward chunk (at least 1).
    pub max_chunk_len: Option<usize>,
    /// `SDPF_GPU_SG_GRADS=0/1`: subgroup gradient sums off / on (where the adapter has them).
    pub subgroup_grads: Option<bool>,
    /// `SDPF_GPU_PAR_STORAGE` set: the parameters in a storage buffer, never a uniform.
    pub params_in_storage: bool,
    /// `SDPF_GPU_INT64=0`: leave SHADER_INT64 off (the 16-bit multiply fallback).
    pub int64: bool,
    /// `SDPF_GPU_TRACE` set: print kernel creations and first dispatches, each timed alone.
    pub trace: bool,
    /// `SDPF_GPU_DUMP=dir`: write each expanded kernel source there.
    pub dump: Option<String>,
}

impl GpuTuning {
    /// Reads the variables from the environment as it is now.
    pub fn from_env() -> GpuTuning {
        let var = |k: &str| std::env::var(k).ok();
        let num = |k: &str| var(k).and_then(|v| v.parse::<usize>().ok());
        GpuTuning {
            wgpu_backend: var("WGPU_BACKEND"),
            no_adapter: var("SDPF_NO_ADAPTER").is_some_and(|v| v == "1"),
            trajectory_workgroup: var("SDPF_GPU_RWG").and_then(|v| v.parse::<u32>().ok()),
            propose_ppt: num("SDPF_GPU_PPT").filter(|&v| v >= 1),
            max_chunks: num("SDPF_GPU_MAX_CHUNKS"),
            max_chunk_len: num("SDPF_GPU_CHUNK_LEN").filter(|&v| v >= 1),
            subgroup_grads: match var("SDPF_GPU_SG_GRADS").as_deref() {
                Some("1") => Some(true),
                Some("0") => Some(false),
                _ => None,
            },
            params_in_storage: std::env::var_os("SDPF_GPU_PAR_STORAGE").is_some(),
            int64: var("SDPF_GPU_INT64").is_none_or(|v| v != "0"),
            trace: std::env::var_os("SDPF_GPU_TRACE").is_some(),
            dump: var("SDPF_GPU_DUMP"),
        }
    }

    /// The process's variables, read the first time they are asked for.
    pub fn env() -> &'static GpuTuning {
        static ENV: OnceLock<GpuTuning> = OnceLock::new();
        ENV.get_or_init(GpuTuning::from_env)
    }
}

impl Default for GpuTuning {
    fn default() -> Self {
        GpuTuning::env().clone()
    }
}
