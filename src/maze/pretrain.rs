//! Pretraining the measurement model on (image, pose) pairs before end-to-end training (as
//! Jonschkowski et al. 2018 train theirs): each image of a batch of K random labelled steps
//! is scored by the cosine likelihood against 2K poses, the K true poses of the batch and the same K
//! positions with random headings, and the loss is the cross-entropy of its own pose under
//! the softmax over the 2K scores. That is the filter's weighting step with the batch's poses
//! as particles, so it teaches the encoders to tell the right pose from nearby wrong ones
//! (other places, and the same place facing elsewhere) before the filter relies on them.
use super::model::{cosine_loglik, cosine_loglik_bwd, MazeNet, MazeNorm, ObsCache, StateCache};
use super::model::{ENC, FEAT, IMG};
use super::sim::MazeDataset;
use crate::real::Real;
use crate::train::Adam;
use rand::{Rng, SeedableRng};

/// Images per pretraining step.
pub const PRETRAIN_BATCH: usize = 64;

/// The (image, pose) rows of one pretraining batch: K images and 2K poses.
pub struct PairBatch {
    pub images: Vec<u8>,
    pub poses: Vec<[f32; 3]>,
}

/// A batch of `k` steps drawn uniformly from the steps `mask` marks (over i * t_len + t, at
/// least one): their images, their true poses, then the same positions with headings drawn
/// uniformly. Steps are drawn uniformly from all and redrawn until labelled (so with every
/// step labelled the draws do not depend on the mask; 1000 tries per step at 0.1% labels).
pub fn sample_batch(data: &MazeDataset, mask: &[bool], k: usize, rng: &mut impl Rng) -> PairBatch {
    let mut images = Vec::with_capacity(k * IMG);
    let mut poses = Vec::with_capacity(2 * k);
    for _ in 0..k {
        let (i, t) = loop {
            let (i, t) = (rng.gen_range(0..data.n_traj), rng.gen_range(0..data.t_len));
            if mask[data.index(i, t)] {
                break (i, t);
            }
        };
        images.extend_from_slice(data.image(i, t));
        poses.push(data.state(i, t));
    }
    for j in 0..k {
        let s = poses[j];
        let h = rng.gen_range(-std::f32::consts::PI..std::f32::consts::PI);
        poses.push([s[0], s[1], h]);
    }
    PairBatch { images, poses }
}

/// Reusable buffers of `pair_loss`.
#[derive(Default)]
pub struct PairWork<F> {
    obs: ObsCache<F>,
    st: StateCache<F>,
    logr: Vec<F>,
    cos: Vec<F>,
    go: Vec<F>,
    gs: Vec<F>,
    gsr: Vec<F>,
}

