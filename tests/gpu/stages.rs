//! Per-stage parity of the WGSL kernels with their CPU twins (src/cpu/*.rs) on random inputs
//! at awkward sizes: N = 1, N = 1000 (not a multiple of any workgroup) with B = 1 and B = 64,
//! and N = 2^17 + 3 with B = 1. Device buffers start as garbage (NaN / 0xDEADBEEF).
use crate::common;
use crate::gpu_common;

use gpu_common::{max_rel, max_rel_elem};
use rand::SeedableRng;
use sdpf::cpu;
use sdpf::cpu::propose_weigh::Dims;
use sdpf::filter::{Backend, FilterConfig, Prior, Problem};
use sdpf::gpu::{Field, GpuBackend, GpuOptions};
use sdpf::model::{KnownLinear, Model, Proposal};
use sdpf::rng::Rng;

const SIZES: [(usize, usize); 5] = [(1, 1), (64, 1), (1, 1000), (64, 1000), (1, (1 << 17) + 3)];
/// Relative tolerance reached by every stage (scale-relative max error).
const TOL: f64 = 1e-4;

fn rng(seed: u64) -> rand_chacha::ChaCha8Rng {
    rand_chacha::ChaCha8Rng::seed_from_u64(seed)
}

fn randv(r: &mut impl rand::Rng, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    (0..n).map(|_| r.gen_range(lo..hi)).collect()
}

/// Normalised log-weights per trajectory, with a spread that varies by trajectory so that some
/// resample (ESS < N/2) and some do not.
fn log_weights(r: &mut impl rand::Rng, b: usize, n: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(b * n);
    for bi in 0..b {
        let spread = [0.1f32, 3.0, 0.5, 6.0][bi % 4];
        let raw: Vec<f32> = (0..n).map(|_| r.gen_range(-spread..spread)).collect();
        let z = sdpf::real::logsumexp(&raw);
        v.extend(raw.iter().map(|x| x - z));
    }
    v
}

/// Sorted random ancestors in [0, N).
fn ancestors(r: &mut impl rand::Rng, b: usize, n: usize) -> Vec<u32> {
    let mut v = Vec::with_capacity(b * n);
    for _ in 0..b {
        let mut a: Vec<u32> = (0..n).map(|_| r.gen_range(0..n as u32)).collect();
        a.sort();
        v.extend(a);
    }
    v
}

/// Sorted ancestors dominated by a few heavy particles, as after weight degeneracy: runs of
/// children many threads' blocks long, long childless gaps, none at the start or the end.
fn heavy_ancestors(r: &mut impl rand::Rng, b: usize, n: usize) -> Vec<u32> {
    let mut v = Vec::with_capacity(b * n);
    for _ in 0..b {
        let heavy = [n as u32 / 5, n as u32 / 2, n as u32 / 2 + 1];
        let mut a: Vec<u32> = (0..n)
            .map(|i| match i * 10 / n {
                0..=2 => heavy[0],
                3..=5 => heavy[1],
                6 => heavy[2],
                _ => r.gen_range(n as u32 / 2 + 2..n as u32 - 1),
            })
            .collect();
        a.sort();
        v.extend(a);
    }
    v
}

struct Case<'a> {
    model: &'a Model,
    params: Vec<f64>,
    obs: Vec<f32>,
    b: usize,
    n: usize,
    prior: Prior,
}

impl Case<'_> {
    fn problem(&self, kappa: f64) -> Problem<'_> {
        Problem {
            model: self.model,
            params: &self.params,
            obs: &self.obs,
            b: self.b,
            t: 1,
            cfg: FilterConfig {
                n: self.n,
                kappa,
                alpha: 0.6,
                seed: 77,
                pl_block: 10,
            },
            prior: self.prior.clone(),
        }
    }
}

fn case<'a>(model: &'a Model, b: usize, n: usize, seed: u64) -> Case<'a> {
    let mut r = rng(seed);
    let d = model.d();
    Case {
        model,
        params: common::random_params(model, seed, 0.3),
        obs: randv(&mut r, b * model.m(), -2.0, 2.0),
        b,
        n,
        prior: Prior::Uniform {
            lo: vec![-1.5; d],
            hi: vec![2.0; d],
        },
    }
}

fn report(stage: &str, b: usize, n: usize, err: f64) {
    eprintln!("{stage:>18} B={b:<3} N={n:<7} rel err {err:.2e}");
    assert!(err <= TOL, "{stage} B={b} N={n}: rel err {err:.3e} > {TOL}");
}

