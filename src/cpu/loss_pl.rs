//! Stage `loss_pl`: the block pseudo-likelihood of DESIGN section 2. Particles and weights are
//! held fixed; lineages are traced back through the stored ancestors; the gradient flows only
//! through the model's log-densities.
//!
//! The NF-DPF's terms are evaluated in blocks: for each step of a PL block, the lineage states
//! of a chunk's weighted particles form the rows of one `NfDpf::log_densities_block` call.
use super::propose_weigh::with_thread_scratch;
use crate::model::nf_dpf::NfBlock;
use crate::model::{Model, NfDpf, Scratch};
use crate::real::Real;
use rayon::prelude::*;

/// Particles per task of the NF-DPF's blocked evaluation.
const NF_CHUNK: usize = 256;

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

/// The tasks of a pass, in the order their partials are summed: (trajectory, PL block, chunk of
/// `chunk` particles).
fn tasks<F>(inp: &PlInputs<F>, chunk: usize) -> Vec<(usize, usize, usize)> {
    let nchunks = inp.n.div_ceil(chunk);
    (0..inp.b)
        .flat_map(|bi| {
            inp.blocks
                .clone()
                .flat_map(move |k| (0..nchunks).map(move |c| (bi, k, c)))
        })
        .collect()
}

/// Sums the tasks' scores and (with `want_grad`) adds their gradient partials to `grad`, in task
/// order. The constant log mu(x_start) of the state box is left out of the score.
fn merge<F: Real>(parts: Vec<(f64, Vec<F>)>, want_grad: bool, grad: &mut [F]) -> f64 {
    let mut total = 0.0;
    for (q, gp) in parts {
        total += q;
        if want_grad {
            for (a, v) in grad.iter_mut().zip(gp) {
                *a += v;
            }
        }
    }
    total
}

/// Returns L_PL and adds `coef` x dL_PL/dtheta to `grad` (when coef != 0).
pub fn run<F: Real>(inp: &PlInputs<F>, coef: f64, grad: &mut [F]) -> f64 {
    if let Model::Nf(nf) = inp.model {
        return run_nf(nf, inp, coef, grad);
    }
    run_particles(inp, coef, grad)
}

/// `run` one particle at a time (the known model; the NF-DPF's reference in tests).
fn run_particles<F: Real>(inp: &PlInputs<F>, coef: f64, grad: &mut [F]) -> f64 {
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
    let tasks = tasks(inp, chunk);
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
    scale * merge(parts, want_grad, grad)
}

