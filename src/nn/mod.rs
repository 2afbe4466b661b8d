//! Neural-network layers over blocks of rows (particles, images): the arithmetic of the CPU
//! path's learnt models as matrix products.
//!
//! A block is a matrix with one row per particle (`Dense::forward`, `backward`: the maze
//! model's layers), or one row per unit and one column per particle (`Dense::forward_t`,
//! `backward_t`: the NF-DPF's flows, so the per-particle arithmetic around the products runs
//! along the SIMD lanes too). A dense layer maps X [rows x n_in] to Y = X W^T + b [rows x n_out]
//! (or Y = W X + b, column-major) with one matrix product, and its backward reduces the
//! parameter gradient over the block's particles with another (dW += dY^T X, or dY X^T),
//! written once per block instead of once per particle. Weights live in the model's
//! flat parameter vector (`model::Layout`), W row-major [n_out][n_in] as the per-particle code
//! and the GPU kernels read it. Nothing here allocates: callers own the buffers and reuse them.
pub mod act;
pub mod conv;
pub mod dense;
pub mod small;

pub use act::Activation;
pub use dense::Dense;

use crate::real::Real;

/// A strided matrix operand: element (r, c) of a `rows x cols` matrix at `r * rs + c * cs`.
#[derive(Clone, Copy, Debug)]
pub struct Strides {
    pub rs: usize,
    pub cs: usize,
}

impl Strides {
    /// Row-major with `ld` values per row.
    pub const fn rows(ld: usize) -> Self {
        Strides { rs: ld, cs: 1 }
    }
    /// The transpose of a row-major matrix with `ld` values per row.
    pub const fn cols(ld: usize) -> Self {
        Strides { rs: 1, cs: ld }
    }
    fn last(self, rows: usize, cols: usize) -> usize {
        (rows - 1) * self.rs + (cols - 1) * self.cs
    }
}

/// dst [m x n] = (accumulate ? dst : 0) + lhs [m x k] . rhs [k x n], through the `gemm` crate
/// (runtime-dispatched SIMD kernels; single-threaded, since rayon already runs one block per
/// core, and deterministic: a fixed summation order for given shapes).
#[allow(clippy::too_many_arguments)]
pub fn matmul<F: Real>(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [F],
    ds: Strides,
    accumulate: bool,
    lhs: &[F],
    ls: Strides,
    rhs: &[F],
    rs: Strides,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(ds.last(m, n) < dst.len(), "matmul: destination too short");
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                for c in 0..n {
                    dst[r * ds.rs + c * ds.cs] = F::zero();
                }
            }
        }
        return;
    }
    assert!(ls.last(m, k) < lhs.len(), "matmul: left operand too short");
    assert!(rs.last(k, n) < rhs.len(), "matmul: right operand too short");
    // SAFETY: every index the product touches was bounds-checked above; dst does not alias
    // lhs or rhs (one is borrowed mutably, the others shared).
    unsafe {
        gemm::gemm::<F>(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            ds.cs as isize,
            ds.rs as isize,
            accumulate,
            lhs.as_ptr(),
            ls.cs as isize,
            ls.rs as isize,
            rhs.as_ptr(),
            rs.cs as isize,
            rs.rs as isize,
            F::one(),
            F::one(),
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Grows `v` to at least `len` values (never shrinks: buffers are reused block after block).
#[inline]
pub fn ensure<F: Real>(v: &mut Vec<F>, len: usize) {
    if v.len() < len {
        v.resize(len, F::zero());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(m: usize, n: usize, k: usize, a: &[f64], b: &[f64]) -> Vec<f64> {
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k).map(|l| a[i * k + l] * b[l * n + j]).sum();
            }
        }
        c
    }

    #[test]
    fn matmul_matches_naive_with_strides_and_accumulation() {
        for &(m, n, k) in &[(1, 1, 1), (7, 5, 3), (65, 32, 15), (3, 10, 0)] {
            let a: Vec<f64> = (0..m * k).map(|i| (i as f64 * 0.37).sin()).collect();
            let b: Vec<f64> = (0..k * n).map(|i| (i as f64 * 0.11).cos()).collect();
            let want = naive(m, n, k, &a, &b);
            let mut c = vec![1.0; m * n];
            matmul(
                m,
                n,
                k,
                &mut c,
                Strides::rows(n),
                false,
                &a,
                Strides::rows(k),
                &b,
                Strides::rows(n),
            );
            for (x, y) in c.iter().zip(&want) {
                assert!((x - y).abs() < 1e-12, "{m}x{n}x{k}: {x} vs {y}");
            }
            // transposed operands (b^T stored row-major) and accumulation into a transposed dst
            let bt: Vec<f64> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect();
            let mut ct = vec![2.0; m * n];
            matmul(
                m,
                n,
                k,
                &mut ct,
                Strides::cols(m),
                true,
                &a,
                Strides::rows(k),
                &bt,
                Strides::cols(k),
            );
            for i in 0..m {
                for j in 0..n {
                    let (x, y) = (ct[j * m + i], want[i * n + j] + 2.0);
                    assert!((x - y).abs() < 1e-12, "{m}x{n}x{k} transposed: {x} vs {y}");
                }
            }
        }
    }
}
