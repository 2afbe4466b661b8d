//! Stage `propose_weigh`: draw x_t from the proposal given the ancestor and y_t, and compute
//! log r = log p(x_t | parent) + log p(y_t | x_t) - log q(x_t | parent, y_t); and its backward.
//!
//! The NF-DPF runs in blocks of CHUNK particles (`NfDpf::propose_weigh_block`): each coupling
//! MLP is a matrix product over the block, and the backward reduces each block's parameter
//! gradient with matrix products (dW = dY^T X) instead of adding it particle by particle.
//! The known model runs particle by particle (it has no parameters to reduce).
use crate::model::nf_dpf::{cols_of, NfBlock};
use crate::model::{Model, NfDpf, Scratch};
use crate::real::Real;
use crate::rng::{Rng, STREAM_PROPOSAL};
use rayon::prelude::*;
use std::any::{Any, TypeId};
use std::cell::RefCell;
use std::collections::HashMap;

/// Particles per parallel task of the forward and per block of the NF-DPF.
pub const CHUNK: usize = 256;
/// Particles per task of the backward, whose parameter-gradient partials are summed in task
/// order (deterministic for any thread count): GRAD_BLOCKS blocks of CHUNK.
pub const GRAD_BLOCKS: usize = 4;

/// Runs `f` on this thread's reusable value of type T (created on first use), so the block
/// buffers are allocated once per thread, not per block or step.
pub fn with_thread_scratch<T: Default + 'static, R>(f: impl FnOnce(&mut T) -> R) -> R {
    thread_local! {
        static SLOTS: RefCell<HashMap<TypeId, Box<dyn Any>>> = RefCell::new(HashMap::new());
    }
    // taken out while in use, so a nested call of the same type gets a fresh value
    let mut v: Box<T> = SLOTS
        .with(|s| s.borrow_mut().remove(&TypeId::of::<T>()))
        .and_then(|b| b.downcast::<T>().ok())
        .unwrap_or_default();
    let r = f(&mut v);
    SLOTS.with(|s| s.borrow_mut().insert(TypeId::of::<T>(), v));
    r
}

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
    if let Model::Nf(nf) = model {
        return run_nf(nf, p, rng, t, dims, obs, x_prev, anc, x, logr);
    }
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
    if let Model::Nf(nf) = model {
        return bwd_nf(nf, p, rng, t, dims, obs, x_prev, anc, lw, dx, du, gpar);
    }
    // only models without learnt flows get here: their backward needs x_t and the parent, not
    // the proposal noise
    let np = model.n_params();
    let partials: Vec<Vec<F>> = gpar
        .par_chunks_mut(CHUNK * d)
        .enumerate()
        .map(|(c, gc)| {
            let mut s = Scratch::<F>::default();
            let mut gp = vec![F::zero(); np];
            for (k, gi) in gc.chunks_mut(d).enumerate() {
                let g = c * CHUNK + k;
                let b = g / n;
                let j = b * n + anc[g] as usize;
                let y = &obs[(b * t_len + t - 1) * m..(b * t_len + t) * m];
                gi.iter_mut().for_each(|v| *v = F::zero());
                if !contributes(lw[g], du[g], &dx[g * d..(g + 1) * d]) {
                    continue;
                }
                model.propose_weigh_bwd(
                    p,
                    &x_prev[j * d..(j + 1) * d],
                    y,
                    &[],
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
    sum_in_order(partials, np)
}

/// Whether a particle enters the backward: a finite log-weight and an incoming adjoint (dL/dlog r
/// or dL/dx non-zero). The others contribute exactly zero, and their intermediates may be
/// infinite (0 x inf would be NaN).
#[inline]
fn contributes<F: Real>(lw: F, du: F, gx: &[F]) -> bool {
    lw != F::neg_infinity() && (du != F::zero() || gx.iter().any(|&v| v != F::zero()))
}

/// The parameter gradient: the partials summed in their order (deterministic for any thread
/// count).
fn sum_in_order<F: Real>(partials: Vec<Vec<F>>, np: usize) -> Vec<F> {
    let mut total = vec![F::zero(); np];
    for part in partials {
        for (a, b) in total.iter_mut().zip(part) {
            *a += b;
        }
    }
    total
}

/// Gathers particle g's ancestor state into column `r` of the block (blk.pt: a particle per
/// column, `cols` columns).
#[inline]
fn gather<F: Real>(
    blk: &mut NfBlock<F>,
    r: usize,
    g: usize,
    cols: usize,
    dims: Dims,
    x_prev: &[F],
    anc: &[u32],
) {
    let (n, d) = (dims.n, dims.d);
    let j = (g / n) * n + anc[g] as usize;
    for i in 0..d {
        blk.pt[i * cols + r] = x_prev[j * d + i];
    }
}

/// The block's columns past its `rows` particles (zero), and y_t of its trajectory `b` in
/// every particle's column (a block never straddles trajectories).
#[allow(clippy::too_many_arguments)]
fn fill_cols<F: Real>(
    blk: &mut NfBlock<F>,
    rows: usize,
    cols: usize,
    b: usize,
    t: usize,
    dims: Dims,
    obs: &[F],
) {
    let Dims { d, m, t_len, .. } = dims;
    for i in 0..d {
        blk.pt[i * cols + rows..(i + 1) * cols]
            .iter_mut()
            .for_each(|v| *v = F::zero());
    }
    let y = &obs[(b * t_len + t - 1) * m..(b * t_len + t) * m];
    for (i, &yi) in y.iter().enumerate() {
        let row = &mut blk.yt[i * cols..(i + 1) * cols];
        row[..rows].iter_mut().for_each(|v| *v = yi);
        row[rows..].iter_mut().for_each(|v| *v = F::zero());
    }
}

/// The block's proposal noise into blk.et (a particle per column, padding zero): for its
/// particles `pids` of trajectory `b`, the normals `Rng::normals_fast` draws for each address
/// (Philox and Box-Muller 8 particles at a time).
fn noise_rows<F: Real>(
    blk: &mut NfBlock<F>,
    rng: &Rng,
    t: usize,
    b: usize,
    pids: &[u32],
    d: usize,
) {
    let (rows, w) = (pids.len(), d.next_multiple_of(4));
    let cols = cols_of(rows);
    let u = &mut blk.unif[..rows * w];
    rng.uniforms_rows(STREAM_PROPOSAL, t as u32, b as u32, pids, w, u);
    crate::rng::box_muller_slice(u);
    for k in 0..d {
        let row = &mut blk.et[k * cols..(k + 1) * cols];
        for (r, v) in row[..rows].iter_mut().enumerate() {
            *v = F::f(blk.unif[r * w + k]);
        }
        row[rows..].iter_mut().for_each(|v| *v = F::zero());
    }
}

#[allow(clippy::too_many_arguments)]
fn run_nf<F: Real>(
    nf: &NfDpf,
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
    let Dims { n, d, m, .. } = dims;
    // blocks never straddle trajectories, so a trajectory's particles get the same arithmetic
    // whichever trajectories share the pass (trajectory groups, checkpoint replays)
    x.par_chunks_mut(n * d)
        .zip(logr.par_chunks_mut(n))
        .enumerate()
        .for_each(|(bi, (xt, lt))| {
            xt.par_chunks_mut(CHUNK * d)
                .zip(lt.par_chunks_mut(CHUNK))
                .enumerate()
                .for_each(|(c, (xc, lc))| {
                    with_thread_scratch(|blk: &mut NfBlock<F>| {
                        let rows = lc.len();
                        let cols = cols_of(rows);
                        blk.prepare(rows, d, m);
                        let mut pids = [0u32; CHUNK];
                        for r in 0..rows {
                            let g = bi * n + c * CHUNK + r;
                            gather(blk, r, g, cols, dims, x_prev, anc);
                            pids[r] = (c * CHUNK + r) as u32;
                        }
                        fill_cols(blk, rows, cols, bi, t, dims, obs);
                        noise_rows(blk, rng, t, bi, &pids[..rows], d);
                        nf.propose_weigh_cols(p, rows, blk);
                        for (r, xr) in xc.chunks_exact_mut(d).enumerate() {
                            for (i, v) in xr.iter_mut().enumerate() {
                                *v = blk.xt[i * cols + r];
                            }
                        }
                        lc.copy_from_slice(&blk.logr[..rows]);
                    })
                })
        });
}

/// The NF-DPF's backward in blocks. Only particles with an incoming adjoint and a finite
/// log-weight enter a block (the others contribute exactly zero, and their intermediates may be
/// infinite: 0 x inf would be NaN), so a block holds up to CHUNK active particles of its task.
#[allow(clippy::too_many_arguments)]
fn bwd_nf<F: Real>(
    nf: &NfDpf,
    p: &[F],
    rng: &Rng,
    t: usize,
    dims: Dims,
    obs: &[F],
    x_prev: &[F],
    anc: &[u32],
    lw: &[F],
    dx: &[F],
    du: &[F],
    gpar: &mut [F],
) -> Vec<F> {
    let Dims { n, d, m, .. } = dims;
    let np = nf.layout.len;
    let task = CHUNK * GRAD_BLOCKS;
    // tasks (and so blocks) within one trajectory, as in the forward; partials kept in
    // (trajectory, task) order for the fixed-order sum
    let partials: Vec<Vec<F>> = gpar
        .par_chunks_mut(n * d)
        .enumerate()
        .map(|(bi, gt)| {
            gt.par_chunks_mut(task * d)
                .enumerate()
                .map(|(c, gc)| {
                    let first = bi * n + c * task;
                    let mut gp = vec![F::zero(); np];
                    gc.iter_mut().for_each(|v| *v = F::zero());
                    with_thread_scratch(|blk: &mut NfBlock<F>| {
                        blk.prepare(CHUNK, d, m);
                        let mut rows_of = [0usize; CHUNK];
                        let mut pids = [0u32; CHUNK];
                        let count = gc.len() / d;
                        let mut k = 0;
                        while k < count {
                            // the block's active particles, then its column count
                            let mut act = [0usize; CHUNK];
                            let mut rows = 0;
                            while k < count && rows < CHUNK {
                                let g = first + k;
                                if contributes(lw[g], du[g], &dx[g * d..(g + 1) * d]) {
                                    act[rows] = g;
                                    rows_of[rows] = k;
                                    rows += 1;
                                }
                                k += 1;
                            }
                            if rows == 0 {
                                continue;
                            }
                            let cols = cols_of(rows);
                            for (r, &g) in act[..rows].iter().enumerate() {
                                gather(blk, r, g, cols, dims, x_prev, anc);
                                pids[r] = (g % n) as u32;
                                for i in 0..d {
                                    blk.g[i * cols + r] = dx[g * d + i];
                                }
                                blk.glogr[r] = du[g];
                            }
                            for i in 0..d {
                                blk.g[i * cols + rows..(i + 1) * cols]
                                    .iter_mut()
                                    .for_each(|v| *v = F::zero());
                            }
                            fill_cols(blk, rows, cols, bi, t, dims, obs);
                            noise_rows(blk, rng, t, bi, &pids[..rows], d);
                            nf.propose_weigh_bwd_cols(p, rows, blk, &mut gp);
                            for (r, &kk) in rows_of[..rows].iter().enumerate() {
                                for i in 0..d {
                                    gc[kk * d + i] = blk.gpt[i * cols + r];
                                }
                            }
                        }
                    });
                    gp
                })
                .collect::<Vec<_>>()
        })
        .collect::<Vec<_>>()
        .into_iter()
        .flatten()
        .collect();
    sum_in_order(partials, np)
}