fn init_case(gpu: &mut GpuBackend, c: &Case) {
    let (b, n, d) = (c.b, c.n, c.model.d());
    for prior in [c.prior.clone(), Prior::standard_normal(d)] {
        let mut p = c.problem(0.5);
        p.prior = prior.clone();
        gpu.setup(&p).unwrap();
        gpu.init_particles().unwrap();
        let xg = gpu.read_f32(Field::X(0)).unwrap();
        let lg = gpu.read_f32(Field::Lw(0)).unwrap();
        let mut xc = vec![0f32; b * n * d];
        let mut lc = vec![0f32; b * n];
        cpu::init_particles::run(&prior, &Rng::new(77), n, d, &mut xc, &mut lc);
        report(
            "init_particles",
            b,
            n,
            max_rel(&xg, &xc, 1.0).max(max_rel(&lg, &lc, 1.0)),
        );
    }
}

/// `shift` is added to the normalised log-weights: -100 puts every W below f32's normal range
/// (flushed to 0 on the GPU), so the GPU's plain sum of W_a / q_a is 0 and its max-shifted
/// fallback must give log W~.
fn resample_case(gpu: &mut GpuBackend, c: &Case, seed: u64, shift: f32) {
    let (b, n) = (c.b, c.n);
    let mut r = rng(seed);
    // kappa = 1 resamples every trajectory, 0.5 only the degenerate ones
    let kappa = if b == 1 || shift != 0.0 { 1.0 } else { 0.5 };
    let p = c.problem(kappa);
    gpu.setup(&p).unwrap();
    let mut lw = log_weights(&mut r, b, n);
    lw.iter_mut().for_each(|l| *l += shift);
    gpu.write_f32(Field::Lw(0), &lw).unwrap();
    gpu.resample(1).unwrap();
    let ag = gpu.read_u32(Field::Anc(1)).unwrap();
    let tg = gpu.read_f32(Field::Lwt(1)).unwrap();
    let fg = gpu.read_u32(Field::Flags).unwrap();
    let mut ac = vec![0u32; b * n];
    let mut tc = vec![0f32; b * n];
    let mut fc = vec![0u32; b];
    cpu::resample::run(
        &Rng::new(77),
        1,
        n,
        kappa,
        0.6,
        &lw,
        &mut ac,
        &mut tc,
        &mut fc,
    );
    assert_eq!(fg, fc, "resampling decisions");
    let diff: Vec<usize> = (0..b * n).filter(|&i| ag[i] != ac[i]).collect();
    // a differing ancestor must be a floating-point tie: every CDF boundary between the two
    // choices lies within rounding of the position (exact CDF in f64; the CPU's sequential f32
    // CDF drifts by ~1e-5 at N = 2^17, so at that size tens of thousands of ancestors differ:
    // the mixture weights and their running sums are computed once per trajectory, not per
    // differing ancestor)
    // the soft-resampling mixture weights of trajectory bi (alpha 0.6), in f64
    let mixture = |bi: usize| -> Vec<f64> {
        lw[bi * n..(bi + 1) * n]
            .iter()
            .map(|&l| 0.6 * (l as f64).exp() + 0.4 / n as f64)
            .collect()
    };
    let mut per_traj: Vec<Option<(Vec<f64>, Vec<f64>)>> = vec![None; b];
    for &i in &diff {
        let (bi, k) = (i / n, i % n);
        let (q, prefix) = per_traj[bi].get_or_insert_with(|| {
            let q = mixture(bi);
            // prefix[j] = q[0] + ... + q[j - 1], summed in order (the same as q[..j].sum())
            let mut prefix = vec![0.0f64; n + 1];
            for j in 0..n {
                prefix[j + 1] = prefix[j] + q[j];
            }
            (q, prefix)
        });
        let tot = prefix[n];
        let u0 = Rng::new(77).uniform(sdpf::rng::STREAM_RESAMPLE, 1, bi as u32, 0) as f64;
        let pos = (k as f64 + u0) / n as f64;
        let (lo, hi) = (ag[i].min(ac[i]) as usize, ag[i].max(ac[i]) as usize);
        let mut c: f64 = prefix[lo] / tot;
        for qj in &q[lo..hi] {
            c += qj / tot;
            assert!(
                (c - pos).abs() < 3e-5,
                "ancestor {i}: gpu {} cpu {} is no tie",
                ag[i],
                ac[i]
            );
        }
    }
    // the CPU's sequential f32 CDF drifts (by ~1e-5 at N = 2^17, moving many ancestors by a few
    // places); the GPU's hierarchical CDF must agree with the exact (f64) ancestors except at
    // ties
    let mut exact = vec![0u32; b * n];
    for bi in 0..b {
        if fc[bi] == 0 {
            (0..n).for_each(|i| exact[bi * n + i] = i as u32);
            continue;
        }
        let q = mixture(bi);
        let tot: f64 = q.iter().sum();
        let u0 = Rng::new(77).uniform(sdpf::rng::STREAM_RESAMPLE, 1, bi as u32, 0) as f64;
        let (mut j, mut c) = (0usize, q[0] / tot);
        for i in 0..n {
            let pos = (i as f64 + u0) / n as f64;
            while j + 1 < n && c <= pos {
                j += 1;
                c += q[j] / tot;
            }
            exact[bi * n + i] = j as u32;
        }
    }
    let off_exact = (0..b * n).filter(|&i| ag[i] != exact[i]).count();
    eprintln!(
        "{:>18} B={b:<3} N={n:<7} GPU ancestors differing from exact f64: {off_exact}",
        "resample"
    );
    // f32 resolves a CDF value near 1/2 to ~6e-8, so a fraction ~2 N x 6e-8 of the positions
    // sit within rounding of a boundary (about 1.6% at N = 2^17)
    // (not with the shift: flat q, every CDF boundary a rounding away from its position)
    let allowed = (b * n) as f64 * (2.0 * n as f64 * 1.2e-7).max(1e-3);
    assert!(
        shift != 0.0 || off_exact as f64 <= allowed,
        "{off_exact} GPU ancestors differ from the exact ones (allowed {allowed:.0})"
    );
    // log W~ where the ancestors agree
    let keep: Vec<usize> = (0..b * n).filter(|&i| ag[i] == ac[i]).collect();
    let g: Vec<f32> = keep.iter().map(|&i| tg[i]).collect();
    let cc: Vec<f32> = keep.iter().map(|&i| tc[i]).collect();
    eprintln!(
        "{:>18} B={b:<3} N={n:<7} ancestors differing (ties) {}/{}; resampled {}/{b}; log W shifted by {shift}",
        "resample",
        diff.len(),
        b * n,
        fc.iter().sum::<u32>()
    );
    if shift == 0.0 {
        report("resample log W~", b, n, max_rel(&g, &cc, 1.0));
    }
    // and everywhere, against the CPU's log W~ on the GPU's own ancestors (tied ancestors move
    // the normaliser, so the comparison above only holds where the ties are few)
    let mut tr = vec![0f32; b * n];
    cpu::resample::apply(n, 0.6, &lw, &fg, &ag, &mut tr);
    report("resample replayed", b, n, max_rel(&tg, &tr, 1.0));
}

