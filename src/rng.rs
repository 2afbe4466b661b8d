//! Philox4x32-10 (Salmon et al., SC11), the counter-based RNG shared by the CPU and GPU paths.
//!
//! Every random number is addressed by (stream, step, trajectory, particle), so both paths draw
//! the same noise and any step can be recomputed exactly. The counter words are
//! `[block << 4 | stream, step, trajectory, particle]` and the key is the 64-bit seed; `block`
//! selects further groups of four numbers for the same address. `shaders/lib/philox.wgsl` is the
//! WGSL twin and must stay bit-identical.

// box_muller_slice reduces its arguments with the split ln 2 and round-to-integer constant
// of nn::act's exp
use crate::nn::act::{LN2_HI, LN2_LO, ROUND};

const M0: u32 = 0xD251_1F53;
const M1: u32 = 0xCD9E_8D57;
const W0: u32 = 0x9E37_79B9;
const W1: u32 = 0xBB67_AE85;

/// Stream ids: which use a draw serves.
pub const STREAM_PRIOR: u32 = 0;
pub const STREAM_RESAMPLE: u32 = 1;
pub const STREAM_PROPOSAL: u32 = 2;

#[inline]
fn mulhilo(a: u32, b: u32) -> (u32, u32) {
    let p = (a as u64) * (b as u64);
    ((p >> 32) as u32, p as u32)
}

/// Philox4x32 with `rounds` rounds (10 is the standard).
pub fn philox4x32_rounds(ctr: [u32; 4], key: [u32; 2], rounds: u32) -> [u32; 4] {
    let mut c = ctr;
    let mut k = key;
    for r in 0..rounds {
        if r > 0 {
            k[0] = k[0].wrapping_add(W0);
            k[1] = k[1].wrapping_add(W1);
        }
        let (hi0, lo0) = mulhilo(M0, c[0]);
        let (hi1, lo1) = mulhilo(M1, c[2]);
        c = [hi1 ^ c[1] ^ k[0], lo1, hi0 ^ c[3] ^ k[1], lo0];
    }
    c
}

/// Philox4x32-10.
#[inline]
pub fn philox4x32_10(ctr: [u32; 4], key: [u32; 2]) -> [u32; 4] {
    philox4x32_rounds(ctr, key, 10)
}

/// A uniform in the open interval (0, 1), exactly representable in f32 (24 significant bits),
/// so the WGSL twin produces the identical value.
#[inline]
pub fn u32_to_unit(x: u32) -> f32 {
    ((x >> 9) as f32 + 0.5) * (1.0 / 8_388_608.0)
}

