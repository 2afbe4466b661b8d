//! 3x3 stride-2 convolutions and transposed convolutions over a batch of images, as matrix
//! products (im2col / col2im + `nn::matmul`), and dropout with a fixed mask.
//!
//! Images are NHWC (row-major rows, pixels, channels last), one after another. Both layers
//! share one geometry: a "big" H x W grid and a "small" H/2 x W/2 grid, the 3x3 kernel centred
//! at big pixel (2 oy, 2 ox) with zero padding 1 on every side. `Conv` maps big to small
//! (24 -> 12 -> 6 -> 3) and `ConvT`, its adjoint geometry with output padding 1, maps small to
//! big (3 -> 6 -> 12 -> 24). im2col writes one row of 9 C values (tap-major: (ky, kx), then
//! channel) per small pixel; a convolution is then one dense product over all small pixels of
//! the batch, and a transposed convolution is the product followed by col2im (the scatter-add
//! adjoint of im2col).
//!
//! Parameters live in the flat vector: `Conv` W [c_out][9 c_in] (row-major, the `Dense`
//! convention with n_in = 9 c_in) and b [c_out]; `ConvT` W [9 c_out][c_in] and b [c_out].
use super::{ensure, matmul, Dense, Strides};
use crate::real::Real;
use serde::{Deserialize, Serialize};

/// The big/small grid pair of a 3x3 stride-2 padding-1 layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Grid {
    /// Big grid (even sizes).
    pub h: usize,
    pub w: usize,
}

impl Grid {
    pub fn small(&self) -> (usize, usize) {
        (self.h / 2, self.w / 2)
    }
    pub fn big_len(&self, c: usize) -> usize {
        self.h * self.w * c
    }
    pub fn small_len(&self, c: usize) -> usize {
        (self.h / 2) * (self.w / 2) * c
    }

    /// The big-grid columns 2 ox - 1 .. 2 ox + 1 under kernel row `ky` of small pixel
    /// (oy, ox): the big row, or `None` when it is padding, and the first column with the
    /// number of taps to skip on the left (1 at ox = 0) and taken (3, or 2 at the right edge).
    #[inline]
    fn taps_row(&self, oy: usize, ox: usize, ky: usize) -> Option<(usize, usize, usize)> {
        let y = (2 * oy + ky) as isize - 1;
        if y < 0 || y >= self.h as isize {
            return None;
        }
        let skip = (ox == 0) as usize;
        let x0 = 2 * ox + skip - 1;
        let take = (3 - skip).min(self.w - x0);
        Some((y as usize * self.w + x0, skip, take))
    }

    /// cols [n_img * hs * ws][9 c] from big images [n_img][h][w][c] (zero outside).
    pub fn im2col<F: Real>(&self, n_img: usize, c: usize, big: &[F], cols: &mut [F]) {
        match c {
            // RGB with c a constant in the inlined body: a kernel row is a fixed-size copy of
            // 9 values instead of a memcpy call
            3 => self.im2col_with(n_img, 3, big, cols),
            _ => self.im2col_with(n_img, c, big, cols),
        }
    }

    #[inline(always)]
    fn im2col_with<F: Real>(&self, n_img: usize, c: usize, big: &[F], cols: &mut [F]) {
        let (hs, ws) = self.small();
        let row = 9 * c;
        for img in 0..n_img {
            let src = &big[img * self.big_len(c)..(img + 1) * self.big_len(c)];
            for oy in 0..hs {
                for ox in 0..ws {
                    let r = (img * hs + oy) * ws + ox;
                    let dst = &mut cols[r * row..(r + 1) * row];
                    // the three taps of a kernel row are adjacent pixels in both layouts
                    for (ky, d) in dst.chunks_exact_mut(3 * c).enumerate() {
                        match self.taps_row(oy, ox, ky) {
                            Some((p, 0, 3)) => {
                                for (d, &v) in d.iter_mut().zip(&src[p * c..(p + 3) * c]) {
                                    *d = v;
                                }
                            }
                            Some((p, skip, take)) => {
                                d.iter_mut().for_each(|v| *v = F::zero());
                                let (a, b) = (skip * c, (skip + take) * c);
                                d[a..b].copy_from_slice(&src[p * c..(p + take) * c]);
                            }
                            None => d.iter_mut().for_each(|v| *v = F::zero()),
                        }
                    }
                }
            }
        }
    }

    /// big [n_img][h][w][c] += the scatter of cols (the adjoint of `im2col`), adding in the
    /// order (image, small pixel, tap).
    pub fn col2im_add<F: Real>(&self, n_img: usize, c: usize, cols: &[F], big: &mut [F]) {
        match c {
            3 => self.col2im_add_with(n_img, 3, cols, big),
            _ => self.col2im_add_with(n_img, c, cols, big),
        }
    }