fn propose_case(gpu: &mut GpuBackend, c: &Case, seed: u64) {
    let (b, n, d) = (c.b, c.n, c.model.d());
    let mut r = rng(seed);
    let p = c.problem(0.5);
    gpu.setup(&p).unwrap();
    let x0 = randv(&mut r, b * n * d, -1.0, 1.0);
    let anc = ancestors(&mut r, b, n);
    // propose_weigh writes u = log W~ + log r (normalise makes log W of it in place)
    let lwt = log_weights(&mut r, b, n);
    gpu.write_f32(Field::X(0), &x0).unwrap();
    gpu.write_u32(Field::Anc(1), &anc).unwrap();
    gpu.write_f32(Field::Lwt(1), &lwt).unwrap();
    gpu.propose_weigh(1).unwrap();
    let xg = gpu.read_f32(Field::X(1)).unwrap();
    let ug = gpu.read_f32(Field::Lw(1)).unwrap();
    let (xc, lc) = cpu_propose(c, &x0, &anc);
    let name = format!("propose_weigh {}", c.model.name());
    let uc: Vec<f32> = lwt.iter().zip(&lc).map(|(w, l)| w + l).collect();
    report(
        &name,
        b,
        n,
        max_rel(&xg, &xc, 1.0).max(max_rel_elem(&ug, &uc, 1.0)),
    );

    // backward at the same inputs
    let mut dx = randv(&mut r, b * n * d, -1.0, 1.0);
    let mut du = randv(&mut r, b * n, -1.0, 1.0);
    // some particles without weight or without adjoint: both backends skip them
    let mut lw1 = log_weights(&mut r, b, n);
    for i in (0..b * n).step_by(7) {
        lw1[i] = f32::NEG_INFINITY;
    }
    for i in (3..b * n).step_by(11) {
        du[i] = 0.0;
        dx[i * d..(i + 1) * d].iter_mut().for_each(|v| *v = 0.0);
    }
    // the GPU applies normalise's per-particle backward inside propose_weigh_bwd: feed `du`
    // as dL/dlog W with no estimate or likelihood adjoint, and give the CPU normalise's du
    gpu.begin_backward(&vec![0.0; b * d], &vec![0.0; b])
        .unwrap();
    gpu.write_f32(Field::Xhat, &vec![0.0; b * d]).unwrap();
    gpu.write_f32(Field::Dx, &dx).unwrap();
    gpu.write_f32(Field::Dlw, &du).unwrap();
    gpu.write_f32(Field::Lw(1), &lw1).unwrap();
    gpu.normalise_bwd(1).unwrap();
    gpu.propose_weigh_bwd(1).unwrap();
    let gg = gpu.read_f32(Field::Gpar).unwrap();
    let dug = gpu.read_f32(Field::Du).unwrap();
    let grad_g = gpu.read_grads().unwrap();
    let dlw_in = du.clone();
    cpu::normalise::bwd(
        n,
        d,
        &lw1,
        &xc,
        &vec![0.0; b * d],
        &vec![0.0; b],
        &mut dx,
        &dlw_in,
        &mut du,
    );
    let (gc, grad_c) = cpu_propose_bwd(c, &x0, &anc, &xc, &lw1, &dx, &du);
    let gerr = if grad_c.is_empty() {
        0.0
    } else {
        gpu_common::rel_norm(&grad_g, &grad_c)
    };
    let perr = max_rel(&gg, &gc, 1.0).max(max_rel(&dug, &du, 1.0));
    if perr.max(gerr) > TOL {
        eprintln!("dL/dparent err {perr:.2e}, parameter gradient err {gerr:.2e}");
        let bad: Vec<usize> = (0..b * n)
            .filter(|&i| (0..d).any(|k| (gg[i * d + k] - gc[i * d + k]).abs() > 1e-3))
            .collect();
        eprintln!(
            "{} bad particles, first {:?}",
            bad.len(),
            &bad[..bad.len().min(10)]
        );
    }
    report(&format!("{name} bwd"), b, n, perr.max(gerr));
}

