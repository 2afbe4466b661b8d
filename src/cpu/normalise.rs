//! Stage `normalise`: u = log W~ + log r, log Zhat = logsumexp u, log W = u - log Zhat, and the
//! estimate xhat = sum W x; and its backward.
use crate::real::{logsumexp, Real};
use rayon::prelude::*;

#[allow(clippy::too_many_arguments)]
pub fn run<F: Real>(
    n: usize,
    d: usize,
    lwt: &[F],
    logr: &[F],
    x: &[F],
    lw: &mut [F],
    logz: &mut [F],
    xhat: &mut [F],
) {
    lw.par_chunks_mut(n)
        .zip(logz.par_iter_mut())
        .zip(xhat.par_chunks_mut(d))
        .enumerate()
        .for_each(|(b, ((l, z), xh))| {
            for i in 0..n {
                l[i] = lwt[b * n + i] + logr[b * n + i];
            }
            let lz = logsumexp(l);
            *z = lz;
            xh.iter_mut().for_each(|v| *v = F::zero());
            if !lz.is_finite() {
                // reported by the driver with the step and trajectory
                l.iter_mut().for_each(|v| *v = F::nan());
                xh.iter_mut().for_each(|v| *v = F::nan());
                return;
            }
            for i in 0..n {
                l[i] -= lz;
                let w = l[i].exp();
                for k in 0..d {
                    xh[k] += w * x[(b * n + i) * d + k];
                }
            }
        });
}

/// Backward. On entry `dx` and `dlw` hold the adjoints of x_t and log W_t from later steps; adds
/// the estimate's part to `dx` and writes dL/du (= dL/dlog r = dL/dlog W~) into `du`.
#[allow(clippy::too_many_arguments)]
pub fn bwd<F: Real>(
    n: usize,
    d: usize,
    lw: &[F],
    x: &[F],
    dxhat: &[F],
    dlogz: &[F],
    dx: &mut [F],
    dlw: &[F],
    du: &mut [F],
) {
    dx.par_chunks_mut(n * d)
        .zip(du.par_chunks_mut(n))
        .enumerate()
        .for_each(|(b, (dxb, dub))| {
            let g = &dxhat[b * d..(b + 1) * d];
            let mut dl: Vec<F> = dlw[b * n..(b + 1) * n].to_vec();
            for i in 0..n {
                let w = lw[b * n + i].exp();
                let mut dot = F::zero();
                for k in 0..d {
                    dxb[i * d + k] += w * g[k];
                    dot += x[(b * n + i) * d + k] * g[k];
                }
                dl[i] += w * dot;
            }
            let s: F = dl.iter().cloned().sum();
            for i in 0..n {
                let w = lw[b * n + i].exp();
                dub[i] = dl[i] - w * s + w * dlogz[b];
            }
        });
}
