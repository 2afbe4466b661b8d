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

/// Issue 21's reproduction (d = 10, every step labelled, N = 64, mini-batches of 8, lr 5e-3):
/// from A = I the learnt proposal ran away (particles near 1e13 by step 100, about 1.8x per
/// step) and the backward overflowed to NaN by iteration 10. From the default initialisation
/// the first 20 iterations need no recovery.
#[test]
fn d10_training_starts_without_numerical_failure() {
    use sdpf::data::linear::{simulate, LinearSpec};
    use sdpf::filter::{FilterConfig, Prior};
    use sdpf::model::{Model, NfDpf, NfDpfSpec};
    use sdpf::train::{train, TrainConfig};
    let data = simulate(&LinearSpec {
        d: 10,
        t: 100,
        trajectories: 50,
        seed: 3,
    });
    let parts = data.split(&[3, 1, 1]);
    let nf = NfDpf::new(NfDpfSpec::new(10, 10));
    let p0: Vec<f64> = nf.init_params(0).iter().map(|&v| v as f64).collect();
    let model = Model::Nf(nf);
    let prior = Prior::uniform_box(parts[0].full_states().unwrap(), 10);
    let cfg = TrainConfig {
        method: Method::Dpf,
        iterations: 20,
        lr: 0.005,
        batch: 8,
        filter: FilterConfig {
            n: 64,
            kappa: 0.5,
            alpha: 0.5,
            seed: 0,
            pl_block: 10,
        },
        val_every: 10,
        ..Default::default()
    };
    let r = train(
        &mut CpuBackend::<f32>::new(),
        &model,
        p0,
        &parts[0],
        &parts[1],
        &prior,
        &cfg,
        &mut |_, _, _| {},
    )
    .unwrap();
    assert!(r.recoveries.is_empty(), "{:?}", r.recoveries);
    assert!(
        r.best_val_rmse < r.initial_val_rmse,
        "{} -> {}",
        r.initial_val_rmse,
        r.best_val_rmse
    );
}

#[test]
fn gradient_clip_and_lr_schedule() {
    use sdpf::train::{clip_norm, scheduled_lr};
    let mut g = vec![3.0, 4.0];
    assert_eq!(clip_norm(&mut g, 10.0), 5.0);
    assert_eq!(g, vec![3.0, 4.0]);
    assert_eq!(clip_norm(&mut g, 1.0), 5.0);
    assert!(
        (g[0] - 0.6).abs() < 1e-12 && (g[1] - 0.8).abs() < 1e-12,
        "{g:?}"
    );
    assert!((clip_norm(&mut g, 0.0) - 1.0).abs() < 1e-12);
    // warm-up ramps to lr at iteration `warmup`; the cosine ends at lr * fin
    assert!((scheduled_lr(0.01, 1.0, 50, 10, 300) - 0.002).abs() < 1e-12);
    assert_eq!(scheduled_lr(0.01, 1.0, 50, 50, 300), 0.01);
    assert!((scheduled_lr(0.01, 0.1, 0, 300, 300) - 0.001).abs() < 1e-12);
    assert_eq!(scheduled_lr(0.01, 0.1, 0, 1, 300), 0.01);
}