/// The f32 parameters and step-1 dimensions the CPU propose stages take for a case.
fn cpu_inputs(c: &Case) -> (Vec<f32>, Dims) {
    let dims = Dims {
        n: c.n,
        d: c.model.d(),
        m: c.model.m(),
        t_len: 1,
    };
    (c.params.iter().map(|&v| v as f32).collect(), dims)
}

/// The CPU's propose_weigh of step 1 (the GPU cases' seed and layout): x_1 and log r.
fn cpu_propose(c: &Case, x0: &[f32], anc: &[u32]) -> (Vec<f32>, Vec<f32>) {
    let (b, n, d) = (c.b, c.n, c.model.d());
    let (pf, dims) = cpu_inputs(c);
    let mut x = vec![0f32; b * n * d];
    let mut logr = vec![0f32; b * n];
    cpu::propose_weigh::run(
        c.model,
        &pf,
        &Rng::new(77),
        1,
        dims,
        &c.obs,
        x0,
        anc,
        &mut x,
        &mut logr,
    );
    (x, logr)
}

/// The CPU's propose_weigh backward of step 1 (the GPU cases' seed and layout): dL/dparent per
/// particle and the parameter gradient.
fn cpu_propose_bwd(
    c: &Case,
    x0: &[f32],
    anc: &[u32],
    x: &[f32],
    lw: &[f32],
    dx: &[f32],
    du: &[f32],
) -> (Vec<f32>, Vec<f64>) {
    let (n, d) = (c.n, c.model.d());
    let (pf, dims) = cpu_inputs(c);
    let mut gc = vec![0f32; c.b * n * d];
    let grad = cpu::propose_weigh::bwd(
        c.model,
        &pf,
        &Rng::new(77),
        1,
        dims,
        &c.obs,
        x0,
        anc,
        x,
        lw,
        dx,
        du,
        &mut gc,
    );
    (gc, grad.iter().map(|&v| v as f64).collect())
}

