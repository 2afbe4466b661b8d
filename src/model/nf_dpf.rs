//! The normalising-flow DPF of DESIGN section 3 (and the learnable bootstrap DPF, which uses
//! the dynamic model as its proposal).
use super::gaussian::{diag_logpdf, diag_logpdf_bwd, matvec, matvec_bwd};
use super::params::Layout;
use super::realnvp::{Flow, FlowBlock, FlowCache};
use crate::nn::dense::sum_cols;
use crate::nn::{ensure, Dense};
use crate::real::{Real, HALF_LOG_2PI};
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

/// Diagonal of the initial dynamic matrix A: a contraction. From A = I (a random walk, on the
/// edge of stability) the first Adam steps on the flows' scales made the learnt transition
/// expansive (about 1.8x per step at d = 10), the particles ran away (1e13 by step 100) and the
/// backward overflowed to NaN, or every log-weight became -inf (EXPERIMENTS.md, training at
/// d = 10).
pub const INIT_A_DIAG: f32 = 0.5;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct NfDpfSpec {
    pub d: usize,
    pub m: usize,
    /// Coupling layers in each flow.
    pub layers: usize,
    /// Hidden widths of each coupling MLP.
    pub hidden: Vec<usize>,
    /// Bootstrap DPF: proposal = dynamic model, no proposal flow.
    pub bootstrap: bool,
    /// Bound on every coupling layer's expanding log-scale (realnvp::GROWTH_BOUND; files
    /// written without it used the contracting side's bound, 3).
    #[serde(default = "super::realnvp::legacy_growth_bound")]
    pub growth: f64,
}

