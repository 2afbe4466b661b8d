//! The known linear-Gaussian model (true parameters, nothing learnt): the correctness oracle.
//! x_t = A x_{t-1} + N(0, Q), y_t = B x_t + N(0, R); bootstrap or locally optimal proposal.
use super::gaussian::{full_logpdf, full_logpdf_grad_x, matvec, matvec_bwd};
use crate::real::{Real, HALF_LOG_2PI};
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
pub enum Proposal {
    Bootstrap,
    Optimal,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct KnownLinear {
    pub d: usize,
    pub m: usize,
    pub proposal: Proposal,
    /// Row-major matrices (f64 so the f64 gradient checks lose nothing).
    pub a: Vec<f64>,
    pub b: Vec<f64>,
    pub q: Vec<f64>,
    pub r: Vec<f64>,
    // derived
    lq: Vec<f64>,
    r_prec: Vec<f64>,
    r_logdet: f64,
    q_prec: Vec<f64>,
    q_logdet: f64,
    /// Optimal proposal: x = M parent + K y + L_sigma eps.
    opt_m: Vec<f64>,
    opt_k: Vec<f64>,
    opt_l: Vec<f64>,
    /// Predictive of y given the parent: N(H parent, S).
    h: Vec<f64>,
    s_prec: Vec<f64>,
    s_logdet: f64,
    #[serde(skip)]
    cache: MatCache,
}

/// The model's matrices in one scalar type.
#[derive(Clone, Debug, Default)]
pub struct Mats<F> {
    a: Vec<F>,
    b: Vec<F>,
    lq: Vec<F>,
    r_prec: Vec<F>,
    q_prec: Vec<F>,
    opt_m: Vec<F>,
    opt_k: Vec<F>,
    opt_l: Vec<F>,
    h: Vec<F>,
    s_prec: Vec<F>,
    /// The diagonals of B and R^-1 when both matrices are diagonal (and B is square).
    b_diag: Option<Vec<F>>,
    r_prec_diag: Option<Vec<F>>,
}

/// The diagonal of a row-major n x n matrix whose off-diagonal entries are all zero.
fn diagonal(m: &[f64], rows: usize, cols: usize) -> Option<Vec<f64>> {
    if rows != cols {
        return None;
    }
    let off_zero = (0..rows).all(|r| (0..cols).all(|c| r == c || m[r * cols + c] == 0.0));
    off_zero.then(|| (0..rows).map(|i| m[i * cols + i]).collect())
}

impl<F: Real> Mats<F> {
    fn from(k: &KnownLinear) -> Self {
        let c = |v: &[f64]| v.iter().map(|&x| F::c(x)).collect::<Vec<F>>();
        let both = diagonal(&k.b, k.m, k.d).zip(diagonal(&k.r_prec, k.m, k.m));
        Mats {
            a: c(&k.a),
            b: c(&k.b),
            lq: c(&k.lq),
            r_prec: c(&k.r_prec),
            q_prec: c(&k.q_prec),
            opt_m: c(&k.opt_m),
            opt_k: c(&k.opt_k),
            opt_l: c(&k.opt_l),
            h: c(&k.h),
            s_prec: c(&k.s_prec),
            b_diag: both.as_ref().map(|(b, _)| c(b)),
            r_prec_diag: both.as_ref().map(|(_, r)| c(r)),
        }
    }
}

/// Lazily converted matrices; not part of the model's identity.
#[derive(Clone, Debug, Default)]
pub struct MatCache {
    m32: std::sync::OnceLock<Mats<f32>>,
    m64: std::sync::OnceLock<Mats<f64>>,
}

impl PartialEq for MatCache {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

fn to_vec(m: &DMatrix<f64>) -> Vec<f64> {
    let mut v = Vec::with_capacity(m.len());
    for r in 0..m.nrows() {
        for c in 0..m.ncols() {
            v.push(m[(r, c)]);
        }
    }
    v
}

fn inv_logdet(m: &DMatrix<f64>) -> (DMatrix<f64>, f64, DMatrix<f64>) {
    let ch = m
        .clone()
        .cholesky()
        .expect("covariance must be positive definite");
    let l = ch.l();
    let logdet = 2.0 * l.diagonal().iter().map(|v| v.ln()).sum::<f64>();
    (ch.inverse(), logdet, l)
}

impl KnownLinear {
    pub fn new(
        d: usize,
        m: usize,
        a: Vec<f64>,
        b: Vec<f64>,
        q: Vec<f64>,
        r: Vec<f64>,
        proposal: Proposal,
    ) -> Self {
        let am = DMatrix::from_row_slice(d, d, &a);
        let bm = DMatrix::from_row_slice(m, d, &b);
        let qm = DMatrix::from_row_slice(d, d, &q);
        let rm = DMatrix::from_row_slice(m, m, &r);
        let (qi, q_logdet, lq) = inv_logdet(&qm);
        let (ri, r_logdet, _) = inv_logdet(&rm);
        let sigma_inv = &qi + bm.transpose() * &ri * &bm;
        let (sigma, _, _) = inv_logdet(&sigma_inv);
        let (_, _, ls) = inv_logdet(&sigma);
        let opt_m = &sigma * &qi * &am;
        let opt_k = &sigma * bm.transpose() * &ri;
        let h = &bm * &am;
        let s = &rm + &bm * &qm * bm.transpose();
        let (si, s_logdet, _) = inv_logdet(&s);
        KnownLinear {
            d,
            m,
            proposal,
            a,
            b,
            q,
            r,
            lq: to_vec(&lq),
            r_prec: to_vec(&ri),
            r_logdet,
            q_prec: to_vec(&qi),
            q_logdet,
            opt_m: to_vec(&opt_m),
            opt_k: to_vec(&opt_k),
            opt_l: to_vec(&ls),
            h: to_vec(&h),
            s_prec: to_vec(&si),
            s_logdet,
            cache: MatCache::default(),
        }
    }

