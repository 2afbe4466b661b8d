//! Stage `propose_weigh`: draw x_t from the proposal given the ancestor and y_t, and compute
//! log r = log p(x_t | parent) + log p(y_t | x_t) - log q(x_t | parent, y_t); and its backward.
use crate::model::{Model, Scratch};
use crate::real::Real;
use crate::rng::{Rng, STREAM_PROPOSAL};
use rayon::prelude::*;

/// Particles per parallel task; also the unit of the deterministic gradient reduction.
pub const CHUNK: usize = 128;

/// Shapes of one step.
#[derive(Clone, Copy, Debug)]
pub struct Dims {
    pub n: usize,
    pub d: usize,
    pub m: usize,
    pub t_len: usize,
}

#[inline]
fn noise<F: Real>(rng: &Rng, t: usize, b: usize, i: usize, raw: &mut [f32], out: &mut [F]) {
    rng.normals(STREAM_PROPOSAL, t as u32, b as u32, i as u32, raw);
    for k in 0..raw.len() {
        out[k] = F::f(raw[k]);
    }
}

#[allow(clippy::too_many_arguments)]
pub fn run<F: Real>(
    model: &Model,
    p: &[F],
    rng: &Rng,
    t: usize,
    dims: Dims,
    obs: &[F],
    x_prev: &[F],
    anc: &[u32],
    x: &mut [F],
    logr: &mut [F],
) {
    let Dims { n, d, m, t_len } = dims;
    x.par_chunks_mut(CHUNK * d)
        .zip(logr.par_chunks_mut(CHUNK))
        .enumerate()
        .for_each(|(c, (xc, lc))| {
            let mut s = Scratch::<F>::default();
            let mut raw = vec![0f32; d];
            let mut eps = vec![F::zero(); d];
            for (k, (xi, li)) in xc.chunks_mut(d).zip(lc.iter_mut()).enumerate() {
                let g = c * CHUNK + k;
                let (b, i) = (g / n, g % n);
                let j = b * n + anc[g] as usize;
                let y = &obs[(b * t_len + t - 1) * m..(b * t_len + t) * m];
                noise(rng, t, b, i, &mut raw, &mut eps);
                *li = model.propose_weigh(p, &x_prev[j * d..(j + 1) * d], y, &eps, xi, &mut s);
            }
        });
}

/// Backward: given x_t (`x`, from the tape), dL/dx_t (`dx`) and dL/dlog r (`du`), writes dL/dparent per particle (`gpar`)
/// and returns the parameter gradient (chunk partials summed in chunk order: deterministic).
/// Particles with no incoming adjoint (zero dL/dx and dL/dlog r, e.g. weights that underflow)
/// or a -inf log-weight contribute exactly zero: they are skipped, since their intermediate
/// values may be infinite and 0 x inf would poison the gradient with NaN.
#[allow(clippy::too_many_arguments)]
pub fn bwd<F: Real>(
    model: &Model,
    p: &[F],
    rng: &Rng,
    t: usize,
    dims: Dims,
    obs: &[F],
    x_prev: &[F],
    anc: &[u32],
    x: &[F],
    lw: &[F],
    dx: &[F],
    du: &[F],
    gpar: &mut [F],
) -> Vec<F> {
    let Dims { n, d, m, t_len } = dims;
    let np = model.n_params();
    let uses_noise = model.bwd_uses_noise();
    let partials: Vec<Vec<F>> = gpar
        .par_chunks_mut(CHUNK * d)
        .enumerate()
        .map(|(c, gc)| {
            let mut s = Scratch::<F>::default();
            let mut raw = vec![0f32; d];
            let mut eps = vec![F::zero(); d];
            let mut gp = vec![F::zero(); np];
            for (k, gi) in gc.chunks_mut(d).enumerate() {
                let g = c * CHUNK + k;
                let (b, i) = (g / n, g % n);
                let j = b * n + anc[g] as usize;
                let y = &obs[(b * t_len + t - 1) * m..(b * t_len + t) * m];
                gi.iter_mut().for_each(|v| *v = F::zero());
                let gx = &dx[g * d..(g + 1) * d];
                if lw[g] == F::neg_infinity()
                    || (du[g] == F::zero() && gx.iter().all(|&v| v == F::zero()))
                {
                    continue;
                }
                if uses_noise {
                    noise(rng, t, b, i, &mut raw, &mut eps);
                }
                model.propose_weigh_bwd(
                    p,
                    &x_prev[j * d..(j + 1) * d],
                    y,
                    &eps,
                    &x[g * d..(g + 1) * d],
                    &dx[g * d..(g + 1) * d],
                    du[g],
                    &mut s,
                    gi,
                    &mut gp,
                );
            }
            gp
        })
        .collect();
    let mut total = vec![F::zero(); np];
    for part in partials {
        for (a, b) in total.iter_mut().zip(part) {
            *a += b;
        }
    }
    total
}
