//! Matrix products of narrow layers (n, k <= 64 for the row-major kernel) as AVX2 + FMA
//! register tiles, in two layouts:
//! - `try_mm`, row-major blocks (a row per particle or image): Y [rows][n] = (Y +) (b +)
//!   X [rows][k] . Wt [k][n]; a tile of R rows keeps R x ceil(n / 8) vector accumulators,
//!   broadcasts one X value per row and input, and reuses each loaded row of Wt for all R rows
//!   (the maze model's layers);
//! - `try_mm_t` and `try_dots`, column-major blocks (a row per unit, a particle per column: the
//!   NF-DPF's flows), with the particles in the SIMD lanes: Y [n][cols] = (Y +) (b +) W X and
//!   the weight gradient dW += dY X^T.
//!
//! The coupling MLPs' layers (5, 10 or 15 inputs to 32 units, 32 units to 10 outputs) are too
//! small for a general GEMM's per-call set-up and packing to pay (`gemm` ran them at 13-26
//! GFLOP/s per core); these kernels pack nothing. Sums run over the inputs in order, after
//! the bias. f32 with AVX2 and FMA only; each `try_` function says when it does not apply.
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Largest n and k the kernel takes.
pub const MAX: usize = 64;

/// The right operand of `try_mm`: Wt [k][n] row-major, or W [n][k] row-major (Wt = W^T, a
/// dense layer's own weights).
#[derive(Clone, Copy, Debug)]
pub enum Right<'a> {
    Wt(&'a [f32]),
    W(&'a [f32]),
}

/// What a product does to each sum before storing it.
#[derive(Clone, Copy, Debug)]
pub enum Epilogue<'a> {
    None,
    /// y = tanh(sum) (`nn::act`'s tanh lanes).
    Tanh,
    /// y = sum (1 - a^2) given a (the adjoint through a tanh layer, a its outputs).
    TanhGrad(&'a [f32], usize),
}

/// y (+)= bias + x . Wt for row-major x [rows][ldx] (first k columns), Wt [k][n] (`right`) and
/// y [rows][ldy] (first n columns; with `accumulate` added to, else overwritten). Returns false
/// (and touches nothing) where the kernel does not apply: no AVX2/FMA, or n or k above MAX.
#[allow(clippy::too_many_arguments)]
pub fn try_mm(
    rows: usize,
    k: usize,
    n: usize,
    x: &[f32],
    ldx: usize,
    right: Right,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ldy: usize,
    accumulate: bool,
) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        if n == 0 || n > MAX || k > MAX || !super::act::has_avx2() {
            return false;
        }
        if rows == 0 {
            return true;
        }
        assert!(
            x.len() >= (rows - 1) * ldx + k,
            "small::try_mm: x too short"
        );
        assert!(
            y.len() >= (rows - 1) * ldy + n,
            "small::try_mm: y too short"
        );
        assert!(bias.is_none_or(|b| b.len() >= n));
        // Wt and the bias padded to whole vectors (zeros beyond n); only the k x ld values
        // used are written (a zeroed 16 KB buffer per call was measurable)
        let nv = n.div_ceil(8);
        let ld = nv * 8;
        let mut wbuf = [std::mem::MaybeUninit::<f32>::uninit(); MAX * MAX];
        for i in 0..k {
            let row = &mut wbuf[i * ld..(i + 1) * ld];
            match right {
                Right::Wt(wt) => {
                    for (c, v) in row[..n].iter_mut().enumerate() {
                        v.write(wt[i * n + c]);
                    }
                }
                Right::W(w) => {
                    for (c, v) in row[..n].iter_mut().enumerate() {
                        v.write(w[c * k + i]);
                    }
                }
            }
            for v in &mut row[n..] {
                v.write(0.0);
            }
        }
        // SAFETY: the first k * ld values were all written above, and the kernel reads no others
        let wp: &[f32] = unsafe { std::slice::from_raw_parts(wbuf.as_ptr() as *const f32, k * ld) };
        let mut bp = [0f32; MAX];
        if let Some(b) = bias {
            bp[..n].copy_from_slice(&b[..n]);
        }
        let a = Args {
            rows,
            k,
            n,
            x,
            ldx,
            wp,
            bias: bias.is_some().then_some(&bp[..]),
            y,
            ldy,
            accumulate,
        };
        // SAFETY: AVX2 and FMA are present (checked above); every access is within the
        // lengths asserted above (rows, k, n) or the padded local buffers
        unsafe {
            match nv {
                1 => tiles::<1, 8>(a),
                2 => tiles::<2, 4>(a),
                3 => tiles::<3, 3>(a),
                4 => tiles::<4, 2>(a),
                5 => tiles::<5, 2>(a),
                6 => tiles::<6, 1>(a),
                7 => tiles::<7, 1>(a),
                _ => tiles::<8, 1>(a),
            }
        }
        true
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (rows, k, n, x, ldx, wt, bias, y, ldy, accumulate);
        false
    }
}