impl NfDpfSpec {
    pub fn new(d: usize, m: usize) -> Self {
        NfDpfSpec {
            d,
            m,
            layers: 2,
            hidden: vec![32],
            bootstrap: false,
            growth: super::realnvp::GROWTH_BOUND,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct NfDpf {
    pub spec: NfDpfSpec,
    pub layout: Layout,
    pub off_a_mat: usize,
    pub off_a_bias: usize,
    pub off_logsig: usize,
    pub flow_t: Flow,
    pub flow_f: Option<Flow>,
    pub off_c_mat: usize,
    pub off_c_bias: usize,
    pub off_logs: usize,
    pub flow_g: Flow,
}

/// Scratch for one particle evaluation (kept across particles so nothing is allocated per call).
#[derive(Default)]
pub struct NfScratch<F> {
    ct: FlowCache<F>,
    cf: FlowCache<F>,
    cti: FlowCache<F>,
    cgi: FlowCache<F>,
}

impl NfDpf {
    pub fn new(spec: NfDpfSpec) -> Self {
        let (d, m) = (spec.d, spec.m);
        let mut layout = Layout::default();
        let off_a_mat = layout.push("dyn.A", &[d, d]);
        let off_a_bias = layout.push("dyn.a", &[d]);
        let off_logsig = layout.push("dyn.log_sigma", &[d]);
        let flow_t = Flow::new(
            &mut layout,
            "dyn.flow",
            d,
            0,
            spec.layers,
            &spec.hidden,
            spec.growth,
        );
        let flow_f = (!spec.bootstrap).then(|| {
            Flow::new(
                &mut layout,
                "prop.flow",
                d,
                m,
                spec.layers,
                &spec.hidden,
                spec.growth,
            )
        });
        let off_c_mat = layout.push("meas.C", &[m, d]);
        let off_c_bias = layout.push("meas.c0", &[m]);
        let off_logs = layout.push("meas.log_s", &[m]);
        let flow_g = Flow::new(
            &mut layout,
            "meas.flow",
            m,
            d,
            spec.layers,
            &spec.hidden,
            spec.growth,
        );
        NfDpf {
            spec,
            layout,
            off_a_mat,
            off_a_bias,
            off_logsig,
            flow_t,
            flow_f,
            off_c_mat,
            off_c_bias,
            off_logs,
            flow_g,
        }
    }

    /// Initial parameters: A = `INIT_A_DIAG` I, unit noise scales, C = I where m = d, and
    /// identity flows (last MLP layers zero).
    pub fn init_params(&self, seed: u64) -> Vec<f32> {
        let (d, m) = (self.spec.d, self.spec.m);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut p = vec![0.0f32; self.layout.len];
        for i in 0..d {
            p[self.off_a_mat + i * d + i] = INIT_A_DIAG;
        }
        for r in 0..m {
            for c in 0..d {
                p[self.off_c_mat + r * d + c] = if r == c { 1.0 } else { 0.0 };
            }
        }
        self.flow_t.init(&mut p, &mut rng);
        if let Some(f) = &self.flow_f {
            f.init(&mut p, &mut rng);
        }
        self.flow_g.init(&mut p, &mut rng);
        p
    }

    fn dyn_mean<F: Real>(&self, p: &[F], parent: &[F]) -> Vec<F> {
        let d = self.spec.d;
        let mut mu = vec![F::zero(); d];
        matvec(
            &p[self.off_a_mat..self.off_a_mat + d * d],
            parent,
            Some(&p[self.off_a_bias..self.off_a_bias + d]),
            &mut mu,
        );
        mu
    }

    fn dyn_mean_bwd<F: Real>(
        &self,
        p: &[F],
        parent: &[F],
        gmu: &[F],
        gp: &mut [F],
        gparent: &mut [F],
    ) {
        let d = self.spec.d;
        let (ga, rest) = gp.split_at_mut(self.off_a_bias);
        matvec_bwd(
            &p[self.off_a_mat..self.off_a_mat + d * d],
            parent,
            gmu,
            Some(&mut ga[self.off_a_mat..self.off_a_mat + d * d]),
            Some(&mut rest[..d]),
            gparent,
        );
    }

    /// log p(y | x) and its pieces.
    fn log_obs_fwd<F: Real>(
        &self,
        p: &[F],
        x: &[F],
        y: &[F],
        s: &mut NfScratch<F>,
    ) -> (F, Vec<F>, Vec<F>) {
        let m = self.spec.m;
        let d = self.spec.d;
        let mut v = vec![F::zero(); m];
        let ld = self.flow_g.inverse(p, y, x, &mut v, &mut s.cgi);
        let mut mu = vec![F::zero(); m];
        matvec(
            &p[self.off_c_mat..self.off_c_mat + m * d],
            x,
            Some(&p[self.off_c_bias..self.off_c_bias + m]),
            &mut mu,
        );
        let lp = diag_logpdf(&v, &mu, &p[self.off_logs..self.off_logs + m]) + ld;
        (lp, v, mu)
    }

    fn log_obs_bwd_inner<F: Real>(
        &self,
        p: &[F],
        x: &[F],
        v: &[F],
        mu: &[F],
        g: F,
        s: &NfScratch<F>,
        gp: &mut [F],
        gx: &mut [F],
    ) {
        let (m, d) = (self.spec.m, self.spec.d);
        let mut gv = vec![F::zero(); m];
        let mut gmu = vec![F::zero(); m];
        let mut glogs = vec![F::zero(); m];
        diag_logpdf_bwd(
            v,
            mu,
            &p[self.off_logs..self.off_logs + m],
            g,
            &mut gv,
            &mut gmu,
            &mut glogs,
        );
        for i in 0..m {
            gp[self.off_logs + i] += glogs[i];
        }
        {
            let (gc, rest) = gp.split_at_mut(self.off_c_bias);
            matvec_bwd(
                &p[self.off_c_mat..self.off_c_mat + m * d],
                x,
                &gmu,
                Some(&mut gc[self.off_c_mat..self.off_c_mat + m * d]),
                Some(&mut rest[..m]),
                gx,
            );
        }
        // v = G^-1(y; x): the gradient reaches x through the context
        self.flow_g.inverse_bwd(p, &s.cgi, &mut gv, g, gp, gx);
    }

    /// log p(x | parent) and its pieces.
    fn log_dyn_fwd<F: Real>(
        &self,
        p: &[F],
        parent: &[F],
        x: &[F],
        s: &mut NfScratch<F>,
    ) -> (F, Vec<F>, Vec<F>) {
        let d = self.spec.d;
        let mut w = vec![F::zero(); d];
        let ld = self.flow_t.inverse(p, x, &[], &mut w, &mut s.cti);
        let mu = self.dyn_mean(p, parent);
        let lp = diag_logpdf(&w, &mu, &p[self.off_logsig..self.off_logsig + d]) + ld;
        (lp, w, mu)
    }

    #[allow(clippy::too_many_arguments)]
    fn log_dyn_bwd_inner<F: Real>(
        &self,
        p: &[F],
        parent: &[F],
        w: &[F],
        mu: &[F],
        g: F,
        s: &NfScratch<F>,
        gp: &mut [F],
        gx: &mut [F],
        gparent: &mut [F],
    ) {
        let d = self.spec.d;
        let mut gw = vec![F::zero(); d];
        let mut gmu = vec![F::zero(); d];
        let mut glogsig = vec![F::zero(); d];
        diag_logpdf_bwd(
            w,
            mu,
            &p[self.off_logsig..self.off_logsig + d],
            g,
            &mut gw,
            &mut gmu,
            &mut glogsig,
        );
        for i in 0..d {
            gp[self.off_logsig + i] += glogsig[i];
        }
        self.dyn_mean_bwd(p, parent, &gmu, gp, gparent);
        self.flow_t.inverse_bwd(p, &s.cti, &mut gw, g, gp, &mut []);
        for i in 0..d {
            gx[i] += gw[i];
        }
    }

    pub fn log_obs<F: Real>(&self, p: &[F], x: &[F], y: &[F], s: &mut NfScratch<F>) -> F {
        self.log_obs_fwd(p, x, y, s).0
    }

    /// Parameter gradient of g * log p(y | x) (x and y held fixed).
    pub fn log_obs_bwd<F: Real>(
        &self,
        p: &[F],
        x: &[F],
        y: &[F],
        g: F,
        s: &mut NfScratch<F>,
        gp: &mut [F],
    ) {
        let (_, v, mu) = self.log_obs_fwd(p, x, y, s);
        let mut gx = vec![F::zero(); self.spec.d];
        self.log_obs_bwd_inner(p, x, &v, &mu, g, s, gp, &mut gx);
    }

    pub fn log_dyn<F: Real>(&self, p: &[F], parent: &[F], x: &[F], s: &mut NfScratch<F>) -> F {
        self.log_dyn_fwd(p, parent, x, s).0
    }

    /// Parameter gradient of g * log p(x | parent) (both states held fixed).
    pub fn log_dyn_bwd<F: Real>(
        &self,
        p: &[F],
        parent: &[F],
        x: &[F],
        g: F,
        s: &mut NfScratch<F>,
        gp: &mut [F],
    ) {
        let (_, w, mu) = self.log_dyn_fwd(p, parent, x, s);
        let d = self.spec.d;
        let mut gx = vec![F::zero(); d];
        let mut gpar = vec![F::zero(); d];
        self.log_dyn_bwd_inner(p, parent, &w, &mu, g, s, gp, &mut gx, &mut gpar);
    }

    /// Propose x from the parent, observation and noise; returns log r (DESIGN section 2 step 4).
    pub fn propose_weigh<F: Real>(
        &self,
        p: &[F],
        parent: &[F],
        y: &[F],
        eps: &[F],
        x: &mut [F],
        s: &mut NfScratch<F>,
    ) -> F {
        self.fwd_full(p, parent, y, eps, x, s).logr
    }

    fn fwd_full<F: Real>(
        &self,
        p: &[F],
        parent: &[F],
        y: &[F],
        eps: &[F],
        x: &mut [F],
        s: &mut NfScratch<F>,
    ) -> Fwd<F> {
        let d = self.spec.d;
        let logsig = &p[self.off_logsig..self.off_logsig + d];
        let mu = self.dyn_mean(p, parent);
        let xdot: Vec<F> = (0..d).map(|i| mu[i] + logsig[i].exp() * eps[i]).collect();
        let mut z1 = vec![F::zero(); d];
        let ld_t = self.flow_t.forward(p, &xdot, &[], &mut z1, &mut s.ct);
        if let Some(ff) = &self.flow_f {
            let ld_f = ff.forward(p, &z1, y, x, &mut s.cf);
            let lq0 = diag_logpdf(&xdot, &mu, logsig);
            let logq = lq0 - ld_t - ld_f;
            let (lpd, w, mud) = self.log_dyn_fwd(p, parent, x, s);
            let (lpo, v, muo) = self.log_obs_fwd(p, x, y, s);
            Fwd {
                logr: lpd + lpo - logq,
                mu,
                xdot,
                z1,
                dyn_parts: (w, mud),
                obs_parts: (v, muo),
            }
        } else {
            x.copy_from_slice(&z1);
            let (obs, v, muo) = self.log_obs_fwd(p, &z1, y, s);
            Fwd {
                logr: obs,
                mu,
                xdot,
                z1,
                dyn_parts: (vec![], vec![]),
                obs_parts: (v, muo),
            }
        }
    }

    /// Backward of `propose_weigh`: given dL/dx (`gx`) and dL/dlog r, adds dL/dparent and dL/dtheta.
    #[allow(clippy::too_many_arguments)]
    pub fn propose_weigh_bwd<F: Real>(
        &self,
        p: &[F],
        parent: &[F],
        y: &[F],
        eps: &[F],
        gx_in: &[F],
        glogr: F,
        s: &mut NfScratch<F>,
        gparent: &mut [F],
        gp: &mut [F],
    ) {
        let d = self.spec.d;
        let mut x = vec![F::zero(); d];
        let f = self.fwd_full(p, parent, y, eps, &mut x, s);
        let mut gx = gx_in.to_vec();
        let logsig_off = self.off_logsig;
        let mut g_xdot = vec![F::zero(); d];
        let mut gmu = vec![F::zero(); d];
        let mut glogsig = vec![F::zero(); d];
        if let Some(ff) = &self.flow_f {
            let (v, muo) = &f.obs_parts;
            self.log_obs_bwd_inner(p, &x, v, muo, glogr, s, gp, &mut gx);
            let (w, mud) = &f.dyn_parts;
            self.log_dyn_bwd_inner(p, parent, w, mud, glogr, s, gp, &mut gx, gparent);
            // log q = lq0 - ldT - ldF, with d logr / d logq = -1
            let glq = -glogr;
            let mut gy = vec![F::zero(); self.spec.m];
            ff.forward_bwd(p, &s.cf, &mut gx, -glq, gp, &mut gy);
            // gx now holds dL/dz1
            self.flow_t
                .forward_bwd(p, &s.ct, &mut gx, -glq, gp, &mut []);
            g_xdot.copy_from_slice(&gx);
            let logsig = &p[logsig_off..logsig_off + d];
            diag_logpdf_bwd(
                &f.xdot,
                &f.mu,
                logsig,
                glq,
                &mut g_xdot,
                &mut gmu,
                &mut glogsig,
            );
        } else {
            let (v, muo) = &f.obs_parts;
            self.log_obs_bwd_inner(p, &f.z1, v, muo, glogr, s, gp, &mut gx);
            self.flow_t
                .forward_bwd(p, &s.ct, &mut gx, F::zero(), gp, &mut []);
            g_xdot.copy_from_slice(&gx);
        }
        // xdot = mu + exp(logsig) * eps
        for i in 0..d {
            gmu[i] += g_xdot[i];
            glogsig[i] += g_xdot[i] * p[logsig_off + i].exp() * eps[i];
            gp[logsig_off + i] += glogsig[i];
        }
        self.dyn_mean_bwd(p, parent, &gmu, gp, gparent);
    }
}

struct Fwd<F> {
    logr: F,
    mu: Vec<F>,
    xdot: Vec<F>,
    z1: Vec<F>,
    /// T^-1(x) and the dynamic mean (the caches for them stay in the scratch).
    dyn_parts: (Vec<F>, Vec<F>),
    /// G^-1(y; x) and the measurement mean.
    obs_parts: (Vec<F>, Vec<F>),
}

/// Buffers of one block evaluation of `propose_weigh` and its backward, kept across blocks
/// (grow-only) so the hot loop allocates nothing. The caller fills `parent`, `y` and `eps`
/// (and for the backward `gx`, `glogr`), [rows][..] each; the block writes `x`, `logr` (and
/// `gparent`). Inside, every state is stored a coordinate per row and a particle per column
/// ([d][cols], cols = rows rounded up to 8, the padding columns zero on input): the
/// per-particle arithmetic of the couplings and densities then runs along the SIMD lanes, as
/// the matrix products do. The padding columns are computed but never enter a reduction.
#[derive(Default)]
pub struct NfBlock<F> {
    /// The caller's scratch for the proposal noise: [rows][d rounded up to 4] uniforms, turned
    /// into normals in place (`rng::box_muller_slice`) before they go to `eps`.
    pub unif: Vec<f32>,
    pub parent: Vec<F>,
    pub y: Vec<F>,
    pub eps: Vec<F>,
    pub x: Vec<F>,
    /// [cols] (the first rows are the block's)
    pub logr: Vec<F>,
    /// [cols] (the caller writes the first rows)
    pub glogr: Vec<F>,
    pub gx: Vec<F>,
    pub gparent: Vec<F>,
    /// The inputs and outputs a particle per column ([d or m][cols], `cols_of(rows)`), for
    /// callers that gather straight into them (`propose_weigh_cols`): parent, y_t, noise,
    /// x_t and dL/dparent.
    pub pt: Vec<F>,
    pub yt: Vec<F>,
    pub et: Vec<F>,
    pub xt: Vec<F>,
    pub gpt: Vec<F>,
    mu: Vec<F>,
    xdot: Vec<F>,
    z1: Vec<F>,
    w: Vec<F>,
    v: Vec<F>,
    muo: Vec<F>,
    ld_t: Vec<F>,
    ld_f: Vec<F>,
    ld_ti: Vec<F>,
    ld_g: Vec<F>,
    zeros: Vec<F>,
    /// per-particle scratch [cols] (log-densities, reduction terms)
    lp: Vec<F>,
    /// dL/dx [d][cols] (the backward's input, then its working adjoint)
    pub g: Vec<F>,
    gw: Vec<F>,
    gv: Vec<F>,
    gmu: Vec<F>,
    gmuo: Vec<F>,
    /// exp(log sigma), exp(-log sigma), exp(-log s) and the block's log-scale gradients [d or m].
    sig: Vec<F>,
    inv_sig: Vec<F>,
    inv_s: Vec<F>,
    glogsig: Vec<F>,
    glogs: Vec<F>,
    ct: FlowBlock<F>,
    cf: FlowBlock<F>,
    cti: FlowBlock<F>,
    cgi: FlowBlock<F>,
}

/// Columns of a block of `rows` particles: whole vectors of 8 lanes.
pub fn cols_of(rows: usize) -> usize {
    rows.next_multiple_of(8)
}

impl<F: Real> NfBlock<F> {
    /// Sizes every buffer for `rows` rows of a model with state d and observation m.
    pub fn prepare(&mut self, rows: usize, d: usize, m: usize) {
        let cols = cols_of(rows);
        for v in [
            &mut self.parent,
            &mut self.eps,
            &mut self.x,
            &mut self.gx,
            &mut self.gparent,
        ] {
            ensure(v, rows * d);
        }
        ensure(&mut self.y, rows * m);
        for v in [
            &mut self.pt,
            &mut self.et,
            &mut self.xt,
            &mut self.gpt,
            &mut self.mu,
            &mut self.xdot,
            &mut self.z1,
            &mut self.w,
            &mut self.g,
            &mut self.gw,
            &mut self.gmu,
        ] {
            ensure(v, cols * d);
        }
        for v in [
            &mut self.yt,
            &mut self.v,
            &mut self.muo,
            &mut self.gv,
            &mut self.gmuo,
        ] {
            ensure(v, cols * m);
        }
        for v in [
            &mut self.logr,
            &mut self.glogr,
            &mut self.ld_t,
            &mut self.ld_f,
            &mut self.ld_ti,
            &mut self.ld_g,
            &mut self.zeros,
            &mut self.lp,
        ] {
            ensure(v, cols);
        }
        for v in [&mut self.sig, &mut self.inv_sig, &mut self.glogsig] {
            ensure(v, d);
        }
        for v in [&mut self.inv_s, &mut self.glogs] {
            ensure(v, m);
        }
        ensure(&mut self.unif, rows * d.next_multiple_of(4));
    }

    /// `prepare`, then the caller's rows of parent, y and eps into the block's columns.
    fn load_rows(&mut self, rows: usize, d: usize, m: usize) {
        let cols = cols_of(rows);
        self.prepare(rows, d, m);
        to_cols(&self.parent, rows, d, &mut self.pt, cols);
        to_cols(&self.y, rows, m, &mut self.yt, cols);
        to_cols(&self.eps, rows, d, &mut self.et, cols);
    }
}

/// dst [w][cols] = src [rows][w] transposed, the padding columns zero.
fn to_cols<F: Real>(src: &[F], rows: usize, w: usize, dst: &mut [F], cols: usize) {
    for i in 0..w {
        let row = &mut dst[i * cols..(i + 1) * cols];
        for (r, v) in row[..rows].iter_mut().enumerate() {
            *v = src[r * w + i];
        }
        row[rows..].iter_mut().for_each(|v| *v = F::zero());
    }
}

/// dst [rows][w] = the first rows columns of src [w][cols], transposed.
fn to_rows<F: Real>(src: &[F], rows: usize, w: usize, cols: usize, dst: &mut [F]) {
    for r in 0..rows {
        for i in 0..w {
            dst[r * w + i] = src[i * cols + r];
        }
    }
}

/// Adds sign x log N(x_c; mu_c, diag(1 / inv)^2) per particle (column) to `out` [cols] for
/// x, mu [k][cols] (`logs` = -log inv); `lp` [cols] is scratch. Each particle's terms are
/// summed over i in order, as the per-particle code sums them.
#[allow(clippy::too_many_arguments)]
fn logpdf_cols<F: Real>(
    cols: usize,
    k: usize,
    x: &[F],
    mu: &[F],
    logs: &[F],
    inv: &[F],
    lp: &mut [F],
    out: &mut [F],
    sign: F,
) {
    let lp = &mut lp[..cols];
    lp.iter_mut().for_each(|v| *v = F::zero());
    for i in 0..k {
        let q = i * cols..(i + 1) * cols;
        let (ls, inv_i) = (logs[i], inv[i]);
        for ((l, &xv), &mv) in lp.iter_mut().zip(&x[q.clone()]).zip(&mu[q]) {
            let z = (xv - mv) * inv_i;
            *l -= F::c(0.5) * z * z + ls + F::c(HALF_LOG_2PI);
        }
    }
    for (o, &l) in out[..cols].iter_mut().zip(&*lp) {
        *o += sign * l;
    }
}

/// Backward of `logpdf_cols` with weight g_c per particle: gx -= g z inv, gmu += g z inv (each
/// written, or added with `add`) over the columns, and glogs += g (z^2 - 1) summed over the
/// first `rows` particles (`sum_cols`); `tmp` [cols] is scratch.
#[allow(clippy::too_many_arguments)]
fn logpdf_cols_bwd<F: Real>(
    rows: usize,
    cols: usize,
    k: usize,
    x: &[F],
    mu: &[F],
    inv: &[F],
    g: &[F],
    scale: F,
    gx: &mut [F],
    gmu: &mut [F],
    add: bool,
    glogs: &mut [F],
    tmp: &mut [F],
) {
    for i in 0..k {
        let q = i * cols..(i + 1) * cols;
        let inv_i = inv[i];
        let (gxi, gmi) = (&mut gx[q.clone()], &mut gmu[q.clone()]);
        let (xi, mi) = (&x[q.clone()], &mu[q]);
        for c in 0..cols {
            let gr = g[c] * scale;
            let z = (xi[c] - mi[c]) * inv_i;
            let a = gr * z * inv_i;
            if add {
                gxi[c] -= a;
                gmi[c] += a;
            } else {
                gxi[c] = -a;
                gmi[c] = a;
            }
            tmp[c] = gr * (z * z - F::one());
        }
        glogs[i] += sum_cols(&tmp[..rows]);
    }
}

impl NfDpf {
    /// Floating-point operations of the matrix products (a multiply-add counts 2) per particle
    /// and step: (forward, forward + backward). The forward evaluates T, F, T^-1 and G^-1 (the
    /// bootstrap DPF: T and G^-1) and the means A x + a and C x + c0; the backward recomputes the
    /// forward and then does two products per layer (dX = dY W, dW += dY^T X), so a
    /// forward+backward costs four forwards, less the proposal flow's first-layer adjoint of
    /// its context y_t (nobody reads it, so it is not computed).
    pub fn matmul_flops(&self) -> (f64, f64) {
        let (d, m) = (self.spec.d as f64, self.spec.m as f64);
        let flow = |f: &Flow| -> f64 {
            f.layers
                .iter()
                .map(|c| {
                    c.mlp
                        .dims
                        .windows(2)
                        .map(|w| 2.0 * (w[0] * w[1]) as f64)
                        .sum::<f64>()
                })
                .sum()
        };
        let mut fwd = flow(&self.flow_t) + flow(&self.flow_g) + 2.0 * d * d + 2.0 * m * d;
        let mut skipped = 0.0;
        if let Some(ff) = &self.flow_f {
            fwd += flow(ff) + flow(&self.flow_t);
            skipped = ff
                .layers
                .iter()
                .map(|c| 2.0 * (c.ctx * c.mlp.dims.get(1).copied().unwrap_or(0)) as f64)
                .sum();
        }
        (fwd, 4.0 * fwd - skipped)
    }

    fn dyn_dense(&self) -> Dense {
        let d = self.spec.d;
        Dense {
            n_in: d,
            n_out: d,
            w: self.off_a_mat,
            b: self.off_a_bias,
        }
    }

    fn obs_dense(&self) -> Dense {
        let (d, m) = (self.spec.d, self.spec.m);
        Dense {
            n_in: d,
            n_out: m,
            w: self.off_c_mat,
            b: self.off_c_bias,
        }
    }

    /// The scale factors of a block evaluation (exp(+-log sigma), exp(-log s)).
    fn block_scales<F: Real>(&self, p: &[F], blk: &mut NfBlock<F>) {
        let (d, m) = (self.spec.d, self.spec.m);
        for i in 0..d {
            let ls = p[self.off_logsig + i];
            blk.sig[i] = ls.exp();
            blk.inv_sig[i] = (-ls).exp();
        }
        for i in 0..m {
            blk.inv_s[i] = (-p[self.off_logs + i]).exp();
        }
    }

    /// log p(y | x) per particle into blk.logr (added), for the states in blk.xt (or blk.z1).
    fn log_obs_block<F: Real>(&self, p: &[F], cols: usize, blk: &mut NfBlock<F>, use_z1: bool) {
        let m = self.spec.m;
        let xs = if use_z1 { &blk.z1 } else { &blk.xt };
        blk.v[..m * cols].copy_from_slice(&blk.yt[..m * cols]);
        self.flow_g
            .inverse_block(p, cols, &mut blk.v, xs, &mut blk.ld_g, &mut blk.cgi);
        self.obs_dense()
            .forward_t(p, cols, xs, cols, &mut blk.muo, cols);
        for (l, &g) in blk.logr[..cols].iter_mut().zip(&blk.ld_g[..cols]) {
            *l += g;
        }
        let logs = &p[self.off_logs..self.off_logs + m];
        logpdf_cols(
            cols,
            m,
            &blk.v,
            &blk.muo,
            logs,
            &blk.inv_s,
            &mut blk.lp,
            &mut blk.logr,
            F::one(),
        );
    }

    /// Backward of `log_obs_block` with weight blk.glogr[c] per particle: the parameter
    /// gradient into `gp` and, with `want_gx`, dL/dx (through the mean and the flow's context)
    /// added to blk.g.
    fn log_obs_bwd_block<F: Real>(
        &self,
        p: &[F],
        rows: usize,
        blk: &mut NfBlock<F>,
        use_z1: bool,
        want_gx: bool,
        gp: &mut [F],
    ) {
        let m = self.spec.m;
        let cols = cols_of(rows);
        let xs = if use_z1 { &blk.z1 } else { &blk.xt };
        blk.glogs[..m].iter_mut().for_each(|v| *v = F::zero());
        logpdf_cols_bwd(
            rows,
            cols,
            m,
            &blk.v,
            &blk.muo,
            &blk.inv_s,
            &blk.glogr,
            F::one(),
            &mut blk.gv,
            &mut blk.gmuo,
            false,
            &mut blk.glogs,
            &mut blk.lp,
        );
        let gx = want_gx.then_some((&mut blk.g[..], cols));
        self.obs_dense()
            .backward_t(p, rows, cols, xs, cols, &blk.gmuo, cols, gp, gx, true, None);
        let gc = want_gx.then_some(&mut blk.g[..]);
        self.flow_g
            .inverse_bwd_block(p, rows, cols, &mut blk.cgi, &mut blk.gv, &blk.glogr, gp, gc);
        for i in 0..m {
            gp[self.off_logs + i] += blk.glogs[i];
        }
    }

    /// log p(x | parent) = log N(T^-1(x); mu, sigma) + log|det J_{T^-1}| per particle added to
    /// blk.logr, for blk.xt, with the dynamic mean already in blk.mu.
    fn log_dyn_block<F: Real>(&self, p: &[F], cols: usize, blk: &mut NfBlock<F>) {
        let d = self.spec.d;
        let logsig = &p[self.off_logsig..self.off_logsig + d];
        blk.w[..d * cols].copy_from_slice(&blk.xt[..d * cols]);
        self.flow_t
            .inverse_block(p, cols, &mut blk.w, &[], &mut blk.ld_ti, &mut blk.cti);
        for (l, &g) in blk.logr[..cols].iter_mut().zip(&blk.ld_ti[..cols]) {
            *l += g;
        }
        logpdf_cols(
            cols,
            d,
            &blk.w,
            &blk.mu,
            logsig,
            &blk.inv_sig,
            &mut blk.lp,
            &mut blk.logr,
            F::one(),
        );
    }

    /// Backward of `log_dyn_block` with weight blk.glogr[c] per particle: dL/dmu into blk.gmu
    /// (written), dL/dx into blk.gw (written), dL/dlog sigma added to blk.glogsig and the flow's
    /// parameter gradient into `gp`.
    fn log_dyn_bwd_block<F: Real>(&self, p: &[F], rows: usize, blk: &mut NfBlock<F>, gp: &mut [F]) {
        let d = self.spec.d;
        let cols = cols_of(rows);
        logpdf_cols_bwd(
            rows,
            cols,
            d,
            &blk.w,
            &blk.mu,
            &blk.inv_sig,
            &blk.glogr,
            F::one(),
            &mut blk.gw,
            &mut blk.gmu,
            false,
            &mut blk.glogsig,
            &mut blk.lp,
        );
        self.flow_t.inverse_bwd_block(
            p,
            rows,
            cols,
            &mut blk.cti,
            &mut blk.gw,
            &blk.glogr,
            gp,
            None,
        );
    }

    /// The pseudo-likelihood's terms for a block (loss_pl): log p(y_r | x_r), plus
    /// log p(x_r | parent_r) when `with_dyn`, per row into blk.logr, for blk.x, blk.y and
    /// blk.parent.
    pub fn log_densities_block<F: Real>(
        &self,
        p: &[F],
        rows: usize,
        blk: &mut NfBlock<F>,
        with_dyn: bool,
    ) {
        let (d, m) = (self.spec.d, self.spec.m);
        let cols = cols_of(rows);
        blk.prepare(rows, d, m);
        self.block_scales(p, blk);
        to_cols(&blk.x, rows, d, &mut blk.xt, cols);
        to_cols(&blk.y, rows, m, &mut blk.yt, cols);
        blk.logr[..cols].iter_mut().for_each(|v| *v = F::zero());
        self.log_obs_block(p, cols, blk, false);
        if with_dyn {
            to_cols(&blk.parent, rows, d, &mut blk.pt, cols);
            self.dyn_dense()
                .forward_t(p, cols, &blk.pt, cols, &mut blk.mu, cols);
            self.log_dyn_block(p, cols, blk);
        }
    }

    /// Parameter gradient of sum_r blk.glogr[r] x (the terms of `log_densities_block`), added
    /// to `gp` (states held fixed), right after `log_densities_block` on the same block (it
    /// reads that evaluation's buffers).
    pub fn log_densities_bwd_block<F: Real>(
        &self,
        p: &[F],
        rows: usize,
        blk: &mut NfBlock<F>,
        with_dyn: bool,
        gp: &mut [F],
    ) {
        let d = self.spec.d;
        let cols = cols_of(rows);
        blk.glogr[rows..cols]
            .iter_mut()
            .for_each(|v| *v = F::zero());
        self.log_obs_bwd_block(p, rows, blk, false, false, gp);
        if with_dyn {
            blk.glogsig[..d].iter_mut().for_each(|v| *v = F::zero());
            self.log_dyn_bwd_block(p, rows, blk, gp);
            for i in 0..d {
                gp[self.off_logsig + i] += blk.glogsig[i];
            }
            self.dyn_dense().backward_t(
                p, rows, cols, &blk.pt, cols, &blk.gmu, cols, gp, None, false, None,
            );
        }
    }

    /// `propose_weigh` for a block of rows: x [rows][d] and log r [rows] from blk.parent, blk.y
    /// and blk.eps. The same arithmetic as the per-particle code (summed in another order), each
    /// coupling MLP as one matrix product per layer over the block.
    pub fn propose_weigh_block<F: Real>(&self, p: &[F], rows: usize, blk: &mut NfBlock<F>) {
        let (d, cols) = (self.spec.d, cols_of(rows));
        blk.load_rows(rows, d, self.spec.m);
        self.propose_weigh_cols(p, rows, blk);
        to_rows(&blk.xt, rows, d, cols, &mut blk.x);
    }

    /// `propose_weigh_block` from and into the block's columns: after `blk.prepare(rows, ..)`
    /// the caller has written blk.pt, blk.yt and blk.et ([d or m][cols_of(rows)], padding
    /// columns zero); x_t is left in blk.xt, log r in blk.logr.
    pub fn propose_weigh_cols<F: Real>(&self, p: &[F], rows: usize, blk: &mut NfBlock<F>) {
        let d = self.spec.d;
        let cols = cols_of(rows);
        self.block_scales(p, blk);
        let logsig = &p[self.off_logsig..self.off_logsig + d];
        self.dyn_dense()
            .forward_t(p, cols, &blk.pt, cols, &mut blk.mu, cols);
        for i in 0..d {
            let q = i * cols..(i + 1) * cols;
            let sig = blk.sig[i];
            for ((xd, &mu), &e) in blk.xdot[q.clone()]
                .iter_mut()
                .zip(&blk.mu[q.clone()])
                .zip(&blk.et[q])
            {
                *xd = mu + sig * e;
            }
        }
        blk.z1[..d * cols].copy_from_slice(&blk.xdot[..d * cols]);
        self.flow_t
            .forward_block(p, cols, &mut blk.z1, &[], &mut blk.ld_t, &mut blk.ct);
        blk.logr[..cols].iter_mut().for_each(|v| *v = F::zero());
        if let Some(ff) = &self.flow_f {
            blk.xt[..d * cols].copy_from_slice(&blk.z1[..d * cols]);
            ff.forward_block(p, cols, &mut blk.xt, &blk.yt, &mut blk.ld_f, &mut blk.cf);
            // log r = log p(x | parent) + log p(y | x) - (log q0(xdot) - ldT - ldF)
            for c in 0..cols {
                blk.logr[c] = blk.ld_t[c] + blk.ld_f[c];
            }
            logpdf_cols(
                cols,
                d,
                &blk.xdot,
                &blk.mu,
                logsig,
                &blk.inv_sig,
                &mut blk.lp,
                &mut blk.logr,
                -F::one(),
            );
            self.log_dyn_block(p, cols, blk);
            self.log_obs_block(p, cols, blk, false);
        } else {
            blk.xt[..d * cols].copy_from_slice(&blk.z1[..d * cols]);
            self.log_obs_block(p, cols, blk, true);
        }
    }

    /// Backward of `propose_weigh_block`: from blk.gx (dL/dx) and blk.glogr (dL/dlog r), writes
    /// blk.gparent and adds the block's parameter gradient to `gp`, each weight matrix's share
    /// reduced over the rows by one matrix product. Recomputes the forward first.
    pub fn propose_weigh_bwd_block<F: Real>(
        &self,
        p: &[F],
        rows: usize,
        blk: &mut NfBlock<F>,
        gp: &mut [F],
    ) {
        let (d, cols) = (self.spec.d, cols_of(rows));
        blk.load_rows(rows, d, self.spec.m);
        to_cols(&blk.gx, rows, d, &mut blk.g, cols);
        self.propose_weigh_bwd_cols(p, rows, blk, gp);
        // the recomputed forward's x_t too, as propose_weigh_block leaves it
        to_rows(&blk.xt, rows, d, cols, &mut blk.x);
        to_rows(&blk.gpt, rows, d, cols, &mut blk.gparent);
    }

    /// `propose_weigh_bwd_block` from and into the block's columns: the caller has written
    /// blk.pt, blk.yt, blk.et (as for `propose_weigh_cols`), blk.g (dL/dx) and blk.glogr;
    /// dL/dparent is left in blk.gpt.
    pub fn propose_weigh_bwd_cols<F: Real>(
        &self,
        p: &[F],
        rows: usize,
        blk: &mut NfBlock<F>,
        gp: &mut [F],
    ) {
        let (d, m) = (self.spec.d, self.spec.m);
        let cols = cols_of(rows);
        self.propose_weigh_cols(p, rows, blk);
        blk.glogsig[..d].iter_mut().for_each(|v| *v = F::zero());
        blk.glogs[..m].iter_mut().for_each(|v| *v = F::zero());
        blk.zeros[..cols].iter_mut().for_each(|v| *v = F::zero());
        blk.glogr[rows..cols]
            .iter_mut()
            .for_each(|v| *v = F::zero());
        let bootstrap = self.flow_f.is_none();
        self.log_obs_bwd_block(p, rows, blk, bootstrap, true, gp);
        let logsig_off = self.off_logsig;
        if let Some(ff) = &self.flow_f {
            self.log_dyn_bwd_block(p, rows, blk, gp);
            for (g, &w) in blk.g[..d * cols].iter_mut().zip(&blk.gw[..d * cols]) {
                *g += w;
            }
            // -log q = -log q0(xdot) + ldT + ldF: the flows' log-dets carry dL/dlog r
            ff.forward_bwd_block(p, rows, cols, &mut blk.cf, &mut blk.g, &blk.glogr, gp, None);
            self.flow_t.forward_bwd_block(
                p,
                rows,
                cols,
                &mut blk.ct,
                &mut blk.g,
                &blk.glogr,
                gp,
                None,
            );
            // blk.g = dL/dxdot from the flows; the base density adds with weight -dL/dlog r
            logpdf_cols_bwd(
                rows,
                cols,
                d,
                &blk.xdot,
                &blk.mu,
                &blk.inv_sig,
                &blk.glogr,
                -F::one(),
                &mut blk.g,
                &mut blk.gmu,
                true,
                &mut blk.glogsig,
                &mut blk.lp,
            );
        } else {
            self.flow_t.forward_bwd_block(
                p,
                rows,
                cols,
                &mut blk.ct,
                &mut blk.g,
                &blk.zeros,
                gp,
                None,
            );
            blk.gmu[..d * cols].iter_mut().for_each(|v| *v = F::zero());
        }
        // xdot = mu + sigma * eps
        for i in 0..d {
            let q = i * cols..(i + 1) * cols;
            let sig = blk.sig[i];
            for (gm, &g) in blk.gmu[q.clone()].iter_mut().zip(&blk.g[q.clone()]) {
                *gm += g;
            }
            for ((t, &g), &e) in blk.lp[..cols]
                .iter_mut()
                .zip(&blk.g[q.clone()])
                .zip(&blk.et[q])
            {
                *t = g * sig * e;
            }
            blk.glogsig[i] += sum_cols(&blk.lp[..rows]);
        }
        for i in 0..d {
            gp[logsig_off + i] += blk.glogsig[i];
        }
        self.dyn_dense().backward_t(
            p,
            rows,
            cols,
            &blk.pt,
            cols,
            &blk.gmu,
            cols,
            gp,
            Some((&mut blk.gpt, cols)),
            false,
            None,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The blocked forward and backward against the per-particle code, in f64, for the NF-DPF
    /// and the bootstrap DPF, at block sizes with awkward tails.
    #[test]
    fn blocked_matches_per_particle() {
        for bootstrap in [false, true] {
            let mut spec = NfDpfSpec::new(5, 3);
            spec.bootstrap = bootstrap;
            let model = NfDpf::new(spec);
            // random (not identity) flows so every path carries gradient
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
            let p: Vec<f64> = model
                .init_params(1)
                .iter()
                .map(|&v| v as f64 + rand::Rng::gen_range(&mut rng, -0.3..0.3))
                .collect();
            let (d, m) = (5, 3);
            for rows in [1usize, 63, 65] {
                let val = |i: usize, s: f64| ((i as f64 + 1.0) * s).sin();
                let mut blk = NfBlock::<f64>::default();
                blk.prepare(rows, d, m);
                for q in 0..rows * d {
                    blk.parent[q] = val(q, 0.7);
                    blk.eps[q] = val(q, 1.3);
                    blk.gx[q] = val(q, 0.9) * 0.5;
                }
                for q in 0..rows * m {
                    blk.y[q] = val(q, 0.4) * 2.0;
                }
                for r in 0..rows {
                    blk.glogr[r] = val(r, 2.1);
                }
                let mut gp_blk = vec![0.0; model.layout.len];
                model.propose_weigh_bwd_block(&p, rows, &mut blk, &mut gp_blk);
                let mut gp_ref = vec![0.0; model.layout.len];
                let mut s = NfScratch::default();
                for r in 0..rows {
                    let (par, y, eps) = (
                        &blk.parent[r * d..(r + 1) * d],
                        &blk.y[r * m..(r + 1) * m],
                        &blk.eps[r * d..(r + 1) * d],
                    );
                    let mut x = vec![0.0; d];
                    let lr = model.propose_weigh(&p, par, y, eps, &mut x, &mut s);
                    assert!(
                        (lr - blk.logr[r]).abs() < 1e-10,
                        "log r row {r}: {lr} vs {}",
                        blk.logr[r]
                    );
                    for i in 0..d {
                        assert!((x[i] - blk.x[r * d + i]).abs() < 1e-10);
                    }
                    let mut gpar = vec![0.0; d];
                    model.propose_weigh_bwd(
                        &p,
                        par,
                        y,
                        eps,
                        &blk.gx[r * d..(r + 1) * d],
                        blk.glogr[r],
                        &mut s,
                        &mut gpar,
                        &mut gp_ref,
                    );
                    for i in 0..d {
                        let (a, b) = (gpar[i], blk.gparent[r * d + i]);
                        assert!(
                            (a - b).abs() < 1e-9 * (1.0 + a.abs()),
                            "dparent row {r}: {a} vs {b}"
                        );
                    }
                }
                let scale = gp_ref.iter().fold(0f64, |a, &v| a.max(v.abs()));
                for (k, (a, b)) in gp_ref.iter().zip(&gp_blk).enumerate() {
                    assert!(
                        (a - b).abs() < 1e-10 * scale.max(1.0),
                        "bootstrap {bootstrap} rows {rows} param {k} ({}): {a} vs {b}",
                        model.layout.name_of(k)
                    );
                }
            }
        }
    }
}