fn normalise_case(gpu: &mut GpuBackend, c: &Case, seed: u64) {
    let (b, n, d) = (c.b, c.n, c.model.d());
    let mut r = rng(seed);
    let p = c.problem(0.5);
    gpu.setup(&p).unwrap();
    // normalise's sums start in propose_weigh (one partial per propose thread): compare the
    // pair against the CPU's propose_weigh then normalise. Some particles carry no weight.
    let mut lwt = log_weights(&mut r, b, n);
    for i in (2..b * n).step_by(5) {
        lwt[i] = f32::NEG_INFINITY;
    }
    let xp = randv(&mut r, b * n * d, -3.0, 3.0);
    let anc = ancestors(&mut r, b, n);
    gpu.write_f32(Field::X(0), &xp).unwrap();
    gpu.write_u32(Field::Anc(1), &anc).unwrap();
    gpu.write_f32(Field::Lwt(1), &lwt).unwrap();
    gpu.propose_weigh(1).unwrap();
    gpu.normalise(1).unwrap();
    let lwg = gpu.read_f32(Field::Lw(1)).unwrap();
    let zg = gpu.read_f32(Field::Logz).unwrap();
    let xhg = gpu.read_f32(Field::Xhat).unwrap();
    let (x, logr) = cpu_propose(c, &xp, &anc);
    let mut lwc = vec![0f32; b * n];
    let mut zc = vec![0f32; b];
    let mut xhc = vec![0f32; b * d];
    cpu::normalise::run(n, d, &lwt, &logr, &x, &mut lwc, &mut zc, &mut xhc);
    let e = max_rel(&lwg, &lwc, 1.0)
        .max(max_rel_elem(&zg, &zc, 1.0))
        .max(max_rel(&xhg, &xhc, 1.0));
    report("propose_weigh + normalise", b, n, e);

    // backward, from the CPU's forward values on both
    gpu.write_f32(Field::X(1), &x).unwrap();
    gpu.write_f32(Field::Lw(1), &lwc).unwrap();
    let dxhat = randv(&mut r, b * d, -1.0, 1.0);
    let dlogz = randv(&mut r, b, -1.0, 1.0);
    let dx0 = randv(&mut r, b * n * d, -1.0, 1.0);
    let dlw = randv(&mut r, b * n, -1.0, 1.0);
    let f64v = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
    gpu.begin_backward(&f64v(&dxhat), &f64v(&dlogz)).unwrap();
    gpu.write_f32(Field::Dx, &dx0).unwrap();
    gpu.write_f32(Field::Dlw, &dlw).unwrap();
    // the per-particle part runs inside propose_weigh_bwd (normalise_bwd.wgsl): compare
    // dL/du and what propose_weigh_bwd makes of dL/dx_t (the parents' adjoints). x_t is the
    // draw from the forward's parents, as in a filter: the NF-DPF's GPU backward reads the
    // stored x_t for its density terms, the CPU's recomputes it from the parents and noise.
    let x0 = xp;
    gpu.normalise_bwd(1).unwrap();
    gpu.propose_weigh_bwd(1).unwrap();
    let dug = gpu.read_f32(Field::Du).unwrap();
    let gg = gpu.read_f32(Field::Gpar).unwrap();
    let mut dxc = dx0.clone();
    let mut duc = vec![0f32; b * n];
    cpu::normalise::bwd(n, d, &lwc, &x, &dxhat, &dlogz, &mut dxc, &dlw, &mut duc);
    let (gc, _) = cpu_propose_bwd(c, &x0, &anc, &x, &lwc, &dxc, &duc);
    report(
        "normalise_bwd",
        b,
        n,
        max_rel(&dug, &duc, 1.0).max(max_rel(&gg, &gc, 1.0)),
    );

    // all weights -inf in trajectory 0: log Zhat = -inf, NaN weights and estimate on both
    for v in &mut lwt[..n] {
        *v = f32::NEG_INFINITY;
    }
    gpu.write_f32(Field::Lwt(1), &lwt).unwrap();
    gpu.propose_weigh(1).unwrap();
    gpu.normalise(1).unwrap();
    let zg0 = gpu.read_f32(Field::Logz).unwrap()[0];
    let lwg0 = gpu.read_f32(Field::Lw(1)).unwrap();
    let xhg0 = gpu.read_f32(Field::Xhat).unwrap();
    let (mut lwc0, mut zc0, mut xhc0) = (vec![0f32; b * n], vec![0f32; b], vec![0f32; b * d]);
    cpu::normalise::run(n, d, &lwt, &logr, &x, &mut lwc0, &mut zc0, &mut xhc0);
    assert_eq!(
        zg0,
        f32::NEG_INFINITY,
        "log Zhat of a trajectory without weight"
    );
    assert_eq!(zc0[0], f32::NEG_INFINITY);
    assert!(lwg0[..n].iter().chain(&xhg0[..d]).all(|v| v.is_nan()));
    assert!(lwc0[..n].iter().chain(&xhc0[..d]).all(|v| v.is_nan()));
}