/// `run` for the NF-DPF in blocks: per task (trajectory, PL block, chunk of NF_CHUNK
/// particles), the chunk's particles with non-zero weight are traced back once, then each step's
/// lineage states are scored as one block (and its parameter gradient reduced over the block).
fn run_nf<F: Real>(nf: &NfDpf, inp: &PlInputs<F>, coef: f64, grad: &mut [F]) -> f64 {
    let PlInputs {
        p,
        b,
        n,
        d,
        m,
        t_len,
        block,
        ..
    } = *inp;
    let tasks = tasks(inp, NF_CHUNK);
    let scale = -1.0 / (b * t_len) as f64;
    let want_grad = coef != 0.0;
    let np = nf.layout.len;
    let parts: Vec<(f64, Vec<F>)> = tasks
        .par_iter()
        .map(|&(bi, k, c)| {
            let s0 = k * block + 1;
            let te = ((k + 1) * block).min(t_len);
            let len = te - s0 + 1;
            let mut gp = vec![F::zero(); if want_grad { np } else { 0 }];
            // the chunk's weighted particles and their lineages: lineage[(s - s0) * rows + r]
            let mut idx = Vec::with_capacity(NF_CHUNK);
            let mut ws = Vec::with_capacity(NF_CHUNK);
            for i in c * NF_CHUNK..((c + 1) * NF_CHUNK).min(n) {
                let w = inp.lw[te][bi * n + i].exp();
                // no weight: its score may be -inf and 0 x -inf is NaN
                if w != F::zero() {
                    idx.push(i);
                    ws.push(w);
                }
            }
            let rows = idx.len();
            if rows == 0 {
                return (0.0, gp);
            }
            let mut lineage = vec![0usize; len * rows];
            for (r, &i) in idx.iter().enumerate() {
                let mut j = i;
                for sidx in (s0..=te).rev() {
                    lineage[(sidx - s0) * rows + r] = j;
                    if sidx > s0 {
                        j = inp.anc[sidx][bi * n + j] as usize;
                    }
                }
            }
            let mut score = vec![F::zero(); rows];
            with_thread_scratch(|blk: &mut NfBlock<F>| {
                blk.prepare(rows, d, m);
                for sidx in s0..=te {
                    let lin = &lineage[(sidx - s0) * rows..(sidx - s0 + 1) * rows];
                    let xs = inp.x[sidx];
                    for (r, &j) in lin.iter().enumerate() {
                        let g = bi * n + j;
                        blk.x[r * d..(r + 1) * d].copy_from_slice(&xs[g * d..(g + 1) * d]);
                    }
                    let y = &inp.obs[(bi * t_len + sidx - 1) * m..(bi * t_len + sidx) * m];
                    for r in 0..rows {
                        blk.y[r * m..(r + 1) * m].copy_from_slice(y);
                    }
                    let with_dyn = sidx > s0;
                    if with_dyn {
                        let prev = &lineage[(sidx - 1 - s0) * rows..(sidx - s0) * rows];
                        let xp = inp.x[sidx - 1];
                        for (r, &j) in prev.iter().enumerate() {
                            let g = bi * n + j;
                            blk.parent[r * d..(r + 1) * d].copy_from_slice(&xp[g * d..(g + 1) * d]);
                        }
                    }
                    nf.log_densities_block(p, rows, blk, with_dyn);
                    for (sc, &v) in score.iter_mut().zip(&blk.logr[..rows]) {
                        *sc += v;
                    }
                    if want_grad {
                        for (g, &w) in blk.glogr[..rows].iter_mut().zip(&ws) {
                            *g = w * F::c(coef * scale);
                        }
                        nf.log_densities_bwd_block(p, rows, blk, with_dyn, &mut gp);
                    }
                }
            });
            let q: f64 = ws.iter().zip(&score).map(|(&w, &sc)| (w * sc).to64()).sum();
            (q, gp)
        })
        .collect();
    scale * merge(parts, want_grad, grad)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::NfDpfSpec;
    use rand::{Rng, SeedableRng};

    /// The blocked NF-DPF pseudo-likelihood and its gradient against the per-particle code, in
    /// f64, with chunk tails, zero weights and a partial last PL block.
    #[test]
    fn blocked_pl_matches_per_particle() {
        let (b, n, d, m, t_len, block) = (2, 300, 3, 2, 5, 2);
        let nf = NfDpf::new(NfDpfSpec::new(d, m));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let p: Vec<f64> = nf
            .init_params(2)
            .iter()
            .map(|&v| v as f64 + rng.gen_range(-0.3..0.3))
            .collect();
        let model = Model::Nf(nf);
        let obs: Vec<f64> = (0..b * t_len * m)
            .map(|_| rng.gen_range(-1.0..1.0))
            .collect();
        let xs: Vec<Vec<f64>> = (0..=t_len)
            .map(|_| (0..b * n * d).map(|_| rng.gen_range(-2.0..2.0)).collect())
            .collect();
        let lws: Vec<Vec<f64>> = (0..=t_len)
            .map(|_| {
                (0..b * n)
                    .map(|i| {
                        if i % 7 == 3 {
                            f64::NEG_INFINITY
                        } else {
                            rng.gen_range(-8.0..-4.0)
                        }
                    })
                    .collect()
            })
            .collect();
        let ancs: Vec<Vec<u32>> = (0..=t_len)
            .map(|_| (0..b * n).map(|_| rng.gen_range(0..n as u32)).collect())
            .collect();
        let x: Vec<&[f64]> = xs.iter().map(|v| &v[..]).collect();
        let lw: Vec<&[f64]> = lws.iter().map(|v| &v[..]).collect();
        let anc: Vec<&[u32]> = ancs.iter().map(|v| &v[..]).collect();
        let inp = PlInputs {
            model: &model,
            p: &p,
            b,
            n,
            d,
            m,
            t_len,
            block,
            obs: &obs,
            x: &x,
            lw: &lw,
            anc: &anc,
            blocks: 0..n_blocks(t_len, block),
        };
        let mut g_blk = vec![0.0; p.len()];
        let mut g_ref = vec![0.0; p.len()];
        let l_blk = run(&inp, 0.7, &mut g_blk);
        let l_ref = run_particles(&inp, 0.7, &mut g_ref);
        assert!(
            (l_blk - l_ref).abs() < 1e-10 * l_ref.abs().max(1.0),
            "{l_blk} vs {l_ref}"
        );
        let scale = g_ref.iter().fold(0f64, |a, &v| a.max(v.abs()));
        assert!(scale > 0.0);
        for (k, (a, b)) in g_ref.iter().zip(&g_blk).enumerate() {
            assert!((a - b).abs() < 1e-10 * scale, "param {k}: {a} vs {b}");
        }
    }
}
