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
                // a select with an unconditional store vectorises; a conditional store is a
                // branch per value
                for (gi, &ai) in g.iter_mut().zip(a) {
                    *gi = if ai <= F::zero() { F::zero() } else { *gi };
                }
            }
        }
    }
}

const LOG2E: f32 = std::f32::consts::LOG2_E;
// ln 2 split so that n * LN2_HI is exact for |n| < 2^9 (Cody and Waite's range reduction)
pub(crate) const LN2_HI: f32 = 0.693_145_75;
pub(crate) const LN2_LO: f32 = 1.428_606_8e-6;
/// Adding and subtracting 1.5 x 2^23 rounds an f32 of magnitude < 2^22 to the nearest integer
/// (round() itself is a library call without SSE4.1).
pub(crate) const ROUND: f32 = 12_582_912.0;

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

/// tanh(x) = x P(x^2) / Q(x^2) on |x| <= TANH_CLAMP, where tanh rounds to +-1 in f32: a
/// rational fit of degrees 10 / 8 in x minimising the largest absolute error (1.2e-9 in exact
/// arithmetic, 2.2e-8 with these f32 coefficients; fitted with mpmath by linearised least
/// squares and Lawson reweighting on 600 Chebyshev points of [0, 9]). Eleven multiply-adds and
/// one division, against e^2x's range reduction and a polynomial: tanh was a fifth of the
/// NF-DPF's CPU time. No cancellation near 0, so no small-argument branch.
const TANH_CLAMP: f32 = 9.0;
const TANH_P: [f32; 6] = [
    1.0,
    1.367_634_4e-1,
    3.863_929_5e-3,
    2.792_329_9e-5,
    3.040_076e-8,
    -1.208_294_06e-11,
];
const TANH_Q: [f32; 5] = [
    1.0,
    4.700_967_4e-1,
    2.722_954_4e-2,
    3.931_040_4e-4,
    1.281_729e-6,
];

/// tanh by the rational fit above, evaluated in f64 (without fused multiply-adds the f32
/// evaluation's rounding reaches 7 ulp of 1; this is the path of CPUs without AVX2, the AVX2
/// lanes compute the fit in f32 with fused multiply-adds). NaN stays NaN.
#[inline(always)]
pub fn tanh_f32(x: f32) -> f32 {
    let x = f64::from(x.clamp(-TANH_CLAMP, TANH_CLAMP));
    let s = x * x;
    let p = TANH_P.iter().rev().fold(0.0, |a, &c| a * s + f64::from(c));
    let q = TANH_Q.iter().rev().fold(0.0, |a, &c| a * s + f64::from(c));
    (x * p / q) as f32
}

#[inline(always)]
fn map_generic(v: &mut [f32], f: impl Fn(f32) -> f32) {
    for x in v.iter_mut() {
        *x = f(*x);
    }
}

/// AVX2 + FMA versions of exp_f32 and tanh_f32, 8 lanes at a time: the same range reduction
/// and polynomials with fused multiply-adds, and tanh's division as a reciprocal estimate with
/// one Newton step (relative error about 1e-7).
#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2 {
    use super::{LN2_HI, LN2_LO, LOG2E, ROUND, TANH_CLAMP, TANH_P, TANH_Q};
    use std::arch::x86_64::*;

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn exp8(x: __m256) -> __m256 {
        // max(c, x) / min(c, x) return x when x is NaN, so NaN stays NaN
        let x = _mm256_min_ps(
            _mm256_set1_ps(88.0),
            _mm256_max_ps(_mm256_set1_ps(-87.0), x),
        );
        let shifted = _mm256_fmadd_ps(x, _mm256_set1_ps(LOG2E), _mm256_set1_ps(ROUND));
        let n = _mm256_sub_ps(shifted, _mm256_set1_ps(ROUND));
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_HI), x);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_LO), r);
        let mut p = _mm256_set1_ps(1.0 / 5040.0);
        for c in [
            1.0 / 720.0,
            1.0 / 120.0,
            1.0 / 24.0,
            1.0 / 6.0,
            0.5,
            1.0,
            1.0,
        ] {
            p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
        }
        let bits = _mm256_sub_epi32(
            _mm256_castps_si256(shifted),
            _mm256_set1_epi32(ROUND.to_bits() as i32 - 127),
        );
        _mm256_mul_ps(p, _mm256_castsi256_ps(_mm256_slli_epi32::<23>(bits)))
    }

    /// tanh of 8 lanes (also a product's epilogue in nn::small).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn tanh8(x: __m256) -> __m256 {
        // max(c, x) / min(c, x) return x when x is NaN, so NaN stays NaN
        let x = _mm256_min_ps(
            _mm256_set1_ps(TANH_CLAMP),
            _mm256_max_ps(_mm256_set1_ps(-TANH_CLAMP), x),
        );
        let s = _mm256_mul_ps(x, x);
        let mut p = _mm256_set1_ps(TANH_P[5]);
        for &c in TANH_P[..5].iter().rev() {
            p = _mm256_fmadd_ps(p, s, _mm256_set1_ps(c));
        }
        let mut q = _mm256_set1_ps(TANH_Q[4]);
        for &c in TANH_Q[..4].iter().rev() {
            q = _mm256_fmadd_ps(q, s, _mm256_set1_ps(c));
        }
        // 1 / q as a reciprocal estimate with one Newton step (vdivps costs as much as the
        // rest of the lane's arithmetic)
        let rc = _mm256_rcp_ps(q);
        let rc = _mm256_mul_ps(rc, _mm256_fnmadd_ps(q, rc, _mm256_set1_ps(2.0)));
        _mm256_mul_ps(_mm256_mul_ps(x, p), rc)
    }

    /// Applies `$f` to `$v` in lanes of 8; the tail goes through a padded lane so every
    /// element gets the same arithmetic wherever it sits. (A macro, not a function taking a
    /// closure: closures do not inherit target features, so the lane function would not inline.)
    macro_rules! map8 {
        ($v:expr, $f:ident) => {{
            let mut chunks = $v.chunks_exact_mut(8);
            for c in &mut chunks {
                // SAFETY: c holds exactly 8 floats; unaligned loads and stores
                unsafe { _mm256_storeu_ps(c.as_mut_ptr(), $f(_mm256_loadu_ps(c.as_ptr()))) };
            }
            let tail = chunks.into_remainder();
            if !tail.is_empty() {
                let mut buf = [0f32; 8];
                buf[..tail.len()].copy_from_slice(tail);
                // SAFETY: buf holds 8 floats
                unsafe { _mm256_storeu_ps(buf.as_mut_ptr(), $f(_mm256_loadu_ps(buf.as_ptr()))) };
                tail.copy_from_slice(&buf[..tail.len()]);
            }
        }};
    }

    #[target_feature(enable = "avx2,fma")]
    pub fn tanh(v: &mut [f32]) {
        map8!(v, tanh8)
    }

    #[target_feature(enable = "avx2,fma")]
    pub fn exp(v: &mut [f32]) {
        map8!(v, exp8)
    }
}

