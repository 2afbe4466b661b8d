//! The paper's linear-Gaussian simulator: x_0 ~ N(0, I), x_t = A x_{t-1} + N(0, I),
//! y_t = B x_t + N(0, 0.1 I), A(i, j) = 0.42^(|i-j|+1), B = 0.5 I.
use super::Dataset;
use crate::model::{KnownLinear, Proposal};
use crate::rng::Rng;

/// RNG stream of the simulator (separate from the filter's streams).
const STREAM_SIM: u32 = 7;

#[derive(Clone, Debug)]
pub struct LinearSpec {
    pub d: usize,
    pub t: usize,
    pub trajectories: usize,
    pub seed: u64,
}

impl Default for LinearSpec {
    fn default() -> Self {
        LinearSpec {
            d: 10,
            t: 100,
            trajectories: 50,
            seed: 0,
        }
    }
}

pub fn simulate(spec: &LinearSpec) -> Dataset {
    let model = KnownLinear::paper(spec.d, Proposal::Bootstrap);
    simulate_model(&model, spec)
}

/// Simulate any linear-Gaussian model (Gaussian noises through Cholesky factors).
pub fn simulate_model(km: &KnownLinear, spec: &LinearSpec) -> Dataset {
    let (d, m, t_len) = (km.d, km.m, spec.t);
    let rng = Rng::new(spec.seed);
    let chol = |v: &[f64], n: usize| {
        let c = nalgebra::DMatrix::from_row_slice(n, n, v)
            .cholesky()
            .expect("positive definite")
            .l();
        (0..n * n).map(|k| c[(k / n, k % n)]).collect::<Vec<f64>>()
    };
    let lq = chol(&km.q, d);
    let lr = chol(&km.r, m);
    let mut states = Vec::with_capacity(spec.trajectories * t_len * d);
    let mut obs = Vec::with_capacity(spec.trajectories * t_len * m);
    let mut z = vec![0f32; d.max(m)];
    for b in 0..spec.trajectories {
        rng.normals(STREAM_SIM, 0, b as u32, 0, &mut z[..d]);
        let mut x: Vec<f64> = z[..d].iter().map(|&v| v as f64).collect();
        for t in 1..=t_len {
            rng.normals(STREAM_SIM, t as u32, b as u32, 0, &mut z[..d]);
            let mut xn = vec![0.0; d];
            for i in 0..d {
                let mut acc = 0.0;
                for j in 0..d {
                    acc += km.a[i * d + j] * x[j] + lq[i * d + j] * z[j] as f64;
                }
                xn[i] = acc;
            }
            x = xn;
            rng.normals(STREAM_SIM, t as u32, b as u32, 1, &mut z[..m]);
            for i in 0..m {
                let mut acc = 0.0;
                for j in 0..d {
                    acc += km.b[i * d + j] * x[j];
                }
                for j in 0..m {
                    acc += lr[i * m + j] * z[j] as f64;
                }
                obs.push(acc as f32);
            }
            states.extend(x.iter().map(|&v| v as f32));
        }
    }
    Dataset {
        name: format!("linear-d{}-seed{}", d, spec.seed),
        n_traj: spec.trajectories,
        t: t_len,
        d,
        m,
        states: Some(states),
        state_mask: None,
        observations: obs,
        actions: None,
    }
}