/// The pretraining loss of a batch (mean cross-entropy over its images) and, when `grad` is
/// given, its gradient added to `grad`.
pub fn pair_loss<F: Real>(
    net: &MazeNet,
    p: &[F],
    norm: &MazeNorm,
    scale: f64,
    batch: &PairBatch,
    w: &mut PairWork<F>,
    grad: Option<&mut [F]>,
) -> f64 {
    let k = batch.images.len() / IMG;
    let rows = batch.poses.len();
    w.obs.n = k;
    w.obs.mask.clear();
    w.obs.x.resize(k * IMG, F::zero());
    for j in 0..k {
        norm.image(
            &batch.images[j * IMG..(j + 1) * IMG],
            &mut w.obs.x[j * IMG..(j + 1) * IMG],
        );
    }
    net.encode_obs(p, &mut w.obs);
    w.st.reserve(rows);
    for (r, s) in batch.poses.iter().enumerate() {
        let x = [F::f(s[0]), F::f(s[1]), F::f(s[2])];
        norm.features(&x, &mut w.st.f[r * FEAT..(r + 1) * FEAT]);
    }
    net.encode_states(p, &mut w.st, 0, rows);
    w.logr.resize(k * rows, F::zero());
    w.cos.resize(k * rows, F::zero());
    let mut loss = 0.0;
    // softmax over each image's row of scores, kept in logr as probabilities for the backward
    for j in 0..k {
        let o = &w.obs.e[j * ENC..(j + 1) * ENC];
        let (lr, c) = (
            &mut w.logr[j * rows..(j + 1) * rows],
            &mut w.cos[j * rows..(j + 1) * rows],
        );
        cosine_loglik(o, &w.st.s[..rows * ENC], lr, c);
        lr.iter_mut().for_each(|v| *v = F::c(v.to64() * scale));
        let m = lr
            .iter()
            .map(|v| v.to64())
            .fold(f64::NEG_INFINITY, f64::max);
        let z: f64 = lr.iter().map(|v| (v.to64() - m).exp()).sum();
        loss += -(lr[j].to64() - m - z.ln());
        for v in lr.iter_mut() {
            *v = F::c((v.to64() - m).exp() / z);
        }
    }
    loss /= k as f64;
    let Some(gp) = grad else {
        return loss;
    };
    w.go.clear();
    w.go.resize(k * ENC, F::zero());
    w.gs.clear();
    w.gs.resize(rows * ENC, F::zero());
    w.gsr.resize(rows * ENC, F::zero());
    let inv = 1.0 / k as f64;
    for j in 0..k {
        // dL/dlogr_jr = scale (softmax_jr - [r == j]) / K
        let g = &mut w.logr[j * rows..(j + 1) * rows];
        for (r, v) in g.iter_mut().enumerate() {
            *v = F::c((v.to64() - if r == j { 1.0 } else { 0.0 }) * inv * scale);
        }
        cosine_loglik_bwd(
            &w.obs.e[j * ENC..(j + 1) * ENC],
            &w.st.s[..rows * ENC],
            &w.cos[j * rows..(j + 1) * rows],
            g,
            &mut w.go[j * ENC..(j + 1) * ENC],
            &mut w.gsr,
        );
        for (a, &b) in w.gs.iter_mut().zip(&w.gsr) {
            *a += b;
        }
    }
    net.encode_states_bwd(p, &mut w.st, &w.gs, gp);
    net.encode_obs_bwd(p, &mut w.obs, &mut w.go, gp);
    loss
}

