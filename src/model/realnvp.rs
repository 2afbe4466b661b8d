//! RealNVP affine coupling layers, optionally conditioned on a context, and flows of them.
//!
//! Layer k keeps x_A (indices i with i % 2 == k % 2) and transforms x_B:
//! y_B = x_B * exp(s) + t, (s_raw, t) = MLP([x_A, c]), s = b tanh(s_raw / b), log|det| = sum s,
//! with b = `Coupling::up` where s_raw > 0 (expansion) and `SCALE_BOUND` where s_raw <= 0
//! (contraction). ds/ds_raw = 1 - tanh(s_raw / b)^2 on both sides.
use super::mlp::{Mlp, MlpBlock, MlpCache};
use super::params::Layout;
use crate::nn::ensure;
use crate::real::Real;
use serde::{Deserialize, Serialize};

/// Bound on a coupling layer's contracting log-scale: s >= -SCALE_BOUND (keeps exp(-s) finite).
pub const SCALE_BOUND: f64 = 3.0;

/// Default bound on a coupling layer's expanding log-scale: s <= GROWTH_BOUND. Where the
/// particles are far from the data the MLP's tanh units saturate and s is the same for every
/// particle, so a transition whose flows may expand by e^3 per coupling ran away geometrically
/// (states 1e12 within 40 steps) between the few labelled steps of low-ratio runs; with
/// e^0.1 per coupling it no longer does (EXPERIMENTS.md, "The numerical failures at low ratios").
pub const GROWTH_BOUND: f64 = 0.1;

