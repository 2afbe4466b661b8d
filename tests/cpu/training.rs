//! Short training runs lower the validation RMSE.
use crate::common;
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

/// A small DPF training run on `train` (validated on `val`), returning its result.
fn partial_run(
    train_ds: &sdpf::data::Dataset,
    val: &sdpf::data::Dataset,
    method: Method,
    ratio: f64,
) -> sdpf::train::TrainResult {
    use sdpf::filter::{FilterConfig, Prior};
    use sdpf::model::{Model, NfDpf, NfDpfSpec};
    use sdpf::train::{train, TrainConfig};
    let mut spec = NfDpfSpec::new(train_ds.d, train_ds.m);
    spec.hidden = vec![4];
    let nf = NfDpf::new(spec);
    let p0: Vec<f64> = nf.init_params(1).iter().map(|&v| v as f64).collect();
    let model = Model::Nf(nf);
    let prior = Prior::standard_normal(train_ds.d);
    let cfg = TrainConfig {
        method,
        ratio,
        iterations: 4,
        lr: 0.01,
        filter: FilterConfig {
            n: 16,
            ..Default::default()
        },
        val_every: 2,
        seed: 2,
        ..Default::default()
    };
    train(
        &mut CpuBackend::<f32>::new(),
        &model,
        p0,
        train_ds,
        val,
        &prior,
        &cfg,
        &mut |_, _, _| {},
    )
    .unwrap()
}

fn small_data() -> sdpf::data::Dataset {
    sdpf::data::linear::simulate(&sdpf::data::linear::LinearSpec {
        d: 2,
        t: 8,
        trajectories: 6,
        seed: 4,
    })
}

/// Every label removed but trajectory 2's: training counts exactly its T labels, the values
/// under the removed labels never reach the supervised term (garbage there changes nothing),
/// and one kept label's value does.
#[test]
fn partial_labels_train_on_exactly_the_states_present() {
    let full = small_data();
    let (tr, va) = (full.subset(0..4), full.subset(4..6));
    let mut partial = tr.clone();
    partial.state_mask = Some((0..4 * 8).map(|k| k / 8 == 2).collect());
    let a = partial_run(&partial, &va, Method::Dpf, 1.0);
    assert_eq!(a.labels, 8);
    // garbage under the unlabelled steps: the same training, bit for bit
    let mut garbage = partial.clone();
    let s = garbage.states.as_mut().unwrap();
    for (k, v) in s.iter_mut().enumerate() {
        if k / (8 * 2) != 2 {
            *v = 1e3 + k as f32;
        }
    }
    let b = partial_run(&garbage, &va, Method::Dpf, 1.0);
    assert_eq!(a.best_params, b.best_params);
    assert_eq!(a.curve.len(), b.curve.len());
    // a labelled value moved: a different training
    let mut moved = partial.clone();
    moved.states.as_mut().unwrap()[2 * 8 * 2 + 3] += 5.0;
    let c = partial_run(&moved, &va, Method::Dpf, 1.0);
    assert_ne!(a.best_params, c.best_params);
    // the fully labelled file trains on all 32
    assert_eq!(partial_run(&tr, &va, Method::Dpf, 1.0).labels, 32);
}

/// --ratio subsamples the labels present, never adding unlabelled steps; on a fully labelled
/// data set it is the experiments' `label_mask`.
#[test]
fn ratio_subsamples_the_present_labels() {
    use sdpf::train::{label_mask, training_labels};
    let full = small_data();
    assert_eq!(
        training_labels(&full, 0.3, 7).unwrap(),
        label_mask(full.n_traj, full.t, 0.3, 7).unwrap()
    );
    let mut partial = full.clone();
    let present: Vec<bool> = (0..full.n_traj * full.t).map(|k| k % 3 == 0).collect();
    partial.state_mask = Some(present.clone());
    let n_present = present.iter().filter(|&&p| p).count();
    let m = training_labels(&partial, 0.5, 7).unwrap();
    assert_eq!(
        m.iter().filter(|&&v| v).count(),
        (0.5 * n_present as f64).round() as usize
    );
    assert!(m.iter().zip(&present).all(|(&m, &p)| !m || p));
    assert_eq!(training_labels(&partial, 1.0, 7).unwrap(), present);
    assert!(training_labels(&partial, 0.0, 7).is_err());
}

