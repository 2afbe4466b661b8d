//! Stage `loss_pl`: the block pseudo-likelihood of DESIGN section 2. Particles and weights are
//! held fixed; lineages are traced back through the stored ancestors; the gradient flows only
//! through the model's log-densities.
use crate::model::{Model, Scratch};
use crate::real::Real;
use rayon::prelude::*;

pub struct PlInputs<'a, F> {
    pub model: &'a Model,
    pub p: &'a [F],
    pub b: usize,
    pub n: usize,
    pub d: usize,
    pub m: usize,
    pub t_len: usize,
    pub block: usize,
    pub obs: &'a [F],
    /// Particles per step ([B][N][d] each; only the steps of `blocks` need to be present).
    pub x: &'a [&'a [F]],
    /// Normalised log-weights per step ([B][N]).
    pub lw: &'a [&'a [F]],
    /// Ancestors per step ([B][N]): anc[t] maps step-t particles to their step-(t-1) parents.
    pub anc: &'a [&'a [u32]],
    /// Which blocks to score (block k covers steps kL+1 ..= (k+1)L).
    pub blocks: std::ops::Range<usize>,
}

/// Number of PL blocks of a trajectory of length `t_len`.
pub fn n_blocks(t_len: usize, block: usize) -> usize {
    t_len.div_ceil(block)
}

/// Returns L_PL and adds `coef` x dL_PL/dtheta to `grad` (when coef != 0).
pub fn run<F: Real>(inp: &PlInputs<F>, coef: f64, grad: &mut [F]) -> f64 {
    let PlInputs {
        model,
        p,
        b,
        n,
        d,
        m,
        t_len,
        block,
        ..
    } = *inp;
    let chunk = 64;
    let nchunks = n.div_ceil(chunk);
    let blocks = inp.blocks.clone();
    let tasks: Vec<(usize, usize, usize)> = (0..b)
        .flat_map(|bi| {
            blocks
                .clone()
                .flat_map(move |k| (0..nchunks).map(move |c| (bi, k, c)))
        })
        .collect();
    let scale = -1.0 / (b * t_len) as f64;
    let want_grad = coef != 0.0 && model.n_params() > 0;
    let np = model.n_params();
    let parts: Vec<(f64, Vec<F>)> = tasks
        .par_iter()
        .map(|&(bi, k, c)| {
            let s0 = k * block + 1;
            let te = ((k + 1) * block).min(t_len);
            let mut s = Scratch::<F>::default();
            let mut gp = vec![F::zero(); if want_grad { np } else { 0 }];
            let mut q = 0.0;
            let xs = |t: usize, j: usize| &inp.x[t][(bi * n + j) * d..(bi * n + j + 1) * d];
            let mut lineage = vec![0usize; te - s0 + 1];
            for i in c * chunk..((c + 1) * chunk).min(n) {
                let w = inp.lw[te][bi * n + i].exp();
                if w == F::zero() {
                    // no weight: its score may be -inf and 0 x -inf is NaN
                    continue;
                }
                // trace back: lineage[s - s0] is the particle index at step s
                let mut j = i;
                for sidx in (s0..=te).rev() {
                    lineage[sidx - s0] = j;
                    if sidx > s0 {
                        j = inp.anc[sidx][bi * n + j] as usize;
                    }
                }
                let mut score = F::zero();
                for sidx in s0..=te {
                    let xcur = xs(sidx, lineage[sidx - s0]);
                    let y = &inp.obs[(bi * t_len + sidx - 1) * m..(bi * t_len + sidx) * m];
                    score += model.log_obs(p, xcur, y, &mut s);
                    if sidx > s0 {
                        let xprev = xs(sidx - 1, lineage[sidx - 1 - s0]);
                        score += model.log_dyn(p, xprev, xcur, &mut s);
                        if want_grad {
                            model.log_dyn_bwd(
                                p,
                                xprev,
                                xcur,
                                w * F::c(coef * scale),
                                &mut s,
                                &mut gp,
                            );
                        }
                    }
                    if want_grad {
                        model.log_obs_bwd(p, xcur, y, w * F::c(coef * scale), &mut s, &mut gp);
                    }
                }
                q += (w * score).to64();
            }
            (q, gp)
        })
        .collect();
    let mut total = 0.0;
    for (q, gp) in parts {
        total += q;
        if want_grad {
            for (a, v) in grad.iter_mut().zip(gp) {
                *a += v;
            }
        }
    }
    // log mu(x_start) is a constant of the state box and is left out
    scale * total
}
