//! The run axis: R independent runs filtered and differentiated side by side on the GPU path
//! give each run what it gets alone (on the GPU path, and on the CPU path up to the parity
//! tolerance of tests/gpu/filter.rs); a numerical failure of one run leaves the others as alone;
//! batched training equals training each run alone.
use crate::common;
use crate::gpu_common;
use sdpf::cpu::CpuBackend;
use sdpf::data::linear::{simulate, LinearSpec};
use sdpf::filter::{
    loss_and_grad, loss_and_grad_runs, Backend, FilterConfig, FilterError, Labels, LossSpec,
    LossValues, Prior, Run, Runs,
};
use sdpf::gpu::{Field, GpuOptions};
use sdpf::model::{Model, NfDpf, NfDpfSpec};
use sdpf::train::{train, train_runs, Method, TrainConfig, TrainResult, TrainRun};

fn rel(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    gpu_common::rel_norm(a, b)
}

/// The loss values to compare (PL is NaN, not computed, where its weight is 0: compared as 0).
fn loss_vec(l: &LossValues) -> Vec<f64> {
    let pl = if l.pl.is_nan() { 0.0 } else { l.pl };
    vec![l.mse, l.elbo, pl, l.total]
}

struct RunData {
    params: Vec<f64>,
    obs: Vec<f32>,
    states: Vec<f32>,
    mask: Vec<bool>,
    prior: Prior,
    seed: u64,
    w: [f64; 3],
}

/// Four runs of one shape with their own parameters, data, labels, priors, seeds and weights.
fn four_runs(model: &Model, b: usize, t: usize) -> Vec<RunData> {
    let d = model.d();
    let weights = [
        [1.0, 0.0, 0.0],
        [1.0, 0.5, 0.0],
        [1.0, 0.0, 2.0],
        [0.3, 0.7, 1.5],
    ];
    (0..4)
        .map(|r| {
            let data = simulate(&LinearSpec {
                d,
                t,
                trajectories: b,
                seed: 20 + r as u64,
            });
            let states = data.full_states().unwrap().to_vec();
            let mask: Vec<bool> = (0..b * t).map(|i| (i + r) % (r + 2) == 0).collect();
            RunData {
                params: common::random_params(model, 40 + r as u64, 0.3),
                prior: Prior::uniform_box(&states, d),
                obs: data.observations,
                states,
                mask,
                seed: 1000 + 17 * r as u64,
                w: weights[r],
            }
        })
        .collect()
}

fn runs_of<'a>(model: &'a Model, rd: &'a [RunData], b: usize, t: usize, n: usize) -> Runs<'a> {
    Runs {
        model,
        b,
        t,
        cfg: FilterConfig {
            n,
            kappa: 0.5,
            alpha: 0.5,
            seed: 0,
            pl_block: 10,
        },
        runs: rd
            .iter()
            .map(|r| Run {
                params: &r.params,
                obs: &r.obs,
                prior: r.prior.clone(),
                seed: r.seed,
                model: None,
            })
            .collect(),
    }
}

fn specs(rd: &[RunData]) -> Vec<LossSpec<'_>> {
    rd.iter()
        .map(|r| LossSpec {
            labels: Some(Labels {
                states: &r.states,
                mask: &r.mask,
            }),
            w_mse: r.w[0],
            w_elbo: r.w[1],
            w_pl: r.w[2],
            batch: None,
        })
        .collect()
}

type Out = (LossValues, Vec<f64>, sdpf::filter::ForwardOut);

fn solo(bk: &mut dyn Backend, runs: &Runs, sp: &[LossSpec]) -> Vec<Result<Out, FilterError>> {
    (0..runs.runs.len())
        .map(|r| loss_and_grad(bk, &runs.problem(r), &sp[r]))
        .collect()
}

#[test]
fn batched_loss_and_grad_equals_each_run_alone() {
    batched_equals_alone(None, 602);
}

/// With the backward's gradient updates summed over subgroups (what hardware GPUs run) each
/// run's chunks are padded to whole workgroups, and a run's gradient still holds its own
/// particles' terms only.
#[test]
fn batched_runs_with_subgroup_sums_equal_each_run_alone() {
    batched_equals_alone(Some(true), 640);
}

