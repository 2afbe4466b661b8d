//! Whole-filter agreement between the GPU backend and CpuBackend::<f32>: same seed, same noise,
//! so the same log Zhat, estimates and ancestors (except at floating-point ties), and the same
//! gradients of every loss.
use crate::common;
use crate::gpu_common;

use sdpf::cpu::CpuBackend;
use sdpf::data::linear::{simulate, LinearSpec};
use sdpf::filter::{
    forward, forward_taped, loss_and_grad, Backend, FilterConfig, Labels, LossSpec, Prior, Problem,
};
use sdpf::gpu::{Field, GpuBackend, GpuOptions};
use sdpf::model::{KnownLinear, Model, NfDpf, NfDpfSpec, Proposal};

fn cfg(n: usize, kappa: f64, seed: u64) -> FilterConfig {
    FilterConfig {
        n,
        kappa,
        alpha: 0.5,
        seed,
        pl_block: 10,
    }
}

struct Cmp {
    logz: f64,
    xhat: f64,
    elbo: f64,
    anc_diff: usize,
    anc_total: usize,
}

fn compare_forward(gpu: &mut GpuBackend, p: &Problem) -> Cmp {
    let mut cpu = CpuBackend::<f32>::new();
    let t0 = std::time::Instant::now();
    // taped: the ancestors of every step are compared below
    let oc = forward_taped(&mut cpu, p).unwrap();
    let tc = t0.elapsed().as_secs_f64();
    let t0 = std::time::Instant::now();
    let og = forward_taped(gpu, p).unwrap();
    let tg = t0.elapsed().as_secs_f64();
    let rel = |a: &[f64], b: &[f64]| gpu_common::rel_norm(a, b);
    let elbo = |o: &sdpf::filter::ForwardOut| -o.logz.iter().sum::<f64>() / o.logz.len() as f64;
    let (ec, eg) = (elbo(&oc), elbo(&og));
    let mut anc_diff = 0;
    let mut anc_total = 0;
    for t in 1..=p.t {
        let ag = gpu.read_u32(Field::Anc(t)).unwrap();
        let ac = cpu.ancestors(t);
        anc_total += ac.len();
        anc_diff += ag.iter().zip(ac).filter(|(a, b)| a != b).count();
    }
    let c = Cmp {
        logz: rel(&og.logz, &oc.logz),
        xhat: rel(&og.xhat, &oc.xhat),
        elbo: ((eg - ec) / ec).abs(),
        anc_diff,
        anc_total,
    };
    eprintln!(
        "{} B={} N={} T={}: ELBO cpu {ec:.6} gpu {eg:.6} (rel {:.2e}); log Zhat rel {:.2e}; \
         xhat rel {:.2e}; ancestors differing {}/{}; resampled cpu {} gpu {}; cpu {tc:.2}s gpu {tg:.2}s",
        p.model.name(),
        p.b,
        p.cfg.n,
        p.t,
        c.elbo,
        c.logz,
        c.xhat,
        c.anc_diff,
        c.anc_total,
        oc.resampled,
        og.resampled
    );
    c
}

#[test]
fn gpu_known_forward_matches_cpu() {
    let Some(mut gpu) = gpu_common::backend() else {
        return;
    };
    let data = simulate(&LinearSpec {
        d: 10,
        t: 50,
        trajectories: 8,
        seed: 3,
    });
    for prop in [Proposal::Bootstrap, Proposal::Optimal] {
        let model = Model::Known(KnownLinear::paper(10, prop));
        let p = Problem {
            model: &model,
            params: &[],
            obs: &data.observations,
            b: 8,
            t: 50,
            cfg: cfg(1000, 0.5, 11),
            prior: Prior::standard_normal(10),
        };
        // without resampling there are no ties: everything agrees to f32 rounding
        let mut p0 = p.clone();
        p0.cfg.kappa = 0.0;
        let c = compare_forward(&mut gpu, &p0);
        assert!(c.elbo < 1e-4 && c.logz < 1e-4 && c.xhat < 1e-4);
        assert_eq!(c.anc_diff, 0);
        // with resampling, the first floating-point tie of a trajectory makes it diverge
        let c = compare_forward(&mut gpu, &p);
        assert!(c.elbo < 2e-3, "ELBO rel {}", c.elbo);
    }
}

fn nf_problem_params(model: &Model, seed: u64) -> Vec<f64> {
    common::random_params(model, seed, 0.08)
}

