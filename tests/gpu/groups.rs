//! Trajectory groups: a problem run a few trajectories per pass (to fit device buffers or a
//! memory budget) gives the losses, estimates and gradients of the whole problem, with the
//! same noise.
use crate::common;
use crate::gpu_common;

use common::*;
use rand::Rng;
use sdpf::cpu::CpuBackend;
use sdpf::data::linear::{simulate, LinearSpec};
use sdpf::filter::{
    forward, loss_and_grad, Backend, FilterConfig, FilterError, Labels, LossSpec, Prior, Problem,
};
use sdpf::gpu::GpuOptions;
use sdpf::model::{KnownLinear, Model, Proposal};

struct Case {
    model: Model,
    params: Vec<f64>,
    obs: Vec<f32>,
    states: Vec<f32>,
    mask: Vec<bool>,
    b: usize,
    t: usize,
}

impl Case {
    fn new(model: Model, b: usize, t: usize, seed: u64) -> Case {
        let (d, m) = (model.d(), model.m());
        let mut r = rng(seed);
        Case {
            params: random_params(&model, seed, 0.1),
            obs: (0..b * t * m).map(|_| r.gen_range(-1.0..1.0)).collect(),
            states: (0..b * t * d).map(|_| r.gen_range(-1.0..1.0)).collect(),
            mask: (0..b * t).map(|k| k % 4 == 1).collect(),
            model,
            b,
            t,
        }
    }
    fn problem(&self, n: usize) -> Problem<'_> {
        Problem {
            model: &self.model,
            params: &self.params,
            obs: &self.obs,
            b: self.b,
            t: self.t,
            cfg: FilterConfig {
                n,
                kappa: 0.6,
                alpha: 0.5,
                seed: 4,
                pl_block: 3,
            },
            prior: Prior::standard_normal(self.model.d()),
        }
    }
    fn spec(&self) -> LossSpec<'_> {
        LossSpec {
            labels: Some(Labels {
                states: &self.states,
                mask: &self.mask,
            }),
            w_mse: 1.0,
            w_elbo: 0.3,
            w_pl: 0.2,
            batch: None,
        }
    }
}

fn rel(a: &[f64], b: &[f64]) -> f64 {
    rel_err(a, b)
}

#[test]
fn cpu_groups_equal_the_whole_problem() {
    // known model: no parameter sums to reorder, so everything is bit-identical
    let c = Case::new(
        Model::Known(KnownLinear::paper(3, Proposal::Bootstrap)),
        5,
        8,
        1,
    );
    let p = c.problem(50);
    let whole = forward(&mut CpuBackend::<f32>::new(), &p).unwrap();
    for g in [1, 2, 3] {
        let mut bk = CpuBackend::<f32>::new().with_max_trajectories(g);
        let part = forward(&mut bk, &p).unwrap();
        assert_eq!(whole.xhat, part.xhat, "groups of {g}");
        assert_eq!(whole.logz, part.logz, "groups of {g}");
        assert_eq!(whole.resampled, part.resampled);
    }
    // NF-DPF, all three losses: the gradient is summed per group (f64: differences are
    // rounding only)
    let c = Case::new(nf_model(3, 2, false), 5, 7, 2);
    let p = c.problem(20);
    let (l0, g0, o0) = loss_and_grad(&mut CpuBackend::<f64>::new(), &p, &c.spec()).unwrap();
    for g in [1, 2, 4] {
        let mut bk = CpuBackend::<f64>::new().with_max_trajectories(g);
        let (l1, g1, o1) = loss_and_grad(&mut bk, &p, &c.spec()).unwrap();
        let e = rel(&g1, &g0);
        println!(
            "groups of {g}: gradient rel err {e:.2e}, losses {:?} vs {:?}",
            l1, l0
        );
        assert!(e < 1e-12, "groups of {g}: {e}");
        for (a, b) in [
            (l1.mse, l0.mse),
            (l1.elbo, l0.elbo),
            (l1.pl, l0.pl),
            (l1.total, l0.total),
        ] {
            assert!((a - b).abs() <= 1e-12 * b.abs().max(1.0), "{a} vs {b}");
        }
        assert_eq!(o1.xhat, o0.xhat);
    }
}

