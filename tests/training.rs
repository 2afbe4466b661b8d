//! Short training runs lower the validation RMSE.
use sdpf::cpu::CpuBackend;
use sdpf::data::linear::{simulate, LinearSpec};
use sdpf::filter::{FilterConfig, Prior};
use sdpf::model::{Model, NfDpf, NfDpfSpec};
use sdpf::train::{train, Method, TrainConfig};

fn run(method: Method, d: usize, iters: usize) -> (f64, f64) {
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
        method,
        ratio: 1.0,
        lambda: 1.0,
        iterations: iters,
        lr: 0.003,
        batch: 0,
        filter: FilterConfig {
            n: 32,
            kappa: 0.5,
            alpha: 0.5,
            seed: 0,
            pl_block: 10,
        },
        val_every: 20,
        patience: 0,
        seed: 5,
    };
    let mut bk = CpuBackend::<f32>::new();
    let r = train(
        &mut bk,
        &model,
        p0,
        &parts[0],
        &parts[1],
        &prior,
        &cfg,
        &mut |_, _, _| {},
    )
    .unwrap();
    for c in &r.curve {
        print!("{}:{:.3} ", c.iter, c.val_rmse);
    }
    println!();
    println!(
        "{}: val RMSE {:.4} -> {:.4} at iteration {}",
        method.name(),
        r.initial_val_rmse,
        r.best_val_rmse,
        r.best_iter
    );
    (r.initial_val_rmse, r.best_val_rmse)
}

#[test]
fn sdpf_elbo_full_labels_lowers_validation_rmse() {
    let (a, b) = run(Method::SdpfElbo, 2, 300);
    assert!(b < 0.8 * a, "{a} -> {b}");
}

#[test]
fn dpf_mse_lowers_validation_rmse() {
    let (a, b) = run(Method::Dpf, 2, 300);
    assert!(b < 0.8 * a, "{a} -> {b}");
}