#[cfg(target_arch = "x86_64")]
struct Args<'a> {
    rows: usize,
    k: usize,
    n: usize,
    x: &'a [f32],
    ldx: usize,
    wp: &'a [f32],
    bias: Option<&'a [f32]>,
    y: &'a mut [f32],
    ldy: usize,
    accumulate: bool,
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tiles<const NV: usize, const R: usize>(mut a: Args) {
    let mut r = 0;
    while r + R <= a.rows {
        tile::<NV, R>(&mut a, r);
        r += R;
    }
    while r < a.rows {
        tile::<NV, 1>(&mut a, r);
        r += 1;
    }
}

/// Rows r0 .. r0 + RR.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile<const NV: usize, const RR: usize>(a: &mut Args, r0: usize) {
    let ld = NV * 8;
    let tail = a.n - (NV - 1) * 8;
    let lanes: [i32; 8] = std::array::from_fn(|l| if l < tail { -1 } else { 0 });
    let mask = _mm256_loadu_si256(lanes.as_ptr() as *const __m256i);
    let xp = a.x.as_ptr();
    let wp = a.wp.as_ptr();
    let yp = a.y.as_mut_ptr();
    let mut acc = [[_mm256_setzero_ps(); NV]; RR];
    for (rr, row) in acc.iter_mut().enumerate() {
        let yr = yp.add((r0 + rr) * a.ldy);
        for (v, av) in row.iter_mut().enumerate() {
            let mut s = match a.bias {
                Some(b) => _mm256_loadu_ps(b.as_ptr().add(v * 8)),
                None => _mm256_setzero_ps(),
            };
            if a.accumulate {
                let old = if v + 1 < NV {
                    _mm256_loadu_ps(yr.add(v * 8))
                } else {
                    _mm256_maskload_ps(yr.add(v * 8), mask)
                };
                s = _mm256_add_ps(old, s);
            }
            *av = s;
        }
    }
    for i in 0..a.k {
        let mut w = [_mm256_setzero_ps(); NV];
        for (v, wv) in w.iter_mut().enumerate() {
            *wv = _mm256_loadu_ps(wp.add(i * ld + v * 8));
        }
        for (rr, row) in acc.iter_mut().enumerate() {
            let xb = _mm256_set1_ps(*xp.add((r0 + rr) * a.ldx + i));
            for (av, &wv) in row.iter_mut().zip(&w) {
                *av = _mm256_fmadd_ps(xb, wv, *av);
            }
        }
    }
    for (rr, row) in acc.iter().enumerate() {
        let yr = yp.add((r0 + rr) * a.ldy);
        for (v, &av) in row.iter().enumerate() {
            if v + 1 < NV {
                _mm256_storeu_ps(yr.add(v * 8), av);
            } else {
                _mm256_maskstore_ps(yr.add(v * 8), mask, av);
            }
        }
    }
}

