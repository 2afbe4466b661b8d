//! The maze DPF's learnt measurement model (after Wen et al. 2021): an observation encoder
//! e_o (convolutions), a state encoder e_s (MLP), the cosine likelihood
//! l = 1 / (1e-8 + 1 - cos(e_o(y), e_s(x))), and the decoder of the auto-encoder loss, with
//! exact backward passes over blocks of images and particles.
//!
//! All layers run over whole blocks through `crate::nn` (matrix products via `gemm`): the
//! observation encoder and decoder over a batch of images, the state encoder over all particles
//! of a block of trajectories and steps.
use super::prof::{self, mm, Dir, Part};
use super::sim::MazeDataset;
use crate::model::Layout;
use crate::nn::conv::{dropout_backward, dropout_forward, Conv, ConvT, Grid};
use crate::nn::{ensure, matmul, Activation, Dense, Strides};
use crate::real::Real;
use rand::{Rng as _, SeedableRng};
use serde::{Deserialize, Serialize};

/// Values of one normalised 24x24x3 observation.
pub const IMG: usize = 24 * 24 * 3;
/// Width of the encodings.
pub const ENC: usize = 128;
/// Width of the state features ((x - m)/s, (y - m)/s, cos w, sin w).
pub const FEAT: usize = 4;
/// Flattened 3x3x64 feature map between the convolutions and the dense layers.
const FLAT: usize = 576;
/// Epsilon of the likelihood's denominator.
pub const LIK_EPS: f64 = 1e-8;
/// Epsilon under the square roots of the encodings' norms (an all-zero encoding has cos 0).
const NORM_EPS: f64 = 1e-12;

/// Normalisation constants from the training split.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct MazeNorm {
    /// Per-pixel mean image (0..255 scale, HWC).
    pub pix_mean: Vec<f32>,
    /// Per-channel standard deviation of the mean-subtracted pixels.
    pub chan_std: [f32; 3],
    /// Mean position of the training states.
    pub pos_mean: [f32; 2],
    /// Mean of the x and y standard deviations of the training states.
    pub pos_scale: f32,
    /// Mean step length of the training trajectories (the supervised loss's position unit).
    pub step_len: f32,
}

impl MazeNorm {
    pub fn from_train(d: &MazeDataset) -> MazeNorm {
        let n_img = d.n_traj * d.t_len;
        let mut mean = vec![0f64; IMG];
        for k in 0..n_img {
            for (m, &v) in mean.iter_mut().zip(&d.images[k * IMG..(k + 1) * IMG]) {
                *m += v as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n_img.max(1) as f64);
        let mut var = [0f64; 3];
        for k in 0..n_img {
            for (i, &v) in d.images[k * IMG..(k + 1) * IMG].iter().enumerate() {
                let e = v as f64 - mean[i];
                var[i % 3] += e * e;
            }
        }
        let per = (n_img * IMG / 3).max(1) as f64;
        let chan_std = var.map(|v| ((v / per).sqrt().max(1e-3)) as f32);
        let (mut sx, mut sy, mut sxx, mut syy) = (0f64, 0f64, 0f64, 0f64);
        for s in &d.states {
            sx += s[0] as f64;
            sy += s[1] as f64;
            sxx += (s[0] as f64).powi(2);
            syy += (s[1] as f64).powi(2);
        }
        let n = d.states.len().max(1) as f64;
        let (mx, my) = (sx / n, sy / n);
        let sdx = (sxx / n - mx * mx).max(0.0).sqrt();
        let sdy = (syy / n - my * my).max(0.0).sqrt();
        let (mut len, mut cnt) = (0f64, 0usize);
        for i in 0..d.n_traj {
            for t in 1..d.t_len {
                let (a, b) = (d.state(i, t - 1), d.state(i, t));
                len += ((b[0] - a[0]) as f64).hypot((b[1] - a[1]) as f64);
                cnt += 1;
            }
        }
        MazeNorm {
            pix_mean: mean.iter().map(|&v| v as f32).collect(),
            chan_std,
            pos_mean: [mx as f32, my as f32],
            pos_scale: ((sdx + sdy) / 2.0).max(1e-3) as f32,
            step_len: if cnt > 0 {
                (len / cnt as f64).max(1e-3) as f32
            } else {
                1.0
            },
        }
    }

    /// out [IMG] = the normalised image.
    pub fn image<F: Real>(&self, img: &[u8], out: &mut [F]) {
        for (i, (o, &v)) in out.iter_mut().zip(img).enumerate() {
            *o = F::f((v as f32 - self.pix_mean[i]) / self.chan_std[i % 3]);
        }
    }

    /// The state features of a pose.
    pub fn features<F: Real>(&self, x: &[F], out: &mut [F]) {
        self.features_with(x, x[2].cos(), x[2].sin(), out)
    }

    /// The state features of a pose whose heading's cosine and sine are known.
    #[inline]
    pub fn features_with<F: Real>(&self, x: &[F], cos: F, sin: F, out: &mut [F]) {
        let s = F::f(self.pos_scale);
        out[0] = (x[0] - F::f(self.pos_mean[0])) / s;
        out[1] = (x[1] - F::f(self.pos_mean[1])) / s;
        out[2] = cos;
        out[3] = sin;
    }
}

/// Layer geometry and parameter offsets of the maze model.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct MazeNet {
    pub layout: Layout,
    pub conv: [Conv; 3],
    pub enc_fc: Dense,
    pub se: [Dense; 4],
    pub dec_fc: Dense,
    pub deconv: [ConvT; 3],
}

impl Default for MazeNet {
    fn default() -> Self {
        Self::new()
    }
}

fn dense(l: &mut Layout, name: &str, n_in: usize, n_out: usize) -> Dense {
    let w = l.push(format!("{name}.w"), &[n_out, n_in]);
    let b = l.push(format!("{name}.b"), &[n_out]);
    Dense { n_in, n_out, w, b }
}