    #[inline(always)]
    fn col2im_add_with<F: Real>(&self, n_img: usize, c: usize, cols: &[F], big: &mut [F]) {
        let (hs, ws) = self.small();
        let row = 9 * c;
        for img in 0..n_img {
            let dst = &mut big[img * self.big_len(c)..(img + 1) * self.big_len(c)];
            for oy in 0..hs {
                for ox in 0..ws {
                    let r = (img * hs + oy) * ws + ox;
                    let src = &cols[r * row..(r + 1) * row];
                    for (ky, s) in src.chunks_exact(3 * c).enumerate() {
                        if let Some((p, skip, take)) = self.taps_row(oy, ox, ky) {
                            let s = &s[skip * c..(skip + take) * c];
                            for (d, &v) in dst[p * c..(p + take) * c].iter_mut().zip(s) {
                                *d += v;
                            }
                        }
                    }
                }
            }
        }
    }
}

/// 3x3 stride-2 convolution, big grid `grid` with `c_in` channels to the small grid with
/// `c_out` channels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Conv {
    pub grid: Grid,
    pub c_in: usize,
    pub c_out: usize,
    pub w: usize,
    pub b: usize,
}

impl Conv {
    pub fn n_params(&self) -> usize {
        9 * self.c_in * self.c_out + self.c_out
    }
    pub fn in_len(&self) -> usize {
        self.grid.big_len(self.c_in)
    }
    pub fn out_len(&self) -> usize {
        self.grid.small_len(self.c_out)
    }
    fn dense(&self) -> Dense {
        Dense {
            n_in: 9 * self.c_in,
            n_out: self.c_out,
            w: self.w,
            b: self.b,
        }
    }
    fn rows(&self, n_img: usize) -> usize {
        n_img * self.grid.small_len(1)
    }

    /// Operations of the forward product over `n_img` images (a multiply-add counts 2).
    pub fn flop(&self, n_img: usize) -> u64 {
        2 * (self.rows(n_img) * 9 * self.c_in * self.c_out) as u64
    }

    /// y [n_img][out_len] = conv(x [n_img][in_len]); `cols` is scratch.
    pub fn forward<F: Real>(&self, p: &[F], n_img: usize, x: &[F], y: &mut [F], cols: &mut Vec<F>) {
        let rows = self.rows(n_img);
        let k = 9 * self.c_in;
        ensure(cols, rows * k);
        self.grid.im2col(n_img, self.c_in, x, cols);
        self.dense().forward(p, rows, cols, k, y, self.c_out);
    }

    /// gp += dL/dparams and, when given, gx = dL/dx (overwritten), from gy = dL/dy. `cols` and
    /// `dcols` are scratch (im2col of x is recomputed).
    #[allow(clippy::too_many_arguments)]
    pub fn backward<F: Real>(
        &self,
        p: &[F],
        n_img: usize,
        x: &[F],
        gy: &[F],
        gp: &mut [F],
        gx: Option<&mut [F]>,
        cols: &mut Vec<F>,
        dcols: &mut Vec<F>,
    ) {
        let rows = self.rows(n_img);
        let k = 9 * self.c_in;
        ensure(cols, rows * k);
        self.grid.im2col(n_img, self.c_in, x, cols);
        match gx {
            None => self
                .dense()
                .backward(p, rows, cols, k, gy, self.c_out, gp, None, false),
            Some(gx) => {
                ensure(dcols, rows * k);
                self.dense().backward(
                    p,
                    rows,
                    cols,
                    k,
                    gy,
                    self.c_out,
                    gp,
                    Some((&mut dcols[..], k)),
                    false,
                );
                let n = n_img * self.in_len();
                gx[..n].iter_mut().for_each(|v| *v = F::zero());
                self.grid.col2im_add(n_img, self.c_in, dcols, gx);
            }
        }
    }
}

/// 3x3 stride-2 transposed convolution (padding 1, output padding 1), small grid of `grid`
/// with `c_in` channels to its big grid with `c_out` channels: the adjoint of a `Conv` with
/// the channel counts swapped, plus a bias.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ConvT {
    pub grid: Grid,
    pub c_in: usize,
    pub c_out: usize,
    pub w: usize,
    pub b: usize,
}

impl ConvT {
    pub fn n_params(&self) -> usize {
        9 * self.c_in * self.c_out + self.c_out
    }
    pub fn in_len(&self) -> usize {
        self.grid.small_len(self.c_in)
    }
    pub fn out_len(&self) -> usize {
        self.grid.big_len(self.c_out)
    }