/// A trajectory without any label still trains the unsupervised term (SDPF-ELBO on a file
/// with no labels in training changes the parameters); DPF refuses it by name; a validation
/// set without labels selects by -ELBO.
#[test]
fn unlabelled_data_trains_the_unsupervised_term() {
    use sdpf::train::ValMetric;
    let full = small_data();
    let (tr, va) = (full.subset(0..4), full.subset(4..6));
    let mut none = tr.clone();
    none.state_mask = Some(vec![false; 4 * 8]);
    let mut va_none = va.clone();
    va_none.states = None;
    va_none.d = 0;
    let r = partial_run(&none, &va_none, Method::SdpfElbo, 1.0);
    assert_eq!(r.labels, 0);
    assert_eq!(r.val_metric, ValMetric::NegElbo);
    assert!(r.curve.iter().all(|c| c.val_rmse.is_finite()));
    assert_eq!(
        partial_run(&tr, &va, Method::SdpfElbo, 1.0).val_metric,
        ValMetric::Rmse
    );
    // the training loss is the unsupervised term alone: finite and non-zero
    let losses: Vec<f64> = r.curve.iter().skip(1).map(|c| c.loss).collect();
    assert_eq!(losses.len(), 2);
    assert!(
        losses.iter().all(|l| l.is_finite() && *l != 0.0),
        "{losses:?}"
    );
    use sdpf::filter::{FilterConfig, Prior};
    use sdpf::model::{Model, NfDpf, NfDpfSpec};
    let mut spec = NfDpfSpec::new(2, 2);
    spec.hidden = vec![4];
    let model = Model::Nf(NfDpf::new(spec));
    let err = sdpf::train::train(
        &mut CpuBackend::<f32>::new(),
        &model,
        vec![0.0; model.n_params()],
        &none,
        &va,
        &Prior::standard_normal(2),
        &sdpf::train::TrainConfig {
            method: Method::Dpf,
            iterations: 1,
            filter: FilterConfig {
                n: 8,
                ..Default::default()
            },
            ..Default::default()
        },
        &mut |_, _, _| {},
    )
    .unwrap_err();
    assert!(err.to_string().contains("has none"), "{err}");
}

/// Truncated backpropagation (`Backend::set_grad_window`): a window of T or more steps cuts
/// only at step 0 (the prior's particles, which carry no parameter) and leaves the gradient
/// exactly as it was; a 10-step window changes it; the window is undone for later passes.
#[test]
fn truncated_backward_window() {
    use sdpf::filter::{loss_and_grad, Backend};
    use sdpf::model::NfDpfSpec;
    common::with_labelled_problem(NfDpfSpec::new(3, 3), |model, pr, loss| {
        let mut bk = CpuBackend::<f64>::new();
        let grad = |bk: &mut CpuBackend<f64>, k: usize| {
            bk.set_grad_window(k).unwrap();
            loss_and_grad(bk, pr, loss).unwrap()
        };
        let (l0, g0, _) = grad(&mut bk, 0);
        let (l30, g30, _) = grad(&mut bk, 30);
        let (l10, g10, _) = grad(&mut bk, 10);
        assert_eq!(l0.total, l30.total);
        assert_eq!(
            l0.total, l10.total,
            "the window changes the gradient, not the loss"
        );
        assert_eq!(g0, g30);
        // the cut is in the states' chain: every block of the transition and the proposal (which
        // make the states) changes; the measurement model's gradient (at the particles' states)
        // does not
        // (blocks behind a zero-initialised last layer have no gradient yet either way)
        let mut changed = 0;
        for e in &model.layout().entries {
            let r = e.offset..e.offset + e.len();
            if g0[r.clone()].iter().all(|&v| v == 0.0) {
                continue;
            }
            let same = g0[r.clone()] == g10[r];
            assert_eq!(same, e.name.starts_with("meas."), "{}", e.name);
            changed += !same as usize;
        }
        assert!(changed >= 4, "{changed} blocks changed");
        let (_, g_again, _) = grad(&mut bk, 0);
        assert_eq!(g0, g_again);
    });
}

/// The default sweep's training settings (d = 10, N = 32, mini-batches of 8, lr 5e-3, clip
/// 10, warm-up 20, 10-step truncated backpropagation) on the seed-0 data of `cargo run
/// --release`, every step labelled: 50 iterations without a numerical-failure recovery.
/// Without the truncation the same run's gradient grew from norm 10 to 1e10 by iteration 21
/// and a recovery followed (EXPERIMENTS.md, "The numerical failures").
#[test]
fn default_settings_train_d10_without_recovery() {
    use sdpf::experiment::linear::{run_one, seed_data, LinearConfig};
    use sdpf::experiment::types::RunKey;
    let cfg = LinearConfig {
        iterations: 50,
        ..LinearConfig::reduced()
    };
    let key = RunKey {
        dim: 10,
        method: Method::Dpf,
        ratio: 1.0,
        lambda: 0.0,
        seed: 0,
    };
    let sd = seed_data(&cfg, 10, 0);
    let r = run_one(&cfg, &key, &sd, &mut CpuBackend::<f32>::new()).unwrap();
    assert!(r.recoveries.is_empty(), "{:?}", r.recoveries);
    assert!(
        r.best_val_rmse < 0.8 * r.initial_val_rmse,
        "{} -> {}",
        r.initial_val_rmse,
        r.best_val_rmse
    );
}