impl MazeNet {
    /// The reference architecture: e_o 3x3/2 convolutions with 16, 32, 64 channels
    /// (24 -> 12 -> 6 -> 3), dense 576 -> 128; e_s 4 -> 16 -> 32 -> 64 -> 128; decoder dense
    /// 128 -> 576, 3x3/2 transposed convolutions with 32, 16, 3 channels (3 -> 6 -> 12 -> 24).
    pub fn new() -> MazeNet {
        let mut l = Layout::default();
        let chans = [3usize, 16, 32, 64];
        let mut grid = Grid { h: 24, w: 24 };
        let conv = std::array::from_fn(|k| {
            let (ci, co) = (chans[k], chans[k + 1]);
            let w = l.push(format!("enc.conv{k}.w"), &[co, 9 * ci]);
            let b = l.push(format!("enc.conv{k}.b"), &[co]);
            let c = Conv {
                grid,
                c_in: ci,
                c_out: co,
                w,
                b,
            };
            let (h, ww) = grid.small();
            grid = Grid { h, w: ww };
            c
        });
        let enc_fc = dense(&mut l, "enc.fc", FLAT, ENC);
        let dims = [FEAT, 16, 32, 64, ENC];
        let se = std::array::from_fn(|k| dense(&mut l, &format!("se.fc{k}"), dims[k], dims[k + 1]));
        let dec_fc = dense(&mut l, "dec.fc", ENC, FLAT);
        let dchans = [64usize, 32, 16, 3];
        let dgrids = [6usize, 12, 24];
        let deconv = std::array::from_fn(|k| {
            let (ci, co) = (dchans[k], dchans[k + 1]);
            let w = l.push(format!("dec.deconv{k}.w"), &[9 * co, ci]);
            let b = l.push(format!("dec.deconv{k}.b"), &[co]);
            ConvT {
                grid: Grid {
                    h: dgrids[k],
                    w: dgrids[k],
                },
                c_in: ci,
                c_out: co,
                w,
                b,
            }
        });
        MazeNet {
            layout: l,
            conv,
            enc_fc,
            se,
            dec_fc,
            deconv,
        }
    }

    pub fn n_params(&self) -> usize {
        self.layout.len
    }

    /// He-normal weights (std sqrt(2 / fan_in)) for the ReLU layers, std sqrt(1 / fan_in) for
    /// the linear outputs (e_s's last layer, the decoder's last layer), zero biases.
    pub fn init_params(&self, seed: u64) -> Vec<f32> {
        let mut p = vec![0f32; self.n_params()];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x6d61_7a65);
        let mut fill = |off: usize, n: usize, fan_in: usize, gain: f32| {
            let s = (gain / fan_in as f32).sqrt();
            for v in &mut p[off..off + n] {
                let (u1, u2): (f32, f32) = (rng.gen_range(1e-7..1.0), rng.gen());
                *v = s * (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos();
            }
        };
        for c in &self.conv {
            fill(c.w, 9 * c.c_in * c.c_out, 9 * c.c_in, 2.0);
        }
        fill(
            self.enc_fc.w,
            self.enc_fc.n_in * self.enc_fc.n_out,
            FLAT,
            2.0,
        );
        for (k, d) in self.se.iter().enumerate() {
            fill(
                d.w,
                d.n_in * d.n_out,
                d.n_in,
                if k == 3 { 1.0 } else { 2.0 },
            );
        }
        fill(self.dec_fc.w, ENC * FLAT, ENC, 2.0);
        for (k, c) in self.deconv.iter().enumerate() {
            // fan-in of a transposed-convolution output: about 9/4 taps x c_in
            let fan = (9 * c.c_in).div_ceil(4);
            fill(
                c.w,
                9 * c.c_in * c.c_out,
                fan,
                if k == 2 { 1.0 } else { 2.0 },
            );
        }
        p
    }
}

/// What the observation encoder's backward needs, for a block of images.
#[derive(Clone, Debug, Default)]
pub struct ObsCache<F> {
    pub n: usize,
    /// Normalised images [n][IMG].
    pub x: Vec<F>,
    a: [Vec<F>; 3],
    /// Flattened conv output after dropout [n][576].
    drop: Vec<F>,
    /// Encodings [n][ENC] (after the ReLU).
    pub e: Vec<F>,
    /// Dropout mask over [n][576] (empty: no dropout).
    pub mask: Vec<bool>,
    pub rate: f64,
    cols: Vec<F>,
    dcols: Vec<F>,
    g: [Vec<F>; 3],
}

/// What the state encoder's backward needs, for a block of rows.
#[derive(Clone, Debug, Default)]
pub struct StateCache<F> {
    pub rows: usize,
    /// Features [rows][FEAT].
    pub f: Vec<F>,
    h: [Vec<F>; 3],
    /// Encodings [rows][ENC] (linear output; the unfused path only).
    pub s: Vec<F>,
    g: [Vec<F>; 3],
    /// The fused head (`encode_states_cos`): G h [rows][H] of the last hidden layer and the
    /// norms |s| per row.
    gh: Vec<F>,
    ns: Vec<F>,
    /// Backward scratch of the fused head: bs_i h_i [rows][H].
    hs: Vec<F>,
}

/// Width of the state encoder's last hidden layer.
const H: usize = 64;

/// Rows per chunk of the state encoder's backward.
const HEAD_CHUNK: usize = 2048;

/// Images per chunk of the encoder and decoder: their activations and im2col buffers (under
/// 1 MB a layer) stay in a core's cache between a layer and the next.
const IMG_CHUNK: usize = 32;

/// The state encoder's output layer s = W h + b folded into the cosine likelihood, so that
/// no particle's 128-wide encoding is formed: with u = W^T o, G = W^T W and v = W^T b,
/// o . s = u . h + o . b and |s|^2 = h . (G h) + 2 v . h + |b|^2, which costs one 64 x 64
/// product per particle instead of a 64 x 128 one, and its backward one 64 x 64 product
/// (the weight gradient through the norm is -W (sum_i bs_i h_i h_i^T) - b (sum_i bs_i h_i)^T)
/// instead of two 64 x 128 ones. The same function as `encode_states` + `cosine_loglik` up to
/// rounding (the GPU stage and the pretraining use that form).
#[derive(Clone, Debug, Default)]
pub struct CosHead<F> {
    /// Observations the head was prepared for.
    pub n_obs: usize,
    gram: Vec<F>,
    v: Vec<F>,
    /// 2 v, for |s|^2 = h . (G h + 2 v) + |b|^2.
    v2: Vec<F>,
    bb: F,
    /// Per observation: u [n_obs][H], o . b, |o|.
    u: Vec<F>,
    ob: Vec<F>,
    no: Vec<F>,
    /// Backward sums per observation: sum_i a_i h_i [n_obs][H], sum_i a_i, sum_i gc_i cos_i / |o|^2.
    m: Vec<F>,
    asum: Vec<F>,
    bo: Vec<F>,
    /// P = sum_i bs_i h_i h_i^T [H][H], r = sum_i bs_i h_i, sum_i bs_i, and W P scratch.
    pm: Vec<F>,
    r: Vec<F>,
    wp: Vec<F>,
}

/// The decoder's activations for a block of images.
#[derive(Clone, Debug, Default)]
pub struct DecCache<F> {
    pub n: usize,
    h: Vec<F>,
    d: [Vec<F>; 2],
    /// Reconstructions [n][IMG].
    pub out: Vec<F>,
    cols: Vec<F>,
    g: [Vec<F>; 3],
    gout: Vec<F>,
}

