//! Gradient checkpointing: the same gradients as the full tape, with less tape memory.
use crate::common;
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
        batch: None,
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

#[test]
fn two_level_checkpointing_is_exact_and_smaller() {
    use sdpf::cpu::{choose_checkpointing, peak_slots};
    let t = 100;
    // the replayed keep/drop rules predict what the backend holds
    assert_eq!(peak_slots(t, 1, 1, Some(5)), t + 1);
    let single = peak_slots(t, 10, 1, Some(5));
    let double = peak_slots(t, 30, 6, Some(5));
    assert!(double < single, "two levels {double} vs one {single}");
    for w in [(1.0, 1.0, 0.0), (0.5, 0.0, 1.0)] {
        let mut plain = CpuBackend::<f32>::new();
        let (g0, l0) = grads(&mut plain, t, w);
        // one step's slot: particles [B][N][d] and log-weights in f32, ancestors in u32 (the slot
        // of step 0 has no ancestors)
        let slot = 3 * 40 * (3 + 2) * 4;
        assert_eq!(plain.peak_tape_bytes(), slot * (t + 1) - 3 * 40 * 4);
        // room for fewer slots than any single-level scheme needs: two levels are chosen
        let mut two = CpuBackend::<f32>::new().with_memory_budget(slot * (single - 1));
        let (g2, l2) = grads(&mut two, t, w);
        let (k, k2) = (two.checkpoint_interval(), two.inner_checkpoint_interval());
        println!(
            "w = {w:?}: k = {k}, k2 = {k2}; peak tape {} slots (one level: {single})",
            two.peak_tape_bytes().div_ceil(slot)
        );
        assert!(k2 > 1, "k = {k}, k2 = {k2}");
        assert_eq!((k, k2), choose_checkpointing(t, 5, single - 1));
        let p = peak_slots(t, k, k2, (w.2 != 0.0).then_some(5));
        assert!(two.peak_tape_bytes() <= slot * p && two.peak_tape_bytes() > slot * (p - 1));
        assert!(two.peak_tape_bytes() < slot * single);
        assert_eq!(l0, l2, "loss");
        assert_eq!(g0, g2, "gradient");
    }
}
