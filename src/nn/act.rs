//! Activations over whole buffers, and the f32 exp and tanh that let them vectorise.
//!
//! libm's expf is a call per value, which keeps a loop scalar; `exp_f32` below is branch-free
//! arithmetic that LLVM turns into SIMD (8 lanes with AVX2 + FMA, chosen at run time, else SSE2),
//! within 2 ulp of the true value for arguments in [-87, 88].
use crate::real::Real;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Activation {
    #[default]
    Tanh,
    Relu,
}

impl Activation {
    /// v = act(v) in place.
    pub fn forward<F: Real>(self, v: &mut [F]) {
        match self {
            Activation::Tanh => F::tanh_slice(v),
            Activation::Relu => v.iter_mut().for_each(|x| *x = x.max(F::zero())),
        }
    }

    /// g *= act'(pre), given the activation's outputs `a`.
    pub fn backward<F: Real>(self, a: &[F], g: &mut [F]) {
        match self {
            Activation::Tanh => {
                for (gi, &ai) in g.iter_mut().zip(a) {
                    *gi *= F::one() - ai * ai;
                }
            }
            Activation::Relu => {
                for (gi, &ai) in g.iter_mut().zip(a) {
                    if ai <= F::zero() {
                        *gi = F::zero();
                    }
                }
            }
        }
    }
}

const LOG2E: f32 = std::f32::consts::LOG2_E;
// ln 2 split so that n * LN2_HI is exact for |n| < 2^9 (Cody and Waite's range reduction)
const LN2_HI: f32 = 0.693_145_75;
const LN2_LO: f32 = 1.428_606_8e-6;
/// Adding and subtracting 1.5 x 2^23 rounds an f32 of magnitude < 2^22 to the nearest integer
/// (round() itself is a library call without SSE4.1).
const ROUND: f32 = 12_582_912.0;

/// e^x for x in [-87, 88] (clamped there: callers pass bounded arguments). x = n ln 2 + r with
/// |r| <= ln 2 / 2, e^r by its Taylor series to degree 7 (remainder below 6e-9 relative), times
/// 2^n built in the exponent bits. NaN stays NaN.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * LOG2E + ROUND;
    let n = shifted - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    // shifted's low mantissa bits hold n (its bits are ROUND's plus n): 2^n from integer
    // arithmetic alone, since `as i32` (saturating) would not vectorise
    let two_n = (shifted
        .to_bits()
        .wrapping_sub(ROUND.to_bits())
        .wrapping_add(127))
        << 23;
    p * f32::from_bits(two_n)
}

/// tanh as `Real::tanh_fast` computes it ((e^2x - 1) / (e^2x + 1), a cubic near 0), with the
/// vectorisable exp.
#[inline(always)]
pub fn tanh_f32(x: f32) -> f32 {
    let x = x.clamp(-15.0, 15.0);
    let e = exp_f32(x + x);
    let big = (e - 1.0) / (e + 1.0);
    let small = x * (1.0 - x * x / 3.0);
    if x.abs() < 0.0005 {
        small
    } else {
        big
    }
}

#[inline(always)]
fn map_generic(v: &mut [f32], f: impl Fn(f32) -> f32) {
    for x in v.iter_mut() {
        *x = f(*x);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tanh_avx2(v: &mut [f32]) {
    map_generic(v, tanh_f32)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_avx2(v: &mut [f32]) {
    map_generic(v, exp_f32)
}

#[cfg(target_arch = "x86_64")]
fn has_avx2() -> bool {
    use std::sync::OnceLock;
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"))
}

/// v = tanh(v), vectorised.
pub fn tanh_slice_f32(v: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: the CPU has AVX2 and FMA (checked above)
        return unsafe { tanh_avx2(v) };
    }
    map_generic(v, tanh_f32)
}

/// v = e^v, vectorised; arguments must lie in [-87, 88].
pub fn exp_slice_f32(v: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: as in tanh_slice_f32
        return unsafe { exp_avx2(v) };
    }
    map_generic(v, exp_f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_and_tanh_match_libm() {
        let mut worst_exp = 0f64;
        let mut worst_tanh = 0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let e = exp_f32(x) as f64;
            let want = (x as f64).exp();
            worst_exp = worst_exp.max(((e - want) / want).abs());
            if x.abs() < 16.0 {
                let t = tanh_f32(x) as f64;
                worst_tanh = worst_tanh.max((t - (x as f64).tanh()).abs());
            }
            x += 0.000_731;
        }
        // 2 ulp of f32 relative for exp; a few ulp of 1 absolute for tanh (as tanh_fast)
        assert!(worst_exp < 2.5e-7, "exp relative error {worst_exp}");
        assert!(worst_tanh < 4e-7, "tanh absolute error {worst_tanh}");
        assert!(exp_f32(f32::NAN).is_nan() && tanh_f32(f32::NAN).is_nan());
        let mut v: Vec<f32> = (0..1000).map(|i| i as f32 * 0.01 - 5.0).collect();
        let want: Vec<f32> = v.iter().map(|&x| tanh_f32(x)).collect();
        tanh_slice_f32(&mut v);
        assert_eq!(
            v, want,
            "the SIMD slice and the scalar function agree bit for bit"
        );
    }

    #[test]
    fn relu_and_tanh_backward() {
        let mut v = vec![-1.0f64, 0.5, 2.0];
        Activation::Relu.forward(&mut v);
        assert_eq!(v, vec![0.0, 0.5, 2.0]);
        let mut g = vec![1.0, 1.0, 1.0];
        Activation::Relu.backward(&v, &mut g);
        assert_eq!(g, vec![0.0, 1.0, 1.0]);
        let mut t = vec![0.3f64];
        Activation::Tanh.forward(&mut t);
        let mut g = vec![2.0];
        Activation::Tanh.backward(&t, &mut g);
        assert!((g[0] - 2.0 * (1.0 - 0.3f64.tanh().powi(2))).abs() < 1e-12);
    }
}