impl MazeNet {
    /// Encode `cache.n` normalised images in `cache.x` into `cache.e`, with dropout on the
    /// flattened conv output when `cache.mask` is non-empty.
    pub fn encode_obs<F: Real>(&self, p: &[F], c: &mut ObsCache<F>) {
        let n = c.n;
        for (k, l) in self.conv.iter().enumerate() {
            ensure(&mut c.a[k], n * l.out_len());
        }
        ensure(&mut c.drop, n * FLAT);
        ensure(&mut c.e, n * ENC);
        if !c.mask.is_empty() {
            assert_eq!(c.mask.len(), n * FLAT, "dropout mask shape");
        }
        // a chunk of images through every layer before the next chunk (cache-sized buffers)
        for i0 in (0..n).step_by(IMG_CHUNK) {
            let m = IMG_CHUNK.min(n - i0);
            for (k, l) in self.conv.iter().enumerate() {
                let (lo, hi) = c.a.split_at_mut(k);
                let x: &[F] = if k == 0 {
                    &c.x[i0 * l.in_len()..]
                } else {
                    &lo[k - 1][i0 * l.in_len()..]
                };
                let y = &mut hi[0][i0 * l.out_len()..(i0 + m) * l.out_len()];
                let t0 = prof::start();
                l.forward(p, m, x, y, &mut c.cols);
                Activation::Relu.forward(y);
                prof::stop(Part::Conv(k, Dir::Fwd), l.flop(m), t0);
            }
            let t0 = prof::start();
            let r = i0 * FLAT..(i0 + m) * FLAT;
            c.drop[r.clone()].copy_from_slice(&c.a[2][r.clone()]);
            if !c.mask.is_empty() {
                dropout_forward(&mut c.drop[r.clone()], &c.mask[r.clone()], c.rate);
            }
            let e = &mut c.e[i0 * ENC..(i0 + m) * ENC];
            self.enc_fc.forward(p, m, &c.drop[r], FLAT, e, ENC);
            Activation::Relu.forward(e);
            prof::stop(Part::EncFc(Dir::Fwd), mm(m, FLAT, ENC), t0);
        }
    }

    /// gp += dL/dparams of the observation encoder, from `ge` = dL/de [n][ENC] (clobbered).
    pub fn encode_obs_bwd<F: Real>(
        &self,
        p: &[F],
        c: &mut ObsCache<F>,
        ge: &mut [F],
        gp: &mut [F],
    ) {
        let n = c.n;
        for i0 in (0..n).step_by(IMG_CHUNK) {
            let m = IMG_CHUNK.min(n - i0);
            let t0 = prof::start();
            let (er, fr) = (i0 * ENC..(i0 + m) * ENC, i0 * FLAT..(i0 + m) * FLAT);
            let ge = &mut ge[er.clone()];
            Activation::Relu.backward(&c.e[er], ge);
            // dL/d(conv output) of the chunk, through the dense layer and the dropout
            ensure(&mut c.g[2], m * FLAT);
            let gx = Some((&mut c.g[2][..], FLAT));
            self.enc_fc
                .backward(p, m, &c.drop[fr.clone()], FLAT, ge, ENC, gp, gx, false);
            if !c.mask.is_empty() {
                dropout_backward(&mut c.g[2][..m * FLAT], &c.mask[fr], c.rate);
            }
            prof::stop(Part::EncFc(Dir::Bwd), 2 * mm(m, FLAT, ENC), t0);
            for k in (0..3).rev() {
                let l = &self.conv[k];
                let t0 = prof::start();
                let out = i0 * l.out_len()..(i0 + m) * l.out_len();
                Activation::Relu.backward(&c.a[k][out], &mut c.g[k][..m * l.out_len()]);
                let (lo, hi) = c.g.split_at_mut(k);
                let gy = &hi[0];
                let x: &[F] = if k == 0 { &c.x } else { &c.a[k - 1] };
                let x = &x[i0 * l.in_len()..(i0 + m) * l.in_len()];
                let gx = if k == 0 {
                    None
                } else {
                    ensure(&mut lo[k - 1], m * l.in_len());
                    Some(&mut lo[k - 1][..])
                };
                l.backward(p, m, x, gy, gp, gx, &mut c.cols, &mut c.dcols);
                let flop = l.flop(m) * (1 + (k > 0) as u64);
                prof::stop(Part::Conv(k, Dir::Bwd), flop, t0);
            }
        }
    }

    /// The hidden layers of e_s over rows r0 .. r0 + rows of `c.f` (`c.h[2]` holds the last).
    fn encode_hidden<F: Real>(&self, p: &[F], c: &mut StateCache<F>, r0: usize, rows: usize) {
        let relu =
            |y: &mut [F], w: usize| Activation::Relu.forward(&mut y[r0 * w..(r0 + rows) * w]);
        let [h0, h1, h2] = &mut c.h;
        let se = &self.se;
        let part = |k: usize| Part::Se(k, Dir::Fwd);
        let flop = |k: usize| mm(rows, se[k].n_in, se[k].n_out);
        let t0 = prof::start();
        se[0].forward(p, rows, &c.f[r0 * FEAT..], FEAT, &mut h0[r0 * 16..], 16);
        relu(h0, 16);
        prof::stop(part(0), flop(0), t0);
        let t0 = prof::start();
        se[1].forward(p, rows, &h0[r0 * 16..], 16, &mut h1[r0 * 32..], 32);
        relu(h1, 32);
        prof::stop(part(1), flop(1), t0);
        let t0 = prof::start();
        se[2].forward(p, rows, &h1[r0 * 32..], 32, &mut h2[r0 * H..], H);
        relu(h2, H);
        prof::stop(part(2), flop(2), t0);
    }

    /// Encode the features in rows r0 .. r0 + rows of `c.f` into `c.s` (the cache holds
    /// `c.rows` rows in all; call `StateCache::reserve` first).
    pub fn encode_states<F: Real>(&self, p: &[F], c: &mut StateCache<F>, r0: usize, rows: usize) {
        self.encode_hidden(p, c, r0, rows);
        let t0 = prof::start();
        let h2 = &c.h[2][r0 * H..];
        self.se[3].forward(p, rows, h2, H, &mut c.s[r0 * ENC..], ENC);
        prof::stop(Part::Se(3, Dir::Fwd), mm(rows, H, ENC), t0);
    }

    /// gp += dL/dparams of the state encoder over all `c.rows` rows, from `gs` [rows][ENC].
    pub fn encode_states_bwd<F: Real>(
        &self,
        p: &[F],
        c: &mut StateCache<F>,
        gs: &[F],
        gp: &mut [F],
    ) {
        let rows = c.rows;
        let t0 = prof::start();
        ensure(&mut c.g[2], rows * H);
        let l = &self.se[3];
        let gx = Some((&mut c.g[2][..], H));
        l.backward(p, rows, &c.h[2], H, gs, ENC, gp, gx, false);
        prof::stop(Part::Se(3, Dir::Bwd), 2 * mm(rows, H, ENC), t0);
        self.hidden_bwd(p, c, 0, rows, gp);
    }