#[test]
fn gpu_nf_forward_matches_cpu() {
    let Some(mut gpu) = gpu_common::backend() else {
        return;
    };
    // B = 4: on a software adapter each particle keeps its own gradient slice (one particle
    // per backward chunk), so at B = 8 the pass would run in trajectory groups and the tape
    // read back below would hold only the last group
    let (d, t, b, n) = (10, 100, 4, 1000);
    let data = simulate(&LinearSpec {
        d,
        t,
        trajectories: b,
        seed: 5,
    });
    let model = Model::Nf(NfDpf::new(NfDpfSpec::new(d, d)));
    let params = nf_problem_params(&model, 9);
    let states = data.full_states().unwrap();
    let p = Problem {
        model: &model,
        params: &params,
        obs: &data.observations,
        b,
        t,
        cfg: cfg(n, 0.5, 21),
        prior: Prior::uniform_box(states, d),
    };
    assert_eq!(gpu.max_trajectories(&p), b, "one pass holds the problem");
    let c = compare_forward(&mut gpu, &p);
    // Free-running, the first floating-point tie of a trajectory makes it diverge (see
    // gpu_divergence_diagnostic); the ELBO then agrees only to Monte Carlo accuracy.
    assert!(c.elbo < 2e-3, "ELBO rel {}", c.elbo);
    // On the same lineage (the CPU replays the GPU's resampling decisions and ancestors) the
    // two backends must give the same numbers to 1e-4; count where the CPU's own systematic
    // choice differed (ties).
    let og = forward_taped(&mut gpu, &p).unwrap();
    let flags = gpu.read_u32(Field::Flags).unwrap();
    let anc: Vec<Vec<u32>> = (1..=t)
        .map(|s| gpu.read_u32(Field::Anc(s)).unwrap())
        .collect();
    let mut cpu = CpuBackend::<f32>::new().with_replayed_resampling(flags, anc);
    let oc = forward(&mut cpu, &p).unwrap();
    let (anc_diff, flag_diff) = cpu.replay_differences();
    let elbo = |o: &sdpf::filter::ForwardOut| -o.logz.iter().sum::<f64>() / o.logz.len() as f64;
    let e_rel = ((elbo(&og) - elbo(&oc)) / elbo(&oc)).abs();
    let lz = gpu_common::rel_norm(&og.logz, &oc.logz);
    let xh = gpu_common::rel_norm(&og.xhat, &oc.xhat);
    eprintln!(
        "same lineage: ELBO rel {e_rel:.2e}, log Zhat rel {lz:.2e}, xhat rel {xh:.2e}; \
         CPU's own choice differed at {anc_diff} of {} ancestors and {flag_diff} of {} flags",
        b * n * t,
        b * t
    );
    assert!(
        e_rel < 1e-4 && lz < 1e-4 && xh < 1e-4,
        "same-lineage agreement"
    );
    assert!(
        anc_diff * 100 < b * n * t,
        "ties should be rare: {anc_diff}"
    );
    // without resampling (no ties) the whole run agrees to f32 rounding
    let mut p0 = p.clone();
    p0.cfg.kappa = 0.0;
    p0.cfg.n = 100;
    p0.t = 20;
    let obs: Vec<f32> = (0..b)
        .flat_map(|bi| data.observations[bi * t * d..(bi * t + 20) * d].to_vec())
        .collect();
    p0.obs = &obs;
    let c = compare_forward(&mut gpu, &p0);
    assert!(
        c.elbo < 1e-4 && c.logz < 1e-4 && c.xhat < 1e-4,
        "no-resampling agreement"
    );
}

fn grad_case(model: &Model, params: &[f64], label: &str) {
    grad_case_with(model, params, label, Default::default())
}