/// Seeded addressable generator.
#[derive(Clone, Copy, Debug)]
pub struct Rng {
    pub key: [u32; 2],
    /// Added to every trajectory index: a group of trajectories run on its own draws the same
    /// noise as in the whole problem.
    pub traj0: u32,
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng {
            key: [seed as u32, (seed >> 32) as u32],
            traj0: 0,
        }
    }

    pub fn with_traj_offset(mut self, traj0: usize) -> Self {
        self.traj0 = traj0 as u32;
        self
    }

    #[inline]
    pub fn raw(&self, stream: u32, block: u32, step: u32, traj: u32, particle: u32) -> [u32; 4] {
        philox4x32_10(
            [
                (block << 4) | stream,
                step,
                traj.wrapping_add(self.traj0),
                particle,
            ],
            self.key,
        )
    }

    /// Four uniforms in (0, 1) for block `block` of an address.
    #[inline]
    pub fn uniform4(
        &self,
        stream: u32,
        block: u32,
        step: u32,
        traj: u32,
        particle: u32,
    ) -> [f32; 4] {
        let r = self.raw(stream, block, step, traj, particle);
        [
            u32_to_unit(r[0]),
            u32_to_unit(r[1]),
            u32_to_unit(r[2]),
            u32_to_unit(r[3]),
        ]
    }

    /// One uniform in (0, 1) for an address (the first of block 0).
    #[inline]
    pub fn uniform(&self, stream: u32, step: u32, traj: u32, particle: u32) -> f32 {
        u32_to_unit(self.raw(stream, 0, step, traj, particle)[0])
    }

    /// Fill `out` with standard normals for an address: Box-Muller on pairs of uniforms, four
    /// normals per Philox block.
    pub fn normals(&self, stream: u32, step: u32, traj: u32, particle: u32, out: &mut [f32]) {
        for (block, chunk) in out.chunks_mut(4).enumerate() {
            let u = self.uniform4(stream, block as u32, step, traj, particle);
            let z = box_muller(u);
            chunk.copy_from_slice(&z[..chunk.len()]);
        }
    }

    /// `normals` through `box_muller_slice`: the same address's pairs of uniforms, the
    /// vectorised Box-Muller (the blocked NF-DPF's proposal noise, equal to `normals` to a few
    /// ulp). A pair's normals do not depend on how many are drawn at once.
    pub fn normals_fast(&self, stream: u32, step: u32, traj: u32, particle: u32, out: &mut [f32]) {
        for (block, chunk) in out.chunks_mut(4).enumerate() {
            let mut z = self.uniform4(stream, block as u32, step, traj, particle);
            box_muller_slice(&mut z);
            chunk.copy_from_slice(&z[..chunk.len()]);
        }
    }

    /// The uniforms `uniforms` gives (stream, step, traj, particles[r]) for every r, w of them
    /// (a multiple of 4) in row r of `out` [rows][w]: one trajectory's particles, 8 at a time
    /// in AVX2 lanes where present (bit for bit the scalar Philox).
    pub fn uniforms_rows(
        &self,
        stream: u32,
        step: u32,
        traj: u32,
        particles: &[u32],
        w: usize,
        out: &mut [f32],
    ) {
        assert!(
            w.is_multiple_of(4) && out.len() >= particles.len() * w,
            "uniforms_rows: {} rows of {w} need a multiple of 4 and {} values, got {}",
            particles.len(),
            particles.len() * w,
            out.len()
        );
        #[cfg(target_arch = "x86_64")]
        if crate::nn::act::has_avx2() {
            let ctr = [stream, step, traj.wrapping_add(self.traj0)];
            // SAFETY: the CPU has AVX2 (checked above); out holds rows x w values (asserted)
            return unsafe { philox_avx2::rows(self.key, ctr, particles, w, out) };
        }
        for (r, &p) in particles.iter().enumerate() {
            self.uniforms(stream, step, traj, p, &mut out[r * w..(r + 1) * w]);
        }
    }

    /// Fill `out` with uniforms in (0, 1) for an address.
    pub fn uniforms(&self, stream: u32, step: u32, traj: u32, particle: u32, out: &mut [f32]) {
        for (block, chunk) in out.chunks_mut(4).enumerate() {
            let u = self.uniform4(stream, block as u32, step, traj, particle);
            chunk.copy_from_slice(&u[..chunk.len()]);
        }
    }
}

/// Box-Muller on (u0, u1) and (u2, u3), in f32 as the WGSL twin does it.
#[inline]
pub fn box_muller(u: [f32; 4]) -> [f32; 4] {
    let two_pi = std::f32::consts::TAU;
    let r0 = (-2.0 * u[0].ln()).sqrt();
    let r1 = (-2.0 * u[2].ln()).sqrt();
    let (s0, c0) = (two_pi * u[1]).sin_cos();
    let (s1, c1) = (two_pi * u[3]).sin_cos();
    [r0 * c0, r0 * s0, r1 * c1, r1 * s1]
}

/// Box-Muller over a buffer of uniforms in place: each pair (u[2k], u[2k+1]) becomes
/// (r cos 2 pi u[2k+1], r sin 2 pi u[2k+1]) with r = sqrt(-2 ln u[2k]), the pairs `box_muller`
/// forms. The blocked NF-DPF draws its proposal noise through this, 8 pairs at a time in AVX2
/// (libm's logf and sincosf, one particle at a time, were an eighth of its CPU time). Its own
/// ln and sincos agree with `box_muller`'s to a few ulp, not bit for bit: ln by the atanh
/// series, and the angle reduced as 4u = k + f (exact in f32) before the quadrant polynomials,
/// where `box_muller` rounds 2 pi u first. The length must be even; every value must lie in
/// (0, 1), as `u32_to_unit` gives.
pub fn box_muller_slice(u: &mut [f32]) {
    assert!(
        u.len().is_multiple_of(2),
        "box_muller_slice: odd length {}",
        u.len()
    );
    #[cfg(target_arch = "x86_64")]
    if crate::nn::act::has_avx2() {
        // SAFETY: the CPU has AVX2 and FMA (checked above)
        return unsafe { bm_avx2::slice(u) };
    }
    for p in u.chunks_exact_mut(2) {
        let (c, s) = sincos_2pi(p[1]);
        let r = (-2.0 * ln_unit(p[0])).sqrt();
        p[0] = r * c;
        p[1] = r * s;
    }
}