#[test]
fn cpu_memory_budget_groups_trajectories() {
    // NF-DPF in f64: a budget that holds two trajectories' checkpointed pass but not three
    let c = Case::new(nf_model(3, 2, false), 5, 7, 6);
    let p = c.problem(30);
    let plan = |g: usize| sdpf::cpu::plan_memory(g * 30, 3, 7, 3, 8, usize::MAX);
    let two = sdpf::cpu::plan_memory(2 * 30, 3, 7, 3, 8, plan(2).bytes / 2);
    assert!(two.k > 1, "the budget makes two trajectories checkpoint");
    let three = sdpf::cpu::plan_memory(3 * 30, 3, 7, 3, 8, two.bytes);
    assert!(three.bytes > two.bytes, "three do not fit");
    let mut bk = CpuBackend::<f64>::new().with_memory_budget(two.bytes);
    assert_eq!(bk.max_trajectories(&p), 2);
    let (l0, g0, o0) = loss_and_grad(&mut CpuBackend::<f64>::new(), &p, &c.spec()).unwrap();
    let (l1, g1, o1) = loss_and_grad(&mut bk, &p, &c.spec()).unwrap();
    let e = rel(&g1, &g0);
    println!("budget groups of 2: gradient rel err {e:.2e}");
    assert!(e < 1e-12, "{e}");
    assert!((l1.total - l0.total).abs() <= 1e-12 * l0.total.abs().max(1.0));
    assert_eq!(o1.xhat, o0.xhat);
    assert!(
        bk.peak_tape_bytes() <= two.bytes,
        "the group's tape stays in the budget"
    );
    // the forward alone (two slots) fits all five trajectories in that budget
    bk.set_keep_tape(false);
    assert_eq!(bk.max_trajectories(&p), 5);
}

#[test]
fn cpu_group_errors_name_the_whole_problem_trajectory() {
    // trajectory 3 gets an observation far outside the model: its weights all underflow
    let mut c = Case::new(
        Model::Known(KnownLinear::paper(2, Proposal::Bootstrap)),
        4,
        3,
        3,
    );
    let m = 2;
    c.obs[(3 * c.t + 1) * m] = 1e30;
    let p = c.problem(10);
    let e = forward(&mut CpuBackend::<f32>::new().with_max_trajectories(2), &p).unwrap_err();
    match e {
        FilterError::Numerical { step, traj, .. } => assert_eq!((step, traj), (2, 3), "{e}"),
        e => panic!("expected a numerical failure, got {e}"),
    }
}

#[test]
fn gpu_groups_equal_the_whole_problem() {
    let Some(mut whole) = gpu_common::backend() else {
        return;
    };
    let d = 4;
    let data = simulate(&LinearSpec {
        d,
        t: 6,
        trajectories: 6,
        seed: 3,
    });
    let model = Model::Known(KnownLinear::paper(d, Proposal::Bootstrap));
    let p = Problem {
        model: &model,
        params: &[],
        obs: &data.observations,
        b: 6,
        t: 6,
        cfg: FilterConfig {
            n: 300,
            kappa: 0.5,
            alpha: 0.5,
            seed: 8,
            pl_block: 3,
        },
        prior: Prior::standard_normal(d),
    };
    let o0 = forward(&mut whole, &p).unwrap();
    // a budget that holds two trajectories' forward-only pass but not three
    let (_, two) = sdpf::gpu::backend::gpu_forward_bytes(2, 300, d, d, 6, 0);
    let mut grouped = gpu_common::backend_with(GpuOptions {
        memory_budget: Some(two as usize),
        ..Default::default()
    })
    .unwrap();
    grouped.set_keep_tape(false);
    assert_eq!(grouped.max_trajectories(&p), 2);
    grouped.set_keep_tape(true);
    // the taped pass of one trajectory does not fit that budget
    assert_eq!(grouped.max_trajectories(&p), 1);
    let o1 = forward(&mut grouped, &p).unwrap();
    assert_eq!(o0.logz, o1.logz);
    assert_eq!(o0.xhat, o1.xhat);
    // and the CPU path, whole, agrees with the grouped GPU run as it does with the whole one
    let oc = forward(&mut CpuBackend::<f32>::new(), &p).unwrap();
    let e = rel(&o1.logz, &oc.logz);
    println!("grouped GPU vs CPU log Zhat rel err {e:.2e}");
    assert!(e < 1e-4, "{e}");

    // NF-DPF gradient of every loss, grouped vs whole on the GPU path
    let c = Case::new(nf_model(3, 2, false), 5, 6, 5);
    let p = c.problem(64);
    let (l0, g0, _) = loss_and_grad(&mut whole, &p, &c.spec()).unwrap();
    // the GPU path's gradient slots (padded weight rows), as max_trajectories counts them
    let np = sdpf::gpu::backend::grad_layout(&c.model).len;
    let (_, two) = sdpf::gpu::backend::gpu_buffer_bytes(2, 64, 3, 2, 6, np);
    let mut grouped = gpu_common::backend_with(GpuOptions {
        memory_budget: Some(two as usize),
        ..Default::default()
    })
    .unwrap();
    assert_eq!(grouped.max_trajectories(&p), 2);
    let (l1, g1, _) = loss_and_grad(&mut grouped, &p, &c.spec()).unwrap();
    let e = rel(&g1, &g0);
    println!(
        "GPU NF-DPF grouped vs whole: gradient rel err {e:.2e}, total {} vs {}",
        l1.total, l0.total
    );
    assert!(e < 1e-5, "{e}");
    assert!(((l1.total - l0.total) / l0.total).abs() < 1e-6);
}