    /// gp += dL/dparams of the hidden layers of e_s over rows r0 .. r0 + rows, from `c.g[2]`
    /// = dL/dh2 of those rows (the last hidden layer's ReLU output; the `c.g` buffers hold
    /// the range's rows only).
    fn hidden_bwd<F: Real>(
        &self,
        p: &[F],
        c: &mut StateCache<F>,
        r0: usize,
        rows: usize,
        gp: &mut [F],
    ) {
        let widths = [16usize, 32, H];
        for k in (0..3).rev() {
            let l = &self.se[k];
            let t0 = prof::start();
            if k == 2 {
                let h2 = &c.h[2][r0 * H..(r0 + rows) * H];
                Activation::Relu.backward(h2, &mut c.g[2][..rows * H]);
            }
            let (x, ldx): (&[F], usize) = if k == 0 {
                (&c.f[r0 * FEAT..(r0 + rows) * FEAT], FEAT)
            } else {
                let w = widths[k - 1];
                (&c.h[k - 1][r0 * w..(r0 + rows) * w], w)
            };
            let (lo, hi) = c.g.split_at_mut(k);
            let gy: &[F] = &hi[0];
            let gx = if k == 0 {
                None
            } else {
                ensure(&mut lo[k - 1], rows * widths[k - 1]);
                Some((&mut lo[k - 1][..], widths[k - 1]))
            };
            l.backward(p, rows, x, ldx, gy, l.n_out, gp, gx, false);
            if k > 0 {
                let w = widths[k - 1];
                let h = &c.h[k - 1][r0 * w..(r0 + rows) * w];
                Activation::Relu.backward(h, &mut c.g[k - 1][..rows * w]);
            }
            let flop = mm(rows, l.n_in, l.n_out) * (1 + (k > 0) as u64);
            prof::stop(Part::Se(k, Dir::Bwd), flop, t0);
        }
    }

    /// Prepare the fused head (`CosHead`) for the parameters `p` and the observation encodings
    /// `e` [n_obs][ENC].
    pub fn cos_prepare<F: Real>(&self, p: &[F], e: &[F], n_obs: usize, hd: &mut CosHead<F>) {
        let t0 = prof::start();
        let l = &self.se[3];
        let w = &p[l.w..l.w + ENC * H];
        let b = &p[l.b..l.b + ENC];
        hd.n_obs = n_obs;
        // G, v and |b|^2 summed in f64: small, and the norms subtract nothing, so exact sums
        // keep |s|^2 to a few ulps
        ensure(&mut hd.gram, H * H);
        ensure(&mut hd.v, H);
        for i in 0..H {
            for j in 0..=i {
                let g: f64 = (0..ENC)
                    .map(|k| w[k * H + i].to64() * w[k * H + j].to64())
                    .sum();
                hd.gram[i * H + j] = F::c(g);
                hd.gram[j * H + i] = F::c(g);
            }
            let v: f64 = (0..ENC).map(|k| w[k * H + i].to64() * b[k].to64()).sum();
            hd.v[i] = F::c(v);
        }
        hd.v2.clear();
        hd.v2.extend(hd.v.iter().map(|&v| v + v));
        hd.bb = F::c(b.iter().map(|x| x.to64() * x.to64()).sum::<f64>());
        ensure(&mut hd.u, n_obs * H);
        matmul(
            n_obs,
            H,
            ENC,
            &mut hd.u,
            Strides::rows(H),
            false,
            e,
            Strides::rows(ENC),
            w,
            Strides::rows(H),
        );
        hd.ob.clear();
        hd.no.clear();
        for o in e[..n_obs * ENC].chunks(ENC) {
            hd.ob.push(dot(o, b));
            hd.no.push((dot(o, o) + F::c(NORM_EPS)).sqrt());
        }
        prof::stop(Part::Head(Dir::Fwd), mm(n_obs, ENC, H), t0);
    }

    /// The state encoder and the cosine log-likelihoods of rows r0 .. r0 + rows of `c.f`
    /// through the fused head: the rows are groups of `n`, group j scored against observation
    /// `obs[j]` of `hd`; `logr` and `cos` [rows]. Call `StateCache::reserve_fused` first.
    #[allow(clippy::too_many_arguments)]
    pub fn encode_states_cos<F: Real>(
        &self,
        p: &[F],
        c: &mut StateCache<F>,
        hd: &CosHead<F>,
        r0: usize,
        n: usize,
        obs: &[usize],
        logr: &mut [F],
        cos: &mut [F],
    ) {
        let rows = n * obs.len();
        self.encode_hidden(p, c, r0, rows);
        let t0 = prof::start();
        let h2 = &c.h[2][r0 * H..(r0 + rows) * H];
        let gh = &mut c.gh[r0 * H..(r0 + rows) * H];
        // G is symmetric: row-major G is also the [k][n] operand G^T
        matmul(
            rows,
            H,
            H,
            gh,
            Strides::rows(H),
            false,
            h2,
            Strides::rows(H),
            &hd.gram,
            Strides::rows(H),
        );
        let ns_out = &mut c.ns[r0..r0 + rows];
        with_avx2(|| {
            for (j, &k) in obs.iter().enumerate() {
                let u = &hd.u[k * H..(k + 1) * H];
                for i in j * n..(j + 1) * n {
                    let h = &h2[i * H..(i + 1) * H];
                    let d = dot(u, h) + hd.ob[k];
                    let q = dot_sum(h, &gh[i * H..(i + 1) * H], &hd.v2) + hd.bb;
                    let ns = (q.max(F::zero()) + F::c(NORM_EPS)).sqrt();
                    ns_out[i] = ns;
                    // rounding can put |cos| a few ulps above 1
                    let cs = (d / (hd.no[k] * ns)).min(F::one()).max(-F::one());
                    cos[i] = cs;
                    logr[i] = -(F::c(LIK_EPS) + F::one() - cs).ln();
                }
            }
        });
        prof::stop(
            Part::Head(Dir::Fwd),
            mm(rows, H, H) + 4 * (rows * H) as u64,
            t0,
        );
    }