/// ln m = 2 s (1 + s^2 / 3 + s^4 / 5 + s^6 / 7 + s^8 / 9), s = (m - 1) / (m + 1), for m in
/// [sqrt 1/2, sqrt 2): |s| <= 0.1716, the next term s^10 / 11 below 5e-9 relative.
const BM_LN: [f32; 5] = [1.0, 1.0 / 3.0, 1.0 / 5.0, 1.0 / 7.0, 1.0 / 9.0];
/// sin(pi f / 2) = f (S[0] + f^2 S[1] + ...) and cos(pi f / 2) = 1 + f^2 (C[0] + f^2 C[1] + ...)
/// for |f| <= 1/2: the Taylor series of (pi / 2)^j / j!, remainders below 2e-9 and 2e-10.
const BM_SIN: [f32; 5] = [
    1.570_796_4,
    -6.459_641e-1,
    7.969_262_5e-2,
    -4.681_754e-3,
    1.604_411_8e-4,
];
const BM_COS: [f32; 5] = [
    -1.233_700_5,
    2.536_695e-1,
    -2.086_348e-2,
    9.192_602_6e-4,
    -2.520_204_2e-5,
];

/// ln x for a normal positive f32 (the scalar twin of the AVX2 lanes).
#[inline]
fn ln_unit(x: f32) -> f32 {
    let bits = x.to_bits();
    let mut e = ((bits >> 23) as i32 - 127) as f32;
    let mut m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    if m > std::f32::consts::SQRT_2 {
        m *= 0.5;
        e += 1.0;
    }
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    let p = BM_LN.iter().rev().fold(0.0, |a, &c| a * s2 + c);
    e * LN2_HI + (2.0 * s * p + e * LN2_LO)
}

/// (cos 2 pi u, sin 2 pi u) for u in (0, 1): 4u = k + f with k the nearest integer (exact),
/// the quadrant k picks and signs sin(pi f / 2) and cos(pi f / 2).
#[inline]
fn sincos_2pi(u: f32) -> (f32, f32) {
    let v = 4.0 * u;
    let kf = (v + ROUND) - ROUND;
    let f = v - kf;
    let f2 = f * f;
    let s = f * BM_SIN.iter().rev().fold(0.0, |a, &c| a * f2 + c);
    let c = 1.0 + f2 * BM_COS.iter().rev().fold(0.0, |a, &c| a * f2 + c);
    let k = kf as u32;
    let (sb, cb) = if k & 1 == 1 { (c, s) } else { (s, c) };
    let sin = if k & 2 != 0 { -sb } else { sb };
    let cos = if (k + 1) & 2 != 0 { -cb } else { cb };
    (cos, sin)
}

#[cfg(target_arch = "x86_64")]
mod philox_avx2 {
    use super::{M0, M1, W0, W1};
    use std::arch::x86_64::*;