    /// Operations of the forward product over `n_img` images (a multiply-add counts 2).
    pub fn flop(&self, n_img: usize) -> u64 {
        2 * (n_img * self.grid.small_len(1) * 9 * self.c_in * self.c_out) as u64
    }

    /// y [n_img][out_len] = convT(x [n_img][in_len]); `cols` is scratch.
    pub fn forward<F: Real>(&self, p: &[F], n_img: usize, x: &[F], y: &mut [F], cols: &mut Vec<F>) {
        let rows = n_img * self.grid.small_len(1);
        let (ci, k) = (self.c_in, 9 * self.c_out);
        ensure(cols, rows * k);
        let w = &p[self.w..self.w + k * ci];
        // cols [rows][9 c_out] = x [rows][c_in] W^T
        matmul(
            rows,
            k,
            ci,
            cols,
            Strides::rows(k),
            false,
            x,
            Strides::rows(ci),
            w,
            Strides::cols(ci),
        );
        let b = &p[self.b..self.b + self.c_out];
        let n = n_img * self.out_len();
        for px in y[..n].chunks_mut(self.c_out) {
            px.copy_from_slice(b);
        }
        self.grid.col2im_add(n_img, self.c_out, cols, y);
    }

    /// gp += dL/dparams and, when given, gx = dL/dx (overwritten), from gy = dL/dy.
    #[allow(clippy::too_many_arguments)]
    pub fn backward<F: Real>(
        &self,
        p: &[F],
        n_img: usize,
        x: &[F],
        gy: &[F],
        gp: &mut [F],
        gx: Option<&mut [F]>,
        dcols: &mut Vec<F>,
    ) {
        let rows = n_img * self.grid.small_len(1);
        let (ci, co, k) = (self.c_in, self.c_out, 9 * self.c_out);
        ensure(dcols, rows * k);
        self.grid.im2col(n_img, co, gy, dcols);
        // gW [9 c_out][c_in] += dcols^T x
        matmul(
            k,
            ci,
            rows,
            &mut gp[self.w..self.w + k * ci],
            Strides::rows(ci),
            true,
            dcols,
            Strides::cols(k),
            x,
            Strides::rows(ci),
        );
        let gb = &mut gp[self.b..self.b + co];
        for px in gy[..n_img * self.out_len()].chunks(co) {
            for (g, &v) in gb.iter_mut().zip(px) {
                *g += v;
            }
        }
        if let Some(gx) = gx {
            let w = &p[self.w..self.w + k * ci];
            matmul(
                rows,
                ci,
                k,
                gx,
                Strides::rows(ci),
                false,
                dcols,
                Strides::rows(k),
                w,
                Strides::rows(ci),
            );
        }
    }
}

/// Inverted dropout with a fixed mask: y = x m / (1 - rate), m in {0, 1}. The mask is drawn by
/// the caller (kept for the backward, so the layer is a fixed linear map and differentiable).
pub fn dropout_forward<F: Real>(x: &mut [F], mask: &[bool], rate: f64) {
    let s = F::c(1.0 / (1.0 - rate));
    for (v, &m) in x.iter_mut().zip(mask) {
        *v = if m { *v * s } else { F::zero() };
    }
}

