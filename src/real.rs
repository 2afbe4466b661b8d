//! The scalar type of the CPU path: f32 for runs, f64 for finite-difference gradient checks.
use num_traits::{Float, FromPrimitive};
use std::fmt::Debug;
use std::iter::Sum;

pub trait Real:
    Float
    + FromPrimitive
    + Debug
    + Default
    + Send
    + Sync
    + Sum
    + std::ops::AddAssign
    + std::ops::SubAssign
    + std::ops::MulAssign
    + 'static
{
    #[inline]
    fn c(x: f64) -> Self {
        Self::from_f64(x).unwrap()
    }
    #[inline]
    fn f(x: f32) -> Self {
        Self::from_f32(x).unwrap()
    }
    #[inline]
    fn to64(self) -> f64 {
        self.to_f64().unwrap()
    }
    /// tanh through one exp: libm's tanhf (via expm1f) dominated the CPU profile. Accurate to
    /// a few ulps of 1 in absolute terms, which is what an activation needs.
    #[inline]
    fn tanh_fast(self) -> Self {
        let x = self.max(Self::c(-15.0)).min(Self::c(15.0));
        if x.abs() < Self::c(0.0005) {
            return x * (Self::one() - x * x / Self::c(3.0));
        }
        let e = (x + x).exp();
        (e - Self::one()) / (e + Self::one())
    }
    /// v = tanh_fast(v) over a buffer (f32: vectorised, nn::act).
    #[inline]
    fn tanh_slice(v: &mut [Self]) {
        v.iter_mut().for_each(|x| *x = x.tanh_fast());
    }
    /// v = e^v over a buffer of bounded arguments ([-87, 88]; f32: vectorised, nn::act).
    #[inline]
    fn exp_slice(v: &mut [Self]) {
        v.iter_mut().for_each(|x| *x = x.exp());
    }
}
// f32's vectorised buffer functions are in nn::act, with its impl of Real
impl Real for f64 {}

/// log(2 pi) / 2.
pub const HALF_LOG_2PI: f64 = 0.918_938_533_204_672_7;

/// Max-shifted log-sum-exp; -inf for an empty or all -inf input.
pub fn logsumexp<F: Real>(v: &[F]) -> F {
    let m = v.iter().cloned().fold(F::neg_infinity(), F::max);
    if m == F::neg_infinity() {
        return m;
    }
    // summed in f64: an f32 running sum over 1e5 terms drifts by ~1e-5 relative (log Zhat off
    // by 6e-5 at N = 131075 against 2e-8 for the GPU's tree), for no measurable cost
    let s: f64 = v.iter().map(|&x| (x - m).exp().to64()).sum();
    m + F::c(s.ln())
}
