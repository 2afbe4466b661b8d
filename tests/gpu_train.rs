//! A short SDPF-ELBO training run on the GPU backend lowers the validation RMSE as the CPU run
//! does (same data, initialisation, noise and settings).
mod gpu_common;
use sdpf::cpu::CpuBackend;
use sdpf::data::linear::{simulate, LinearSpec};
use sdpf::filter::{Backend, FilterConfig, Prior};
use sdpf::model::{Model, NfDpf, NfDpfSpec};
use sdpf::train::{train, Method, TrainConfig};

fn run(bk: &mut dyn Backend) -> (f64, f64) {
    let d = 2;
    let data = simulate(&LinearSpec {
        d,
        t: 30,
        trajectories: 25,
        seed: 3,
    });
    let parts = data.split(&[3, 1, 1]);
    let mut spec = NfDpfSpec::new(d, d);
    spec.hidden = vec![8];
    let nf = NfDpf::new(spec);
    let p0: Vec<f64> = nf.init_params(1).iter().map(|&v| v as f64).collect();
    let model = Model::Nf(nf);
    let prior = Prior::uniform_box(parts[0].full_states().unwrap(), d);
    let cfg = TrainConfig {
        method: Method::SdpfElbo,
        ratio: 1.0,
        lambda: 1.0,
        iterations: 100,
        lr: 0.003,
        batch: 0,
        filter: FilterConfig {
            n: 16,
            kappa: 0.5,
            alpha: 0.5,
            seed: 0,
            pl_block: 10,
        },
        val_every: 20,
        patience: 0,
        seed: 5,
    };
    let r = train(
        bk,
        &model,
        p0,
        &parts[0],
        &parts[1],
        &prior,
        &cfg,
        &mut |_, _, _| {},
    )
    .unwrap();
    println!(
        "{}: val RMSE {:.4} -> {:.4} (iteration {})",
        bk.name(),
        r.initial_val_rmse,
        r.best_val_rmse,
        r.best_iter
    );
    (r.initial_val_rmse, r.best_val_rmse)
}

#[test]
fn gpu_training_lowers_validation_rmse_like_cpu() {
    let Some(mut gpu) = gpu_common::backend() else {
        return;
    };
    let (g0, g1) = run(&mut gpu);
    let (c0, c1) = run(&mut CpuBackend::<f32>::new());
    assert!((g0 - c0).abs() < 1e-3 * c0, "same start: gpu {g0} cpu {c0}");
    assert!(g1 < 0.9 * g0, "GPU training: {g0} -> {g1}");
    assert!(c1 < 0.9 * c0, "CPU training: {c0} -> {c1}");
    // the same objective from the same start: the two runs end close (noise differs only at
    // floating-point ties in resampling)
    assert!((g1 - c1).abs() < 0.1 * c1, "gpu {g1} vs cpu {c1}");
}