/// The weights of `try_mm_t`: element (o, i) at `o * os + i * is` (a dense layer's W [n][k]
/// row-major is `os = k, is = 1`; its transpose `os = 1, is = n`).
#[derive(Clone, Copy, Debug)]
pub struct Wsel<'a> {
    pub w: &'a [f32],
    pub os: usize,
    pub is: usize,
}

/// The column-major twin of `try_mm`, for blocks stored one row per unit (particles along the
/// rows, in the SIMD lanes): y [n][ldy] (its first `cols` columns, `cols` a multiple of 8)
/// (+)= bias[o] + sum_i w(o, i) x[i][..] over the inputs in order, then `epi` (TanhGrad reads
/// a [n][lda]). A tile keeps 4 outputs x 24 columns in registers, broadcasts each weight once
/// per tile and loads each input row's 24 columns once for the 4 outputs; no packing. Each
/// value gets the same operations in the same order as in `try_mm`. Returns false (touching
/// nothing) without AVX2/FMA.
#[allow(clippy::too_many_arguments)]
pub fn try_mm_t(
    n: usize,
    k: usize,
    cols: usize,
    x: &[f32],
    ldx: usize,
    w: Wsel,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ldy: usize,
    accumulate: bool,
    epi: Epilogue,
) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        if !super::act::has_avx2() {
            return false;
        }
        assert!(
            cols.is_multiple_of(8),
            "small::try_mm_t: {cols} columns, not a multiple of 8"
        );
        if n == 0 || cols == 0 {
            return true;
        }
        assert!(
            k == 0 || x.len() >= (k - 1) * ldx + cols,
            "small::try_mm_t: x too short"
        );
        assert!(
            y.len() >= (n - 1) * ldy + cols,
            "small::try_mm_t: y too short"
        );
        assert!(
            k == 0 || w.w.len() > (n - 1) * w.os + (k - 1) * w.is,
            "small::try_mm_t: weights too short"
        );
        assert!(bias.is_none_or(|b| b.len() >= n));
        if let Epilogue::TanhGrad(t, lda) = epi {
            assert!(
                t.len() >= (n - 1) * lda + cols,
                "small::try_mm_t: tanh outputs too short"
            );
        }
        let a = ArgsT {
            n,
            k,
            cols,
            x,
            ldx,
            w,
            bias,
            y,
            ldy,
            accumulate,
            epi,
        };
        // SAFETY: AVX2 and FMA are present (checked above); every access is within the
        // lengths asserted above
        unsafe { tiles_t(a) };
        true
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (n, k, cols, x, ldx, w, bias, y, ldy, accumulate, epi);
        false
    }
}

#[cfg(target_arch = "x86_64")]
struct ArgsT<'a> {
    n: usize,
    k: usize,
    cols: usize,
    x: &'a [f32],
    ldx: usize,
    w: Wsel<'a>,
    bias: Option<&'a [f32]>,
    y: &'a mut [f32],
    ldy: usize,
    accumulate: bool,
    epi: Epilogue<'a>,
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tiles_t(mut a: ArgsT) {
    let mut o = 0;
    while o + 4 <= a.n {
        cols_t::<4>(&mut a, o);
        o += 4;
    }
    if o + 2 <= a.n {
        cols_t::<2>(&mut a, o);
        o += 2;
    }
    if o < a.n {
        cols_t::<1>(&mut a, o);
    }
}

#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn cols_t<const O: usize>(a: &mut ArgsT, o0: usize) {
    let mut c = 0;
    while c + 24 <= a.cols {
        tile_t::<O, 3>(a, o0, c);
        c += 24;
    }
    while c < a.cols {
        tile_t::<O, 1>(a, o0, c);
        c += 8;
    }
}