    /// The backward of `encode_states_cos` over all `c.rows` rows (groups of `n` rows in
    /// order, group j against observation `obs[j]`) from `glogr` [rows] and the forward's
    /// `cos` [rows]: gp += dL/dparams of e_s, `go` [n_obs][ENC] += dL/do, for the observation
    /// encodings `e` the head was prepared for.
    #[allow(clippy::too_many_arguments)]
    pub fn encode_states_cos_bwd<F: Real>(
        &self,
        p: &[F],
        c: &mut StateCache<F>,
        hd: &mut CosHead<F>,
        e: &[F],
        n: usize,
        obs: &[usize],
        cos: &[F],
        glogr: &[F],
        go: &mut [F],
        gp: &mut [F],
    ) {
        let rows = c.rows;
        assert_eq!(rows, n * obs.len(), "fused head: rows vs groups");
        let n_obs = hd.n_obs;
        let zeroed = |v: &mut Vec<F>, len: usize| {
            v.clear();
            v.resize(len, F::zero());
        };
        zeroed(&mut hd.m, n_obs * H);
        zeroed(&mut hd.asum, n_obs);
        zeroed(&mut hd.bo, n_obs);
        zeroed(&mut hd.r, H);
        zeroed(&mut hd.pm, H * H);
        let mut bsum = F::zero();
        // a chunk of groups at a time, through the head and the hidden layers, so the rows'
        // gradients stay in cache
        let per = (HEAD_CHUNK / n).max(1);
        ensure(&mut c.g[2], (per * n).min(rows) * H);
        ensure(&mut c.hs, (per * n).min(rows) * H);
        for j0 in (0..obs.len()).step_by(per) {
            let t0 = prof::start();
            let j1 = (j0 + per).min(obs.len());
            let (r0, cr) = (j0 * n, (j1 - j0) * n);
            let (h2, gh2, hs) = (&c.h[2], &mut c.g[2], &mut c.hs);
            with_avx2(|| {
                for (j, &k) in obs.iter().enumerate().take(j1).skip(j0) {
                    let u = &hd.u[k * H..(k + 1) * H];
                    let no = hd.no[k];
                    let m = &mut hd.m[k * H..(k + 1) * H];
                    for i in j * n..(j + 1) * n {
                        let (row, crow) = (i * H..(i + 1) * H, (i - r0) * H..(i - r0 + 1) * H);
                        let (g, hsi) = (&mut gh2[crow.clone()], &mut hs[crow]);
                        if glogr[i] == F::zero() {
                            g.iter_mut().for_each(|v| *v = F::zero());
                            hsi.iter_mut().for_each(|v| *v = F::zero());
                            continue;
                        }
                        let (h, ghi) = (&h2[row.clone()], &c.gh[row]);
                        let (ns, cs) = (c.ns[i], cos[i]);
                        // dlogr/dcos = 1 / (eps + 1 - cos); a = dL/d(o . s), -bs / 2 = dL/d|s|^2
                        let gc = glogr[i] / (F::c(LIK_EPS) + F::one() - cs);
                        let a = gc / (no * ns);
                        let bs = gc * cs / (ns * ns);
                        hd.bo[k] += gc * cs / (no * no);
                        hd.asum[k] += a;
                        bsum += bs;
                        // fixed-length views: the loop runs without bounds checks, in SIMD lanes
                        let (u, h, ghi, v) = (row64(u), row64(h), row64(ghi), row64(&hd.v));
                        let g: &mut [F; H] = g.try_into().unwrap();
                        let hsi: &mut [F; H] = hsi.try_into().unwrap();
                        let m: &mut [F; H] = (&mut m[..]).try_into().unwrap();
                        let r: &mut [F; H] = (&mut hd.r[..]).try_into().unwrap();
                        for q in 0..H {
                            g[q] = a * u[q] - bs * (ghi[q] + v[q]);
                            hsi[q] = bs * h[q];
                            m[q] += a * h[q];
                            r[q] += hsi[q];
                        }
                    }
                }
            });
            // P += sum_i bs_i h_i h_i^T over the chunk
            matmul(
                H,
                H,
                cr,
                &mut hd.pm,
                Strides::rows(H),
                true,
                hs,
                Strides::cols(H),
                &h2[r0 * H..(r0 + cr) * H],
                Strides::rows(H),
            );
            prof::stop(Part::Head(Dir::Bwd), mm(cr, H, H) + 8 * (cr * H) as u64, t0);
            self.hidden_bwd(p, c, r0, cr, gp);
        }
        let t0 = prof::start();
        let l = &self.se[3];
        let w = &p[l.w..l.w + ENC * H];
        let b = &p[l.b..l.b + ENC];
        ensure(&mut hd.wp, ENC * H);
        matmul(
            ENC,
            H,
            H,
            &mut hd.wp,
            Strides::rows(H),
            false,
            w,
            Strides::rows(H),
            &hd.pm,
            Strides::rows(H),
        );
        // dW = sum_k o_k m_k^T - W P - b r^T
        let gw = &mut gp[l.w..l.w + ENC * H];
        matmul(
            ENC,
            H,
            n_obs,
            gw,
            Strides::rows(H),
            true,
            e,
            Strides::cols(ENC),
            &hd.m,
            Strides::rows(H),
        );
        for kk in 0..ENC {
            for q in 0..H {
                gw[kk * H + q] -= hd.wp[kk * H + q] + b[kk] * hd.r[q];
            }
        }
        // db = sum_k A_k o_k - W r - b sum_i bs_i
        let gb = &mut gp[l.b..l.b + ENC];
        for kk in 0..ENC {
            gb[kk] -= dot(&w[kk * H..(kk + 1) * H], &hd.r) + b[kk] * bsum;
        }
        for k in 0..n_obs {
            let a = hd.asum[k];
            for (g, &o) in gb.iter_mut().zip(&e[k * ENC..(k + 1) * ENC]) {
                *g += a * o;
            }
        }
        // do_k = W m_k + b A_k - bo_k o_k
        matmul(
            n_obs,
            ENC,
            H,
            go,
            Strides::rows(ENC),
            true,
            &hd.m,
            Strides::rows(H),
            w,
            Strides::cols(H),
        );
        for k in 0..n_obs {
            let (a, bo) = (hd.asum[k], hd.bo[k]);
            let gok = &mut go[k * ENC..(k + 1) * ENC];
            for kk in 0..ENC {
                gok[kk] += b[kk] * a - bo * e[k * ENC + kk];
            }
        }
        prof::stop(Part::Head(Dir::Bwd), 0, t0);
    }