    /// The paper's model: A(i,j) = 0.42^(|i-j|+1), B = 0.5 I, Q = I, R = 0.1 I.
    pub fn paper(d: usize, proposal: Proposal) -> Self {
        let mut a = vec![0.0; d * d];
        let mut b = vec![0.0; d * d];
        let mut q = vec![0.0; d * d];
        let mut r = vec![0.0; d * d];
        for i in 0..d {
            for j in 0..d {
                a[i * d + j] = 0.42f64.powi((i as i32 - j as i32).abs() + 1);
            }
            b[i * d + i] = 0.5;
            q[i * d + i] = 1.0;
            r[i * d + i] = 0.1;
        }
        Self::new(d, d, a, b, q, r, proposal)
    }

    /// The derived matrices and log-determinants by name (f64, row-major), for the GPU path's
    /// constant buffer: lq, r_prec, q_prec, opt_m, opt_k, opt_l, h, s_prec, r_logdet, q_logdet,
    /// s_logdet.
    pub fn derived(&self) -> Vec<(&'static str, Vec<f64>)> {
        vec![
            ("lq", self.lq.clone()),
            ("r_prec", self.r_prec.clone()),
            ("q_prec", self.q_prec.clone()),
            ("opt_m", self.opt_m.clone()),
            ("opt_k", self.opt_k.clone()),
            ("opt_l", self.opt_l.clone()),
            ("h", self.h.clone()),
            ("s_prec", self.s_prec.clone()),
            ("r_logdet", vec![self.r_logdet]),
            ("q_logdet", vec![self.q_logdet]),
            ("s_logdet", vec![self.s_logdet]),
        ]
    }

    pub fn with_proposal(&self, proposal: Proposal) -> Self {
        let mut k = self.clone();
        k.proposal = proposal;
        k
    }

    /// The matrices in the run's scalar type, converted once.
    fn mats<F: Real>(&self) -> &Mats<F> {
        use std::any::Any;
        let any: &dyn Any = if std::any::TypeId::of::<F>() == std::any::TypeId::of::<f32>() {
            self.cache.m32.get_or_init(|| Mats::from(self))
        } else {
            self.cache.m64.get_or_init(|| Mats::from(self))
        };
        any.downcast_ref::<Mats<F>>()
            .expect("scalar type is f32 or f64")
    }

    /// log p(y | x) = log N(y; B x, R).
    pub fn log_obs<F: Real>(&self, x: &[F], y: &[F]) -> F {
        with_scratch(self.m, |mu| self.log_obs_with(x, y, mu))
    }

    fn log_obs_with<F: Real>(&self, x: &[F], y: &[F], mu: &mut [F]) -> F {
        let mt = self.mats::<F>();
        match (&mt.b_diag, &mt.r_prec_diag) {
            // The paper's B and R are diagonal: O(d) instead of two O(d^2) products.
            (Some(bd), Some(pd)) => {
                let mut q = F::zero();
                for i in 0..self.m {
                    let e = y[i] - bd[i] * x[i];
                    q += e * pd[i] * e;
                }
                -F::c(0.5) * q - F::c(0.5 * self.r_logdet) - F::c(self.m as f64 * HALF_LOG_2PI)
            }
            _ => {
                matvec(&mt.b, x, None, mu);
                full_logpdf(y, mu, &mt.r_prec, F::c(self.r_logdet))
            }
        }
    }

