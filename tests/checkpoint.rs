//! Gradient checkpointing: the same gradients as the full tape, with less tape memory.
mod common;
use common::*;
use rand::Rng;
use sdpf::cpu::CpuBackend;
use sdpf::filter::{loss_and_grad, FilterConfig, Labels, LossSpec, Prior, Problem};

fn grads(bk: &mut CpuBackend<f32>, t: usize, w: (f64, f64, f64)) -> (Vec<f64>, f64) {
    let (b, d, m, n) = (3, 3, 2, 40);
    let model = nf_model(d, m, false);
    let mut r = rng(5);
    let obs: Vec<f32> = (0..b * t * m).map(|_| r.gen_range(-1.0..1.0)).collect();
    let states: Vec<f32> = (0..b * t * d).map(|_| r.gen_range(-1.0..1.0)).collect();
    let mask: Vec<bool> = (0..b * t).map(|k| k % 3 == 0).collect();
    let p = random_params(&model, 3, 0.1);
    let pr = Problem {
        model: &model,
        params: &p,
        obs: &obs,
        b,
        t,
        cfg: FilterConfig {
            n,
            kappa: 0.5,
            alpha: 0.5,
            seed: 9,
            pl_block: 5,
        },
        prior: Prior::standard_normal(d),
    };
    let spec = LossSpec {
        labels: Some(Labels {
            states: &states,
            mask: &mask,
        }),
        w_mse: w.0,
        w_elbo: w.1,
        w_pl: w.2,
    };
    let (lv, g, _) = loss_and_grad(bk, &pr, &spec).unwrap();
    (g, lv.total)
}

#[test]
fn checkpointed_gradients_equal_plain_ones() {
    for w in [(1.0, 0.5, 0.0), (0.0, 0.0, 1.0), (1.0, 1.0, 0.1)] {
        let mut plain = CpuBackend::<f32>::new();
        let (g0, l0) = grads(&mut plain, 27, w);
        for k in [5, 10] {
            let mut ck = CpuBackend::<f32>::new().with_checkpoint_every(k);
            let (g1, l1) = grads(&mut ck, 27, w);
            assert_eq!(ck.checkpoint_interval(), k);
            // recomputation draws the same noise through the same stages: bit-identical
            assert_eq!(l0, l1, "loss, k = {k}, w = {w:?}");
            assert_eq!(g0, g1, "gradient, k = {k}, w = {w:?}");
        }
    }
}

#[test]
fn checkpointing_lowers_tape_memory() {
    let w = (1.0, 1.0, 0.0);
    let mut plain = CpuBackend::<f32>::new();
    grads(&mut plain, 100, w);
    let mut ck = CpuBackend::<f32>::new().with_checkpoint_every(10);
    grads(&mut ck, 100, w);
    let (a, b) = (plain.peak_tape_bytes(), ck.peak_tape_bytes());
    println!(
        "peak tape bytes: plain {a}, every 10th step {b} ({:.1}x less)",
        a as f64 / b as f64
    );
    // 101 slots against 11 checkpoints + one recomputed segment of 10
    assert!(b * 4 < a, "{a} vs {b}");
    // an automatic choice from a budget of a quarter of the full tape
    let mut auto = CpuBackend::<f32>::new().with_memory_budget(a / 4);
    let (g_auto, _) = grads(&mut auto, 100, w);
    let (g_plain, _) = grads(&mut plain, 100, w);
    assert!(auto.checkpoint_interval() > 1);
    assert!(
        auto.peak_tape_bytes() <= a / 4,
        "{} > {}",
        auto.peak_tape_bytes(),
        a / 4
    );
    assert_eq!(g_auto, g_plain);
}
