//! A short SDPF-ELBO training run on the GPU backend lowers the validation RMSE as the CPU run
//! does (same data, initialisation, noise and settings).
use crate::common;
use crate::gpu_common;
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

/// Truncated backpropagation (`Backend::set_grad_window`) on the GPU path: the gradient with a
/// 10-step window is the CPU path's (f64) with the same window, and differs from the whole
/// chain's.
#[test]
fn gpu_truncated_backward_matches_cpu() {
    use sdpf::filter::{loss_and_grad, Backend};
    use sdpf::model::NfDpfSpec;
    let Some(mut gpu) = gpu_common::backend() else {
        return;
    };
    // the shape of the other small NF-DPF tests (common::nf_model(2, 2, false)): one compile
    let mut spec = NfDpfSpec::new(2, 2);
    spec.hidden = vec![6];
    common::with_labelled_problem(spec, |_, pr, loss| {
        let mut cpu = CpuBackend::<f64>::new();
        let grad = |bk: &mut dyn Backend, k: usize| {
            bk.set_grad_window(k).unwrap();
            loss_and_grad(bk, pr, loss).unwrap().1
        };
        let c10 = grad(&mut cpu, 10);
        let g10 = grad(&mut gpu, 10);
        let g0 = grad(&mut gpu, 0);
        let r = gpu_common::rel_norm(&g10, &c10);
        eprintln!("10-step window: GPU against CPU gradient rel diff {r:.2e}");
        assert!(r < 1e-3, "gradient rel {r}");
        let cut = gpu_common::rel_norm(&g0, &g10);
        assert!(
            cut > 1e-2,
            "the window changed the GPU gradient by only {cut:.2e}"
        );
    });
}
