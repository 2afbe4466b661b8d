//! The normalising-flow DPF of DESIGN section 3 (and the learnable bootstrap DPF, which uses
//! the dynamic model as its proposal).
use super::gaussian::{diag_logpdf, diag_logpdf_bwd, matvec, matvec_bwd};
use super::params::Layout;
use super::realnvp::{Flow, FlowCache};
use crate::real::Real;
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
}

impl NfDpfSpec {
    pub fn new(d: usize, m: usize) -> Self {
        NfDpfSpec {
            d,
            m,
            layers: 2,
            hidden: vec![32],
            bootstrap: false,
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
        let flow_t = Flow::new(&mut layout, "dyn.flow", d, 0, spec.layers, &spec.hidden);
        let flow_f = (!spec.bootstrap)
            .then(|| Flow::new(&mut layout, "prop.flow", d, m, spec.layers, &spec.hidden));
        let off_c_mat = layout.push("meas.C", &[m, d]);
        let off_c_bias = layout.push("meas.c0", &[m]);
        let off_logs = layout.push("meas.log_s", &[m]);
        let flow_g = Flow::new(&mut layout, "meas.flow", m, d, spec.layers, &spec.hidden);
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
