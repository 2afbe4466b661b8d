//! A short SDPF-ELBO training run on the GPU backend lowers the validation RMSE as the CPU run
//! does (same data, initialisation, noise and settings).
mod common;
mod gpu_common;
use sdpf::cpu::CpuBackend;
use sdpf::train::Method;

#[test]
fn gpu_training_lowers_validation_rmse_like_cpu() {
    let Some(mut gpu) = gpu_common::backend() else {
        return;
    };
    let g = common::tiny_training_run(&mut gpu, Method::SdpfElbo, 16, 100);
    let c = common::tiny_training_run(&mut CpuBackend::<f32>::new(), Method::SdpfElbo, 16, 100);
    let (g0, g1, c0, c1) = (
        g.initial_val_rmse,
        g.best_val_rmse,
        c.initial_val_rmse,
        c.best_val_rmse,
    );
    assert!((g0 - c0).abs() < 1e-3 * c0, "same start: gpu {g0} cpu {c0}");
    assert!(g1 < 0.9 * g0, "GPU training: {g0} -> {g1}");
    assert!(c1 < 0.9 * c0, "CPU training: {c0} -> {c1}");
    // the same objective from the same start: the two runs end close (noise differs only at
    // floating-point ties in resampling)
    assert!((g1 - c1).abs() < 0.1 * c1, "gpu {g1} vs cpu {c1}");
}