fn resample_bwd_case(gpu: &mut GpuBackend, c: &Case, seed: u64) {
    let (b, n) = (c.b, c.n);
    let mut r = rng(seed);
    let p = c.problem(0.5);
    gpu.setup(&p).unwrap();
    for heavy in [false, true] {
        let lw = log_weights(&mut r, b, n);
        let anc = if heavy {
            heavy_ancestors(&mut r, b, n)
        } else {
            ancestors(&mut r, b, n)
        };
        let lwt = log_weights(&mut r, b, n);
        resample_bwd_one(gpu, c, &mut r, &lw, &anc, &lwt, heavy);
    }
}

#[allow(clippy::too_many_arguments)]
fn resample_bwd_one(
    gpu: &mut GpuBackend,
    c: &Case,
    r: &mut impl rand::Rng,
    lw: &[f32],
    anc: &[u32],
    lwt: &[f32],
    heavy: bool,
) {
    let (b, n, d) = (c.b, c.n, c.model.d());
    let flags: Vec<u32> = (0..b).map(|i| (i % 3 != 1) as u32).collect();
    let du = randv(r, b * n, -1.0, 1.0);
    let gpar = randv(r, b * n * d, -1.0, 1.0);
    gpu.begin_backward(&vec![0.0; b * d], &vec![0.0; b])
        .unwrap();
    gpu.write_f32(Field::Lw(0), lw).unwrap();
    gpu.write_u32(Field::Anc(1), anc).unwrap();
    gpu.write_f32(Field::Lwt(1), lwt).unwrap();
    gpu.write_u32(Field::Flags, &flags).unwrap();
    gpu.write_f32(Field::Du, &du).unwrap();
    gpu.write_f32(Field::Gpar, &gpar).unwrap();
    gpu.resample_bwd(1).unwrap();
    // the outputs are now the current adjoints
    let dxg = gpu.read_f32(Field::Dx).unwrap();
    let dlg = gpu.read_f32(Field::Dlw).unwrap();
    let mut dxc = vec![0f32; b * n * d];
    let mut dlc = vec![0f32; b * n];
    cpu::resample::bwd(
        n, d, 0.6, lw, anc, lwt, &flags, &du, &gpar, &mut dxc, &mut dlc,
    );
    report(
        if heavy {
            "resample_bwd heavy"
        } else {
            "resample_bwd"
        },
        b,
        n,
        max_rel(&dxg, &dxc, 1.0).max(max_rel(&dlg, &dlc, 1.0)),
    );
}

/// The adapter's own shapes, and (`wide`) a hardware GPU's workgroup size for the per-trajectory
/// stages (lavapipe's default is 8), particles per propose thread and resample_bwd blocks.
fn known_options(wide: bool, separate_backward: bool) -> GpuOptions {
    GpuOptions {
        fill_garbage: true,
        trajectory_workgroup: wide.then_some(256),
        hardware_shapes: wide,
        separate_backward,
        ..Default::default()
    }
}

#[test]
fn gpu_stage_parity_known_model() {
    // each backward stage on its own (the known model fuses them by default: the next test)
    let Some(gpu) = gpu_common::backend_with(known_options(false, true)) else {
        return;
    };
    known_model_cases(gpu);
}

/// As above at a hardware GPU's shapes (a test of its own, so the two run on both test threads).
#[test]
fn gpu_stage_parity_known_model_hardware_shapes() {
    let Some(wide) = gpu_common::backend_with(known_options(true, true)) else {
        return;
    };
    known_model_cases(wide);
}

