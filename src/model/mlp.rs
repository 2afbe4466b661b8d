//! A small tanh MLP reading its weights from the flat parameter vector.
use super::params::Layout;
use crate::nn::{ensure, Activation, Dense};
use crate::real::Real;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Mlp {
    /// Layer widths: input, hidden..., output.
    pub dims: Vec<usize>,
    pub w_off: Vec<usize>,
    pub b_off: Vec<usize>,
}

/// Activations of one evaluation: the input then every hidden layer (after tanh).
#[derive(Clone, Debug, Default)]
pub struct MlpCache<F> {
    pub act: Vec<F>,
}

/// Activations of one block evaluation: `acts[k]` holds layer k's input for every particle
/// ([dims[k]][cols], a particle per column: the MLP input, then each hidden layer after tanh);
/// `grads` the backward's buffers of the same shapes.
#[derive(Clone, Debug, Default)]
pub struct MlpBlock<F> {
    pub acts: Vec<Vec<F>>,
    grads: Vec<Vec<F>>,
}

impl Mlp {
    /// Widest layer the forward's stack buffer holds.
    pub const MAX_WIDTH: usize = 64;

    pub fn new(layout: &mut Layout, name: &str, dims: &[usize]) -> Mlp {
        assert!(
            dims.iter().all(|&w| w <= Self::MAX_WIDTH),
            "MLP layers are at most {} wide, got {dims:?}",
            Self::MAX_WIDTH
        );
        let mut w_off = Vec::new();
        let mut b_off = Vec::new();
        for k in 0..dims.len() - 1 {
            w_off.push(layout.push(format!("{name}.w{k}"), &[dims[k + 1], dims[k]]));
            b_off.push(layout.push(format!("{name}.b{k}"), &[dims[k + 1]]));
        }
        Mlp {
            dims: dims.to_vec(),
            w_off,
            b_off,
        }
    }

    pub fn n_layers(&self) -> usize {
        self.dims.len() - 1
    }

    /// Glorot-uniform hidden layers; the last layer starts at zero so the flow is the identity.
    pub fn init(&self, p: &mut [f32], rng: &mut impl rand::Rng) {
        let l = self.n_layers();
        for k in 0..l {
            let (fan_in, fan_out) = (self.dims[k], self.dims[k + 1]);
            let n = fan_in * fan_out;
            let w = &mut p[self.w_off[k]..self.w_off[k] + n];
            if k + 1 == l {
                w.iter_mut().for_each(|v| *v = 0.0);
            } else {
                let a = (6.0 / (fan_in + fan_out).max(1) as f32).sqrt();
                w.iter_mut().for_each(|v| *v = rng.gen_range(-a..a));
            }
            p[self.b_off[k]..self.b_off[k] + fan_out]
                .iter_mut()
                .for_each(|v| *v = 0.0);
        }
    }

    /// out = MLP(input); the cache keeps what the backward needs.
    pub fn forward<F: Real>(&self, p: &[F], input: &[F], out: &mut [F], cache: &mut MlpCache<F>) {
        let l = self.n_layers();
        cache.act.clear();
        cache.act.extend_from_slice(input);
        let mut start = 0;
        let mut hidden = [F::zero(); Self::MAX_WIDTH];
        for k in 0..l {
            let (ni, no) = (self.dims[k], self.dims[k + 1]);
            let w = &p[self.w_off[k]..self.w_off[k] + ni * no];
            let b = &p[self.b_off[k]..self.b_off[k] + no];
            let a = &cache.act[start..start + ni];
            let dst: &mut [F] = if k + 1 == l {
                &mut out[..no]
            } else {
                &mut hidden[..no]
            };
            for ((o, row), &bo) in dst.iter_mut().zip(w.chunks_exact(ni.max(1))).zip(b) {
                *o = row.iter().zip(a).fold(bo, |acc, (&wi, &ai)| acc + wi * ai);
            }
            if ni == 0 {
                dst.copy_from_slice(b);
            }
            if k + 1 < l {
                cache.act.extend(hidden[..no].iter().map(|v| v.tanh_fast()));
            }
            start += ni;
        }
    }

