//! `cargo bench`: forward and forward+backward (ELBO) of the filter on the CPU path (and the GPU
//! path where an adapter exists), known linear-Gaussian model and NF-DPF, d = 10, T = 100.
//! `sdpf bench` runs the full matrix with particle-steps per second and memory.
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use sdpf::backend::{self, BackendChoice, BackendOptions};
use sdpf::data::linear::{simulate, LinearSpec};
use sdpf::filter::{forward, loss_and_grad, FilterConfig, LossSpec, Prior, Problem};
use sdpf::model::{KnownLinear, Model, NfDpf, NfDpfSpec, Proposal};

fn bench(c: &mut Criterion) {
    let (d, t, b) = (10, 100, 32);
    let data = simulate(&LinearSpec {
        d,
        t,
        trajectories: b,
        seed: 0,
    });
    let nf = NfDpf::new(NfDpfSpec::new(d, d));
    let nf_params: Vec<f64> = nf.init_params(0).iter().map(|&v| v as f64).collect();
    let models = [
        (
            "known",
            Model::Known(KnownLinear::paper(d, Proposal::Bootstrap)),
            vec![],
        ),
        ("nf", Model::Nf(nf), nf_params),
    ];
    let mut group = c.benchmark_group("filter");
    group.sample_size(10);
    for choice in [BackendChoice::Cpu, BackendChoice::Gpu] {
        let Ok(mut bk) = backend::make(
            &BackendOptions {
                backend: choice,
                ..Default::default()
            },
            true,
        ) else {
            eprintln!("{choice:?}: no backend here, skipped");
            continue;
        };
        for (name, model, params) in &models {
            let sizes: &[usize] = if *name == "nf" {
                &[100, 1000]
            } else {
                &[1000, 10000]
            };
            for &n in sizes {
                let pr = Problem {
                    model,
                    params,
                    obs: &data.observations,
                    b,
                    t,
                    cfg: FilterConfig {
                        n,
                        kappa: 1.0,
                        alpha: 0.5,
                        seed: 1,
                        pl_block: 10,
                    },
                    prior: Prior::standard_normal(d),
                };
                group.throughput(Throughput::Elements((n * b * t) as u64));
                let id = format!("{choice:?}/{name}/forward");
                group.bench_with_input(BenchmarkId::new(id, n), &n, |bch, _| {
                    bch.iter(|| forward(bk.as_mut(), &pr).unwrap())
                });
                let spec = LossSpec {
                    labels: None,
                    w_mse: 0.0,
                    w_elbo: 1.0,
                    w_pl: 0.0,
                    batch: None,
                };
                let id = format!("{choice:?}/{name}/forward+backward");
                group.bench_with_input(BenchmarkId::new(id, n), &n, |bch, _| {
                    bch.iter(|| loss_and_grad(bk.as_mut(), &pr, &spec).unwrap())
                });
            }
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