/// `sg`: GpuOptions::subgroup_grads; `ncr`: the chunks each run should get.
fn batched_equals_alone(sg: Option<bool>, ncr: usize) {
    // chunks of several particles, as on a hardware GPU (a software adapter takes one particle
    // per chunk by default; this small model stays under llvmpipe's loop limit at two, and the
    // kernels would report it otherwise)
    let Some(mut gpu) = gpu_common::backend_with(GpuOptions {
        fill_garbage: true,
        max_chunk_len: Some(16),
        subgroup_grads: sg,
        ..Default::default()
    }) else {
        return;
    };
    if sg == Some(true) && !gpu_common::has_subgroups_or_skip(&gpu) {
        return;
    }
    // with subgroup sums the model of tests/gpu/filter.rs's subgroup test (every flow, both
    // kinds of hidden layer), whose one-run kernels the suite then compiles once
    let model = if sg == Some(true) {
        common::two_layer_model(false)
    } else {
        common::nf_model(2, 2, false)
    };
    // 3 x 401 particles per run: more than the 1024 chunks of one run, so chunks hold 2 particles
    // and the last chunk of each run holds 1 (a run's chunks must not reach into the next run)
    let (b, t, n) = (3, 12, 401);
    let rd = four_runs(&model, b, t);
    let runs = runs_of(&model, &rd, b, t, n);
    let sp = specs(&rd);
    let batched = loss_and_grad_runs(&mut gpu, &runs, &sp).unwrap();
    let (nr, nc) = gpu.chunks().unwrap();
    assert_eq!(
        (nr, nc),
        (4 * ncr, 2),
        "chunk partition (chunks, per chunk)"
    );
    // the batch's lineage, for the CPU to replay run by run: a single floating-point tie in
    // resampling makes a free-running trajectory diverge (see tests/gpu/filter.rs)
    let bb = 4 * b;
    let flags = gpu.read_u32(Field::Flags).unwrap();
    let anc: Vec<Vec<u32>> = (1..=t)
        .map(|s| gpu.read_u32(Field::Anc(s)).unwrap())
        .collect();
    let gpu_solo = solo(&mut gpu, &runs, &sp);
    let mut cpu_solo = Vec::new();
    let mut ties = 0;
    for r in 0..4 {
        let fl: Vec<u32> = (0..t)
            .flat_map(|s| flags[s * bb + r * b..s * bb + (r + 1) * b].to_vec())
            .collect();
        let an: Vec<Vec<u32>> = anc
            .iter()
            .map(|a| a[r * b * n..(r + 1) * b * n].to_vec())
            .collect();
        let mut cpu = CpuBackend::<f32>::new().with_replayed_resampling(fl, an);
        cpu_solo.push(loss_and_grad(&mut cpu, &runs.problem(r), &sp[r]));
        ties += cpu.replay_differences().0;
    }
    assert!(ties * 100 < 4 * b * n * t, "ties should be rare: {ties}");
    let mut cpu = CpuBackend::<f32>::new();
    let cpu_alone = solo(&mut cpu, &runs, &sp);
    let cpu_batched = loss_and_grad_runs(&mut cpu, &runs, &sp).unwrap();
    for r in 0..4 {
        let (lb, gb, fb) = batched[r].as_ref().unwrap();
        let (ls, gs, fs) = gpu_solo[r].as_ref().unwrap();
        let (lc, gc, fc) = cpu_solo[r].as_ref().unwrap();
        let (lcb, gcb, _) = cpu_batched[r].as_ref().unwrap();
        let (lca, gca, _) = cpu_alone[r].as_ref().unwrap();
        let e_gs = (
            rel(&loss_vec(lb), &loss_vec(ls)),
            rel(gb, gs),
            rel(&fb.xhat, &fs.xhat),
            rel(&fb.logz, &fs.logz),
        );
        let e_c = (
            rel(&loss_vec(lb), &loss_vec(lc)),
            rel(gb, gc),
            rel(&fb.xhat, &fc.xhat),
        );
        eprintln!(
            "run {r} weights {:?}: batched GPU vs GPU alone: loss {:.1e} grad {:.1e} xhat {:.1e} \
             logz {:.1e}; vs CPU alone on its lineage: loss {:.1e} grad {:.1e} xhat {:.1e}; \
             |grad| {:.3e}",
            rd[r].w,
            e_gs.0,
            e_gs.1,
            e_gs.2,
            e_gs.3,
            e_c.0,
            e_c.1,
            e_c.2,
            gc.iter().map(|v| v * v).sum::<f64>().sqrt()
        );
        assert!(
            e_gs.0 < 1e-6 && e_gs.1 < 1e-6 && e_gs.2 < 1e-6 && e_gs.3 < 1e-6,
            "run {r}: batched vs alone on the GPU path {e_gs:?}"
        );
        // on the same lineage only f32 arithmetic differs
        assert!(
            e_c.0 < 1e-5 && e_c.1 < 1e-5 && e_c.2 < 1e-5,
            "run {r}: batched GPU vs CPU on the same lineage {e_c:?}"
        );
        // the CPU path's batched call is the runs one after another
        assert_eq!(loss_vec(lcb), loss_vec(lca), "run {r}: CPU batched loss");
        assert_eq!(gcb, gca, "run {r}: CPU batched gradient");
    }
    // the runs really differ (a batch that gave every run run 0's result would fail here)
    let g0 = &batched[0].as_ref().unwrap().1;
    for (r, res) in batched.iter().enumerate().skip(1) {
        assert!(rel(&res.as_ref().unwrap().1, g0) > 1e-2, "run {r} vs run 0");
    }
}

