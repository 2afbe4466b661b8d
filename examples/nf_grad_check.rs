//! GPU against CPU gradient of the default NF-DPF (d = 10, width 32) at a size whose backward
//! chunks hold 16 particles (the most per thread): a probe for llvmpipe's loop limit.
//!   WGPU_BACKEND=vulkan cargo run --release --example nf_grad_check [N B [CHUNK]]
//! CHUNK forces the most particles per backward chunk (GpuOptions::max_chunk_len).
use rand::{Rng, SeedableRng};
use sdpf::cpu::CpuBackend;
use sdpf::data::linear::{simulate, LinearSpec};
use sdpf::filter::{loss_and_grad, FilterConfig, LossSpec, Prior, Problem};
use sdpf::gpu::{GpuBackend, GpuOptions};
use sdpf::model::{Model, NfDpf, NfDpfSpec};

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let (n, b) = (
        args.first().copied().unwrap_or(1024),
        args.get(1).copied().unwrap_or(16),
    );
    let (d, t) = (10, 2);
    let model = Model::Nf(NfDpf::new(NfDpfSpec::new(d, d)));
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let mut params: Vec<f64> = (0..model.n_params())
        .map(|_| r.gen_range(-0.08..0.08))
        .collect();
    if let Model::Nf(nf) = &model {
        for i in 0..d {
            params[nf.off_a_mat + i * d + i] += 0.8;
        }
    }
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
        cfg: FilterConfig {
            n,
            kappa: 0.5,
            alpha: 0.5,
            seed: 4,
            pl_block: 10,
        },
        prior: Prior::uniform_box(states, d),
    };
    let spec = LossSpec {
        labels: None,
        w_mse: 0.0,
        w_elbo: 1.0,
        w_pl: 0.0,
        batch: None,
    };
    let mut cpu = CpuBackend::<f32>::new();
    let (lc, gc, _) = loss_and_grad(&mut cpu, &p, &spec).unwrap();
    let mut gpu = GpuBackend::new(&GpuOptions {
        max_chunk_len: args.get(2).copied(),
        ..Default::default()
    })
    .unwrap();
    let (lg, gg, _) = match loss_and_grad(&mut gpu, &p, &spec) {
        Ok(v) => v,
        Err(e) => {
            println!("N = {n}, B = {b}: GPU error: {e}");
            return;
        }
    };
    let num: f64 = gg
        .iter()
        .zip(&gc)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f64>()
        .sqrt();
    let den: f64 = gc.iter().map(|v| v * v).sum::<f64>().sqrt();
    println!(
        "N = {n}, B = {b}, chunks {:?}: loss cpu {:.6} gpu {:.6}; gradient rel diff {:.3e}",
        gpu.chunks(),
        lc.total,
        lg.total,
        num / den
    );
}
