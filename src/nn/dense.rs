//! A dense (fully connected) layer over a block of rows.
use super::{matmul, small, Activation, Strides};
use crate::real::Real;
use std::any::TypeId;

/// `v` as f32 when F is f32 (the narrow-layer kernel is f32 only).
fn as_f32<F: Real>(v: &[F]) -> Option<&[f32]> {
    // SAFETY: F is f32 (same layout), checked by TypeId
    (TypeId::of::<F>() == TypeId::of::<f32>())
        .then(|| unsafe { std::slice::from_raw_parts(v.as_ptr() as *const f32, v.len()) })
}

fn as_f32_mut<F: Real>(v: &mut [F]) -> Option<&mut [f32]> {
    // SAFETY: as in as_f32
    (TypeId::of::<F>() == TypeId::of::<f32>())
        .then(|| unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr() as *mut f32, v.len()) })
}
use serde::{Deserialize, Serialize};

/// Y = X W^T + b with W [n_out][n_in] row-major at `w` and b [n_out] at `b` in the flat
/// parameter vector.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Dense {
    pub n_in: usize,
    pub n_out: usize,
    pub w: usize,
    pub b: usize,
}

impl Dense {
    /// y [rows][ldy] (its first n_out columns) = x [rows][ldx] (first n_in columns) W^T + b.
    pub fn forward<F: Real>(
        &self,
        p: &[F],
        rows: usize,
        x: &[F],
        ldx: usize,
        y: &mut [F],
        ldy: usize,
    ) {
        let (ni, no) = (self.n_in, self.n_out);
        let b = &p[self.b..self.b + no];
        let w = &p[self.w..self.w + no * ni];
        if let (Some(x32), Some(y32), Some(w32), Some(b32)) =
            (as_f32(x), as_f32_mut(y), as_f32(w), as_f32(b))
        {
            let right = small::Right::W(w32);
            if small::try_mm(rows, ni, no, x32, ldx, right, Some(b32), y32, ldy, false) {
                return;
            }
        }
        for r in 0..rows {
            y[r * ldy..r * ldy + no].copy_from_slice(b);
        }
        matmul(
            rows,
            no,
            ni,
            y,
            Strides::rows(ldy),
            true,
            x,
            Strides::rows(ldx),
            w,
            Strides::cols(ni),
        );
    }

    /// Backward over the block: gp[W] += dY^T X and gp[b] += the column sums of dY (summed over
    /// the rows in order), and, when given, dX = dY W (overwritten, or added to with
    /// `accumulate_gx`).
    #[allow(clippy::too_many_arguments)]
    pub fn backward<F: Real>(
        &self,
        p: &[F],
        rows: usize,
        x: &[F],
        ldx: usize,
        gy: &[F],
        ldgy: usize,
        gp: &mut [F],
        gx: Option<(&mut [F], usize)>,
        accumulate_gx: bool,
    ) {
        let (ni, no) = (self.n_in, self.n_out);
        if rows == 0 {
            return;
        }
        matmul(
            no,
            ni,
            rows,
            &mut gp[self.w..self.w + no * ni],
            Strides::rows(ni),
            true,
            gy,
            Strides::cols(ldgy),
            x,
            Strides::rows(ldx),
        );
        let gb = &mut gp[self.b..self.b + no];
        for r in 0..rows {
            for (g, &v) in gb.iter_mut().zip(&gy[r * ldgy..r * ldgy + no]) {
                *g += v;
            }
        }
        if let Some((gx, ldgx)) = gx {
            let w = &p[self.w..self.w + no * ni];
            if let (Some(gy32), Some(gx32), Some(w32)) = (as_f32(gy), as_f32_mut(gx), as_f32(w)) {
                // W [no][ni] is already the [k][n] operand of dX = dY W
                if small::try_mm(
                    rows,
                    no,
                    ni,
                    gy32,
                    ldgy,
                    small::Right::Wt(w32),
                    None,
                    gx32,
                    ldgx,
                    accumulate_gx,
                ) {
                    return;
                }
            }
            matmul(
                rows,
                ni,
                no,
                gx,
                Strides::rows(ldgx),
                accumulate_gx,
                gy,
                Strides::rows(ldgy),
                w,
                Strides::rows(ni),
            );
        }
    }
}

/// Sums of 8 interleaved partials, combined in a fixed order: a deterministic reduction over
/// the columns that vectorises (a single running sum is one chain of dependent adds).
#[inline]
pub fn sum_cols<F: Real>(v: &[F]) -> F {
    let mut part = [F::zero(); 8];
    let mut chunks = v.chunks_exact(8);
    for c in &mut chunks {
        for (p, &x) in part.iter_mut().zip(c) {
            *p += x;
        }
    }
    for (p, &x) in part.iter_mut().zip(chunks.remainder()) {
        *p += x;
    }
    ((part[0] + part[4]) + (part[1] + part[5])) + ((part[2] + part[6]) + (part[3] + part[7]))
}