#[test]
fn a_failing_run_leaves_the_others_as_alone() {
    let Some(mut gpu) = gpu_common::backend() else {
        return;
    };
    let model = common::nf_model(2, 2, true);
    let (b, t, n) = (2, 12, 32);
    let mut rd = four_runs(&model, b, t);
    // observations far out of reach: every particle's weight underflows to -inf at step 5 of
    // run 1's second trajectory
    let m = model.m();
    let at = (t + 4) * m;
    rd[1].obs[at..at + m].iter_mut().for_each(|v| *v = 1e30);
    let runs = runs_of(&model, &rd, b, t, n);
    let sp = specs(&rd);
    let batched = loss_and_grad_runs(&mut gpu, &runs, &sp).unwrap();
    let gpu_solo = solo(&mut gpu, &runs, &sp);
    for r in 0..4 {
        match (&batched[r], &gpu_solo[r]) {
            (Err(eb), Err(es)) => {
                assert_eq!(r, 1, "run {r} failed: {eb}");
                assert_eq!(eb.to_string(), es.to_string(), "the same failure as alone");
                match eb {
                    FilterError::Numerical { step, traj, .. } => {
                        assert_eq!((*step, *traj), (5, 1), "{eb}")
                    }
                    e => panic!("run 1: not a numerical failure: {e}"),
                }
            }
            (Ok((lb, gb, _)), Ok((ls, gs, _))) => {
                assert_ne!(r, 1, "run 1 should fail");
                let (el, eg) = (rel(&loss_vec(lb), &loss_vec(ls)), rel(gb, gs));
                eprintln!("run {r} beside a failing run: loss rel {el:.1e}, gradient rel {eg:.1e}");
                assert!(el < 1e-6 && eg < 1e-6, "run {r}: {el} {eg}");
                assert!(gb.iter().all(|v| v.is_finite()));
            }
            (b, s) => panic!(
                "run {r}: batched {:?} vs alone {:?}",
                b.as_ref().err(),
                s.as_ref().err()
            ),
        }
    }
}

fn tiny_training(d: usize, seed: u64, method: Method, ratio: f64, lambda: f64) -> TrainConfig {
    TrainConfig {
        method,
        ratio,
        lambda,
        iterations: 6,
        lr: 0.01,
        batch: 4,
        filter: FilterConfig {
            n: 8,
            kappa: 0.5,
            alpha: 0.5,
            seed,
            pl_block: 5,
        },
        val_every: 2,
        patience: 0,
        seed: seed + d as u64,
        ..Default::default()
    }
}

#[test]
fn batched_training_equals_each_run_trained_alone() {
    let Some(mut gpu) = gpu_common::backend() else {
        return;
    };
    let d = 2;
    let mut spec = NfDpfSpec::new(d, d);
    spec.hidden = vec![6];
    let nf = NfDpf::new(spec);
    let model = Model::Nf(nf.clone());
    // two seeds' data sets (10 trajectories of 10 steps: 6 train, 2 validation, 2 test)
    let sets: Vec<_> = (0..2u64)
        .map(|s| {
            let data = simulate(&LinearSpec {
                d,
                t: 10,
                trajectories: 10,
                seed: s,
            });
            let parts = data.split(&[3, 1, 1]);
            let prior = Prior::uniform_box(parts[0].full_states().unwrap(), d);
            (parts, prior)
        })
        .collect();
    let cfgs = [
        (0, Method::Dpf, 0.5, 0.0),
        (0, Method::SdpfElbo, 0.1, 1.0),
        (1, Method::SdpfPl, 0.1, 0.1),
        (1, Method::SdpfElbo, 1.0, 1e-2),
        (0, Method::SdpfPl, 1.0, 1.0),
    ];
    let runs: Vec<TrainRun> = cfgs
        .iter()
        .map(|&(s, method, ratio, lambda)| TrainRun {
            params: nf.init_params(s).iter().map(|&v| v as f64).collect(),
            train: &sets[s as usize].0[0],
            val: &sets[s as usize].0[1],
            prior: &sets[s as usize].1,
            cfg: tiny_training(d, s, method, ratio, lambda),
        })
        .collect();
    let mut calls = 0;
    let batched = train_runs(&mut gpu, &model, runs.clone(), &mut |_, _, _, _| calls += 1).unwrap();
    assert_eq!(calls, 5 * 6, "one progress call per run and iteration");
    for (r, run) in runs.iter().enumerate() {
        let alone: TrainResult = train(
            &mut gpu,
            &model,
            run.params.clone(),
            run.train,
            run.val,
            run.prior,
            &run.cfg,
            &mut |_, _, _| {},
        )
        .unwrap();
        let b = batched[r].as_ref().unwrap();
        let curve = |x: &TrainResult| x.curve.iter().map(|c| c.val_rmse).collect::<Vec<_>>();
        let losses = |x: &TrainResult| x.curve[1..].iter().map(|c| c.loss).collect::<Vec<_>>();
        let (ec, el, ep) = (
            rel(&curve(b), &curve(&alone)),
            rel(&losses(b), &losses(&alone)),
            rel(&b.best_params, &alone.best_params),
        );
        eprintln!(
            "run {r} {:?}: val RMSE {:.4} -> {:.4} (alone {:.4} -> {:.4}); curve rel {ec:.1e}, \
             losses rel {el:.1e}, best params rel {ep:.1e}",
            cfgs[r],
            b.initial_val_rmse,
            b.best_val_rmse,
            alone.initial_val_rmse,
            alone.best_val_rmse
        );
        assert_eq!(b.curve.len(), 4, "validations at 0, 2, 4, 6");
        assert_eq!(b.iterations_run, alone.iterations_run);
        assert_eq!(b.best_iter, alone.best_iter, "run {r}: best iteration");
        assert!(
            ec < 1e-6 && el < 1e-6 && ep < 1e-6,
            "run {r}: {ec} {el} {ep}"
        );
        let last = b.curve.last().unwrap().val_rmse;
        assert!(last != b.initial_val_rmse, "run {r} did not train");
    }
}