/// Whether this CPU runs the AVX2 + FMA kernels (checked once).
#[cfg(target_arch = "x86_64")]
pub fn has_avx2() -> bool {
    use std::sync::OnceLock;
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"))
}

/// v = tanh(v), vectorised.
pub fn tanh_slice_f32(v: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: the CPU has AVX2 and FMA (checked above)
        return unsafe { avx2::tanh(v) };
    }
    map_generic(v, tanh_f32)
}

/// f32's buffer functions are the vectorised ones above.
impl Real for f32 {
    #[inline]
    fn tanh_slice(v: &mut [Self]) {
        tanh_slice_f32(v)
    }
    #[inline]
    fn exp_slice(v: &mut [Self]) {
        exp_slice_f32(v)
    }
}

/// v = e^v, vectorised; arguments must lie in [-87, 88].
pub fn exp_slice_f32(v: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: as in tanh_slice_f32
        return unsafe { avx2::exp(v) };
    }
    map_generic(v, exp_f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_and_tanh_match_libm() {
        let xs: Vec<f32> = (0..240_000).map(|i| -87.0 + i as f32 * 0.000_72).collect();
        let check = |name: &str, exp: &[f32], tanh: &[f32]| {
            let mut worst_exp = 0f64;
            let mut worst_tanh = 0f64;
            for (k, &x) in xs.iter().enumerate() {
                let want = (x as f64).exp();
                worst_exp = worst_exp.max(((exp[k] as f64 - want) / want).abs());
                worst_tanh = worst_tanh.max((tanh[k] as f64 - (x as f64).tanh()).abs());
            }
            // 2 ulp of f32 relative for exp; a few ulp of 1 absolute for tanh (as tanh_fast)
            assert!(worst_exp < 2.5e-7, "{name}: exp relative error {worst_exp}");
            assert!(
                worst_tanh < 4e-7,
                "{name}: tanh absolute error {worst_tanh}"
            );
        };
        let scalar_exp: Vec<f32> = xs.iter().map(|&x| exp_f32(x)).collect();
        let scalar_tanh: Vec<f32> = xs.iter().map(|&x| tanh_f32(x)).collect();
        check("scalar", &scalar_exp, &scalar_tanh);
        let (mut e, mut t) = (xs.clone(), xs.clone());
        exp_slice_f32(&mut e);
        tanh_slice_f32(&mut t);
        check("slice", &e, &t);
        // an element's value does not depend on where it sits (SIMD body or padded tail)
        let mut shifted = xs[3..1000].to_vec();
        tanh_slice_f32(&mut shifted);
        assert_eq!(shifted, t[3..1000].to_vec());
        let mut nan = [f32::NAN, 1.0, f32::NAN];
        tanh_slice_f32(&mut nan);
        assert!(nan[0].is_nan() && nan[2].is_nan() && !nan[1].is_nan());
        let mut nan = [f32::NAN; 9];
        exp_slice_f32(&mut nan);
        assert!(nan.iter().all(|v| v.is_nan()));
        assert!(exp_f32(f32::NAN).is_nan() && tanh_f32(f32::NAN).is_nan());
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