/// The layer on blocks stored one row per unit (`[units][ld]`, a particle per column): the
/// layout of the NF-DPF's blocked flows, where the particles fill the SIMD lanes.
impl Dense {
    /// y [n_out][ldy] = W x + b for x [n_in][ldx], over the first `cols` columns (a multiple
    /// of 8 for the vector kernel; any count otherwise).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_t<F: Real>(
        &self,
        p: &[F],
        cols: usize,
        x: &[F],
        ldx: usize,
        y: &mut [F],
        ldy: usize,
    ) {
        self.forward_t_act(p, cols, x, ldx, y, ldy, None)
    }

    /// `forward_t`, then y = act(y) when given (tanh in the product's own pass where the
    /// vector kernel applies: the same values as a separate pass).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_t_act<F: Real>(
        &self,
        p: &[F],
        cols: usize,
        x: &[F],
        ldx: usize,
        y: &mut [F],
        ldy: usize,
        act: Option<Activation>,
    ) {
        let (ni, no) = (self.n_in, self.n_out);
        let b = &p[self.b..self.b + no];
        let w = &p[self.w..self.w + no * ni];
        if cols.is_multiple_of(8) && matches!(act, None | Some(Activation::Tanh)) {
            if let (Some(x32), Some(y32), Some(w32), Some(b32)) =
                (as_f32(x), as_f32_mut(y), as_f32(w), as_f32(b))
            {
                let ws = small::Wsel {
                    w: w32,
                    os: ni,
                    is: 1,
                };
                let epi = match act {
                    Some(Activation::Tanh) => small::Epilogue::Tanh,
                    _ => small::Epilogue::None,
                };
                if small::try_mm_t(no, ni, cols, x32, ldx, ws, Some(b32), y32, ldy, false, epi) {
                    return;
                }
            }
        }
        for o in 0..no {
            let yr = &mut y[o * ldy..o * ldy + cols];
            yr.iter_mut().for_each(|v| *v = b[o]);
            for i in 0..ni {
                let wv = w[o * ni + i];
                for (v, &xv) in yr.iter_mut().zip(&x[i * ldx..i * ldx + cols]) {
                    *v += xv * wv;
                }
            }
        }
        if let Some(a) = act {
            for o in 0..no {
                a.forward(&mut y[o * ldy..o * ldy + cols]);
            }
        }
    }

    /// Backward of `forward_t` over the first `rows` columns: gp[W] += dY X^T, gp[b] += the
    /// row sums of dY (`sum_cols`), and, when given, dX = W^T dY over the first `cols`
    /// columns (overwritten, or added to with `accumulate_gx`), then taken through
    /// `input_act` (x holds that activation's outputs: dX becomes the adjoint of its inputs).
    #[allow(clippy::too_many_arguments)]
    pub fn backward_t<F: Real>(
        &self,
        p: &[F],
        rows: usize,
        cols: usize,
        x: &[F],
        ldx: usize,
        gy: &[F],
        ldgy: usize,
        gp: &mut [F],
        gx: Option<(&mut [F], usize)>,
        accumulate_gx: bool,
        input_act: Option<Activation>,
    ) {
        let (ni, no) = (self.n_in, self.n_out);
        if rows == 0 {
            return;
        }
        let gw = &mut gp[self.w..self.w + no * ni];
        let fast = match (as_f32(gy), as_f32(x), as_f32_mut(gw)) {
            (Some(gy32), Some(x32), Some(gw32)) => {
                small::try_dots(no, ni, rows, gy32, ldgy, x32, ldx, gw32, ni)
            }
            _ => false,
        };
        if !fast {
            matmul(
                no,
                ni,
                rows,
                gw,
                Strides::rows(ni),
                true,
                gy,
                Strides::rows(ldgy),
                x,
                Strides::cols(ldx),
            );
        }
        for o in 0..no {
            gp[self.b + o] += sum_cols(&gy[o * ldgy..o * ldgy + rows]);
        }
        if let Some((gx, ldgx)) = gx {
            self.input_grad_t(
                p,
                cols,
                gy,
                ldgy,
                gx,
                ldgx,
                ni,
                accumulate_gx,
                x,
                ldx,
                input_act,
            );
        }
    }

    /// dX = W^T dY for the first `n` inputs (of n_in) over `cols` columns, overwritten or
    /// added to, then taken through `input_act` given its outputs x [n_in][ldx] (see
    /// `backward_t`): the inputs whose adjoint nobody reads are skipped.
    #[allow(clippy::too_many_arguments)]
    pub fn input_grad_t<F: Real>(
        &self,
        p: &[F],
        cols: usize,
        gy: &[F],
        ldgy: usize,
        gx: &mut [F],
        ldgx: usize,
        n: usize,
        accumulate_gx: bool,
        x: &[F],
        ldx: usize,
        input_act: Option<Activation>,
    ) {
        let (ni, no) = (self.n_in, self.n_out);
        assert!(n <= ni, "Dense::input_grad_t: {n} of {ni} inputs");
        let w = &p[self.w..self.w + no * ni];
        let fused = matches!(input_act, Some(Activation::Tanh)) && !accumulate_gx;
        if cols.is_multiple_of(8) {
            if let (Some(gy32), Some(gx32), Some(w32), Some(x32)) =
                (as_f32(gy), as_f32_mut(gx), as_f32(w), as_f32(x))
            {
                let epi = if fused {
                    small::Epilogue::TanhGrad(x32, ldx)
                } else {
                    small::Epilogue::None
                };
                // dX[i] = sum_o W[o][i] dY[o]: element (i, o) of the kernel's weights
                let ws = small::Wsel {
                    w: w32,
                    os: 1,
                    is: ni,
                };
                if small::try_mm_t(
                    n,
                    no,
                    cols,
                    gy32,
                    ldgy,
                    ws,
                    None,
                    gx32,
                    ldgx,
                    accumulate_gx,
                    epi,
                ) {
                    if !fused {
                        through_t(input_act, n, cols, x, ldx, gx, ldgx);
                    }
                    return;
                }
            }
        }
        for i in 0..n {
            let gr = &mut gx[i * ldgx..i * ldgx + cols];
            if !accumulate_gx {
                gr.iter_mut().for_each(|v| *v = F::zero());
            }
            for o in 0..no {
                let wv = w[o * ni + i];
                for (v, &g) in gr.iter_mut().zip(&gy[o * ldgy..o * ldgy + cols]) {
                    *v += g * wv;
                }
            }
        }
        through_t(input_act, n, cols, x, ldx, gx, ldgx);
    }
}

