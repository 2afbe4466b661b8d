//! The exact Kalman filter: filtering means and covariances and log p(y_1:T).
use super::Dataset;
use crate::model::KnownLinear;
use nalgebra::{DMatrix, DVector};

pub struct KalmanOut {
    /// Filtering means [B][T][d].
    pub means: Vec<f64>,
    /// Filtering covariances [B][T][d][d].
    pub covs: Vec<f64>,
    /// log p(y_1:T) per trajectory.
    pub log_lik: Vec<f64>,
}

/// Filter every trajectory; the prior of x_0 is N(m0, P0).
pub fn filter(km: &KnownLinear, data: &Dataset, m0: &[f64], p0: &[f64]) -> KalmanOut {
    let (d, m, t_len) = (km.d, km.m, data.t);
    let a = DMatrix::from_row_slice(d, d, &km.a);
    let bm = DMatrix::from_row_slice(m, d, &km.b);
    let q = DMatrix::from_row_slice(d, d, &km.q);
    let r = DMatrix::from_row_slice(m, m, &km.r);
    let mut means = Vec::with_capacity(data.n_traj * t_len * d);
    let mut covs = Vec::with_capacity(data.n_traj * t_len * d * d);
    let mut log_lik = Vec::with_capacity(data.n_traj);
    let ln2pi = (2.0 * std::f64::consts::PI).ln();
    for b in 0..data.n_traj {
        let mut mu = DVector::from_column_slice(m0);
        let mut p = DMatrix::from_row_slice(d, d, p0);
        let mut ll = 0.0;
        for t in 0..t_len {
            let mp = &a * &mu;
            let pp = &a * &p * a.transpose() + &q;
            let y = DVector::from_iterator(m, data.obs(b, t).iter().map(|&v| v as f64));
            let s = &bm * &pp * bm.transpose() + &r;
            let ch = s
                .clone()
                .cholesky()
                .expect("innovation covariance positive definite");
            let innov = &y - &bm * &mp;
            let sol = ch.solve(&innov);
            let logdet = 2.0 * ch.l().diagonal().iter().map(|v| v.ln()).sum::<f64>();
            ll += -0.5 * (innov.dot(&sol) + logdet + m as f64 * ln2pi);
            let k = &pp * bm.transpose() * ch.inverse();
            mu = &mp + &k * innov;
            let ikh = DMatrix::identity(d, d) - &k * &bm;
            // Joseph form keeps P symmetric positive definite
            p = &ikh * &pp * ikh.transpose() + &k * &r * k.transpose();
            means.extend(mu.iter());
            for i in 0..d {
                for j in 0..d {
                    covs.push(p[(i, j)]);
                }
            }
        }
        log_lik.push(ll);
    }
    KalmanOut {
        means,
        covs,
        log_lik,
    }
}

/// The paper's prior x_0 ~ N(0, I).
pub fn filter_std_prior(km: &KnownLinear, data: &Dataset) -> KalmanOut {
    let d = km.d;
    let mut p0 = vec![0.0; d * d];
    for i in 0..d {
        p0[i * d + i] = 1.0;
    }
    filter(km, data, &vec![0.0; d], &p0)
}