    /// Decode `n` encodings [n][ENC] into `c.out`.
    pub fn decode<F: Real>(&self, p: &[F], n: usize, e: &[F], c: &mut DecCache<F>) {
        c.n = n;
        let t0 = prof::start();
        ensure(&mut c.h, n * FLAT);
        self.dec_fc.forward(p, n, e, ENC, &mut c.h, FLAT);
        Activation::Relu.forward(&mut c.h[..n * FLAT]);
        prof::stop(Part::DecFc(Dir::Fwd), mm(n, ENC, FLAT), t0);
        for k in 0..3 {
            let l = &self.deconv[k];
            let t0 = prof::start();
            let mut y = if k < 2 {
                std::mem::take(&mut c.d[k])
            } else {
                std::mem::take(&mut c.out)
            };
            ensure(&mut y, n * l.out_len());
            let x: &[F] = if k == 0 { &c.h } else { &c.d[k - 1] };
            l.forward(p, n, x, &mut y, &mut c.cols);
            if k < 2 {
                Activation::Relu.forward(&mut y[..n * l.out_len()]);
                c.d[k] = y;
            } else {
                c.out = y;
            }
            prof::stop(Part::Deconv(k, Dir::Fwd), l.flop(n), t0);
        }
    }

    /// The auto-encoder loss of `n` images: the sum over all values of (decode(e) - x)^2
    /// against the normalised images `x`, divided by `count` (n x IMG for a plain mean; the
    /// whole batch's count for a block's share); adds `w` x its gradient to `gp` and to `ge`
    /// [n][ENC] (nothing when `w` is 0).
    #[allow(clippy::too_many_arguments)]
    pub fn ae_loss<F: Real>(
        &self,
        p: &[F],
        n: usize,
        e: &[F],
        x: &[F],
        count: usize,
        w: f64,
        c: &mut DecCache<F>,
        gp: &mut [F],
        ge: &mut [F],
    ) -> f64 {
        // images are independent here: a chunk at a time, forward and backward, so the
        // decoder's activations stay in cache
        let mut sum = 0.0;
        for i0 in (0..n).step_by(IMG_CHUNK) {
            let m = IMG_CHUNK.min(n - i0);
            let ge = if w != 0.0 {
                &mut ge[i0 * ENC..(i0 + m) * ENC]
            } else {
                &mut []
            };
            let (e, x) = (&e[i0 * ENC..(i0 + m) * ENC], &x[i0 * IMG..(i0 + m) * IMG]);
            sum += self.ae_loss_chunk(p, m, e, x, count, w, c, gp, ge);
        }
        sum
    }

    #[allow(clippy::too_many_arguments)]
    fn ae_loss_chunk<F: Real>(
        &self,
        p: &[F],
        n: usize,
        e: &[F],
        x: &[F],
        count: usize,
        w: f64,
        c: &mut DecCache<F>,
        gp: &mut [F],
        ge: &mut [F],
    ) -> f64 {
        self.decode(p, n, e, c);
        let len = n * IMG;
        ensure(&mut c.gout, len);
        let k = F::c(2.0 * w / count as f64);
        // eight partial sums: the loop vectorises
        let mut acc = [0f64; 8];
        for ((o, xv), g) in c.out[..len]
            .chunks(8)
            .zip(x[..len].chunks(8))
            .zip(c.gout[..len].chunks_mut(8))
        {
            for j in 0..o.len() {
                let r = o[j] - xv[j];
                acc[j] += (r * r).to64();
                g[j] = k * r;
            }
        }
        let sum: f64 = acc.iter().sum();
        if w != 0.0 {
            let [l0, l1, l2] = &self.deconv;
            let part = |k: usize| Part::Deconv(k, Dir::Bwd);
            let mut dc = std::mem::take(&mut c.cols);
            let t0 = prof::start();
            ensure(&mut c.g[1], n * l2.in_len());
            l2.backward(p, n, &c.d[1], &c.gout, gp, Some(&mut c.g[1][..]), &mut dc);
            let m = n * l2.in_len();
            Activation::Relu.backward(&c.d[1][..m], &mut c.g[1][..m]);
            prof::stop(part(2), 2 * l2.flop(n), t0);
            let t0 = prof::start();
            ensure(&mut c.g[0], n * l1.in_len());
            {
                let (g0, g1) = c.g.split_at_mut(1);
                l1.backward(p, n, &c.d[0], &g1[0], gp, Some(&mut g0[0][..]), &mut dc);
            }
            let m = n * l1.in_len();
            Activation::Relu.backward(&c.d[0][..m], &mut c.g[0][..m]);
            prof::stop(part(1), 2 * l1.flop(n), t0);
            let t0 = prof::start();
            ensure(&mut c.g[2], n * FLAT);
            {
                let (lo, hi) = c.g.split_at_mut(2);
                l0.backward(p, n, &c.h, &lo[0], gp, Some(&mut hi[0][..]), &mut dc);
            }
            Activation::Relu.backward(&c.h[..n * FLAT], &mut c.g[2][..n * FLAT]);
            prof::stop(part(0), 2 * l0.flop(n), t0);
            let t0 = prof::start();
            self.dec_fc
                .backward(p, n, e, ENC, &c.g[2], FLAT, gp, Some((ge, ENC)), true);
            prof::stop(Part::DecFc(Dir::Bwd), 2 * mm(n, ENC, FLAT), t0);
            c.cols = dc;
        }
        sum / count as f64
    }
}

impl<F: Real> StateCache<F> {
    /// Room for `rows` rows.
    pub fn reserve(&mut self, rows: usize) {
        self.reserve_hidden(rows);
        ensure(&mut self.s, rows * ENC);
    }

    /// Room for `rows` rows of the fused head (`encode_states_cos`): no encodings.
    pub fn reserve_fused(&mut self, rows: usize) {
        self.reserve_hidden(rows);
        ensure(&mut self.gh, rows * H);
        ensure(&mut self.ns, rows);
    }

    fn reserve_hidden(&mut self, rows: usize) {
        self.rows = rows;
        ensure(&mut self.f, rows * FEAT);
        for (k, w) in [16usize, 32, 64].iter().enumerate() {
            ensure(&mut self.h[k], rows * w);
        }
    }
}

/// Cosine log-likelihoods: logr[i] = -ln(1e-8 + 1 - cos(o, s_i)) for the rows of `s`
/// ([rows][ENC]); `cos` keeps the cosines for the backward.
pub fn cosine_loglik<F: Real>(o: &[F], s: &[F], logr: &mut [F], cos: &mut [F]) {
    let no = (dot(o, o) + F::c(NORM_EPS)).sqrt();
    for (i, (lr, c)) in logr.iter_mut().zip(cos.iter_mut()).enumerate() {
        let si = &s[i * ENC..(i + 1) * ENC];
        let ns = (dot(si, si) + F::c(NORM_EPS)).sqrt();
        *c = dot(o, si) / (no * ns);
        *lr = -(F::c(LIK_EPS) + F::one() - *c).ln();
    }
}