fn grad_case_with(model: &Model, params: &[f64], label: &str, opts: GpuOptions) {
    let sg = opts.subgroup_grads == Some(true);
    let Some(mut gpu) = gpu_common::backend_with(GpuOptions {
        fill_garbage: true,
        ..opts
    }) else {
        return;
    };
    if sg && !gpu_common::has_subgroups_or_skip(&gpu) {
        return;
    }
    let (d, t, b, n) = (model.d(), 12, 3, 100);
    let data = simulate(&LinearSpec {
        d,
        t,
        trajectories: b,
        seed: 8,
    });
    let states = data.full_states().unwrap();
    let mask: Vec<bool> = (0..b * t).map(|i| i % 3 == 0).collect();
    let p = Problem {
        model,
        params,
        obs: &data.observations,
        b,
        t,
        cfg: cfg(n, 0.5, 4),
        prior: Prior::uniform_box(states, d),
    };
    for (name, w) in [
        ("MSE", [1.0, 0.0, 0.0]),
        ("ELBO", [0.0, 1.0, 0.0]),
        ("PL", [0.0, 0.0, 1.0]),
    ] {
        let spec = LossSpec {
            labels: Some(Labels {
                states,
                mask: &mask,
            }),
            w_mse: w[0],
            w_elbo: w[1],
            w_pl: w[2],
            batch: None,
        };
        let mut cpu = CpuBackend::<f32>::new();
        let (lc, gc, _) = loss_and_grad(&mut cpu, &p, &spec).unwrap();
        let (lg, gg, _) = loss_and_grad(&mut gpu, &p, &spec).unwrap();
        let r = gpu_common::rel_norm(&gg, &gc);
        let norm = gc.iter().map(|v| v * v).sum::<f64>().sqrt();
        eprintln!(
            "{label} {name}: loss cpu {:.6} gpu {:.6}; |grad| {norm:.4e}; rel diff {r:.2e}",
            lc.total, lg.total
        );
        assert!(
            ((lg.total - lc.total) / lc.total).abs() < 1e-4,
            "{name} loss"
        );
        assert!(r < 1e-3, "{label} {name} gradient rel {r}");
    }
}

#[test]
fn gpu_nf_gradients_match_cpu() {
    // every loss at a small width (the default d = 10 model's gradient: below). The shape of
    // tests/gpu/runs.rs and train.rs (d = m = 2, one hidden layer of 6), so the suite compiles
    // its kernels once; odd D and D != M are the stage tests' (3, 2)
    let model = common::nf_model(2, 2, false);
    let params = nf_problem_params(&model, 2);
    grad_case(&model, &params, "nf-dpf");
}

#[test]
fn gpu_bootstrap_dpf_gradients_match_cpu() {
    // two hidden layers (the one-layer bootstrap DPF is tests/gpu/runs.rs's)
    let model = common::two_layer_model(true);
    let params = nf_problem_params(&model, 3);
    grad_case(&model, &params, "bootstrap-dpf");
}

/// The backward's gradient updates summed over subgroups (lib/gacc_sg.wgsl: what hardware GPUs
/// run) give the CPU's gradient too: a model with every flow and both kinds of hidden layer.
#[test]
fn gpu_nf_gradients_match_cpu_with_subgroup_sums() {
    let model = common::two_layer_model(false);
    let params = nf_problem_params(&model, 5);
    let opts = GpuOptions {
        subgroup_grads: Some(true),
        ..Default::default()
    };
    grad_case_with(&model, &params, "nf-dpf, subgroup sums", opts);
}

#[test]
fn gpu_known_backward_runs() {
    let Some(mut gpu) = gpu_common::backend() else {
        return;
    };
    let model = Model::Known(KnownLinear::paper(4, Proposal::Optimal));
    let data = simulate(&LinearSpec {
        d: 4,
        t: 10,
        trajectories: 2,
        seed: 1,
    });
    let p = Problem {
        model: &model,
        params: &[],
        obs: &data.observations,
        b: 2,
        t: 10,
        cfg: cfg(64, 1.0, 2),
        prior: Prior::standard_normal(4),
    };
    let spec = LossSpec {
        w_elbo: 1.0,
        w_pl: 1.0,
        ..Default::default()
    };
    let mut cpu = CpuBackend::<f32>::new();
    let (lc, gc, _) = loss_and_grad(&mut cpu, &p, &spec).unwrap();
    let (lg, gg, _) = loss_and_grad(&mut gpu, &p, &spec).unwrap();
    assert!(gc.is_empty() && gg.is_empty());
    assert!(
        ((lg.pl - lc.pl) / lc.pl).abs() < 1e-4,
        "PL {} vs {}",
        lg.pl,
        lc.pl
    );
    assert!(gpu.name().starts_with("gpu"));
}

