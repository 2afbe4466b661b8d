//! Resident memory over many GPU-path passes (alternating shapes, as training with validation
//! does): `cargo run --release --example gpu_mem [passes] [nf]`; SAME_SHAPE=1 keeps one shape,
//! FWD_ONLY=1 runs forward passes only, TRIM=1 calls glibc's malloc_trim before each report (to
//! tell memory still held from memory freed but kept by the allocator), SMAPS=1 prints the
//! largest resident mappings at the end.
use sdpf::data::linear::{simulate, LinearSpec};
use sdpf::filter::{forward, loss_and_grad, FilterConfig, LossSpec, Prior, Problem};
use sdpf::gpu::{GpuBackend, GpuOptions};
use sdpf::model::{KnownLinear, Model, NfDpf, NfDpfSpec, Proposal};

extern "C" {
    fn malloc_trim(pad: usize) -> i32;
}

fn rss_mb() -> f64 {
    sdpf::bench::read_status("VmRSS:").unwrap_or(0) as f64 / 1048576.0
}

fn main() {
    let passes: usize = std::env::args()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or(200);
    let mut gpu = GpuBackend::new(&GpuOptions::default()).expect("GPU adapter");
    let d = 2;
    // `nf` as the second argument: the NF-DPF (slow on software adapters); else the known model
    let model = if std::env::args().nth(2).as_deref() == Some("nf") {
        Model::Nf(NfDpf::new(NfDpfSpec::new(d, d)))
    } else {
        Model::Known(KnownLinear::paper(d, Proposal::Bootstrap))
    };
    let params: Vec<f64> = match &model {
        Model::Nf(nf) => nf.init_params(0).iter().map(|&v| v as f64).collect(),
        _ => vec![],
    };
    let data = simulate(&LinearSpec {
        d,
        t: 100,
        trajectories: 30,
        seed: 0,
    });
    let spec = LossSpec {
        w_elbo: 1.0,
        ..Default::default()
    };
    for i in 0..passes {
        let same = std::env::var("SAME_SHAPE").is_ok();
        let b = if i % 5 == 4 && !same { 10 } else { 30 };
        let p = Problem {
            model: &model,
            params: &params,
            obs: &data.observations[..b * 100 * d],
            b,
            t: 100,
            cfg: FilterConfig {
                n: 16,
                seed: i as u64,
                ..Default::default()
            },
            prior: Prior::standard_normal(d),
        };
        if b == 10 || std::env::var("FWD_ONLY").is_ok() {
            forward(&mut gpu, &p).unwrap();
        } else {
            loss_and_grad(&mut gpu, &p, &spec).unwrap();
        }
        if i % 10 == 0 || i + 1 == passes {
            let before = rss_mb();
            if std::env::var("TRIM").is_ok() {
                // SAFETY: malloc_trim only returns free heap pages to the kernel.
                unsafe { malloc_trim(0) };
            }
            println!(
                "pass {i}: RSS {before:.0} MB, after trim {:.0} MB",
                rss_mb()
            );
        }
    }
    if std::env::var("SMAPS").is_ok() {
        // resident memory by mapping (heap, anonymous, memfd device memory, ...)
        let sm = std::fs::read_to_string("/proc/self/smaps").unwrap_or_default();
        let mut by: std::collections::BTreeMap<String, u64> = Default::default();
        let mut cur = String::new();
        for l in sm.lines() {
            let f: Vec<&str> = l.split_whitespace().collect();
            if f.len() >= 5 && f[0].contains('-') && !l.starts_with("Rss") {
                cur = f.get(5..).map(|v| v.join(" ")).unwrap_or_default();
                if cur.is_empty() {
                    cur = "[anon]".into();
                }
            } else if f.first() == Some(&"Rss:") {
                *by.entry(cur.clone()).or_default() += f[1].parse::<u64>().unwrap_or(0);
            }
        }
        let mut v: Vec<_> = by.into_iter().collect();
        v.sort_by_key(|e| std::cmp::Reverse(e.1));
        for (name, kb) in v.iter().take(6) {
            println!("  {:>8} MB  {name}", kb / 1024);
        }
    }
}