/// Backward of `cosine_loglik`: adds dL/do to `go` and writes dL/ds_i into `gs` rows, from
/// `glogr` = dL/dlogr.
pub fn cosine_loglik_bwd<F: Real>(
    o: &[F],
    s: &[F],
    cos: &[F],
    glogr: &[F],
    go: &mut [F],
    gs: &mut [F],
) {
    let no = (dot(o, o) + F::c(NORM_EPS)).sqrt();
    for (i, (&c, &g)) in cos.iter().zip(glogr).enumerate() {
        let si = &s[i * ENC..(i + 1) * ENC];
        let gsi = &mut gs[i * ENC..(i + 1) * ENC];
        if g == F::zero() {
            gsi.iter_mut().for_each(|v| *v = F::zero());
            continue;
        }
        let ns = (dot(si, si) + F::c(NORM_EPS)).sqrt();
        // dlogr/dcos = 1 / (eps + 1 - cos)
        let gc = g / (F::c(LIK_EPS) + F::one() - c);
        let a = gc / (no * ns);
        let bs = gc * c / (ns * ns);
        let bo = gc * c / (no * no);
        for k in 0..ENC {
            gsi[k] = a * o[k] - bs * si[k];
            go[k] += a * si[k] - bo * o[k];
        }
    }
}

/// A row of the state encoder's last hidden layer as a fixed-length array.
#[inline]
fn row64<F>(v: &[F]) -> &[F; H] {
    v.try_into().unwrap()
}

/// Runs `f` compiled for AVX2 where the CPU has it: the fused head's per-row loops are plain
/// Rust that LLVM vectorises 8 lanes wide there (4 with the baseline SSE2). The same
/// operations in the same order either way, so the same results.
#[inline(always)]
fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    if crate::nn::act::has_avx2() {
        #[target_feature(enable = "avx2,fma")]
        fn run<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        // SAFETY: the CPU has AVX2 and FMA (checked above)
        return unsafe { run(f) };
    }
    f()
}

/// sum_k a_k (b_k + c_k), in four partial sums as `dot`.
#[inline]
fn dot_sum<F: Real>(a: &[F], b: &[F], c: &[F]) -> F {
    let mut acc = [F::zero(); 4];
    let n = a.len() / 4 * 4;
    for k in (0..n).step_by(4) {
        for j in 0..4 {
            acc[j] += a[k + j] * (b[k + j] + c[k + j]);
        }
    }
    let mut s = (acc[0] + acc[1]) + (acc[2] + acc[3]);
    for k in n..a.len() {
        s += a[k] * (b[k] + c[k]);
    }
    s
}