    /// (hi, lo) of the 32 x 32 -> 64 products a_l * m per lane: mul_epu32 takes the even
    /// lanes, the odd ones shifted down; the halves go back to their lanes by blends.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn mulhilo8(a: __m256i, m: __m256i) -> (__m256i, __m256i) {
        let even = _mm256_mul_epu32(a, m);
        let odd = _mm256_mul_epu32(_mm256_srli_epi64::<32>(a), m);
        let lo = _mm256_blend_epi32::<0b1010_1010>(even, _mm256_slli_epi64::<32>(odd));
        let hi = _mm256_blend_epi32::<0b1010_1010>(_mm256_srli_epi64::<32>(even), odd);
        (hi, lo)
    }

    /// `u32_to_unit` per lane.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn unit8(x: __m256i) -> __m256 {
        let v = _mm256_cvtepi32_ps(_mm256_srli_epi32::<9>(x));
        _mm256_mul_ps(
            _mm256_add_ps(v, _mm256_set1_ps(0.5)),
            _mm256_set1_ps(1.0 / 8_388_608.0),
        )
    }

    /// Philox4x32-10 of the counters [block << 4 | ctr[0], ctr[1], ctr[2], particle] for 8
    /// particles at a time; see `Rng::uniforms_rows`.
    #[target_feature(enable = "avx2")]
    pub fn rows(key: [u32; 2], ctr: [u32; 3], particles: &[u32], w: usize, out: &mut [f32]) {
        let (m0, m1) = (_mm256_set1_epi32(M0 as i32), _mm256_set1_epi32(M1 as i32));
        for (c8, ps) in particles.chunks(8).enumerate() {
            let mut lanes = [0u32; 8];
            lanes[..ps.len()].copy_from_slice(ps);
            // SAFETY: lanes holds 8 u32
            let p = unsafe { _mm256_loadu_si256(lanes.as_ptr() as *const __m256i) };
            for block in 0..w / 4 {
                let mut c = [
                    _mm256_set1_epi32((((block as u32) << 4) | ctr[0]) as i32),
                    _mm256_set1_epi32(ctr[1] as i32),
                    _mm256_set1_epi32(ctr[2] as i32),
                    p,
                ];
                let mut k = key;
                for r in 0..10 {
                    if r > 0 {
                        k[0] = k[0].wrapping_add(W0);
                        k[1] = k[1].wrapping_add(W1);
                    }
                    let (hi0, lo0) = mulhilo8(c[0], m0);
                    let (hi1, lo1) = mulhilo8(c[2], m1);
                    let k0 = _mm256_set1_epi32(k[0] as i32);
                    let k1 = _mm256_set1_epi32(k[1] as i32);
                    c = [
                        _mm256_xor_si256(_mm256_xor_si256(hi1, c[1]), k0),
                        lo1,
                        _mm256_xor_si256(_mm256_xor_si256(hi0, c[3]), k1),
                        lo0,
                    ];
                }
                let mut u = [[0f32; 8]; 4];
                for (j, uj) in u.iter_mut().enumerate() {
                    // SAFETY: uj holds 8 f32
                    unsafe { _mm256_storeu_ps(uj.as_mut_ptr(), unit8(c[j])) };
                }
                for l in 0..ps.len() {
                    let row = (c8 * 8 + l) * w + 4 * block;
                    for (j, uj) in u.iter().enumerate() {
                        out[row + j] = uj[l];
                    }
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod bm_avx2 {
    use super::{BM_COS, BM_LN, BM_SIN, LN2_HI, LN2_LO, ROUND};
    use std::arch::x86_64::*;

    /// The eight pairs (a[2k], a[2k+1]) of 16 uniforms, evens in `a`, odds in `b` (in the
    /// order shuffle_ps leaves them: pairs 0, 1, 4, 5 | 2, 3, 6, 7).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn pairs8(u0: __m256, u1: __m256) -> (__m256, __m256) {
        let e = _mm256_shuffle_ps::<0b10_00_10_00>(u0, u1);
        let o = _mm256_shuffle_ps::<0b11_01_11_01>(u0, u1);
        (e, o)
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn ln8(x: __m256) -> __m256 {
        let bits = _mm256_castps_si256(x);
        let e = _mm256_sub_epi32(_mm256_srli_epi32::<23>(bits), _mm256_set1_epi32(127));
        let m = _mm256_castsi256_ps(_mm256_or_si256(
            _mm256_and_si256(bits, _mm256_set1_epi32(0x007f_ffff)),
            _mm256_set1_epi32(0x3f80_0000),
        ));
        let big = _mm256_cmp_ps::<_CMP_GT_OQ>(m, _mm256_set1_ps(std::f32::consts::SQRT_2));
        let m = _mm256_blendv_ps(m, _mm256_mul_ps(m, _mm256_set1_ps(0.5)), big);
        let e = _mm256_add_ps(
            _mm256_cvtepi32_ps(e),
            _mm256_and_ps(big, _mm256_set1_ps(1.0)),
        );
        let one = _mm256_set1_ps(1.0);
        let s = _mm256_div_ps(_mm256_sub_ps(m, one), _mm256_add_ps(m, one));
        let s2 = _mm256_mul_ps(s, s);
        let mut p = _mm256_set1_ps(BM_LN[4]);
        for &c in BM_LN[..4].iter().rev() {
            p = _mm256_fmadd_ps(p, s2, _mm256_set1_ps(c));
        }
        let lm = _mm256_mul_ps(_mm256_add_ps(s, s), p);
        let lo = _mm256_fmadd_ps(e, _mm256_set1_ps(LN2_LO), lm);
        _mm256_fmadd_ps(e, _mm256_set1_ps(LN2_HI), lo)
    }

    /// (cos 2 pi u, sin 2 pi u), as `super::sincos_2pi`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn sincos8(u: __m256) -> (__m256, __m256) {
        let v = _mm256_mul_ps(u, _mm256_set1_ps(4.0));
        let shifted = _mm256_add_ps(v, _mm256_set1_ps(ROUND));
        let kf = _mm256_sub_ps(shifted, _mm256_set1_ps(ROUND));
        let k = _mm256_sub_epi32(
            _mm256_castps_si256(shifted),
            _mm256_castps_si256(_mm256_set1_ps(ROUND)),
        );
        let f = _mm256_sub_ps(v, kf);
        let f2 = _mm256_mul_ps(f, f);
        let mut ps = _mm256_set1_ps(BM_SIN[4]);
        let mut pc = _mm256_set1_ps(BM_COS[4]);
        for j in (0..4).rev() {
            ps = _mm256_fmadd_ps(ps, f2, _mm256_set1_ps(BM_SIN[j]));
            pc = _mm256_fmadd_ps(pc, f2, _mm256_set1_ps(BM_COS[j]));
        }
        let s = _mm256_mul_ps(f, ps);
        let c = _mm256_fmadd_ps(f2, pc, _mm256_set1_ps(1.0));
        let one = _mm256_set1_epi32(1);
        let swap = _mm256_castsi256_ps(_mm256_cmpeq_epi32(_mm256_and_si256(k, one), one));
        let sb = _mm256_blendv_ps(s, c, swap);
        let cb = _mm256_blendv_ps(c, s, swap);
        // the sign bit from bit 1 of k (sin) and of k + 1 (cos)
        let two = _mm256_set1_epi32(2);
        let ssign = _mm256_slli_epi32::<30>(_mm256_and_si256(k, two));
        let csign = _mm256_slli_epi32::<30>(_mm256_and_si256(_mm256_add_epi32(k, one), two));
        let sin = _mm256_xor_ps(sb, _mm256_castsi256_ps(ssign));
        let cos = _mm256_xor_ps(cb, _mm256_castsi256_ps(csign));
        (cos, sin)
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn block16(p: *mut f32) {
        // SAFETY (callers): p points at 16 floats
        unsafe {
            let (a, b) = pairs8(_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8)));
            let r = _mm256_sqrt_ps(_mm256_mul_ps(_mm256_set1_ps(-2.0), ln8(a)));
            let (c, s) = sincos8(b);
            let (zc, zs) = (_mm256_mul_ps(r, c), _mm256_mul_ps(r, s));
            // unpack restores the pair order (see pairs8)
            _mm256_storeu_ps(p, _mm256_unpacklo_ps(zc, zs));
            _mm256_storeu_ps(p.add(8), _mm256_unpackhi_ps(zc, zs));
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub fn slice(u: &mut [f32]) {
        let mut chunks = u.chunks_exact_mut(16);
        for c in &mut chunks {
            // SAFETY: c holds exactly 16 floats
            block16(c.as_mut_ptr());
        }
        let tail = chunks.into_remainder();
        if !tail.is_empty() {
            // the padding's pairs are valid uniforms, transformed and dropped
            let mut buf = [0.5f32; 16];
            buf[..tail.len()].copy_from_slice(tail);
            block16(buf.as_mut_ptr());
            tail.copy_from_slice(&buf[..tail.len()]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_is_open_interval() {
        assert!(u32_to_unit(0) > 0.0);
        assert!(u32_to_unit(u32::MAX) < 1.0);
    }

    /// box_muller_slice against f64 Box-Muller of the same uniforms, and against `box_muller`
    /// (libm in f32), on Philox uniforms plus the extremes of u32_to_unit and the quadrant
    /// boundaries of the angle; both the AVX2 lanes (where present) and the scalar twin.
    #[test]
    fn box_muller_slice_matches_f64() {
        let rng = Rng::new(7);
        let mut u: Vec<f32> = Vec::new();
        for i in 0..50_000u32 {
            u.extend(rng.uniform4(STREAM_PROPOSAL, 0, 1, 2, i));
        }
        let edges = [
            u32_to_unit(0),
            u32_to_unit(u32::MAX),
            0.25,
            0.5,
            0.75,
            0.125,
            0.875,
            1.0 - 1.0 / 8_388_608.0,
            std::f32::consts::FRAC_1_SQRT_2,
            0.707_106_9,
        ];
        for &a in &edges {
            for &b in &edges {
                u.extend([a, b]);
            }
        }
        u.extend([0.3, 0.6, 0.9, 0.4]);
        assert!(
            !u.len().is_multiple_of(16),
            "the padded tail must be exercised"
        );
        let check = |name: &str, z: &[f32]| {
            let mut worst = 0f64;
            let mut worst_libm = 0f64;
            for (k, p) in u.chunks_exact(2).enumerate() {
                let r = (-2.0 * (p[0] as f64).ln()).sqrt();
                let th = std::f64::consts::TAU * p[1] as f64;
                let want = [r * th.cos(), r * th.sin()];
                let libm = box_muller([p[0], p[1], 0.5, 0.5]);
                for j in 0..2 {
                    let got = z[2 * k + j] as f64;
                    // errors in ulp of r (the pair's radius, at least 1)
                    let scale = r.max(1.0) * f32::EPSILON as f64;
                    worst = worst.max((got - want[j]).abs() / scale);
                    worst_libm = worst_libm.max((got - libm[j] as f64).abs() / scale);
                }
            }
            // the ln's, the polynomials' and sqrt's roundings (1.3 ulp measured)
            assert!(worst < 2.0, "{name}: {worst} ulp of r from f64 Box-Muller");
            // box_muller rounds 2 pi u before its sincos (3.8 ulp measured)
            assert!(
                worst_libm < 8.0,
                "{name}: {worst_libm} ulp of r from box_muller"
            );
        };
        let mut z = u.clone();
        box_muller_slice(&mut z);
        check("slice", &z);
        let mut zs = u.clone();
        for p in zs.chunks_exact_mut(2) {
            let (c, s) = sincos_2pi(p[1]);
            let r = (-2.0 * ln_unit(p[0])).sqrt();
            p[0] = r * c;
            p[1] = r * s;
        }
        check("scalar", &zs);
        // a pair's value does not depend on where it sits (SIMD body or padded tail)
        let mut shifted = u[6..1000].to_vec();
        box_muller_slice(&mut shifted);
        assert_eq!(shifted, z[6..1000].to_vec());
    }

    /// uniforms_rows against `uniforms` per particle: scattered particle indices, row counts
    /// that end in partial groups of 8, a trajectory offset.
    #[test]
    fn uniforms_rows_match_uniforms() {
        let rng = Rng::new(0x1234_5678_9abc_def0).with_traj_offset(5);
        for rows in [1usize, 7, 8, 9, 17, 64] {
            let ps: Vec<u32> = (0..rows as u32).map(|r| r * 37 % 1000 + r / 3).collect();
            for w in [4usize, 12] {
                let mut got = vec![f32::NAN; rows * w];
                rng.uniforms_rows(STREAM_PROPOSAL, 9, 3, &ps, w, &mut got);
                for (r, &p) in ps.iter().enumerate() {
                    let mut want = vec![0f32; w];
                    rng.uniforms(STREAM_PROPOSAL, 9, 3, p, &mut want);
                    assert_eq!(
                        &got[r * w..(r + 1) * w],
                        &want[..],
                        "rows {rows} w {w} row {r}"
                    );
                }
            }
        }
    }
}
