//! Without any adapter (SDPF_NO_ADAPTER=1 simulates that) creating the GPU backend fails with a
//! clear error. Its own test binary, because it sets a process-wide variable.
use sdpf::gpu::{GpuBackend, GpuError, GpuOptions};

#[test]
fn gpu_no_adapter_gives_clear_error() {
    std::env::set_var("SDPF_NO_ADAPTER", "1");
    let err = GpuBackend::new(&GpuOptions::default())
        .err()
        .expect("must fail");
    let msg = err.to_string();
    eprintln!("{msg}");
    assert!(matches!(err, GpuError::NoAdapter(_)));
    assert!(
        msg.contains("no GPU adapter") && msg.contains("--backend cpu"),
        "{msg}"
    );
    assert!(sdpf::gpu::adapter_summary().is_err());
    assert!(sdpf::gpu::info().contains("none"));
}