#[inline]
fn dot<F: Real>(a: &[F], b: &[F]) -> F {
    // four partial sums: lets the loop vectorise without reassociation
    let mut acc = [F::zero(); 4];
    let n = a.len() / 4 * 4;
    for k in (0..n).step_by(4) {
        for j in 0..4 {
            acc[j] += a[k + j] * b[k + j];
        }
    }
    let mut s = (acc[0] + acc[1]) + (acc[2] + acc[3]);
    for k in n..a.len() {
        s += a[k] * b[k];
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(net: &MazeNet) -> Vec<f64> {
        // biases non-zero too, so every path is exercised
        let mut p: Vec<f64> = net.init_params(3).iter().map(|&v| v as f64).collect();
        for (i, v) in p.iter_mut().enumerate() {
            *v += 0.02 * ((i as f64) * 0.77).sin();
        }
        p
    }

    /// Parameter indices to check: a few from every entry of the layout.
    fn sample_idx(net: &MazeNet, prefix: &str) -> Vec<usize> {
        let mut v = vec![];
        for e in net
            .layout
            .entries
            .iter()
            .filter(|e| e.name.starts_with(prefix))
        {
            let n = e.len();
            for j in 0..5 {
                v.push(e.offset + (j * 7919 + 13) % n);
            }
        }
        v
    }

    fn fd_check(p: &[f64], idx: &[usize], grad: &[f64], loss: &dyn Fn(&[f64]) -> f64, what: &str) {
        let h = 1e-6;
        for &k in idx {
            let (mut a, mut b) = (p.to_vec(), p.to_vec());
            a[k] += h;
            b[k] -= h;
            let fd = (loss(&a) - loss(&b)) / (2.0 * h);
            let tol = 1e-6 * (1.0 + fd.abs().max(grad[k].abs())) + 1e-7;
            assert!(
                (fd - grad[k]).abs() < tol,
                "{what} {k}: fd {fd} vs {}",
                grad[k]
            );
        }
    }

    fn images(n: usize) -> Vec<f64> {
        (0..n * IMG)
            .map(|i| ((i as f64) * 0.013).sin() * 1.3)
            .collect()
    }

    #[test]
    fn observation_encoder_gradient_with_dropout() {
        let net = MazeNet::new();
        let p = params(&net);
        let n = 2;
        let x = images(n);
        let g: Vec<f64> = (0..n * ENC).map(|i| (i as f64 * 0.31).cos()).collect();
        let mask: Vec<bool> = (0..n * FLAT).map(|i| i % 5 != 0).collect();
        let mk = || ObsCache {
            n,
            x: x.clone(),
            mask: mask.clone(),
            rate: 0.2,
            ..Default::default()
        };
        let loss = |p: &[f64]| {
            let mut c = mk();
            net.encode_obs(p, &mut c);
            c.e.iter().zip(&g).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut c = mk();
        net.encode_obs(&p, &mut c);
        let mut gp = vec![0.0; p.len()];
        let mut ge = g.clone();
        net.encode_obs_bwd(&p, &mut c, &mut ge, &mut gp);
        fd_check(&p, &sample_idx(&net, "enc."), &gp, &loss, "e_o");
    }

    #[test]
    fn state_encoder_and_cosine_likelihood_gradient() {
        let net = MazeNet::new();
        let p = params(&net);
        let rows = 7;
        let f: Vec<f64> = (0..rows * FEAT).map(|i| (i as f64 * 0.53).sin()).collect();
        let o0: Vec<f64> = (0..ENC).map(|i| (i as f64 * 0.21).cos().abs()).collect();
        let g: Vec<f64> = (0..rows).map(|i| 1.0 + i as f64 * 0.1).collect();
        let run = |p: &[f64], o: &[f64]| {
            let mut c = StateCache::default();
            c.reserve(rows);
            c.f[..rows * FEAT].copy_from_slice(&f);
            net.encode_states(p, &mut c, 0, 3);
            net.encode_states(p, &mut c, 3, rows - 3);
            let mut logr = vec![0.0; rows];
            let mut cos = vec![0.0; rows];
            cosine_loglik(o, &c.s, &mut logr, &mut cos);
            (c, logr, cos)
        };
        let loss = |p: &[f64], o: &[f64]| {
            let (_, logr, _) = run(p, o);
            logr.iter().zip(&g).map(|(a, b)| a * b).sum::<f64>()
        };
        let (mut c, _, cos) = run(&p, &o0);
        let mut go = vec![0.0; ENC];
        let mut gs = vec![0.0; rows * ENC];
        cosine_loglik_bwd(&o0, &c.s, &cos, &g, &mut go, &mut gs);
        let mut gp = vec![0.0; p.len()];
        net.encode_states_bwd(&p, &mut c, &gs, &mut gp);
        fd_check(&p, &sample_idx(&net, "se."), &gp, &|p| loss(p, &o0), "e_s");
        fd_check(
            &o0,
            &(0..ENC).step_by(9).collect::<Vec<_>>(),
            &go,
            &|o| loss(&p, o),
            "cos/o",
        );
    }

    /// The fused head against the unfused state encoder + cosine likelihood (values and
    /// backward, f64), and its gradient against finite differences.
    #[test]
    fn fused_head_matches_the_unfused_path_and_finite_differences() {
        let net = MazeNet::new();
        let p = params(&net);
        let (n, n_obs) = (5, 3);
        let obs = [2usize, 0, 2, 1];
        let rows = n * obs.len();
        let f: Vec<f64> = (0..rows * FEAT).map(|i| (i as f64 * 0.53).sin()).collect();
        let e0: Vec<f64> = (0..n_obs * ENC)
            .map(|i| (i as f64 * 0.21).cos().abs())
            .collect();
        let g: Vec<f64> = (0..rows)
            .map(|i| if i == 7 { 0.0 } else { 1.0 + i as f64 * 0.1 })
            .collect();
        let fused = |p: &[f64], e: &[f64]| {
            let mut c = StateCache::default();
            c.reserve_fused(rows);
            c.f[..rows * FEAT].copy_from_slice(&f);
            let mut hd = CosHead::default();
            net.cos_prepare(p, e, n_obs, &mut hd);
            let (mut logr, mut cos) = (vec![0.0; rows], vec![0.0; rows]);
            // two calls, as the filter makes one per step
            net.encode_states_cos(p, &mut c, &hd, 0, n, &obs[..1], &mut logr, &mut cos);
            let (l1, c1) = (&mut logr[n..], &mut cos[n..]);
            net.encode_states_cos(p, &mut c, &hd, n, n, &obs[1..], l1, c1);
            (c, hd, logr, cos)
        };
        let (mut c, mut hd, logr, cos) = fused(&p, &e0);
        let mut gp = vec![0.0; p.len()];
        let mut go = vec![0.0; n_obs * ENC];
        net.encode_states_cos_bwd(
            &p, &mut c, &mut hd, &e0, n, &obs, &cos, &g, &mut go, &mut gp,
        );

        let mut u = StateCache::default();
        u.reserve(rows);
        u.f[..rows * FEAT].copy_from_slice(&f);
        net.encode_states(&p, &mut u, 0, rows);
        let (mut logr_u, mut cos_u) = (vec![0.0; rows], vec![0.0; rows]);
        let mut gs = vec![0.0; rows * ENC];
        let mut go_u = vec![0.0; n_obs * ENC];
        for (j, &k) in obs.iter().enumerate() {
            let (r, o) = (j * n..(j + 1) * n, &e0[k * ENC..(k + 1) * ENC]);
            let sr = &u.s[r.start * ENC..r.end * ENC];
            cosine_loglik(o, sr, &mut logr_u[r.clone()], &mut cos_u[r.clone()]);
            let go_k = &mut go_u[k * ENC..(k + 1) * ENC];
            let gsr = &mut gs[r.start * ENC..r.end * ENC];
            cosine_loglik_bwd(o, sr, &cos_u[r.clone()], &g[r], go_k, gsr);
        }
        let mut gp_u = vec![0.0; p.len()];
        net.encode_states_bwd(&p, &mut u, &gs, &mut gp_u);
        let close = |a: &[f64], b: &[f64], what: &str| {
            for (i, (x, y)) in a.iter().zip(b).enumerate() {
                assert!(
                    (x - y).abs() < 1e-9 * (1.0 + y.abs()),
                    "{what}[{i}]: {x} vs {y}"
                );
            }
        };
        close(&logr, &logr_u, "logr");
        close(&cos, &cos_u, "cos");
        close(&gp, &gp_u, "dL/dparams");
        close(&go, &go_u, "dL/do");

        let loss = |p: &[f64], e: &[f64]| {
            let (_, _, logr, _) = fused(p, e);
            logr.iter().zip(&g).map(|(a, b)| a * b).sum::<f64>()
        };
        fd_check(
            &p,
            &sample_idx(&net, "se."),
            &gp,
            &|p| loss(p, &e0),
            "fused e_s",
        );
        let idx: Vec<usize> = (0..n_obs * ENC).step_by(11).collect();
        fd_check(&e0, &idx, &go, &|e| loss(&p, e), "fused o");
    }

    #[test]
    fn decoder_ae_loss_gradient() {
        let net = MazeNet::new();
        let p = params(&net);
        let n = 2;
        let x = images(n);
        let e0: Vec<f64> = (0..n * ENC)
            .map(|i| (i as f64 * 0.41).sin().abs())
            .collect();
        let loss = |p: &[f64], e: &[f64]| {
            let mut c = DecCache::default();
            let mut gp = vec![0.0; p.len()];
            let mut ge = vec![0.0; n * ENC];
            net.ae_loss(p, n, e, &x, n * IMG, 0.0, &mut c, &mut gp, &mut ge)
        };
        let mut c = DecCache::default();
        let mut gp = vec![0.0; p.len()];
        let mut ge = vec![0.0; n * ENC];
        let w = 1.5;
        let l = net.ae_loss(&p, n, &e0, &x, n * IMG, w, &mut c, &mut gp, &mut ge);
        assert!(l.is_finite() && l > 0.0);
        let gp1: Vec<f64> = gp.iter().map(|v| v / w).collect();
        let ge1: Vec<f64> = ge.iter().map(|v| v / w).collect();
        fd_check(
            &p,
            &sample_idx(&net, "dec."),
            &gp1,
            &|p| loss(p, &e0),
            "dec",
        );
        fd_check(
            &e0,
            &(0..n * ENC).step_by(17).collect::<Vec<_>>(),
            &ge1,
            &|e| loss(&p, e),
            "dec/e",
        );
    }

    #[test]
    fn parameter_count() {
        let net = MazeNet::new();
        let want = (27 * 16 + 16)
            + (144 * 32 + 32)
            + (288 * 64 + 64)
            + (576 * 128 + 128)
            + (4 * 16 + 16)
            + (16 * 32 + 32)
            + (32 * 64 + 64)
            + (64 * 128 + 128)
            + (128 * 576 + 576)
            + (576 * 32 + 32)
            + (288 * 16 + 16)
            + (144 * 3 + 3);
        assert_eq!(net.n_params(), want);
    }
}