/// Where each trajectory first resamples differently (run with --ignored --nocapture).
#[test]
#[ignore]
fn gpu_divergence_diagnostic() {
    let Some(mut gpu) = gpu_common::backend() else {
        return;
    };
    let data = simulate(&LinearSpec {
        d: 10,
        t: 50,
        trajectories: 8,
        seed: 3,
    });
    let model = Model::Known(KnownLinear::paper(10, Proposal::Bootstrap));
    let p = Problem {
        model: &model,
        params: &[],
        obs: &data.observations,
        b: 8,
        t: 50,
        cfg: cfg(1000, 0.5, 11),
        prior: Prior::standard_normal(10),
    };
    let mut cpu = CpuBackend::<f32>::new();
    forward_taped(&mut cpu, &p).unwrap();
    forward_taped(&mut gpu, &p).unwrap();
    for b in 0..8 {
        let mut first = None;
        for t in 1..=50 {
            let ag = gpu.read_u32(Field::Anc(t)).unwrap();
            let ac = cpu.ancestors(t);
            let nd = (0..1000)
                .filter(|&i| ag[b * 1000 + i] != ac[b * 1000 + i])
                .count();
            if nd > 0 && first.is_none() {
                first = Some((t, nd));
            }
        }
        eprintln!("traj {b}: first step with differing ancestors (step, count): {first:?}");
    }
}

/// The default NF-DPF (d = 10, width 32) with the backward's default chunks of several
/// particles: llvmpipe's loop limit (Mesa 22; Mesa 25 has none) once cut such chunks short and
/// gave a gradient 52-77% off, silently (examples/nf_grad_check.rs); the generated flows loop
/// 512 times per particle at this width (one loop over each coupling's hidden units). A chunk
/// forced past Mesa 22's limit (1024 particles) is reported there, and right where the adapter
/// has no limit: never returned wrong.
#[test]
fn gpu_nf_default_width_gradient_and_loop_limit() {
    let Some(mut gpu) = gpu_common::backend() else {
        return;
    };
    let (d, t, b, n) = (10, 2, 8, 512);
    let model = Model::Nf(NfDpf::new(NfDpfSpec::new(d, d)));
    let params = nf_problem_params(&model, 2);
    let data = simulate(&LinearSpec {
        d,
        t,
        trajectories: b,
        seed: 8,
    });
    let states = data.full_states().unwrap();
    let p = Problem {
        model: &model,
        params: &params,
        obs: &data.observations,
        b,
        t,
        cfg: cfg(n, 0.5, 4),
        prior: Prior::uniform_box(states, d),
    };
    let spec = LossSpec {
        labels: None,
        w_mse: 0.0,
        w_elbo: 1.0,
        w_pl: 0.0,
        batch: None,
    };
    let (_, gc, _) = loss_and_grad(&mut CpuBackend::<f32>::new(), &p, &spec).unwrap();
    let (_, gg, _) = loss_and_grad(&mut gpu, &p, &spec).unwrap();
    let r = gpu_common::rel_norm(&gg, &gc);
    eprintln!(
        "default NF-DPF, chunks {:?}: gradient rel diff {r:.2e}",
        gpu.chunks()
    );
    assert!(r < 1e-3, "gradient rel {r}");
    assert!(gpu.chunks().unwrap().1 > 1, "chunks {:?}", gpu.chunks());
    // grown chunks of 100 particles (about 51,300 loop iterations per thread, within Mesa 22's
    // limit of 65,535): the same gradient
    let mut grown = gpu_common::backend_with(GpuOptions {
        max_chunk_len: Some(100),
        max_chunks: Some(4096 / 100 + 1),
        ..Default::default()
    })
    .expect("the adapter found above");
    let (_, gw, _) = loss_and_grad(&mut grown, &p, &spec).unwrap();
    assert_eq!(grown.chunks().unwrap().1, 100, "{:?}", grown.chunks());
    let r = gpu_common::rel_norm(&gw, &gc);
    eprintln!("chunks of 100: gradient rel diff {r:.2e}");
    assert!(r < 1e-3, "gradient rel {r}");
    // chunks of 1024 particles: about 5.2e5 loop iterations per thread
    let mut long = gpu_common::backend_with(GpuOptions {
        fill_garbage: true,
        max_chunk_len: Some(1024),
        max_chunks: Some(4),
        ..Default::default()
    })
    .expect("the adapter found above");
    match loss_and_grad(&mut long, &p, &spec) {
        Err(e) => {
            // only an adapter with a loop limit may refuse, and it must say why
            let e = e.to_string();
            eprintln!("{e}");
            assert!(long.adapter_is_software(), "{e}");
            assert!(
                e.contains("propose_weigh_bwd") && e.contains("65535"),
                "{e}"
            );
        }
        Ok((_, gl, _)) => {
            let r = gpu_common::rel_norm(&gl, &gc);
            eprintln!("chunks of 1024 (no loop limit): gradient rel diff {r:.2e}");
            assert!(r < 1e-3, "gradient rel {r}");
        }
    }
}
