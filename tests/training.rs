//! Short training runs lower the validation RMSE.
mod common;
use sdpf::cpu::CpuBackend;
use sdpf::train::Method;

fn run(method: Method) -> (f64, f64) {
    let r = common::tiny_training_run(&mut CpuBackend::<f32>::new(), method, 32, 300);
    (r.initial_val_rmse, r.best_val_rmse)
}

#[test]
fn sdpf_elbo_full_labels_lowers_validation_rmse() {
    let (a, b) = run(Method::SdpfElbo);
    assert!(b < 0.8 * a, "{a} -> {b}");
}

#[test]
fn dpf_mse_lowers_validation_rmse() {
    let (a, b) = run(Method::Dpf);
    assert!(b < 0.8 * a, "{a} -> {b}");
}