/// Outputs o0 .. o0 + O, columns c0 .. c0 + 8 CV.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_t<const O: usize, const CV: usize>(a: &mut ArgsT, o0: usize, c0: usize) {
    let xp = a.x.as_ptr();
    let wp = a.w.w.as_ptr();
    let yp = a.y.as_mut_ptr();
    let mut acc = [[_mm256_setzero_ps(); CV]; O];
    for (oo, row) in acc.iter_mut().enumerate() {
        let yr = yp.add((o0 + oo) * a.ldy + c0);
        let b = match a.bias {
            Some(b) => _mm256_set1_ps(b[o0 + oo]),
            None => _mm256_setzero_ps(),
        };
        for (v, av) in row.iter_mut().enumerate() {
            *av = if a.accumulate {
                _mm256_add_ps(_mm256_loadu_ps(yr.add(v * 8)), b)
            } else {
                b
            };
        }
    }
    for i in 0..a.k {
        let mut xv = [_mm256_setzero_ps(); CV];
        for (v, xvv) in xv.iter_mut().enumerate() {
            *xvv = _mm256_loadu_ps(xp.add(i * a.ldx + c0 + v * 8));
        }
        for (oo, row) in acc.iter_mut().enumerate() {
            let wb = _mm256_set1_ps(*wp.add((o0 + oo) * a.w.os + i * a.w.is));
            for (av, &xvv) in row.iter_mut().zip(&xv) {
                *av = _mm256_fmadd_ps(xvv, wb, *av);
            }
        }
    }
    for (oo, row) in acc.iter().enumerate() {
        let yr = yp.add((o0 + oo) * a.ldy + c0);
        for (v, &av) in row.iter().enumerate() {
            let av = match a.epi {
                Epilogue::None => av,
                Epilogue::Tanh => super::act::avx2::tanh8(av),
                Epilogue::TanhGrad(t, lda) => {
                    let tv = _mm256_loadu_ps(t.as_ptr().add((o0 + oo) * lda + c0 + v * 8));
                    // (1 - a a) rounded as Activation::backward rounds it
                    let one = _mm256_set1_ps(1.0);
                    _mm256_mul_ps(av, _mm256_sub_ps(one, _mm256_mul_ps(tv, tv)))
                }
            };
            _mm256_storeu_ps(yr.add(v * 8), av);
        }
    }
}

/// gw [n][ldw] += a . b^T over the first `rows` columns: gw[o][i] += sum_c a[o][c] b[i][c] for
/// a [n][lda] and b [k][ldb] (a dense layer's weight gradient dY X^T on column-major blocks).
/// A tile keeps 4 x 3 sums of 8 lanes each (lane l sums the columns c = l mod 8, the last
/// vector masked to `rows`), then adds each tile sum's lanes in a fixed order: deterministic,
/// and without a general GEMM's per-call set-up and packing, which cost as much as the
/// arithmetic at these sizes. Returns false (touching nothing) without AVX2/FMA.
#[allow(clippy::too_many_arguments)]
pub fn try_dots(
    n: usize,
    k: usize,
    rows: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    ldb: usize,
    gw: &mut [f32],
    ldw: usize,
) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        if !super::act::has_avx2() {
            return false;
        }
        if n == 0 || k == 0 || rows == 0 {
            return true;
        }
        assert!(
            a.len() >= (n - 1) * lda + rows,
            "small::try_dots: a too short"
        );
        assert!(
            b.len() >= (k - 1) * ldb + rows,
            "small::try_dots: b too short"
        );
        assert!(
            gw.len() >= (n - 1) * ldw + k,
            "small::try_dots: gw too short"
        );
        let d = DotArgs {
            n,
            k,
            rows,
            a,
            lda,
            b,
            ldb,
            gw,
            ldw,
        };
        // SAFETY: AVX2 and FMA are present (checked above); every access is within the
        // lengths asserted above (the last vector of a row is a masked load)
        unsafe { dots(d) };
        true
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (n, k, rows, a, lda, b, ldb, gw, ldw);
        false
    }
}

#[cfg(target_arch = "x86_64")]
struct DotArgs<'a> {
    n: usize,
    k: usize,
    rows: usize,
    a: &'a [f32],
    lda: usize,
    b: &'a [f32],
    ldb: usize,
    gw: &'a mut [f32],
    ldw: usize,
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dots(mut d: DotArgs) {
    let mut o = 0;
    while o + 4 <= d.n {
        dots_row::<4>(&mut d, o);
        o += 4;
    }
    if o + 2 <= d.n {
        dots_row::<2>(&mut d, o);
        o += 2;
    }
    if o < d.n {
        dots_row::<1>(&mut d, o);
    }
}