    pub fn log_dyn<F: Real>(&self, parent: &[F], x: &[F]) -> F {
        let mut mu = vec![F::zero(); self.d];
        matvec(&self.mats::<F>().a, parent, None, &mut mu);
        full_logpdf(x, &mu, &self.mats::<F>().q_prec, F::c(self.q_logdet))
    }

    pub fn propose_weigh<F: Real>(&self, parent: &[F], y: &[F], eps: &[F], x: &mut [F]) -> F {
        let d = self.d;
        with_scratch(2 * d + self.m, |s| {
            let (noise, rest) = s.split_at_mut(d);
            let (ky, mu) = rest.split_at_mut(d);
            self.propose_weigh_with(parent, y, eps, x, noise, ky, mu)
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn propose_weigh_with<F: Real>(
        &self,
        parent: &[F],
        y: &[F],
        eps: &[F],
        x: &mut [F],
        noise: &mut [F],
        ky: &mut [F],
        mu: &mut [F],
    ) -> F {
        let mt = self.mats::<F>();
        match self.proposal {
            Proposal::Bootstrap => {
                lower_matvec(&mt.lq, eps, noise);
                matvec(&mt.a, parent, Some(noise), x);
                self.log_obs_with(x, y, mu)
            }
            Proposal::Optimal => {
                matvec(&mt.opt_l, eps, None, noise);
                matvec(&mt.opt_k, y, Some(noise), ky);
                matvec(&mt.opt_m, parent, Some(ky), x);
                matvec(&mt.h, parent, None, mu);
                full_logpdf(y, mu, &mt.s_prec, F::c(self.s_logdet))
            }
        }
    }

    /// Backward: adds dL/dparent given the output x_t, dL/dx_t and dL/dlog r (the model has no
    /// parameters, and x_t = (linear in the parent) + noise, so nothing is recomputed).
    pub fn propose_weigh_bwd<F: Real>(
        &self,
        parent: &[F],
        y: &[F],
        x: &[F],
        gx_in: &[F],
        glogr: F,
        gparent: &mut [F],
    ) {
        let (d, m) = (self.d, self.m);
        let mt = self.mats::<F>();
        with_scratch(d + 2 * m, |s| {
            let (gx, s) = s.split_at_mut(d);
            let (mu, gmu) = s.split_at_mut(m);
            gx.copy_from_slice(gx_in);
            let mat = match self.proposal {
                Proposal::Bootstrap => {
                    // log r = log N(y; B x, R): d/dx = B^T R^-1 (y - B x); x = A parent + noise.
                    match (&mt.b_diag, &mt.r_prec_diag) {
                        (Some(bd), Some(pd)) => {
                            for i in 0..m {
                                gx[i] += glogr * bd[i] * pd[i] * (y[i] - bd[i] * x[i]);
                            }
                        }
                        _ => {
                            matvec(&mt.b, x, None, mu);
                            // d/dmu log N(y; mu, R) = -d/dy
                            full_logpdf_grad_x(mu, y, &mt.r_prec, glogr, gmu);
                            matvec_bwd(&mt.b, x, gmu, None, None, gx);
                        }
                    }
                    &mt.a
                }
                Proposal::Optimal => {
                    // x = M parent + K y + L eps, log r = log N(y; H parent, S)
                    matvec(&mt.h, parent, None, mu);
                    full_logpdf_grad_x(mu, y, &mt.s_prec, glogr, gmu);
                    matvec_bwd(&mt.h, parent, gmu, None, None, gparent);
                    &mt.opt_m
                }
            };
            // gparent += mat^T gx
            matvec_bwd(mat, parent, gx, None, None, gparent);
        })
    }
}

/// Run `f` on a zeroed scratch slice of `len` values: on the stack when small (the per-particle
/// hot path), on the heap otherwise.
#[inline]
fn with_scratch<F: Real, R>(len: usize, f: impl FnOnce(&mut [F]) -> R) -> R {
    const STACK: usize = 512;
    if len <= STACK {
        let mut a = [F::zero(); STACK];
        f(&mut a[..len])
    } else {
        let mut v = vec![F::zero(); len];
        f(&mut v)
    }
}

/// out = L v for a row-major lower-triangular L (the Cholesky factor): skips the zero half.
#[inline]
fn lower_matvec<F: Real>(l: &[F], v: &[F], out: &mut [F]) {
    let n = v.len();
    for r in 0..n {
        let row = &l[r * n..r * n + r + 1];
        let mut acc = F::zero();
        for c in 0..=r {
            acc += row[c] * v[c];
        }
        out[r] = acc;
    }
}