/// g = dL/dx from g = dL/dy, in place, for the same mask.
pub fn dropout_backward<F: Real>(g: &mut [F], mask: &[bool], rate: f64) {
    dropout_forward(g, mask, rate)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vals(n: usize, a: f64) -> Vec<f64> {
        (0..n).map(|i| ((i as f64 + 1.0) * a).sin()).collect()
    }

    /// A direct convolution (no im2col) as the reference of the forward.
    fn conv_naive(l: &Conv, p: &[f64], n_img: usize, x: &[f64]) -> Vec<f64> {
        let (hs, ws) = l.grid.small();
        let mut y = vec![0.0; n_img * l.out_len()];
        for img in 0..n_img {
            for oy in 0..hs {
                for ox in 0..ws {
                    for co in 0..l.c_out {
                        let mut s = p[l.b + co];
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (yy, xx) = (2 * oy + ky, 2 * ox + kx);
                                if yy == 0 || xx == 0 || yy > l.grid.h || xx > l.grid.w {
                                    continue;
                                }
                                for ci in 0..l.c_in {
                                    let xi = ((img * l.grid.h + yy - 1) * l.grid.w + xx - 1)
                                        * l.c_in
                                        + ci;
                                    let wi = l.w + co * 9 * l.c_in + (ky * 3 + kx) * l.c_in + ci;
                                    s += p[wi] * x[xi];
                                }
                            }
                        }
                        y[((img * hs + oy) * ws + ox) * l.c_out + co] = s;
                    }
                }
            }
        }
        y
    }

    /// Central differences of L = sum(G . f(p, x)) against the backward, for every parameter
    /// and a spread of inputs.
    #[allow(clippy::type_complexity)]
    fn check_fd(
        np: usize,
        nx: usize,
        ny: usize,
        f: &dyn Fn(&[f64], &[f64]) -> Vec<f64>,
        b: &dyn Fn(&[f64], &[f64], &[f64], &mut [f64], &mut [f64]),
    ) {
        let p = vals(np, 0.37);
        let x = vals(nx, 0.11);
        let g = vals(ny, 0.73);
        let loss = |p: &[f64], x: &[f64]| f(p, x).iter().zip(&g).map(|(a, b)| a * b).sum::<f64>();
        let mut gp = vec![0.0; np];
        let mut gx = vec![7.0; nx];
        b(&p, &x, &g, &mut gp, &mut gx);
        let h = 1e-6;
        for k in 0..np {
            let (mut a, mut c) = (p.clone(), p.clone());
            a[k] += h;
            c[k] -= h;
            let fd = (loss(&a, &x) - loss(&c, &x)) / (2.0 * h);
            assert!(
                (fd - gp[k]).abs() < 1e-6 * (1.0 + fd.abs()),
                "param {k}: {fd} vs {}",
                gp[k]
            );
        }
        for k in (0..nx).step_by(3) {
            let (mut a, mut c) = (x.clone(), x.clone());
            a[k] += h;
            c[k] -= h;
            let fd = (loss(&p, &a) - loss(&p, &c)) / (2.0 * h);
            assert!(
                (fd - gx[k]).abs() < 1e-6 * (1.0 + fd.abs()),
                "input {k}: {fd} vs {}",
                gx[k]
            );
        }
    }

    /// The big pixel under tap (ky, kx) of small pixel (oy, ox), if inside the grid.
    fn tap(g: &Grid, oy: usize, ox: usize, ky: usize, kx: usize) -> Option<usize> {
        let y = (2 * oy + ky) as isize - 1;
        let x = (2 * ox + kx) as isize - 1;
        if y < 0 || x < 0 || y >= g.h as isize || x >= g.w as isize {
            None
        } else {
            Some(y as usize * g.w + x as usize)
        }
    }

    /// im2col and col2im_add against tap-by-tap loops, bit for bit (the scatter adds in the
    /// same order), on grids with and without clipped edges.
    #[test]
    fn im2col_and_col2im_match_tap_by_tap() {
        for &(h, w, c, n_img) in &[(2, 2, 1, 1), (4, 6, 3, 2), (24, 24, 3, 1), (6, 2, 2, 1)] {
            let g = Grid { h, w };
            let (hs, ws) = g.small();
            let big: Vec<f32> = (0..n_img * g.big_len(c))
                .map(|i| 1.0 + (i as f32 * 0.37).sin())
                .collect();
            let rows = n_img * hs * ws;
            let mut cols = vec![f32::NAN; rows * 9 * c];
            g.im2col(n_img, c, &big, &mut cols);
            let mut want = vec![0f32; rows * 9 * c];
            let src: Vec<f32> = (0..rows * 9 * c).map(|i| (i as f32 * 0.11).cos()).collect();
            let mut back = vec![0.5f32; n_img * g.big_len(c)];
            let mut back_want = back.clone();
            g.col2im_add(n_img, c, &src, &mut back);
            for img in 0..n_img {
                for oy in 0..hs {
                    for ox in 0..ws {
                        let r = (img * hs + oy) * ws + ox;
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let o = r * 9 * c + (ky * 3 + kx) * c;
                                if let Some(px) = tap(&g, oy, ox, ky, kx) {
                                    let b0 = img * g.big_len(c) + px * c;
                                    want[o..o + c].copy_from_slice(&big[b0..b0 + c]);
                                    for ch in 0..c {
                                        back_want[b0 + ch] += src[o + ch];
                                    }
                                }
                            }
                        }
                    }
                }
            }
            assert_eq!(cols, want, "im2col {h}x{w}x{c}");
            assert_eq!(back, back_want, "col2im {h}x{w}x{c}");
        }
    }

    #[test]
    fn conv_matches_direct_and_gradients() {
        for &(h, w, ci, co, n_img) in &[(6, 6, 2, 3, 2), (4, 8, 3, 2, 1), (24, 24, 3, 2, 1)] {
            let l = Conv {
                grid: Grid { h, w },
                c_in: ci,
                c_out: co,
                w: 1,
                b: 1 + 9 * ci * co,
            };
            let np = 1 + l.n_params();
            let (nx, ny) = (n_img * l.in_len(), n_img * l.out_len());
            let fwd = |p: &[f64], x: &[f64]| {
                let mut y = vec![0.0; ny];
                l.forward(p, n_img, x, &mut y, &mut Vec::new());
                y
            };
            let (p, x) = (vals(np, 0.37), vals(nx, 0.11));
            for (a, b) in fwd(&p, &x).iter().zip(conv_naive(&l, &p, n_img, &x)) {
                assert!((a - b).abs() < 1e-12);
            }
            check_fd(np, nx, ny, &fwd, &|p, x, g, gp, gx| {
                l.backward(
                    p,
                    n_img,
                    x,
                    g,
                    gp,
                    Some(gx),
                    &mut Vec::new(),
                    &mut Vec::new(),
                )
            });
        }
    }

    #[test]
    fn conv_maps_24_12_6_3() {
        let mut g = Grid { h: 24, w: 24 };
        let mut sizes = vec![];
        for _ in 0..3 {
            let (h, w) = g.small();
            sizes.push((h, w));
            g = Grid { h, w };
        }
        assert_eq!(sizes, vec![(12, 12), (6, 6), (3, 3)]);
    }

    #[test]
    fn conv_transpose_is_the_adjoint_and_gradients() {
        for &(hs, ws, ci, co, n_img) in &[(3, 3, 3, 2, 2), (2, 4, 2, 3, 1)] {
            let grid = Grid {
                h: 2 * hs,
                w: 2 * ws,
            };
            let l = ConvT {
                grid,
                c_in: ci,
                c_out: co,
                w: 2,
                b: 2 + 9 * ci * co,
            };
            let np = 2 + l.n_params();
            let (nx, ny) = (n_img * l.in_len(), n_img * l.out_len());
            let fwd = |p: &[f64], x: &[f64]| {
                let mut y = vec![0.0; ny];
                l.forward(p, n_img, x, &mut y, &mut Vec::new());
                y
            };
            // <convT(x) - b, z> = <x, conv(z)> for the conv with the same kernel and no bias
            let mut p = vals(np, 0.37);
            for v in &mut p[l.b..l.b + co] {
                *v = 0.0;
            }
            let x = vals(nx, 0.11);
            let z = vals(ny, 0.29);
            // conv weight Wc [c_in][9 c_out] from the convT weight Wt [9 c_out][c_in]
            let k = 9 * co;
            let mut pc = vec![0.0; k * ci + ci];
            for r in 0..k {
                for c in 0..ci {
                    pc[c * k + r] = p[l.w + r * ci + c];
                }
            }
            let conv = Conv {
                grid,
                c_in: co,
                c_out: ci,
                w: 0,
                b: k * ci,
            };
            let mut cz = vec![0.0; nx];
            conv.forward(&pc, n_img, &z, &mut cz, &mut Vec::new());
            let lhs: f64 = fwd(&p, &x).iter().zip(&z).map(|(a, b)| a * b).sum();
            let rhs: f64 = x.iter().zip(&cz).map(|(a, b)| a * b).sum();
            assert!((lhs - rhs).abs() < 1e-10, "{lhs} vs {rhs}");
            check_fd(np, nx, ny, &fwd, &|p, x, g, gp, gx| {
                l.backward(p, n_img, x, g, gp, Some(gx), &mut Vec::new())
            });
        }
    }

    #[test]
    fn dropout_fixed_mask_gradient() {
        let mask = [true, false, true, true];
        let x = vec![0.5f64, -1.0, 2.0, 3.0];
        let mut y = x.clone();
        dropout_forward(&mut y, &mask, 0.25);
        assert_eq!(y, vec![0.5 / 0.75, 0.0, 2.0 / 0.75, 3.0 / 0.75]);
        // a linear map: dL/dx_k = (y(x + e_k) - y(x)) . g exactly
        let g = vec![1.0, 2.0, 3.0, 4.0];
        let mut gx = g.clone();
        dropout_backward(&mut gx, &mask, 0.25);
        for k in 0..4 {
            let mut xe = x.clone();
            xe[k] += 1.0;
            dropout_forward(&mut xe, &mask, 0.25);
            let fd: f64 = xe
                .iter()
                .zip(&y)
                .zip(&g)
                .map(|((a, b), c)| (a - b) * c)
                .sum();
            assert!((fd - gx[k]).abs() < 1e-12);
        }
    }
}
