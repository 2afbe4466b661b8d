//! Diagonal Gaussian log-density with its backward, and small dense linear algebra helpers.
use crate::real::{Real, HALF_LOG_2PI};

/// log N(x; mu, diag(exp(logs))^2).
pub fn diag_logpdf<F: Real>(x: &[F], mu: &[F], logs: &[F]) -> F {
    let mut lp = F::zero();
    for i in 0..x.len() {
        let z = (x[i] - mu[i]) * (-logs[i]).exp();
        lp -= F::c(0.5) * z * z + logs[i] + F::c(HALF_LOG_2PI);
    }
    lp
}

/// Adds g * d(diag_logpdf)/d(x, mu, logs) to the given gradients.
pub fn diag_logpdf_bwd<F: Real>(
    x: &[F],
    mu: &[F],
    logs: &[F],
    g: F,
    gx: &mut [F],
    gmu: &mut [F],
    glogs: &mut [F],
) {
    for i in 0..x.len() {
        let inv = (-logs[i]).exp();
        let z = (x[i] - mu[i]) * inv;
        gx[i] -= g * z * inv;
        gmu[i] += g * z * inv;
        glogs[i] += g * (z * z - F::one());
    }
}

/// out = M v + b for a row-major (rows x cols) matrix.
pub fn matvec<F: Real>(m: &[F], v: &[F], b: Option<&[F]>, out: &mut [F]) {
    let cols = v.len();
    for (r, o) in out.iter_mut().enumerate() {
        let row = &m[r * cols..(r + 1) * cols];
        let mut acc = b.map_or(F::zero(), |b| b[r]);
        for c in 0..cols {
            acc += row[c] * v[c];
        }
        *o = acc;
    }
}

/// Backward of out = M v + b: gm += g v^T, gb += g, gv += M^T g.
pub fn matvec_bwd<F: Real>(
    m: &[F],
    v: &[F],
    g: &[F],
    gm: Option<&mut [F]>,
    gb: Option<&mut [F]>,
    gv: &mut [F],
) {
    let cols = v.len();
    if let Some(gm) = gm {
        for (r, &gr) in g.iter().enumerate() {
            for c in 0..cols {
                gm[r * cols + c] += gr * v[c];
            }
        }
    }
    if let Some(gb) = gb {
        for (r, &gr) in g.iter().enumerate() {
            gb[r] += gr;
        }
    }
    for (r, &gr) in g.iter().enumerate() {
        for c in 0..cols {
            gv[c] += m[r * cols + c] * gr;
        }
    }
}

/// Full-covariance Gaussian log-density given the precision matrix and log|Sigma|.
pub fn full_logpdf<F: Real>(x: &[F], mu: &[F], prec: &[F], logdet: F) -> F {
    let n = x.len();
    let mut q = F::zero();
    for i in 0..n {
        let di = x[i] - mu[i];
        for j in 0..n {
            q += di * prec[i * n + j] * (x[j] - mu[j]);
        }
    }
    -F::c(0.5) * q - F::c(0.5) * logdet - F::c(n as f64 * HALF_LOG_2PI)
}

/// d full_logpdf / dx = -P (x - mu) (P symmetric).
pub fn full_logpdf_grad_x<F: Real>(x: &[F], mu: &[F], prec: &[F], g: F, gx: &mut [F]) {
    let n = x.len();
    for i in 0..n {
        let mut acc = F::zero();
        for j in 0..n {
            acc += prec[i * n + j] * (x[j] - mu[j]);
        }
        gx[i] -= g * acc;
    }
}
