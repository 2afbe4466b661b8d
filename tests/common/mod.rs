#![allow(dead_code)]
use rand::{Rng, SeedableRng};
use sdpf::model::{Model, NfDpf, NfDpfSpec};

pub fn rng(seed: u64) -> rand_chacha::ChaCha8Rng {
    rand_chacha::ChaCha8Rng::seed_from_u64(seed)
}

/// Random parameters (flows far from the identity) so every term of the gradient is exercised.
pub fn random_params(model: &Model, seed: u64, scale: f64) -> Vec<f64> {
    let mut r = rng(seed);
    let mut p: Vec<f64> = (0..model.n_params())
        .map(|_| r.gen_range(-scale..scale))
        .collect();
    if let Model::Nf(nf) = model {
        let d = nf.spec.d;
        for i in 0..d {
            p[nf.off_a_mat + i * d + i] += 0.8;
        }
    }
    p
}

pub fn nf_model(d: usize, m: usize, bootstrap: bool) -> Model {
    let mut spec = NfDpfSpec::new(d, m);
    spec.hidden = vec![6];
    spec.bootstrap = bootstrap;
    Model::Nf(NfDpf::new(spec))
}

/// Relative error ||a - b|| / max(||b||, tiny).
pub fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    let num: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt();
    let den: f64 = b.iter().map(|y| y * y).sum::<f64>().sqrt();
    num / den.max(1e-300)
}

/// Central finite differences of f at x.
pub fn fd_grad(f: &mut dyn FnMut(&[f64]) -> f64, x: &[f64], h: f64) -> Vec<f64> {
    let mut xp = x.to_vec();
    (0..x.len())
        .map(|i| {
            let orig = xp[i];
            xp[i] = orig + h;
            let fp = f(&xp);
            xp[i] = orig - h;
            let fm = f(&xp);
            xp[i] = orig;
            (fp - fm) / (2.0 * h)
        })
        .collect()
}
