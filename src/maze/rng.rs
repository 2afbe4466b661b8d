//! Seeding and Gaussian sampling helpers (rand 0.8 without rand_distr).

use rand::Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// SplitMix64 finaliser: decorrelates nearby (seed, index) pairs.
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Independent generator for trajectory `traj` and purpose `stream`
/// (dynamics, odometry noise, image noise), so each part can be switched off
/// or computed in any order without changing the others.
pub(crate) fn sub_rng(seed: u64, traj: u64, stream: u64) -> ChaCha8Rng {
    let s = splitmix64(
        splitmix64(splitmix64(seed) ^ traj) ^ stream.wrapping_mul(0xD6E8_FEB8_6659_FD93),
    );
    ChaCha8Rng::seed_from_u64(s)
}

/// Box-Muller standard normal sampler that keeps the spare value.
pub(crate) struct Gauss {
    spare: Option<f64>,
}

impl Gauss {
    pub(crate) fn new() -> Self {
        Gauss { spare: None }
    }

    pub(crate) fn sample<R: Rng + ?Sized>(&mut self, rng: &mut R) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        // 1 - u lies in (0, 1], so ln is finite.
        let u1: f64 = 1.0 - rng.gen::<f64>();
        let u2: f64 = rng.gen::<f64>();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
        self.spare = Some(r * s);
        r * c
    }
}