    /// Accumulates parameter gradients into `gp` and writes the input gradient to `g_in`.
    pub fn backward<F: Real>(
        &self,
        p: &[F],
        cache: &MlpCache<F>,
        g_out: &[F],
        gp: &mut [F],
        g_in: &mut [F],
    ) {
        let l = self.n_layers();
        // two stack buffers, swapped layer by layer (no allocation on the hot path)
        let mut ga = [F::zero(); Self::MAX_WIDTH];
        let mut gb = [F::zero(); Self::MAX_WIDTH];
        ga[..g_out.len()].copy_from_slice(g_out);
        let mut end = cache.act.len();
        for k in (0..l).rev() {
            let (ni, no) = (self.dims[k], self.dims[k + 1]);
            let start = end - ni;
            let a = &cache.act[start..end];
            let w = &p[self.w_off[k]..self.w_off[k] + ni * no];
            let gi = &mut gb[..ni];
            gi.iter_mut().for_each(|v| *v = F::zero());
            for o in 0..no {
                let go = ga[o];
                if go == F::zero() {
                    continue;
                }
                gp[self.b_off[k] + o] += go;
                let gw = &mut gp[self.w_off[k] + o * ni..self.w_off[k] + (o + 1) * ni];
                let row = &w[o * ni..(o + 1) * ni];
                for ((gwi, gii), (&ai, &wi)) in
                    gw.iter_mut().zip(gi.iter_mut()).zip(a.iter().zip(row))
                {
                    *gwi += go * ai;
                    *gii += go * wi;
                }
            }
            if k > 0 {
                // through tanh: a = tanh(pre)
                for (gii, &ai) in gi.iter_mut().zip(a) {
                    *gii *= F::one() - ai * ai;
                }
            }
            std::mem::swap(&mut ga, &mut gb);
            end = start;
        }
        g_in.copy_from_slice(&ga[..g_in.len()]);
    }

    fn dense(&self, k: usize) -> Dense {
        Dense {
            n_in: self.dims[k],
            n_out: self.dims[k + 1],
            w: self.w_off[k],
            b: self.b_off[k],
        }
    }

    /// Sizes the block buffers for blocks of `cols` columns (grow-only); the caller then
    /// writes the input into `blk.acts[0]`.
    pub fn prepare_block<F: Real>(&self, cols: usize, blk: &mut MlpBlock<F>) {
        let l = self.n_layers();
        blk.acts.resize_with(l, Vec::new);
        blk.grads.resize_with(l, Vec::new);
        for k in 0..l {
            ensure(&mut blk.acts[k], cols * self.dims[k]);
            ensure(&mut blk.grads[k], cols * self.dims[k]);
        }
    }

    /// out [n_out][cols] = MLP(blk.acts[0]) for every column (a particle per column, `cols` of
    /// them): one matrix product per layer.
    pub fn forward_block<F: Real>(
        &self,
        p: &[F],
        cols: usize,
        blk: &mut MlpBlock<F>,
        out: &mut [F],
    ) {
        let l = self.n_layers();
        for k in 0..l {
            let layer = self.dense(k);
            let no = layer.n_out;
            if k + 1 == l {
                layer.forward_t(p, cols, &blk.acts[k], cols, out, cols);
            } else {
                let (lo, hi) = blk.acts.split_at_mut(k + 1);
                let dst = &mut hi[0][..no * cols];
                let act = Some(Activation::Tanh);
                layer.forward_t_act(p, cols, &lo[k], cols, dst, cols, act);
            }
        }
    }

    /// Backward of `forward_block` from dL/dout [n_out][cols]: adds the parameter gradient
    /// (reduced over the first `rows` columns) to `gp` and writes dL/dinput [n_in][cols] to
    /// `g_in` for the first `need_in` inputs (the others' adjoint is not computed).
    #[allow(clippy::too_many_arguments)]
    pub fn backward_block<F: Real>(
        &self,
        p: &[F],
        rows: usize,
        cols: usize,
        blk: &mut MlpBlock<F>,
        g_out: &[F],
        gp: &mut [F],
        g_in: &mut [F],
        need_in: usize,
    ) {
        let l = self.n_layers();
        for k in (0..l).rev() {
            let layer = self.dense(k);
            let (ni, no) = (layer.n_in, layer.n_out);
            let (glo, ghi) = blk.grads.split_at_mut(k + 1);
            let gy: &[F] = if k + 1 == l {
                g_out
            } else {
                &ghi[0][..no * cols]
            };
            let x = &blk.acts[k];
            layer.backward_t(p, rows, cols, x, cols, gy, cols, gp, None, false, None);
            if k == 0 {
                layer.input_grad_t(p, cols, gy, cols, g_in, cols, need_in, false, x, cols, None);
            } else {
                // acts[k] is tanh's output: dX goes through it
                let gx = &mut glo[k][..ni * cols];
                let act = Some(Activation::Tanh);
                layer.input_grad_t(p, cols, gy, cols, gx, cols, ni, false, x, cols, act);
            }
        }
    }
}
