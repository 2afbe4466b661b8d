//! Stage `resample`: per-trajectory ESS test and soft systematic resampling (Karkus et al.
//! 2018), and its backward (range sums over the sorted ancestors).
use crate::real::{logsumexp, Real};
use crate::rng::{Rng, STREAM_RESAMPLE};
use rayon::prelude::*;

/// Whether a trajectory with normalised log-weights `lw` resamples.
pub fn decide<F: Real>(lw: &[F], kappa: f64) -> bool {
    if kappa >= 1.0 {
        return true;
    }
    let s: F = lw.iter().map(|&l| (l + l).exp()).sum();
    let ess = F::one() / s;
    ess < F::c(kappa * lw.len() as f64)
}

/// The mixture q_i = alpha W_i + (1 - alpha) / N.
#[inline]
pub fn mix<F: Real>(lw: F, alpha: F, n: F) -> F {
    alpha * lw.exp() + (F::one() - alpha) / n
}

/// Systematic ancestors on q (sorted), with the CDF pinned to 1 at the end.
pub fn systematic<F: Real>(q: &[F], u0: F, anc: &mut [u32]) {
    let n = q.len();
    let total: F = q.iter().cloned().sum();
    let mut j = 0usize;
    let nf = F::c(n as f64);
    let mut cj = q[0] / total;
    for (i, a) in anc.iter_mut().enumerate() {
        let pos = (F::c(i as f64) + u0) / nf;
        while j + 1 < n && cj <= pos {
            j += 1;
            cj = if j + 1 == n {
                F::one()
            } else {
                cj + q[j] / total
            };
        }
        *a = j as u32;
    }
}

#[allow(clippy::too_many_arguments)]
pub fn run<F: Real>(
    rng: &Rng,
    t: usize,
    n: usize,
    kappa: f64,
    alpha: f64,
    lw_prev: &[F],
    anc: &mut [u32],
    lwt: &mut [F],
    flag: &mut [u32],
) {
    let alpha_f = F::c(alpha);
    let nf = F::c(n as f64);
    anc.par_chunks_mut(n)
        .zip(lwt.par_chunks_mut(n))
        .zip(flag.par_iter_mut())
        .enumerate()
        .for_each(|(b, ((a, lt), fl))| {
            let lw = &lw_prev[b * n..(b + 1) * n];
            if decide(lw, kappa) {
                *fl = 1;
                let q: Vec<F> = lw.iter().map(|&l| mix(l, alpha_f, nf)).collect();
                let u0 = F::f(rng.uniform(STREAM_RESAMPLE, t as u32, b as u32, 0));
                systematic(&q, u0, a);
                for i in 0..n {
                    let j = a[i] as usize;
                    lt[i] = lw[j] - q[j].ln();
                }
                let z = logsumexp(lt);
                lt.iter_mut().for_each(|v| *v -= z);
            } else {
                *fl = 0;
                for i in 0..n {
                    a[i] = i as u32;
                }
                lt.copy_from_slice(lw);
            }
        });
}

/// Backward: `dlwt` = dL/dlog W~ and `gpar` = dL/dparent per child particle; writes dL/dx_{t-1}
/// (the sum over each ancestor's contiguous range of children) and dL/dlog W_{t-1}.
#[allow(clippy::too_many_arguments)]
pub fn bwd<F: Real>(
    n: usize,
    d: usize,
    alpha: f64,
    lw_prev: &[F],
    anc: &[u32],
    lwt: &[F],
    flag: &[u32],
    dlwt: &[F],
    gpar: &[F],
    dx_prev: &mut [F],
    dlw_prev: &mut [F],
) {
    let alpha_f = F::c(alpha);
    let nf = F::c(n as f64);
    dx_prev
        .par_chunks_mut(n * d)
        .zip(dlw_prev.par_chunks_mut(n))
        .enumerate()
        .for_each(|(b, (dx, dlw))| {
            let a = &anc[b * n..(b + 1) * n];
            let gp = &gpar[b * n * d..(b + 1) * n * d];
            let dl = &dlwt[b * n..(b + 1) * n];
            dx.iter_mut().for_each(|v| *v = F::zero());
            if flag[b] == 0 {
                dx.copy_from_slice(gp);
                dlw.copy_from_slice(dl);
                return;
            }
            let lw = &lw_prev[b * n..(b + 1) * n];
            let lt = &lwt[b * n..(b + 1) * n];
            let sum_dl: F = dl.iter().cloned().sum();
            dlw.iter_mut().for_each(|v| *v = F::zero());
            // children of ancestor j are one contiguous range because `a` is sorted
            let mut i = 0;
            while i < n {
                let j = a[i] as usize;
                let mut g = F::zero();
                while i < n && a[i] as usize == j {
                    g += dl[i] - lt[i].exp() * sum_dl;
                    for k in 0..d {
                        dx[j * d + k] += gp[i * d + k];
                    }
                    i += 1;
                }
                let q = mix(lw[j], alpha_f, nf);
                dlw[j] = g * (F::one() - alpha_f * lw[j].exp() / q);
            }
        });
}

/// Log W~ for given decisions and ancestors: replays another backend's resampling, and
/// recomputes log W~ in the backward (the tape does not keep it). Same arithmetic as `run`.
pub fn apply<F: Real>(
    n: usize,
    alpha: f64,
    lw_prev: &[F],
    flag: &[u32],
    anc: &[u32],
    lwt: &mut [F],
) {
    let alpha_f = F::c(alpha);
    let nf = F::c(n as f64);
    lwt.par_chunks_mut(n)
        .zip(flag.par_iter())
        .enumerate()
        .for_each(|(b, (lt, &fl))| {
            let lw = &lw_prev[b * n..(b + 1) * n];
            if fl == 0 {
                lt.copy_from_slice(lw);
                return;
            }
            for i in 0..n {
                let j = anc[b * n + i] as usize;
                lt[i] = lw[j] - mix(lw[j], alpha_f, nf).ln();
            }
            let z = logsumexp(lt);
            lt.iter_mut().for_each(|v| *v -= z);
        });
}