/// Files written before the expansion bound existed used SCALE_BOUND on both sides.
pub fn legacy_growth_bound() -> f64 {
    SCALE_BOUND
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Coupling {
    pub d: usize,
    pub ctx: usize,
    pub ia: Vec<usize>,
    pub ib: Vec<usize>,
    pub mlp: Mlp,
    /// Bound on the expanding log-scale (s <= up); the contracting side is SCALE_BOUND.
    #[serde(default = "legacy_growth_bound")]
    pub up: f64,
}

/// The coupling's log-scale bound for a raw MLP output: `up` for expansion, SCALE_BOUND else.
#[inline(always)]
fn side<F: Real>(raw: F, up: F, down: F) -> F {
    if raw > F::zero() {
        up
    } else {
        down
    }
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

/// What one layer keeps for the backward of a block evaluation ([..][cols] each: a particle
/// per column, so the per-particle arithmetic runs along the SIMD lanes).
#[derive(Clone, Debug, Default)]
pub struct CouplingBlock<F> {
    mlp: MlpBlock<F>,
    /// The MLP's outputs (raw s, then t) [2 nb][cols].
    out: Vec<F>,
    s: Vec<F>,
    th: Vec<F>,
    /// exp(s) (forward) or exp(-s) (inverse).
    e: Vec<F>,
    in_b: Vec<F>,
    out_b: Vec<F>,
    g_out: Vec<F>,
    g_in: Vec<F>,
}

impl Coupling {
    pub fn new(
        layout: &mut Layout,
        name: &str,
        d: usize,
        ctx: usize,
        parity: usize,
        hidden: &[usize],
        up: f64,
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
            up,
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
        let (su, sd) = (F::c(self.up), F::c(SCALE_BOUND));
        cache.th.clear();
        cache.s.clear();
        for &raw in &out[..nb] {
            let b = side(raw, su, sd);
            let th = (raw / b).tanh_fast();
            cache.th.push(th);
            cache.s.push(b * th);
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

    fn n_in(&self) -> usize {
        self.ia.len() + self.ctx
    }

    /// (s, t) for a block of `cols` particles stored one row per coordinate: `keep`
    /// [d][cols] holds x_A (forward) or y_A, `c` [ctx][cols].
    fn st_block<F: Real>(
        &self,
        p: &[F],
        cols: usize,
        keep: &[F],
        c: &[F],
        blk: &mut CouplingBlock<F>,
    ) {
        let (na, nb, nin, ctx) = (self.ia.len(), self.ib.len(), self.n_in(), self.ctx);
        self.mlp.prepare_block(cols, &mut blk.mlp);
        if nin > 0 {
            let inp = &mut blk.mlp.acts[0][..nin * cols];
            for (j, &i) in self.ia.iter().enumerate() {
                inp[j * cols..(j + 1) * cols].copy_from_slice(&keep[i * cols..(i + 1) * cols]);
            }
            inp[na * cols..].copy_from_slice(&c[..ctx * cols]);
        }
        for v in [&mut blk.out, &mut blk.g_out] {
            ensure(v, 2 * nb * cols);
        }
        for v in [
            &mut blk.s,
            &mut blk.th,
            &mut blk.e,
            &mut blk.in_b,
            &mut blk.out_b,
        ] {
            ensure(v, nb * cols);
        }
        ensure(&mut blk.g_in, nin * cols);
        self.mlp
            .forward_block(p, cols, &mut blk.mlp, &mut blk.out[..2 * nb * cols]);
        if nb == 0 {
            return;
        }
        let (su, sd) = (F::c(self.up), F::c(SCALE_BOUND));
        let th = &mut blk.th[..nb * cols];
        for (t, &o) in th.iter_mut().zip(&blk.out[..nb * cols]) {
            *t = o / side(o, su, sd);
        }
        F::tanh_slice(th);
        // tanh keeps the sign of s_raw, so th picks the same side
        for (s, &th) in blk.s[..nb * cols].iter_mut().zip(&*th) {
            *s = th * side(th, su, sd);
        }
    }

    /// The B half's update of a block: for every coordinate ib[k] and particle, with x_i its
    /// value, records x_i, writes v = f(x_i, e, t) back, records v, and adds `sign` s to the
    /// particle's log-det.
    #[inline(always)]
    fn apply_block<F: Real>(
        &self,
        cols: usize,
        x: &mut [F],
        ld: &mut [F],
        blk: &mut CouplingBlock<F>,
        sign: F,
        f: impl Fn(F, F, F) -> F,
    ) {
        let nb = self.ib.len();
        for (k, &i) in self.ib.iter().enumerate() {
            let xr = &mut x[i * cols..(i + 1) * cols];
            let t = &blk.out[(nb + k) * cols..(nb + k + 1) * cols];
            let e = &blk.e[k * cols..(k + 1) * cols];
            let inb = &mut blk.in_b[k * cols..(k + 1) * cols];
            let outb = &mut blk.out_b[k * cols..(k + 1) * cols];
            for c in 0..cols {
                let xi = xr[c];
                let v = f(xi, e[c], t[c]);
                inb[c] = xi;
                outb[c] = v;
                xr[c] = v;
            }
        }
        // each particle's log-det adds its s in the order k = 0, 1, ..
        for sk in blk.s[..nb * cols].chunks_exact(cols) {
            for (ldr, &v) in ld[..cols].iter_mut().zip(sk) {
                *ldr += sign * v;
            }
        }
    }

    /// `forward` for a block, in place on x [d][cols]; adds each particle's log|det J| to `ld`.
    pub fn forward_block<F: Real>(
        &self,
        p: &[F],
        cols: usize,
        x: &mut [F],
        c: &[F],
        ld: &mut [F],
        blk: &mut CouplingBlock<F>,
    ) {
        self.st_block(p, cols, x, c, blk);
        let nb = self.ib.len();
        blk.e[..nb * cols].copy_from_slice(&blk.s[..nb * cols]);
        F::exp_slice(&mut blk.e[..nb * cols]);
        self.apply_block(cols, x, ld, blk, F::one(), |x, e, t| x * e + t);
    }

    /// `inverse` for a block, in place on y [d][cols]; adds each particle's log|det J_{f^-1}|
    /// to `ld`.
    pub fn inverse_block<F: Real>(
        &self,
        p: &[F],
        cols: usize,
        y: &mut [F],
        c: &[F],
        ld: &mut [F],
        blk: &mut CouplingBlock<F>,
    ) {
        self.st_block(p, cols, y, c, blk);
        let nb = self.ib.len();
        for (e, &s) in blk.e[..nb * cols].iter_mut().zip(&blk.s[..nb * cols]) {
            *e = -s;
        }
        F::exp_slice(&mut blk.e[..nb * cols]);
        self.apply_block(cols, y, ld, blk, -F::one(), |y, e, t| (y - t) * e);
    }

    /// MLP backward of a block from blk.g_out, adding the A-part input gradient into `g`
    /// [d][cols] and the context gradient into `gc` [ctx][cols] when given; the parameter
    /// gradient is reduced over the first `rows` particles.
    #[allow(clippy::too_many_arguments)]
    fn st_backward_block<F: Real>(
        &self,
        p: &[F],
        rows: usize,
        cols: usize,
        blk: &mut CouplingBlock<F>,
        gp: &mut [F],
        g: &mut [F],
        gc: Option<&mut [F]>,
    ) {
        let (na, nb, nin, ctx) = (self.ia.len(), self.ib.len(), self.n_in(), self.ctx);
        // the context's adjoint only where someone reads it
        let need = if gc.is_some() { nin } else { na };
        self.mlp.backward_block(
            p,
            rows,
            cols,
            &mut blk.mlp,
            &blk.g_out[..2 * nb * cols],
            gp,
            &mut blk.g_in[..nin * cols],
            need,
        );
        if nin == 0 {
            return;
        }
        let gin = &blk.g_in[..nin * cols];
        for (j, &i) in self.ia.iter().enumerate() {
            for (gk, &v) in g[i * cols..(i + 1) * cols]
                .iter_mut()
                .zip(&gin[j * cols..(j + 1) * cols])
            {
                *gk += v;
            }
        }
        if let (Some(gc), true) = (gc, ctx > 0) {
            for (a, &v) in gc[..ctx * cols].iter_mut().zip(&gin[na * cols..]) {
                *a += v;
            }
        }
    }

    /// The B half of a block backward: for every coordinate ib[k] and particle, with g_i its
    /// adjoint, sets (dL/ds_raw, dL/dt) in blk.g_out from `f(g_i, e, in_b, out_b,
    /// dL/dlogdet) = (g_s, g_t, new g_i)` and writes the new g_i back.
    #[inline(always)]
    fn unapply_block<F: Real>(
        &self,
        cols: usize,
        g: &mut [F],
        gld: &[F],
        blk: &mut CouplingBlock<F>,
        f: impl Fn(F, F, F, F, F) -> (F, F, F),
    ) {
        let nb = self.ib.len();
        let (gs_out, gt_out) = blk.g_out[..2 * nb * cols].split_at_mut(nb * cols);
        for (k, &i) in self.ib.iter().enumerate() {
            let gr = &mut g[i * cols..(i + 1) * cols];
            let q = k * cols..(k + 1) * cols;
            let (e, th) = (&blk.e[q.clone()], &blk.th[q.clone()]);
            let (inb, outb) = (&blk.in_b[q.clone()], &blk.out_b[q.clone()]);
            let (gs, gt) = (&mut gs_out[q.clone()], &mut gt_out[q]);
            for c in 0..cols {
                let (vs, vt, gnew) = f(gr[c], e[c], inb[c], outb[c], gld[c]);
                gs[c] = vs * (F::one() - th[c] * th[c]);
                gt[c] = vt;
                gr[c] = gnew;
            }
        }
    }

    /// Backward of `forward_block`: `g` [d][cols] holds dL/dy and becomes dL/dx; `gld` [cols]
    /// is dL/dlogdet per particle.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_bwd_block<F: Real>(
        &self,
        p: &[F],
        rows: usize,
        cols: usize,
        blk: &mut CouplingBlock<F>,
        g: &mut [F],
        gld: &[F],
        gp: &mut [F],
        gc: Option<&mut [F]>,
    ) {
        // y = x e^s + t: dL/ds = gy x e^s + dL/dlogdet, dL/dt = gy, dL/dx = gy e^s
        self.unapply_block(cols, g, gld, blk, |gy, e, x, _, gl| {
            (gy * x * e + gl, gy, gy * e)
        });
        self.st_backward_block(p, rows, cols, blk, gp, g, gc);
    }

    /// Backward of `inverse_block`: `g` holds dL/dx and becomes dL/dy.
    #[allow(clippy::too_many_arguments)]
    pub fn inverse_bwd_block<F: Real>(
        &self,
        p: &[F],
        rows: usize,
        cols: usize,
        blk: &mut CouplingBlock<F>,
        g: &mut [F],
        gld: &[F],
        gp: &mut [F],
        gc: Option<&mut [F]>,
    ) {
        // x = (y - t) e^-s, log-det -sum s: dL/ds = -gx x - dL/dlogdet, dL/dt = -gx e^-s,
        // dL/dy = gx e^-s
        self.unapply_block(cols, g, gld, blk, |gx, e, _, x, gl| {
            (-gx * x - gl, -gx * e, gx * e)
        });
        self.st_backward_block(p, rows, cols, blk, gp, g, gc);
    }
}

/// A stack of coupling layers with alternating masks, all conditioned on the same context.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Flow {
    pub d: usize,
    pub ctx: usize,
    pub layers: Vec<Coupling>,
}

/// Per-layer buffers of one block evaluation of a flow.
#[derive(Clone, Debug, Default)]
pub struct FlowBlock<F> {
    layers: Vec<CouplingBlock<F>>,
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
        up: f64,
    ) -> Self {
        let layers = (0..n_layers)
            .map(|k| Coupling::new(layout, &format!("{name}.l{k}"), d, ctx, k, hidden, up))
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

    /// y = T(x; c) for a block of `cols` particles, in place on x [d][cols] (a particle per
    /// column, c [ctx][cols]); `ld` [cols] receives log|det J_T|.
    pub fn forward_block<F: Real>(
        &self,
        p: &[F],
        cols: usize,
        x: &mut [F],
        c: &[F],
        ld: &mut [F],
        blk: &mut FlowBlock<F>,
    ) {
        blk.layers.resize_with(self.layers.len(), Default::default);
        ld[..cols].iter_mut().for_each(|v| *v = F::zero());
        for (l, lb) in self.layers.iter().zip(blk.layers.iter_mut()) {
            l.forward_block(p, cols, x, c, ld, lb);
        }
    }

    /// x = T^-1(y; c) for a block, in place on y; `ld` receives log|det J_{T^-1}|.
    pub fn inverse_block<F: Real>(
        &self,
        p: &[F],
        cols: usize,
        y: &mut [F],
        c: &[F],
        ld: &mut [F],
        blk: &mut FlowBlock<F>,
    ) {
        blk.layers.resize_with(self.layers.len(), Default::default);
        ld[..cols].iter_mut().for_each(|v| *v = F::zero());
        for (l, lb) in self.layers.iter().zip(blk.layers.iter_mut()).rev() {
            l.inverse_block(p, cols, y, c, ld, lb);
        }
    }

    /// Backward of `forward_block`: `g` holds dL/dy and becomes dL/dx; adds dL/dc to `gc`;
    /// the parameter gradient is reduced over the first `rows` particles.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_bwd_block<F: Real>(
        &self,
        p: &[F],
        rows: usize,
        cols: usize,
        blk: &mut FlowBlock<F>,
        g: &mut [F],
        gld: &[F],
        gp: &mut [F],
        mut gc: Option<&mut [F]>,
    ) {
        for (l, lb) in self.layers.iter().zip(blk.layers.iter_mut()).rev() {
            l.forward_bwd_block(p, rows, cols, lb, g, gld, gp, gc.as_deref_mut());
        }
    }

    /// Backward of `inverse_block`: `g` holds dL/dx and becomes dL/dy.
    #[allow(clippy::too_many_arguments)]
    pub fn inverse_bwd_block<F: Real>(
        &self,
        p: &[F],
        rows: usize,
        cols: usize,
        blk: &mut FlowBlock<F>,
        g: &mut [F],
        gld: &[F],
        gp: &mut [F],
        mut gc: Option<&mut [F]>,
    ) {
        for (l, lb) in self.layers.iter().zip(blk.layers.iter_mut()) {
            l.inverse_bwd_block(p, rows, cols, lb, g, gld, gp, gc.as_deref_mut());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// log|det| of one coupling (d = 2: one transformed coordinate) stays in
    /// [-SCALE_BOUND, up] for MLP outputs far past both bounds, per particle and blocked, and
    /// the two agree.
    #[test]
    fn log_scale_bounded_on_both_sides() {
        let mut layout = Layout::default();
        let up = 0.1;
        let flow = Flow::new(&mut layout, "f", 2, 0, 1, &[8], up);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // zero biases and large output weights: the raw log-scale is an odd function of x_A,
        // of either sign and well beyond both bounds
        let mut p: Vec<f64> = (0..layout.len).map(|_| rng.gen_range(-4.0..4.0)).collect();
        let m = &flow.layers[0].mlp;
        for (k, &b) in m.b_off.iter().enumerate() {
            p[b..b + m.dims[k + 1]].iter_mut().for_each(|v| *v = 0.0);
        }
        let (w, n) = (m.w_off[1], m.dims[1] * m.dims[2]);
        p[w..w + n].iter_mut().for_each(|v| *v *= 5.0);
        let rows = 200;
        let x: Vec<f64> = (0..2 * rows).map(|_| rng.gen_range(-5.0..5.0)).collect();
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        let mut cache = FlowCache::default();
        // the block holds a particle per column: [coordinate][rows]
        let mut xb: Vec<f64> = (0..2 * rows)
            .map(|q| x[(q % rows) * 2 + q / rows])
            .collect();
        let mut ldb = vec![0.0; rows];
        let mut blk = FlowBlock::default();
        flow.forward_block(&p, rows, &mut xb, &[], &mut ldb, &mut blk);
        for r in 0..rows {
            let mut y = [0.0; 2];
            let ld = flow.forward(&p, &x[2 * r..2 * r + 2], &[], &mut y, &mut cache);
            assert!((-SCALE_BOUND..=up).contains(&ld), "row {r}: log|det| {ld}");
            assert!(
                (ld - ldb[r]).abs() < 1e-12,
                "row {r}: {ld} vs blocked {}",
                ldb[r]
            );
            lo = lo.min(ld);
            hi = hi.max(ld);
        }
        // both sides reached close to their bounds, so both were exercised
        assert!(
            lo < -0.9 * SCALE_BOUND && hi > 0.9 * up,
            "range [{lo}, {hi}]"
        );
    }

    /// A coupling from a file written before the expansion bound existed keeps the symmetric
    /// bound it was trained with.
    #[test]
    fn files_without_the_expansion_bound_keep_the_symmetric_one() {
        let mut layout = Layout::default();
        let c = Coupling::new(&mut layout, "c", 4, 1, 0, &[3], GROWTH_BOUND);
        let mut v = serde_json::to_value(&c).unwrap();
        assert_eq!(v["up"], serde_json::json!(GROWTH_BOUND));
        v.as_object_mut().unwrap().remove("up");
        let old: Coupling = serde_json::from_value(v).unwrap();
        assert_eq!(old.up, SCALE_BOUND);
    }
}