#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn dots_row<const O: usize>(d: &mut DotArgs, o0: usize) {
    let mut i = 0;
    while i + 3 <= d.k {
        dot_tile::<O, 3>(d, o0, i);
        i += 3;
    }
    if i + 2 <= d.k {
        dot_tile::<O, 2>(d, o0, i);
        i += 2;
    }
    if i < d.k {
        dot_tile::<O, 1>(d, o0, i);
    }
}

/// Outputs o0 .. o0 + O, inputs i0 .. i0 + I.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_tile<const O: usize, const I: usize>(d: &mut DotArgs, o0: usize, i0: usize) {
    let (ap, bp) = (d.a.as_ptr(), d.b.as_ptr());
    let mut acc = [[_mm256_setzero_ps(); I]; O];
    let full = d.rows / 8 * 8;
    let mut c = 0;
    while c < full {
        let mut bv = [_mm256_setzero_ps(); I];
        for (ii, v) in bv.iter_mut().enumerate() {
            *v = _mm256_loadu_ps(bp.add((i0 + ii) * d.ldb + c));
        }
        for (oo, row) in acc.iter_mut().enumerate() {
            let av = _mm256_loadu_ps(ap.add((o0 + oo) * d.lda + c));
            for (s, &v) in row.iter_mut().zip(&bv) {
                *s = _mm256_fmadd_ps(av, v, *s);
            }
        }
        c += 8;
    }
    if c < d.rows {
        let tail = d.rows - c;
        let lanes: [i32; 8] = std::array::from_fn(|l| if l < tail { -1 } else { 0 });
        let mask = _mm256_loadu_si256(lanes.as_ptr() as *const __m256i);
        let mut bv = [_mm256_setzero_ps(); I];
        for (ii, v) in bv.iter_mut().enumerate() {
            *v = _mm256_maskload_ps(bp.add((i0 + ii) * d.ldb + c), mask);
        }
        for (oo, row) in acc.iter_mut().enumerate() {
            let av = _mm256_maskload_ps(ap.add((o0 + oo) * d.lda + c), mask);
            for (s, &v) in row.iter_mut().zip(&bv) {
                *s = _mm256_fmadd_ps(av, v, *s);
            }
        }
    }
    for (oo, row) in acc.iter().enumerate() {
        for (ii, &s) in row.iter().enumerate() {
            // ((l0 + l4) + (l2 + l6)) + ((l1 + l5) + (l3 + l7)): a fixed order
            let h = _mm_add_ps(_mm256_castps256_ps128(s), _mm256_extractf128_ps::<1>(s));
            let h = _mm_add_ps(h, _mm_movehl_ps(h, h));
            let h = _mm_add_ss(h, _mm_shuffle_ps::<1>(h, h));
            let g = d.gw.as_mut_ptr().add((o0 + oo) * d.ldw + i0 + ii);
            *g += _mm_cvtss_f32(h);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against a plain f64 product at every vector width and row tails, with and without bias
    /// and accumulation, strided rows; the columns beyond n are never written.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn matches_plain_product() {
        if !crate::nn::act::has_avx2() {
            return;
        }
        for &(rows, k, n) in &[
            (1, 5, 32),
            (7, 15, 32),
            (65, 32, 10),
            (9, 3, 5),
            (13, 64, 64),
            (3, 0, 12),
            (17, 10, 41),
            (13, 7, 27),
        ] {
            let ldx = k + 3;
            let ldy = n + 2;
            let x: Vec<f32> = (0..rows * ldx)
                .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
                .collect();
            let wt: Vec<f32> = (0..k * n)
                .map(|i| ((i * 53 % 89) as f32 / 44.0) - 1.0)
                .collect();
            let b: Vec<f32> = (0..n).map(|i| i as f32 * 0.1 - 0.7).collect();
            for (bias, acc) in [(false, false), (true, false), (true, true), (false, true)] {
                let y0: Vec<f32> = (0..rows * ldy).map(|i| (i % 7) as f32 - 3.0).collect();
                let mut y = y0.clone();
                // both layouts of the right operand
                let w: Vec<f32> = (0..n * k).map(|q| wt[(q % k) * n + q / k]).collect();
                let right = if acc { Right::W(&w) } else { Right::Wt(&wt) };
                let used = try_mm(
                    rows,
                    k,
                    n,
                    &x,
                    ldx,
                    right,
                    bias.then_some(&b[..]),
                    &mut y,
                    ldy,
                    acc,
                );
                assert!(used);
                for r in 0..rows {
                    for c in 0..ldy {
                        let q = r * ldy + c;
                        if c >= n {
                            assert_eq!(y[q], y0[q], "column {c} beyond n written");
                            continue;
                        }
                        let mut want = if acc { y0[q] as f64 } else { 0.0 };
                        if bias {
                            want += b[c] as f64;
                        }
                        for i in 0..k {
                            want += x[r * ldx + i] as f64 * wt[i * n + c] as f64;
                        }
                        assert!(
                            (y[q] as f64 - want).abs() < 1e-5 * (1.0 + want.abs()),
                            "{rows}x{k}x{n} bias {bias} acc {acc} ({r},{c}): {} vs {want}",
                            y[q]
                        );
                    }
                }
            }
        }
        // not applicable: nothing touched
        let mut y = vec![1.0; 65];
        assert!(!try_mm(
            1,
            1,
            65,
            &[1.0],
            1,
            Right::Wt(&[1.0; 65]),
            None,
            &mut y,
            65,
            false
        ));
        assert!(y.iter().all(|&v| v == 1.0));
    }

    /// The column-major kernel against a plain f64 product at every output tail (the tiles of
    /// 4, 2 and 1 outputs) and column tail (24 and 8), with and without bias and accumulation,
    /// both weight layouts, strided rows, and the tanh and tanh-adjoint epilogues bit for bit
    /// against the separate passes they replace; columns beyond `cols` are never written.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn column_major_matches_plain_product() {
        if !crate::nn::act::has_avx2() {
            return;
        }
        for &(n, k, cols) in &[
            (32, 5, 256),
            (10, 32, 64),
            (7, 15, 8),
            (1, 3, 40),
            (6, 1, 16),
            (3, 0, 24),
        ] {
            let (ldx, ldy) = (cols + 5, cols + 3);
            let x: Vec<f32> = (0..k.max(1) * ldx)
                .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
                .collect();
            let w: Vec<f32> = (0..n * k)
                .map(|i| ((i * 53 % 89) as f32 / 44.0) - 1.0)
                .collect();
            let b: Vec<f32> = (0..n).map(|i| i as f32 * 0.1 - 0.7).collect();
            // row-major W [n][k], and its transpose stored [k][n]
            let wt: Vec<f32> = (0..n * k).map(|q| w[(q % n) * k + q / n]).collect();
            for (bias, acc, transposed) in [
                (false, false, false),
                (true, false, true),
                (true, true, false),
                (false, true, true),
            ] {
                let y0: Vec<f32> = (0..n * ldy).map(|i| (i % 7) as f32 - 3.0).collect();
                let mut y = y0.clone();
                let ws = if transposed {
                    Wsel {
                        w: &wt,
                        os: 1,
                        is: n,
                    }
                } else {
                    Wsel {
                        w: &w,
                        os: k,
                        is: 1,
                    }
                };
                let bs = bias.then_some(&b[..]);
                assert!(try_mm_t(
                    n,
                    k,
                    cols,
                    &x,
                    ldx,
                    ws,
                    bs,
                    &mut y,
                    ldy,
                    acc,
                    Epilogue::None
                ));
                for o in 0..n {
                    for c in 0..ldy {
                        let q = o * ldy + c;
                        if c >= cols {
                            assert_eq!(y[q], y0[q], "column {c} beyond cols written");
                            continue;
                        }
                        let mut want = if acc { y0[q] as f64 } else { 0.0 };
                        if bias {
                            want += b[o] as f64;
                        }
                        for i in 0..k {
                            want += w[o * k + i] as f64 * x[i * ldx + c] as f64;
                        }
                        assert!(
                            (y[q] as f64 - want).abs() < 1e-5 * (1.0 + want.abs()),
                            "{n}x{k}x{cols} bias {bias} acc {acc} ({o},{c}): {} vs {want}",
                            y[q]
                        );
                    }
                }
                // the epilogue: the same values as the product followed by g *= 1 - a^2
                let a: Vec<f32> = (0..n * ldy)
                    .map(|i| ((i * 29 % 67) as f32 / 34.0) - 1.0)
                    .collect();
                let mut fused = y0.clone();
                let epi = Epilogue::TanhGrad(&a, ldy);
                assert!(try_mm_t(
                    n, k, cols, &x, ldx, ws, bs, &mut fused, ldy, acc, epi
                ));
                for o in 0..n {
                    for c in 0..cols {
                        let q = o * ldy + c;
                        assert_eq!(fused[q], y[q] * (1.0 - a[q] * a[q]), "epilogue ({o},{c})");
                    }
                }
                // and tanh: the same values as the separate pass over the stored sums
                let mut th = y0.clone();
                let epi = Epilogue::Tanh;
                assert!(try_mm_t(
                    n, k, cols, &x, ldx, ws, bs, &mut th, ldy, acc, epi
                ));
                let mut want = y.clone();
                crate::nn::act::tanh_slice_f32(&mut want);
                for o in 0..n {
                    for c in 0..cols {
                        let q = o * ldy + c;
                        assert_eq!(th[q], want[q], "tanh epilogue ({o},{c})");
                    }
                }
            }
        }
    }

    /// The weight-gradient kernel against a plain f64 sum at every output and input tail
    /// (tiles of 4, 2, 1 by 3, 2, 1) and column counts with a masked last vector; values past
    /// `rows` (set to NaN here) never enter, and gw is added to.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn dots_match_plain_sums() {
        if !crate::nn::act::has_avx2() {
            return;
        }
        for &(n, k, rows) in &[
            (32, 15, 256),
            (10, 32, 63),
            (7, 5, 1),
            (3, 10, 65),
            (1, 1, 9),
        ] {
            let (lda, ldb, ldw) = (rows + 8, rows + 3, k + 2);
            let mut a: Vec<f32> = (0..n * lda)
                .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
                .collect();
            let mut b: Vec<f32> = (0..k * ldb)
                .map(|i| ((i * 53 % 89) as f32 / 44.0) - 1.0)
                .collect();
            for o in 0..n {
                a[o * lda + rows..(o + 1) * lda]
                    .iter_mut()
                    .for_each(|v| *v = f32::NAN);
            }
            for i in 0..k {
                b[i * ldb + rows..(i + 1) * ldb]
                    .iter_mut()
                    .for_each(|v| *v = f32::NAN);
            }
            let g0: Vec<f32> = (0..n * ldw).map(|i| (i % 5) as f32 - 2.0).collect();
            let mut g = g0.clone();
            assert!(try_dots(n, k, rows, &a, lda, &b, ldb, &mut g, ldw));
            for o in 0..n {
                for i in 0..ldw {
                    let q = o * ldw + i;
                    if i >= k {
                        assert_eq!(g[q], g0[q], "column {i} beyond k written");
                        continue;
                    }
                    let want = g0[q] as f64
                        + (0..rows)
                            .map(|c| a[o * lda + c] as f64 * b[i * ldb + c] as f64)
                            .sum::<f64>();
                    assert!(
                        (g[q] as f64 - want).abs() < 1e-4 * (1.0 + want.abs()),
                        "{n}x{k}x{rows} ({o},{i}): {} vs {want}",
                        g[q]
                    );
                }
            }
        }
    }
}