/// propose_weigh_bwd + resample_bwd as the one kernel a model without parameters runs
/// (propose_resample_bwd.wgsl) against the CPU's normalise, propose_weigh and resample
/// backward in a row, at odd D (scalar accesses) and even D (vec2).
#[test]
fn gpu_fused_backward_known_model() {
    for wide in [false, true] {
        let Some(mut gpu) = gpu_common::backend_with(known_options(wide, false)) else {
            return;
        };
        for d in [3, 4] {
            for prop in [Proposal::Bootstrap, Proposal::Optimal] {
                let model = Model::Known(KnownLinear::paper(d, prop));
                for (k, &(b, n)) in SIZES.iter().enumerate() {
                    let c = case(&model, b, n, 60 + k as u64);
                    fused_bwd_case(&mut gpu, &c, 70 + k as u64);
                }
            }
        }
    }
}

fn fused_bwd_case(gpu: &mut GpuBackend, c: &Case, seed: u64) {
    let (b, n, d) = (c.b, c.n, c.model.d());
    let mut r = rng(seed);
    gpu.setup(&c.problem(0.5)).unwrap();
    for heavy in [false, true] {
        // the step-1 tape as a forward leaves it: normalised log W_1 (some particles without
        // weight) and xhat = sum W x, which the fused kernel's sum of dL/du relies on
        let x0 = randv(&mut r, b * n * d, -1.0, 1.0);
        let x1 = randv(&mut r, b * n * d, -1.0, 1.0);
        let lw0 = log_weights(&mut r, b, n);
        let lwt = log_weights(&mut r, b, n);
        let anc = if heavy {
            heavy_ancestors(&mut r, b, n)
        } else {
            ancestors(&mut r, b, n)
        };
        let mut lw1 = log_weights(&mut r, b, n);
        if n > 1 {
            for i in (0..b * n).step_by(7) {
                lw1[i] = f32::NEG_INFINITY;
            }
        }
        let mut xhat = vec![0f32; b * d];
        for bi in 0..b {
            let z = sdpf::real::logsumexp(&lw1[bi * n..(bi + 1) * n]);
            for v in &mut lw1[bi * n..(bi + 1) * n] {
                *v -= z;
            }
            for k in 0..d {
                xhat[bi * d + k] = (bi * n..(bi + 1) * n)
                    .map(|i| (lw1[i] as f64).exp() * x1[i * d + k] as f64)
                    .sum::<f64>() as f32;
            }
        }
        let flags: Vec<u32> = (0..b).map(|i| (i % 3 != 1) as u32).collect();
        let dxhat = randv(&mut r, b * d, -1.0, 1.0);
        let dlogz = randv(&mut r, b, -1.0, 1.0);
        let mut dx = randv(&mut r, b * n * d, -1.0, 1.0);
        let mut dlw = randv(&mut r, b * n, -1.0, 1.0);
        for i in (3..b * n).step_by(11) {
            dlw[i] = 0.0;
            dx[i * d..(i + 1) * d].iter_mut().for_each(|v| *v = 0.0);
        }
        let f64v = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
        gpu.begin_backward(&f64v(&dxhat), &f64v(&dlogz)).unwrap();
        gpu.write_f32(Field::X(0), &x0).unwrap();
        gpu.write_f32(Field::X(1), &x1).unwrap();
        gpu.write_f32(Field::Lw(0), &lw0).unwrap();
        gpu.write_f32(Field::Lw(1), &lw1).unwrap();
        gpu.write_f32(Field::Lwt(1), &lwt).unwrap();
        gpu.write_u32(Field::Anc(1), &anc).unwrap();
        gpu.write_u32(Field::Flags, &flags).unwrap();
        gpu.write_f32(Field::Xhat, &xhat).unwrap();
        gpu.write_f32(Field::Dx, &dx).unwrap();
        gpu.write_f32(Field::Dlw, &dlw).unwrap();
        gpu.normalise_bwd(1).unwrap();
        gpu.propose_weigh_bwd(1).unwrap();
        gpu.resample_bwd(1).unwrap();
        let dxg = gpu.read_f32(Field::Dx).unwrap();
        let dlg = gpu.read_f32(Field::Dlw).unwrap();
        let mut du = vec![0f32; b * n];
        cpu::normalise::bwd(n, d, &lw1, &x1, &dxhat, &dlogz, &mut dx, &dlw, &mut du);
        let (gpar, _) = cpu_propose_bwd(c, &x0, &anc, &x1, &lw1, &dx, &du);
        let mut dxc = vec![0f32; b * n * d];
        let mut dlc = vec![0f32; b * n];
        cpu::resample::bwd(
            n, d, 0.6, &lw0, &anc, &lwt, &flags, &du, &gpar, &mut dxc, &mut dlc,
        );
        let name = format!(
            "fused bwd d={d}{}{}",
            if c.model.name().contains("optimal") {
                " opt"
            } else {
                ""
            },
            if heavy { " heavy" } else { "" }
        );
        report(
            &name,
            b,
            n,
            max_rel(&dxg, &dxc, 1.0).max(max_rel(&dlg, &dlc, 1.0)),
        );
    }
}