fn sweep_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("sdpf-runs-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn batched_sweep_equals_one_run_at_a_time_and_resumes() {
    use sdpf::backend::{BackendChoice, BackendOptions};
    use sdpf::experiment::linear::{run_sweep_batched, LinearConfig};
    if gpu_common::backend().is_none() {
        return;
    }
    let cfg = LinearConfig {
        dims: vec![2],
        ratios: vec![0.01, 1.0],
        seeds: vec![0, 1],
        lambdas: vec![1.0, 1e-2],
        particles: 8,
        iterations: 4,
        val_every: 2,
        trajectories: 10,
        steps: 10,
        hidden: vec![6],
        lr: 5e-3,
        patience: 0,
        clip: 0.0,
        warmup: 0,
        ..LinearConfig::paper()
    };
    let be = BackendOptions {
        backend: BackendChoice::Gpu,
        ..Default::default()
    };
    let (one, batched) = (sweep_dir("one"), sweep_dir("batched"));
    let alone = run_sweep_batched(&cfg, &one, &be, 1, &mut |_, _, _, _| {}).unwrap();
    // 20 runs in batches of 7, 7 and 6: batches cross from seed 0's runs into seed 1's
    let mut fresh = 0;
    let side = run_sweep_batched(&cfg, &batched, &be, 7, &mut |_, _, _, reused| {
        fresh += !reused as usize
    })
    .unwrap();
    assert_eq!((alone.runs.len(), fresh), (20, 20));
    let check = |rep: &sdpf::experiment::types::SweepReport, what: &str| {
        for (a, b) in rep.runs.iter().zip(&alone.runs) {
            assert_eq!(a.key, b.key);
            let va: Vec<f64> = a.curve.iter().map(|c| c.val_rmse).collect();
            let vb: Vec<f64> = b.curve.iter().map(|c| c.val_rmse).collect();
            let e = (
                ((a.test_rmse - b.test_rmse) / b.test_rmse).abs(),
                rel(&va, &vb),
            );
            assert!(e.0 < 1e-6 && e.1 < 1e-6, "{what} {}: {e:?}", a.key.id());
            assert!(a.test_rmse.is_finite());
        }
    };
    check(&side, "batched");
    // resume: three unfinished runs, apart in the sweep, make one new batch; the others are
    // neither retrained nor rewritten
    let runs = batched.join("runs");
    let mut files: Vec<_> = std::fs::read_dir(&runs)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    for i in [1, 8, 15] {
        std::fs::remove_file(&files[i]).unwrap();
    }
    let mtimes: Vec<_> = files
        .iter()
        .filter(|p| p.exists())
        .map(|p| (p.clone(), std::fs::metadata(p).unwrap().modified().unwrap()))
        .collect();
    let mut retrained = 0;
    let resumed = run_sweep_batched(&cfg, &batched, &be, 7, &mut |_, _, _, reused| {
        retrained += !reused as usize
    })
    .unwrap();
    assert_eq!(retrained, 3);
    for (p, t) in mtimes {
        assert_eq!(
            std::fs::metadata(&p).unwrap().modified().unwrap(),
            t,
            "{p:?}"
        );
    }
    check(&resumed, "resumed");
    let _ = std::fs::remove_dir_all(&one);
    let _ = std::fs::remove_dir_all(&batched);
}
