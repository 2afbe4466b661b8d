//! Throughput of the GPU path vs the CPU path in the same run (particle-steps per second,
//! forward and forward+backward), with per-stage GPU timings from timestamp queries.
//! `cargo test --release --test gpu bench:: -- --ignored --nocapture`; SDPF_BENCH_N="100,1000"
//! picks the particle counts.
use crate::common;
use crate::gpu_common;

use sdpf::cpu::CpuBackend;
use sdpf::data::linear::{simulate, LinearSpec};
use sdpf::filter::{forward, loss_and_grad, Backend, FilterConfig, LossSpec, Prior, Problem};
use sdpf::gpu::GpuOptions;
use sdpf::model::{KnownLinear, Model, NfDpf, NfDpfSpec, Proposal};
use std::time::Instant;

fn time<B: Backend>(bk: &mut B, p: &Problem, spec: &LossSpec) -> (f64, f64) {
    let t0 = Instant::now();
    forward(bk, p).unwrap();
    let tf = t0.elapsed().as_secs_f64();
    let t0 = Instant::now();
    loss_and_grad(bk, p, spec).unwrap();
    (tf, t0.elapsed().as_secs_f64())
}

#[test]
#[ignore]
fn gpu_bench_throughput() {
    let Some(mut gpu) = gpu_common::backend_with(GpuOptions {
        profile: true,
        ..Default::default()
    }) else {
        return;
    };
    eprintln!("{}", gpu.name());
    let ns: Vec<usize> = std::env::var("SDPF_BENCH_N")
        .unwrap_or_else(|_| "100,1000,10000".into())
        .split(',')
        .map(|s| s.trim().parse().unwrap())
        .collect();
    let d = 10;
    let known = Model::Known(KnownLinear::paper(d, Proposal::Bootstrap));
    let nf = Model::Nf(NfDpf::new(NfDpfSpec::new(d, d)));
    let nf_params = common::random_params(&nf, 1, 0.05);
    let spec = LossSpec {
        w_elbo: 1.0,
        ..Default::default()
    };
    for (model, params, b) in [(&known, vec![], 32usize), (&nf, nf_params, 8)] {
        for &n in &ns {
            // fewer steps for the large runs keep lavapipe's share of the run in minutes
            let t = if model.n_params() > 0 {
                (2_000_000 / (n * b)).clamp(2, 100)
            } else {
                (20_000_000 / (n * b)).clamp(5, 100)
            };
            let data = simulate(&LinearSpec {
                d,
                t,
                trajectories: b,
                seed: 1,
            });
            let p = Problem {
                model,
                params: &params,
                obs: &data.observations,
                b,
                t,
                cfg: FilterConfig {
                    n,
                    kappa: 0.5,
                    alpha: 0.5,
                    seed: 2,
                    pl_block: 10,
                },
                prior: Prior::standard_normal(d),
            };
            let ps = (n * b * t) as f64;
            let (cf, cb) = time(&mut CpuBackend::<f32>::new(), &p, &spec);
            gpu.reset_profile();
            let (gf, gb) = time(&mut gpu, &p, &spec);
            eprintln!(
                "{:<24} d={d} B={b:<3} T={t:<3} N={n:<6}: forward cpu {:.3e} gpu {:.3e} \
                 particle-steps/s; fwd+bwd cpu {:.3e} gpu {:.3e}",
                model.name(),
                ps / cf,
                ps / gf,
                ps / cb,
                ps / gb
            );
            let prof = gpu.profile();
            let total: f64 = prof.iter().map(|x| x.1).sum();
            let line: Vec<String> = prof
                .iter()
                .map(|(s, sec, c)| format!("{s} {:.1} ms/{c}", sec * 1e3))
                .collect();
            eprintln!(
                "    gpu stages (2 forwards + 1 backward, {:.3}s): {}",
                total,
                line.join(", ")
            );
        }
    }
}
