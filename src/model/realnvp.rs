//! RealNVP affine coupling layers, optionally conditioned on a context, and flows of them.
//!
//! Layer k keeps x_A (indices i with i % 2 == k % 2) and transforms x_B:
//! y_B = x_B * exp(s) + t, (s_raw, t) = MLP([x_A, c]), s = S tanh(s_raw / S), log|det| = sum s.
use super::mlp::{Mlp, MlpCache};
use super::params::Layout;
use crate::real::Real;
use serde::{Deserialize, Serialize};

/// Bound on the log-scale of a coupling layer (keeps exp(s) finite).
pub const SCALE_BOUND: f64 = 3.0;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Coupling {
    pub d: usize,
    pub ctx: usize,
    pub ia: Vec<usize>,
    pub ib: Vec<usize>,
    pub mlp: Mlp,
}

/// What one layer evaluation keeps for its backward.
#[derive(Clone, Debug, Default)]
pub struct CouplingCache<F> {
    /// The B half of the layer's output (forward: y_B; inverse: x_B).
    out_b: Vec<F>,
    /// The B half of the layer's input.
    in_b: Vec<F>,
    s: Vec<F>,
    th: Vec<F>,
    mlp: MlpCache<F>,
}

impl Coupling {
    pub fn new(
        layout: &mut Layout,
        name: &str,
        d: usize,
        ctx: usize,
        parity: usize,
        hidden: &[usize],
    ) -> Self {
        assert!(
            d + ctx <= Mlp::MAX_WIDTH,
            "flow dimension + context must be at most {}",
            Mlp::MAX_WIDTH
        );
        let ia: Vec<usize> = (0..d).filter(|i| i % 2 == parity % 2).collect();
        let ib: Vec<usize> = (0..d).filter(|i| i % 2 != parity % 2).collect();
        let mut dims = vec![ia.len() + ctx];
        dims.extend_from_slice(hidden);
        dims.push(2 * ib.len());
        let mlp = Mlp::new(layout, name, &dims);
        Coupling {
            d,
            ctx,
            ia,
            ib,
            mlp,
        }
    }

    /// (s, t) of the layer into `cache.s` and `out[nb..]`; `keep` holds x_A (forward) or y_A.
    fn st<F: Real>(
        &self,
        p: &[F],
        keep: &[F],
        c: &[F],
        cache: &mut CouplingCache<F>,
        out: &mut [F],
    ) {
        let mut input = [F::zero(); Mlp::MAX_WIDTH];
        let na = self.ia.len();
        for (k, &i) in self.ia.iter().enumerate() {
            input[k] = keep[i];
        }
        input[na..na + self.ctx].copy_from_slice(c);
        let nb = self.ib.len();
        self.mlp.forward(
            p,
            &input[..na + self.ctx],
            &mut out[..2 * nb],
            &mut cache.mlp,
        );
        let sb = F::c(SCALE_BOUND);
        cache.th.clear();
        cache.s.clear();
        for &raw in &out[..nb] {
            let th = (raw / sb).tanh_fast();
            cache.th.push(th);
            cache.s.push(sb * th);
        }
    }

    /// y = f(x; c); returns log|det J|.
    pub fn forward<F: Real>(
        &self,
        p: &[F],
        x: &[F],
        c: &[F],
        y: &mut [F],
        cache: &mut CouplingCache<F>,
    ) -> F {
        let mut out = [F::zero(); Mlp::MAX_WIDTH];
        self.st(p, x, c, cache, &mut out);
        let nb = self.ib.len();
        y.copy_from_slice(x);
        cache.out_b.clear();
        cache.in_b.clear();
        let mut ld = F::zero();
        for (j, &i) in self.ib.iter().enumerate() {
            let v = x[i] * cache.s[j].exp() + out[nb + j];
            y[i] = v;
            cache.in_b.push(x[i]);
            cache.out_b.push(v);
            ld += cache.s[j];
        }
        ld
    }

    /// x = f^-1(y; c); returns log|det J_{f^-1}| = -sum s.
    pub fn inverse<F: Real>(
        &self,
        p: &[F],
        y: &[F],
        c: &[F],
        x: &mut [F],
        cache: &mut CouplingCache<F>,
    ) -> F {
        let mut out = [F::zero(); Mlp::MAX_WIDTH];
        self.st(p, y, c, cache, &mut out);
        let nb = self.ib.len();
        x.copy_from_slice(y);
        cache.out_b.clear();
        cache.in_b.clear();
        let mut ld = F::zero();
        for (j, &i) in self.ib.iter().enumerate() {
            let v = (y[i] - out[nb + j]) * (-cache.s[j]).exp();
            x[i] = v;
            cache.in_b.push(y[i]);
            cache.out_b.push(v);
            ld -= cache.s[j];
        }
        ld
    }

    /// Shared tail of both backwards: MLP backward from (g_s, g_t), adding the A-part input
    /// gradient into `g_keep` and the context gradient into `gc`.
    fn st_backward<F: Real>(
        &self,
        p: &[F],
        cache: &CouplingCache<F>,
        gs: &[F],
        gt: &[F],
        gp: &mut [F],
        g_keep: &mut [F],
        gc: &mut [F],
    ) {
        let nb = self.ib.len();
        let mut g_out = [F::zero(); Mlp::MAX_WIDTH];
        for j in 0..nb {
            g_out[j] = gs[j] * (F::one() - cache.th[j] * cache.th[j]);
            g_out[nb + j] = gt[j];
        }
        let mut g_in = [F::zero(); Mlp::MAX_WIDTH];
        let n_in = self.ia.len() + self.ctx;
        self.mlp
            .backward(p, &cache.mlp, &g_out[..2 * nb], gp, &mut g_in[..n_in]);
        for (k, &i) in self.ia.iter().enumerate() {
            g_keep[i] += g_in[k];
        }
        for k in 0..self.ctx {
            gc[k] += g_in[self.ia.len() + k];
        }
    }