/// g [n][ldg] *= act'(.) over `cols` columns, given the activation's outputs a [n][lda].
fn through_t<F: Real>(
    act: Option<Activation>,
    n: usize,
    cols: usize,
    a: &[F],
    lda: usize,
    g: &mut [F],
    ldg: usize,
) {
    let Some(act) = act else { return };
    for i in 0..n {
        act.backward(&a[i * lda..i * lda + cols], &mut g[i * ldg..i * ldg + cols]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 7 -> 5 layer at offset 3 of its parameter vector, the parameters, and `rows` rows of
    /// inputs (`ldx` values each) and output adjoints.
    #[allow(clippy::type_complexity)]
    fn fixture(rows: usize, ldx: usize) -> (Dense, Vec<f64>, Vec<f64>, Vec<f64>) {
        let (ni, no) = (7, 5);
        let layer = Dense {
            n_in: ni,
            n_out: no,
            w: 3,
            b: 3 + ni * no,
        };
        let np = 3 + ni * no + no;
        let p: Vec<f64> = (0..np)
            .map(|i| ((i * 7919) % 17) as f64 / 8.0 - 1.0)
            .collect();
        let x: Vec<f64> = (0..rows * ldx).map(|i| (i as f64 * 0.3).sin()).collect();
        let g: Vec<f64> = (0..rows * no).map(|i| (i as f64 * 0.7).cos()).collect();
        (layer, p, x, g)
    }

    /// The layer against per-row dot products, and its backward against central differences of
    /// L = sum(G . Y) at awkward row counts.
    #[test]
    fn dense_forward_and_backward() {
        for &rows in &[1usize, 63, 65] {
            let ldx = 7 + 2;
            let (layer, p, x, g) = fixture(rows, ldx);
            let (ni, no, np) = (layer.n_in, layer.n_out, p.len());
            let mut y = vec![0.0; rows * no];
            layer.forward(&p, rows, &x, ldx, &mut y, no);
            for r in 0..rows {
                for o in 0..no {
                    let want = p[layer.b + o]
                        + (0..ni)
                            .map(|i| p[layer.w + o * ni + i] * x[r * ldx + i])
                            .sum::<f64>();
                    assert!((y[r * no + o] - want).abs() < 1e-12);
                }
            }
            let loss = |p: &[f64], x: &[f64]| {
                let mut y = vec![0.0; rows * no];
                layer.forward(p, rows, x, ldx, &mut y, no);
                y.iter().zip(&g).map(|(a, b)| a * b).sum::<f64>()
            };
            let mut gp = vec![0.0; np];
            let mut gx = vec![9.0; rows * ni];
            layer.backward(
                &p,
                rows,
                &x,
                ldx,
                &g,
                no,
                &mut gp,
                Some((&mut gx, ni)),
                false,
            );
            let h = 1e-6;
            for k in 3..np {
                let (mut a, mut b) = (p.clone(), p.clone());
                a[k] += h;
                b[k] -= h;
                let fd = (loss(&a, &x) - loss(&b, &x)) / (2.0 * h);
                assert!(
                    (fd - gp[k]).abs() < 1e-6,
                    "rows {rows} param {k}: {fd} vs {}",
                    gp[k]
                );
            }
            for r in [0, rows - 1] {
                for i in 0..ni {
                    let (mut a, mut b) = (x.clone(), x.clone());
                    a[r * ldx + i] += h;
                    b[r * ldx + i] -= h;
                    let fd = (loss(&p, &a) - loss(&p, &b)) / (2.0 * h);
                    assert!((fd - gx[r * ni + i]).abs() < 1e-6);
                }
            }
        }
    }

    /// The column-major layer against the row-major one, forward and backward, in f64 (the
    /// generic loops) and f32 (the vector kernel), at column counts with tails; the bias
    /// gradient's 8-way reduction against a plain sum.
    #[test]
    fn column_major_layer_matches_row_major() {
        for &rows in &[1usize, 8, 63, 65] {
            let cols = rows.next_multiple_of(8);
            let (layer, p, x, g) = fixture(rows, 7);
            let (ni, no, np) = (layer.n_in, layer.n_out, p.len());
            // [units][cols] copies, padding columns zero
            let t = |v: &[f64], w: usize| -> Vec<f64> {
                (0..w * cols)
                    .map(|q| {
                        let (i, c) = (q / cols, q % cols);
                        if c < rows {
                            v[c * w + i]
                        } else {
                            0.0
                        }
                    })
                    .collect()
            };
            let (xt, gt) = (t(&x, ni), t(&g, no));
            let mut y = vec![0.0; rows * no];
            layer.forward(&p, rows, &x, ni, &mut y, no);
            let mut gp = vec![0.0; np];
            let mut gx = vec![0.0; rows * ni];
            layer.backward(
                &p,
                rows,
                &x,
                ni,
                &g,
                no,
                &mut gp,
                Some((&mut gx, ni)),
                false,
            );
            let f32s = |v: &[f64]| v.iter().map(|&a| a as f32).collect::<Vec<f32>>();
            let (p32, xt32, gt32) = (f32s(&p), f32s(&xt), f32s(&gt));
            // f64 (generic loops)
            let mut yt = vec![0.0; no * cols];
            layer.forward_t(&p, cols, &xt, cols, &mut yt, cols);
            let mut gp_t = vec![0.0; np];
            let mut gxt = vec![0.0; ni * cols];
            layer.backward_t(
                &p,
                rows,
                cols,
                &xt,
                cols,
                &gt,
                cols,
                &mut gp_t,
                Some((&mut gxt, cols)),
                false,
                None,
            );
            // f32 (the vector kernel)
            let mut yt32 = vec![0f32; no * cols];
            layer.forward_t(&p32, cols, &xt32, cols, &mut yt32, cols);
            let mut gp32 = vec![0f32; np];
            let mut gxt32 = vec![0f32; ni * cols];
            layer.backward_t(
                &p32,
                rows,
                cols,
                &xt32,
                cols,
                &gt32,
                cols,
                &mut gp32,
                Some((&mut gxt32, cols)),
                false,
                None,
            );
            for r in 0..rows {
                for o in 0..no {
                    let want = y[r * no + o];
                    assert!((yt[o * cols + r] - want).abs() < 1e-12);
                    assert!((yt32[o * cols + r] as f64 - want).abs() < 1e-5);
                }
                for i in 0..ni {
                    let want = gx[r * ni + i];
                    assert!((gxt[i * cols + r] - want).abs() < 1e-12);
                    assert!((gxt32[i * cols + r] as f64 - want).abs() < 1e-5);
                }
            }
            for k in 3..np {
                assert!((gp_t[k] - gp[k]).abs() < 1e-12, "rows {rows} param {k}");
                assert!((gp32[k] as f64 - gp[k]).abs() < 1e-4 * (1.0 + gp[k].abs()));
            }
        }
        let v: Vec<f64> = (0..37).map(|i| (i as f64 * 0.9).sin()).collect();
        assert!((sum_cols(&v) - v.iter().sum::<f64>()).abs() < 1e-13);
    }
}
