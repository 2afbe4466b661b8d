//! Stage `init_particles`: x_0 from the prior, log W_0 = -log N.
use crate::filter::Prior;
use crate::real::Real;
use crate::rng::{Rng, STREAM_PRIOR};
use rayon::prelude::*;

pub fn run<F: Real>(prior: &Prior, rng: &Rng, n: usize, d: usize, x0: &mut [F], lw0: &mut [F]) {
    x0.par_chunks_mut(n * d).enumerate().for_each(|(b, xb)| {
        let mut u = vec![0f32; d];
        for (i, xi) in xb.chunks_mut(d).enumerate() {
            match prior {
                Prior::Gaussian { mean, std } => {
                    rng.normals(STREAM_PRIOR, 0, b as u32, i as u32, &mut u);
                    for k in 0..d {
                        xi[k] = F::c(mean[k]) + F::c(std[k]) * F::f(u[k]);
                    }
                }
                Prior::Uniform { lo, hi } => {
                    rng.uniforms(STREAM_PRIOR, 0, b as u32, i as u32, &mut u);
                    for k in 0..d {
                        xi[k] = F::c(lo[k]) + F::c(hi[k] - lo[k]) * F::f(u[k]);
                    }
                }
            }
        }
    });
    let v = -F::c(n as f64).ln();
    lw0.iter_mut().for_each(|w| *w = v);
}
