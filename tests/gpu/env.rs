//! Without any adapter (SDPF_NO_ADAPTER=1 simulates that) creating the GPU backend fails with a
//! clear error. The test runs alone in a child process (`run_alone`): the variable is
//! process-wide.
use sdpf::gpu::{GpuBackend, GpuError, GpuOptions};

#[test]
fn gpu_no_adapter_gives_clear_error() {
    const ME: &str = "env::gpu_no_adapter_gives_clear_error";
    if !crate::alone(ME) {
        return crate::run_alone(ME, &[("SDPF_NO_ADAPTER", "1")]);
    }
    assert_eq!(std::env::var("SDPF_NO_ADAPTER").as_deref(), Ok("1"));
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
