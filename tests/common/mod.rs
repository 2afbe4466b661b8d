#![allow(dead_code)]
use rand::{Rng, SeedableRng};
use sdpf::model::{Model, NfDpf, NfDpfSpec};

pub fn rng(seed: u64) -> rand_chacha::ChaCha8Rng {
    rand_chacha::ChaCha8Rng::seed_from_u64(seed)
}

/// Random parameters (flows far from the identity) so every term of the gradient is exercised.
pub fn random_params(model: &Model, seed: u64, scale: f64) -> Vec<f64> {
    let mut r = rng(seed);
    let mut p: Vec<f64> = (0..model.n_params())
        .map(|_| r.gen_range(-scale..scale))
        .collect();
    if let Model::Nf(nf) = model {
        let d = nf.spec.d;
        for i in 0..d {
            p[nf.off_a_mat + i * d + i] += 0.8;
        }
    }
    p
}

/// The small model with two hidden layers (d = m = 2, widths 4 and 4): every flow, and both
/// kinds of hidden layer (from the input, and hidden to hidden) in the generated GPU code. The
/// GPU tests that need two hidden layers share it, so lavapipe compiles its kernels once (their
/// compile time grows with the parameter count; the subgroup-sum variant took about 4 minutes
/// at d = m = 4 and widths 8, 8).
pub fn two_layer_model(bootstrap: bool) -> Model {
    let mut spec = NfDpfSpec::new(2, 2);
    spec.hidden = vec![4, 4];
    spec.bootstrap = bootstrap;
    Model::Nf(NfDpf::new(spec))
}

pub fn nf_model(d: usize, m: usize, bootstrap: bool) -> Model {
    let mut spec = NfDpfSpec::new(d, m);
    spec.hidden = vec![6];
    spec.bootstrap = bootstrap;
    Model::Nf(NfDpf::new(spec))
}

/// Relative error ||a - b|| / max(||b||, tiny).
pub fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    let num: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt();
    let den: f64 = b.iter().map(|y| y * y).sum::<f64>().sqrt();
    num / den.max(1e-300)
}

/// Central finite differences of f at x.
pub fn fd_grad(f: &mut dyn FnMut(&[f64]) -> f64, x: &[f64], h: f64) -> Vec<f64> {
    let mut xp = x.to_vec();
    (0..x.len())
        .map(|i| {
            let orig = xp[i];
            xp[i] = orig + h;
            let fp = f(&xp);
            xp[i] = orig - h;
            let fm = f(&xp);
            xp[i] = orig;
            (fp - fm) / (2.0 * h)
        })
        .collect()
}

/// A small training run (d = 2, T = 30, 15 training trajectories, all labelled) on any backend:
/// shared by the CPU and GPU training tests so both train the same problem.
pub fn tiny_training_run(
    bk: &mut dyn sdpf::filter::Backend,
    method: sdpf::train::Method,
    n: usize,
    iterations: usize,
) -> sdpf::train::TrainResult {
    use sdpf::data::linear::{simulate, LinearSpec};
    use sdpf::filter::{FilterConfig, Prior};
    use sdpf::train::{train, TrainConfig};
    let d = 2;
    let data = simulate(&LinearSpec {
        d,
        t: 30,
        trajectories: 25,
        seed: 3,
    });
    let parts = data.split(&[3, 1, 1]);
    // the shape of nf_model(2, 2, false), whose GPU kernels the other tests compile too
    let mut spec = NfDpfSpec::new(d, d);
    spec.hidden = vec![6];
    let nf = NfDpf::new(spec);
    let p0: Vec<f64> = nf.init_params(1).iter().map(|&v| v as f64).collect();
    let model = Model::Nf(nf);
    let prior = Prior::uniform_box(parts[0].full_states().unwrap(), d);
    let cfg = TrainConfig {
        method,
        ratio: 1.0,
        lambda: 1.0,
        iterations,
        lr: 0.003,
        batch: 0,
        filter: FilterConfig {
            n,
            kappa: 0.5,
            alpha: 0.5,
            seed: 0,
            pl_block: 10,
        },
        val_every: 20,
        patience: 0,
        seed: 5,
        ..Default::default()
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
    let curve: Vec<String> = r
        .curve
        .iter()
        .map(|c| format!("{}:{:.3}", c.iter, c.val_rmse))
        .collect();
    println!(
        "{} on {}: val RMSE {:.4} -> {:.4} at iteration {} [{}]",
        method.name(),
        bk.name(),
        r.initial_val_rmse,
        r.best_val_rmse,
        r.best_iter,
        curve.join(" ")
    );
    r
}

/// A small labelled problem for gradient checks of the backward's options (the truncation
/// window): the NF-DPF `spec` at its initial parameters on simulated data of its dimension
/// (4 trajectories of 30 steps, every step labelled), N = 16, and the loss MSE + 0.5 x ELBO;
/// `f` gets the model, the problem and the loss.
pub fn with_labelled_problem(
    spec: NfDpfSpec,
    f: impl FnOnce(&Model, &sdpf::filter::Problem, &sdpf::filter::LossSpec),
) {
    use sdpf::data::linear::{simulate, LinearSpec};
    use sdpf::filter::{FilterConfig, Labels, LossSpec, Prior, Problem};
    let d = spec.d;
    let data = simulate(&LinearSpec {
        d,
        t: 30,
        trajectories: 4,
        seed: 5,
    });
    let nf = NfDpf::new(spec);
    let p: Vec<f64> = nf.init_params(0).iter().map(|&v| v as f64).collect();
    let model = Model::Nf(nf);
    let pr = Problem {
        model: &model,
        params: &p,
        obs: &data.observations,
        b: data.n_traj,
        t: data.t,
        cfg: FilterConfig {
            n: 16,
            ..Default::default()
        },
        prior: Prior::standard_normal(d),
    };
    let mask = vec![true; data.n_traj * data.t];
    let loss = LossSpec {
        labels: Some(Labels {
            states: data.states.as_ref().unwrap(),
            mask: &mask,
        }),
        w_mse: 1.0,
        w_elbo: 0.5,
        w_pl: 0.0,
        batch: None,
    };
    f(&model, &pr, &loss);
}