fn known_model_cases(mut gpu: GpuBackend) {
    for prop in [Proposal::Bootstrap, Proposal::Optimal] {
        let model = Model::Known(KnownLinear::paper(3, prop));
        for (k, &(b, n)) in SIZES.iter().enumerate() {
            let c = case(&model, b, n, 10 + k as u64);
            if prop == Proposal::Bootstrap {
                init_case(&mut gpu, &c);
                resample_case(&mut gpu, &c, 20 + k as u64, 0.0);
                if k == 3 {
                    resample_case(&mut gpu, &c, 25, -100.0);
                }
                normalise_case(&mut gpu, &c, 30 + k as u64);
                resample_bwd_case(&mut gpu, &c, 40 + k as u64);
            }
            propose_case(&mut gpu, &c, 50 + k as u64);
        }
    }
}

#[test]
fn gpu_stage_parity_nf_models() {
    // the adapter's own chunk lengths (on lavapipe one or two particles: N = 2^17 gives 65538+
    // gradient slices, which the two-level reduce_grads sums)
    let Some(mut gpu) = gpu_common::backend_with(GpuOptions {
        fill_garbage: true,
        ..Default::default()
    }) else {
        return;
    };
    nf_cases(&mut gpu);
    // a hardware GPU's 4 particles per propose thread (1 on lavapipe for these models)
    let mut hw = gpu_common::backend_with(GpuOptions {
        fill_garbage: true,
        hardware_shapes: true,
        max_chunk_len: Some(16),
        ..Default::default()
    })
    .expect("the adapter found above");
    nf_cases(&mut hw);
}

fn nf_cases(gpu: &mut GpuBackend) {
    for boot in [false, true] {
        let model = common::nf_model(3, 2, boot);
        for (k, &(b, n)) in SIZES.iter().enumerate().rev() {
            let c = case(&model, b, n, 60 + k as u64);
            propose_case(gpu, &c, 70 + k as u64);
            if boot {
                normalise_case(gpu, &c, 80 + k as u64);
            }
        }
    }
}

/// llvmpipe ends a kernel's loops after 65535 iterations in all: the per-trajectory workgroup
/// grows with N to stay under it (N = 2^17 + 3 above), and a trajectory that cannot fit is an
/// error naming the limit, not silently unwritten ancestors.
#[test]
fn software_adapter_loop_limit() {
    use sdpf::gpu::{trajectory_loop_bound, SOFTWARE_LOOP_LIMIT};
    // 8 threads at N = 2^17 + 3 is what left ancestors unwritten; 32 fits
    assert!(trajectory_loop_bound(131_075, 8, 0.6) > SOFTWARE_LOOP_LIMIT);
    assert!(trajectory_loop_bound(131_075, 32, 0.6) <= SOFTWARE_LOOP_LIMIT);
    // alpha = 1: a thread's walk may cross every ancestor
    assert!(trajectory_loop_bound(70_000, 256, 1.0) > SOFTWARE_LOOP_LIMIT);
    let Some(mut gpu) = gpu_common::backend() else {
        return;
    };
    if !gpu.adapter_is_software() {
        return;
    }
    let model = Model::Known(KnownLinear::paper(3, Proposal::Bootstrap));
    let mut c = case(&model, 1, 70_000, 5);
    c.prior = Prior::standard_normal(3);
    let mut p = c.problem(0.5);
    p.cfg.alpha = 1.0;
    let e = gpu.setup(&p).unwrap_err().to_string();
    assert!(e.contains("65535") && e.contains("N = 70000"), "{e}");
    p.cfg.alpha = 0.5;
    gpu.setup(&p).unwrap();
}