    /// Backward of `forward`: given dL/dy (in `g`, overwritten with dL/dx) and dL/dlogdet.
    pub fn forward_bwd<F: Real>(
        &self,
        p: &[F],
        cache: &CouplingCache<F>,
        g: &mut [F],
        gld: F,
        gp: &mut [F],
        gc: &mut [F],
    ) {
        let nb = self.ib.len();
        let mut gs = [F::zero(); Mlp::MAX_WIDTH];
        let mut gt = [F::zero(); Mlp::MAX_WIDTH];
        for (j, &i) in self.ib.iter().enumerate() {
            let gy = g[i];
            let e = cache.s[j].exp();
            gs[j] = gy * cache.in_b[j] * e + gld;
            gt[j] = gy;
            g[i] = gy * e;
        }
        self.st_backward(p, cache, &gs[..nb], &gt[..nb], gp, g, gc);
    }

    /// Backward of `inverse`: given dL/dx (in `g`, overwritten with dL/dy) and dL/dlogdet.
    pub fn inverse_bwd<F: Real>(
        &self,
        p: &[F],
        cache: &CouplingCache<F>,
        g: &mut [F],
        gld: F,
        gp: &mut [F],
        gc: &mut [F],
    ) {
        let nb = self.ib.len();
        let mut gs = [F::zero(); Mlp::MAX_WIDTH];
        let mut gt = [F::zero(); Mlp::MAX_WIDTH];
        for (j, &i) in self.ib.iter().enumerate() {
            let gx = g[i];
            let e = (-cache.s[j]).exp();
            gs[j] = -gx * cache.out_b[j] - gld;
            gt[j] = -gx * e;
            g[i] = gx * e;
        }
        self.st_backward(p, cache, &gs[..nb], &gt[..nb], gp, g, gc);
    }
}

/// A stack of coupling layers with alternating masks, all conditioned on the same context.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Flow {
    pub d: usize,
    pub ctx: usize,
    pub layers: Vec<Coupling>,
}

/// Per-layer caches of one flow evaluation.
#[derive(Clone, Debug, Default)]
pub struct FlowCache<F> {
    layers: Vec<CouplingCache<F>>,
}

impl Flow {
    pub fn new(
        layout: &mut Layout,
        name: &str,
        d: usize,
        ctx: usize,
        n_layers: usize,
        hidden: &[usize],
    ) -> Self {
        let layers = (0..n_layers)
            .map(|k| Coupling::new(layout, &format!("{name}.l{k}"), d, ctx, k, hidden))
            .collect();
        Flow { d, ctx, layers }
    }

    pub fn init(&self, p: &mut [f32], rng: &mut impl rand::Rng) {
        for l in &self.layers {
            l.mlp.init(p, rng);
        }
    }

    fn prepare<F: Real>(&self, cache: &mut FlowCache<F>) {
        cache
            .layers
            .resize_with(self.layers.len(), Default::default);
    }

    /// y = T(x; c), returns log|det J_T(x)|.
    pub fn forward<F: Real>(
        &self,
        p: &[F],
        x: &[F],
        c: &[F],
        y: &mut [F],
        cache: &mut FlowCache<F>,
    ) -> F {
        self.prepare(cache);
        let mut buf = [F::zero(); Mlp::MAX_WIDTH];
        let cur = &mut buf[..self.d];
        cur.copy_from_slice(x);
        let mut ld = F::zero();
        for (l, lc) in self.layers.iter().zip(cache.layers.iter_mut()) {
            ld += l.forward(p, cur, c, y, lc);
            cur.copy_from_slice(y);
        }
        y.copy_from_slice(cur);
        ld
    }

    /// x = T^-1(y; c), returns log|det J_{T^-1}(y)|.
    pub fn inverse<F: Real>(
        &self,
        p: &[F],
        y: &[F],
        c: &[F],
        x: &mut [F],
        cache: &mut FlowCache<F>,
    ) -> F {
        self.prepare(cache);
        let mut buf = [F::zero(); Mlp::MAX_WIDTH];
        let cur = &mut buf[..self.d];
        cur.copy_from_slice(y);
        let mut ld = F::zero();
        for (l, lc) in self.layers.iter().zip(cache.layers.iter_mut()).rev() {
            ld += l.inverse(p, cur, c, x, lc);
            cur.copy_from_slice(x);
        }
        x.copy_from_slice(cur);
        ld
    }

    /// Backward of `forward`: `g` holds dL/dy on entry and dL/dx on exit; adds dL/dc to `gc`.
    pub fn forward_bwd<F: Real>(
        &self,
        p: &[F],
        cache: &FlowCache<F>,
        g: &mut [F],
        gld: F,
        gp: &mut [F],
        gc: &mut [F],
    ) {
        for (l, lc) in self.layers.iter().zip(cache.layers.iter()).rev() {
            l.forward_bwd(p, lc, g, gld, gp, gc);
        }
    }

    /// Backward of `inverse`: `g` holds dL/dx on entry and dL/dy on exit.
    pub fn inverse_bwd<F: Real>(
        &self,
        p: &[F],
        cache: &FlowCache<F>,
        g: &mut [F],
        gld: F,
        gp: &mut [F],
        gc: &mut [F],
    ) {
        for (l, lc) in self.layers.iter().zip(cache.layers.iter()) {
            l.inverse_bwd(p, lc, g, gld, gp, gc);
        }
    }
}