/// `steps` Adam steps of the pretraining loss on the labelled steps of `data` (`mask` over
/// i * t_len + t: only poses the training may see), learning rate `lr`, from `p`.
/// `scale` multiplies the scores as `DpfConfig::loglik_scale` does in the filter.
/// Returns the mean loss of the first and the last tenth of the steps.
pub fn pretrain(
    net: &MazeNet,
    p: &mut [f32],
    norm: &MazeNorm,
    data: &MazeDataset,
    mask: &[bool],
    scale: f64,
    steps: usize,
    lr: f64,
    seed: u64,
) -> Result<(f64, f64), String> {
    assert_eq!(mask.len(), data.n_traj * data.t_len, "label mask shape");
    if !mask.iter().any(|&m| m) {
        return Err("measurement-model pretraining needs at least one labelled step".into());
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x9e7a_a1a5);
    let mut p64: Vec<f64> = p.iter().map(|&v| v as f64).collect();
    let mut adam = Adam::new(p.len(), lr);
    let mut w = PairWork::<f32>::default();
    let tenth = (steps / 10).max(1);
    let (mut first, mut last) = (0.0, 0.0);
    let (mut g, mut g64) = (vec![0f32; p.len()], vec![0f64; p.len()]);
    for s in 0..steps {
        let b = sample_batch(data, mask, PRETRAIN_BATCH, &mut rng);
        g.fill(0.0);
        let l = pair_loss(net, p, norm, scale, &b, &mut w, Some(&mut g));
        if !l.is_finite() {
            return Err(format!(
                "measurement-model pretraining step {s}: loss is {l}"
            ));
        }
        if let Some(k) = g.iter().position(|v| !v.is_finite()) {
            return Err(format!(
                "measurement-model pretraining step {s}: non-finite gradient of {}",
                net.layout.name_of(k)
            ));
        }
        for (a, &v) in g64.iter_mut().zip(&g) {
            *a = v as f64;
        }
        adam.step(&mut p64, &g64);
        for (a, &v) in p.iter_mut().zip(&p64) {
            *a = v as f32;
        }
        if s < tenth {
            first += l / tenth as f64;
        }
        if s + tenth >= steps {
            last += l / tenth as f64;
        }
    }
    Ok((first, last))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::maze::{simulate, Maze, SimOptions};

    /// The pretraining loss's gradient against central differences, in f64, on parameters of
    /// every encoder layer.
    #[test]
    fn pair_loss_gradient_matches_finite_differences() {
        let maze = Maze::load("nav01").unwrap();
        let d = simulate(&maze, 2, 6, 5, SimOptions::default());
        let norm = MazeNorm::from_train(&d);
        let net = MazeNet::new();
        let p: Vec<f64> = net.init_params(3).iter().map(|&v| v as f64).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let b = sample_batch(&d, &[true; 12], 5, &mut rng);
        let mut w = PairWork::<f64>::default();
        let mut g = vec![0f64; p.len()];
        pair_loss(&net, &p, &norm, 1.7, &b, &mut w, Some(&mut g));
        let n = p.len();
        let mut checked = 0;
        for k in (0..n).step_by(n / 97 + 1) {
            let h = 1e-5;
            let mut q = p.clone();
            q[k] += h;
            let lp = pair_loss(&net, &q, &norm, 1.7, &b, &mut w, None);
            q[k] -= 2.0 * h;
            let lm = pair_loss(&net, &q, &norm, 1.7, &b, &mut w, None);
            let fd = (lp - lm) / (2.0 * h);
            if fd.abs().max(g[k].abs()) > 1e-7 {
                checked += 1;
            }
            assert!(
                (fd - g[k]).abs() <= 1e-6 + 1e-4 * fd.abs().max(g[k].abs()),
                "{}: analytic {} vs finite difference {fd}",
                net.layout.name_of(k),
                g[k]
            );
        }
        assert!(checked > 20, "only {checked} parameters had a gradient");
    }

    /// Sixty steps on a small set lower the loss (the encoders learn to tell poses
    /// apart).
    #[test]
    fn pretraining_lowers_the_loss() {
        let maze = Maze::load("nav01").unwrap();
        let d = simulate(&maze, 8, 20, 7, SimOptions::default());
        let norm = MazeNorm::from_train(&d);
        let net = MazeNet::new();
        let mut p = net.init_params(2);
        let (first, last) =
            pretrain(&net, &mut p, &norm, &d, &[true; 160], 1.0, 60, 1e-3, 4).unwrap();
        assert!(last < first - 0.3, "loss {first} -> {last}");
    }

    /// Pretraining sees the poses of labelled steps only: every drawn pose is one of them.
    #[test]
    fn batches_draw_labelled_steps_only() {
        let maze = Maze::load("nav01").unwrap();
        let d = simulate(&maze, 3, 10, 5, SimOptions::default());
        let steps = [4usize, 17, 29];
        let mask: Vec<bool> = (0..30).map(|k| steps.contains(&k)).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let b = sample_batch(&d, &mask, 40, &mut rng);
        for s in &b.poses[..40] {
            assert!(steps.iter().any(|&k| d.states[k] == *s), "{s:?}");
        }
        let norm = MazeNorm::from_train(&d);
        let net = MazeNet::new();
        let mut p = net.init_params(1);
        let e = pretrain(&net, &mut p, &norm, &d, &[false; 30], 1.0, 5, 1e-3, 1);
        assert!(e.unwrap_err().contains("labelled step"));
    }
}
