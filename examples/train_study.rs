//! The d = 10 training study of EXPERIMENTS.md ("Training at d = 10 with every step labelled"):
//! one DPF training run on the CPU path with the knobs the study varies, reporting validation
//! curve, test RMSE, the Kalman filter's test RMSE on the same split, and the learnt linear
//! parameters against the truth.
//!   cargo run --release --example train_study -- data=d.json n=64 batch=8 lr=0.005 iters=300
//! Keys (default): data (simulate d = 10, seed 3), n (64), batch (8), lr (0.005), iters (300),
//! val_every (10), layers (2; 0: flows off, a linear-Gaussian model), hidden (32),
//! bootstrap (0), seed (0), a0 (diagonal of the initial A, the model's default), prior (box | normal),
//! clip (gradient-norm clip, 0: none), decay (cosine decay of lr to this fraction, 1: none),
//! warmup (iterations of linear lr ramp, 0), patience (0), method (dpf | elbo | pl), lambda (1),
//! bptt (truncated backpropagation window in steps, 0: the whole chain).
use sdpf::cpu::CpuBackend;
use sdpf::data::kalman;
use sdpf::data::linear::{simulate, LinearSpec};
use sdpf::data::Dataset;
use sdpf::filter::{rmse, FilterConfig, Prior};
use sdpf::model::{KnownLinear, Model, NfDpf, NfDpfSpec, Proposal};
use sdpf::train::{self, Method, TrainConfig};
use std::collections::HashMap;

fn main() {
    let kv: HashMap<String, String> = std::env::args()
        .skip(1)
        .filter_map(|a| {
            a.split_once('=')
                .map(|(k, v)| (k.to_string(), v.to_string()))
        })
        .collect();
    let get = |k: &str, d: &str| kv.get(k).cloned().unwrap_or_else(|| d.to_string());
    let num =
        |k: &str, d: &str| -> f64 { get(k, d).parse().unwrap_or_else(|e| panic!("{k}: {e}")) };
    let data = match kv.get("data") {
        Some(p) => Dataset::load(std::path::Path::new(p)).expect("dataset"),
        None => simulate(&LinearSpec {
            d: 10,
            t: 100,
            trajectories: 50,
            seed: 3,
        }),
    };
    let d = data.d;
    let parts = data.split(&[3, 1, 1]);
    let (tr, va, te) = (&parts[0], &parts[1], &parts[2]);
    let mut spec = NfDpfSpec::new(d, data.m);
    spec.layers = num("layers", "2") as usize;
    spec.hidden = vec![num("hidden", "32") as usize];
    spec.bootstrap = num("bootstrap", "0") != 0.0;
    let nf = NfDpf::new(spec);
    let seed = num("seed", "0") as u64;
    let mut p0: Vec<f64> = nf.init_params(seed).iter().map(|&v| v as f64).collect();
    if let Some(a0) = kv.get("a0") {
        let a0: f64 = a0.parse().expect("a0");
        for i in 0..d {
            p0[nf.off_a_mat + i * d + i] = a0;
        }
    }
    let prior = match get("prior", "box").as_str() {
        "normal" => Prior::standard_normal(d),
        _ => Prior::uniform_box(tr.full_states().unwrap(), d),
    };
    let method = match get("method", "dpf").as_str() {
        "elbo" => Method::SdpfElbo,
        "pl" => Method::SdpfPl,
        _ => Method::Dpf,
    };
    let n = num("n", "64") as usize;
    let cfg = TrainConfig {
        method,
        ratio: 1.0,
        lambda: num("lambda", "1"),
        iterations: num("iters", "300") as usize,
        lr: num("lr", "0.005"),
        batch: num("batch", "8") as usize,
        filter: FilterConfig {
            n,
            kappa: 0.5,
            alpha: 0.5,
            seed,
            pl_block: 10,
        },
        val_every: num("val_every", "10") as usize,
        patience: num("patience", "0") as usize,
        seed,
        clip: num("clip", "0"),
        lr_final: num("decay", "1"),
        warmup: num("warmup", "0") as usize,
        bptt: num("bptt", "0") as usize,
    };
    let model = Model::Nf(nf.clone());
    let mut bk = CpuBackend::<f32>::new();
    let t0 = std::time::Instant::now();
    let res = train::train(&mut bk, &model, p0, tr, va, &prior, &cfg, &mut |_, _, _| {})
        .expect("training");
    let secs = t0.elapsed().as_secs_f64();
    let test_cfg = FilterConfig {
        seed: seed + 12345,
        ..cfg.filter.clone()
    };
    let test = train::evaluate(&mut bk, &model, &res.best_params, te, &prior, &test_cfg)
        .expect("test filter");
    let km = KnownLinear::paper(d, Proposal::Bootstrap);
    let kf = kalman::filter_std_prior(&km, te);
    let kal = rmse(&kf.means, te.full_states().unwrap());
    // the particle filter with the true parameters on the same split, prior and noise: what N
    // particles allow with the bootstrap and the locally optimal proposal
    let reference = |prop: Proposal, bk: &mut CpuBackend<f32>| {
        let known = Model::Known(KnownLinear::paper(d, prop));
        train::evaluate(bk, &known, &[], te, &prior, &test_cfg).expect("reference filter")
    };
    let (pf_boot, pf_opt) = (
        reference(Proposal::Bootstrap, &mut bk),
        reference(Proposal::Optimal, &mut bk),
    );
    println!(
        "true-parameter PF with N = {n}: bootstrap {pf_boot:.4}, optimal proposal {pf_opt:.4}"
    );
    let curve: Vec<String> = res
        .curve
        .iter()
        .map(|c| format!("{}:{:.4}", c.iter, c.val_rmse))
        .collect();
    println!("curve {}", curve.join(" "));
    for r in &res.recoveries {
        println!("recovery {r}");
    }
    // the learnt linear parts against the truth (A(i,j) = 0.42^(|i-j|+1), C = 0.5 I,
    // sigma = 1, s = sqrt(0.1))
    let p = &res.best_params;
    let mut a_err = 0.0f64;
    for i in 0..d {
        for j in 0..d {
            let t = 0.42f64.powi((i as i32 - j as i32).abs() + 1);
            a_err = a_err.max((p[nf.off_a_mat + i * d + j] - t).abs());
        }
    }
    let mean =
        |off: usize, f: &dyn Fn(f64) -> f64| (0..d).map(|i| f(p[off + i])).sum::<f64>() / d as f64;
    let c_diag = (0..d).map(|i| p[nf.off_c_mat + i * d + i]).sum::<f64>() / d as f64;
    println!(
        "params max|A - A*| {:.3}, mean diag C {:.3} (0.5), mean sigma {:.3} (1), mean s {:.3} (0.316), mean |a| {:.3}, mean |c0| {:.3}",
        a_err,
        c_diag,
        mean(nf.off_logsig, &|v| v.exp()),
        mean(nf.off_logs, &|v| v.exp()),
        mean(nf.off_a_bias, &|v| v.abs()),
        mean(nf.off_c_bias, &|v| v.abs()),
    );
    println!(
        "result val {:.4} -> {:.4} (best at {}), test {:.4}, kalman {:.4}, ratio {:.3}, recoveries {}, clipped {}, {:.0} s",
        res.initial_val_rmse,
        res.best_val_rmse,
        res.best_iter,
        test,
        kal,
        test / kal,
        res.recoveries.len(),
        res.clipped,
        secs
    );
}
