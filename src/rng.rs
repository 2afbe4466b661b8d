//! Philox4x32-10 (Salmon et al., SC11), the counter-based RNG shared by the CPU and GPU paths.
//!
//! Every random number is addressed by (stream, step, trajectory, particle), so both paths draw
//! the same noise and any step can be recomputed exactly. The counter words are
//! `[block << 4 | stream, step, trajectory, particle]` and the key is the 64-bit seed; `block`
//! selects further groups of four numbers for the same address. `shaders/lib/philox.wgsl` is the
//! WGSL twin and must stay bit-identical.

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_is_open_interval() {
        assert!(u32_to_unit(0) > 0.0);
        assert!(u32_to_unit(u32::MAX) < 1.0);
    }
}
