//! The forward filter alone keeps no tape (`Backend::set_keep_tape(false)` inside
//! `filter::forward`): the same estimates as a taped forward, a few steps of memory instead of
//! T + 1, and a clear error from a backward pass that would need the tape.
use crate::common;
use crate::gpu_common;
use common::*;
use rand::Rng;
use sdpf::cpu::CpuBackend;
use sdpf::filter::{
    forward, forward_taped, loss_and_grad, Backend, FilterConfig, LossSpec, Prior, Problem,
};
use sdpf::gpu::backend::{gpu_buffer_bytes, gpu_forward_bytes};
use sdpf::gpu::Field;
use sdpf::model::{KnownLinear, Model, Proposal};

const T: usize = 30;

fn problem<'a>(model: &'a Model, obs: &'a [f32], b: usize, n: usize) -> Problem<'a> {
    Problem {
        model,
        params: &[],
        obs,
        b,
        t: T,
        cfg: FilterConfig {
            n,
            kappa: 0.5,
            alpha: 0.5,
            seed: 4,
            pl_block: 5,
        },
        prior: Prior::standard_normal(model.d()),
    }
}

fn elbo() -> LossSpec<'static> {
    LossSpec {
        labels: None,
        w_mse: 0.0,
        w_elbo: 1.0,
        w_pl: 0.0,
        batch: None,
    }
}

fn obs(b: usize, m: usize) -> Vec<f32> {
    let mut r = rng(3);
    (0..b * T * m).map(|_| r.gen_range(-1.0..1.0)).collect()
}

#[test]
fn cpu_forward_keeps_two_slots_and_the_same_estimates() {
    let model = Model::Known(KnownLinear::paper(4, Proposal::Bootstrap));
    let y = obs(3, 4);
    let p = problem(&model, &y, 3, 200);
    let mut bk = CpuBackend::<f32>::new();
    let taped = forward_taped(&mut bk, &p).unwrap();
    let full = bk.peak_tape_bytes();
    let alone = forward(&mut bk, &p).unwrap();
    let two = bk.peak_tape_bytes();
    assert_eq!(alone.xhat, taped.xhat);
    assert_eq!(alone.logz, taped.logz);
    assert_eq!(alone.resampled, taped.resampled);
    // a slot is x, log W and the ancestors of one step (step 0 has no ancestors)
    let slot = 3 * 200 * (4 + 2) * 4;
    println!("CPU tape peak: taped {full} B, forward alone {two} B (slot {slot} B)");
    assert_eq!(full, (T + 1) * slot - 3 * 200 * 4);
    assert_eq!(two, 2 * slot);
    // a backward pass on the forward-only pass is an error naming why
    let e = bk.begin_backward(&vec![0.0; 3 * T * 4], &vec![0.0; 3 * T]);
    let msg = e.unwrap_err().to_string();
    assert!(msg.contains("forward-only"), "{msg}");
    // and loss_and_grad keeps its tape again
    let (_, _, out) = loss_and_grad(&mut bk, &p, &elbo()).unwrap();
    assert_eq!(out.logz, taped.logz);
}

#[test]
fn gpu_forward_allocates_two_steps_and_gives_the_same_estimates() {
    let Some(mut gpu) = gpu_common::backend() else {
        return;
    };
    let (b, n, d) = (3, 300, 4);
    let model = Model::Known(KnownLinear::paper(d, Proposal::Bootstrap));
    let y = obs(b, d);
    let p = problem(&model, &y, b, n);
    let alone = forward(&mut gpu, &p).unwrap();
    let fwd_bytes = gpu.allocated_bytes();
    let msg = gpu.read_f32(Field::X(3)).unwrap_err().to_string();
    assert!(msg.contains("forward-only"), "{msg}");
    let msg = gpu
        .begin_backward(&vec![0.0; b * T * d], &vec![0.0; b * T])
        .unwrap_err()
        .to_string();
    assert!(msg.contains("forward-only"), "{msg}");
    let taped = forward_taped(&mut gpu, &p).unwrap();
    let taped_bytes = gpu.allocated_bytes();
    assert_eq!(alone.xhat, taped.xhat);
    assert_eq!(alone.logz, taped.logz);
    assert_eq!(alone.resampled, taped.resampled);
    assert_eq!(gpu.read_f32(Field::X(3)).unwrap().len(), b * n * d);
    // the planning estimates bound what was allocated, and the forward alone is a few steps
    let (_, fwd_est) = gpu_forward_bytes(b, n, d, d, T, 0);
    let (_, taped_est) = gpu_buffer_bytes(b, n, d, d, T, 0);
    println!(
        "GPU allocated: forward alone {fwd_bytes} B (estimate {fwd_est}), taped {taped_bytes} B \
         (estimate {taped_est})"
    );
    assert!(fwd_bytes <= fwd_est, "{fwd_bytes} > {fwd_est}");
    assert!(taped_bytes <= taped_est, "{taped_bytes} > {taped_est}");
    let step = (b * n * (d + 3) * 4) as u64;
    assert!(taped_bytes >= (T as u64 + 1) * step);
    assert!(fwd_bytes < 5 * step, "{fwd_bytes} >= 5 steps of {step}");
    // a forward-only pass after a taped one of its shape runs on that tape (no reallocation)
    let again = forward(&mut gpu, &p).unwrap();
    assert_eq!(gpu.allocated_bytes(), taped_bytes);
    assert_eq!(again.logz, taped.logz);
    let (_, _, out) = loss_and_grad(&mut gpu, &p, &elbo()).unwrap();
    assert_eq!(out.logz, taped.logz);
}
