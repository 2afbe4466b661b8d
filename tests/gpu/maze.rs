//! The maze model's kernels on the GPU path (sdpf::gpu::maze, shaders/maze_*.wgsl)
//! against its CPU twin, the maze code itself (maze::filter_model::propose_particle, MazeNorm::features,
//! MazeNet::encode_states, model::cosine_loglik and their backwards), stage by stage: the
//! motion (x_t), the state encodings, the cosines and log r, then the backward's state-encoder
//! gradient and dL/do (through `MazeGpu`, the kernels on one step's rows). Sizes N = 1, 100,
//! 2^17 + 3 and B = 1, 33; every output and scratch buffer starts as NaNs. Both paths draw the
//! motion noise from the same Philox addresses. Then whole blocks on the GPU path's tape
//! against the CPU path's.
use crate::common;
use crate::gpu_common;

use gpu_common::{max_rel, max_rel_elem, rel_norm};
use rand::Rng as _;
use sdpf::gpu::maze::{MazeGpu, MazeStep};
use sdpf::gpu::GpuOptions;
use sdpf::maze::filter_model::{pos_norm, propose_particle, SeSlice};
use sdpf::maze::model::{cosine_loglik, cosine_loglik_bwd, MazeNet, MazeNorm, StateCache};
use sdpf::maze::model::{ENC, FEAT, IMG};
use sdpf::real::Real;
use sdpf::rng::Rng;

/// Relative tolerance of the other stages' parity tests (tests/gpu/stages.rs).
const TOL: f64 = 1e-4;
const SEED: u64 = 77;

fn maze_gpu(opts: GpuOptions) -> Option<MazeGpu> {
    gpu_common::per_thread_devices();
    gpu_common::or_skip(MazeGpu::new(&opts))
}

/// The GPU path's backend, shared as the maze's blocks take it (`maze::dpf::Workspace`).
fn shared_gpu(opts: GpuOptions) -> Option<sdpf::backend::SharedBackend> {
    gpu_common::per_thread_devices();
    let b = gpu_common::or_skip(sdpf::gpu::GpuBackend::new(&opts))?;
    let b: Box<dyn sdpf::filter::Backend + Send> = Box::new(b);
    Some(std::sync::Arc::new(std::sync::Mutex::new(b)))
}

fn poisoned() -> GpuOptions {
    GpuOptions {
        fill_garbage: true,
        ..Default::default()
    }
}

/// The maze model's state encoder as the GPU stage takes it.
fn se(net: &MazeNet) -> SeSlice {
    SeSlice::of(net).unwrap()
}

fn norm() -> MazeNorm {
    MazeNorm {
        pix_mean: vec![0.0; IMG],
        chan_std: [1.0; 3],
        pos_mean: [480.0, 310.0],
        pos_scale: 260.0,
        step_len: 30.0,
    }
}

/// He-initialised parameters with non-zero biases, so every path of the encoder is used.
fn params(net: &MazeNet, seed: u64) -> Vec<f64> {
    let mut p: Vec<f64> = net.init_params(seed).iter().map(|&v| v as f64).collect();
    for (i, v) in p.iter_mut().enumerate() {
        *v += 0.05 * ((i as f64) * 0.77).sin();
    }
    p
}

struct Inputs {
    b: usize,
    n: usize,
    t: usize,
    traj0: usize,
    x_prev: Vec<f32>,
    anc: Vec<u32>,
    act: Vec<f32>,
    oenc: Vec<f32>,
}

fn inputs(b: usize, n: usize, t: usize, traj0: usize, seed: u64) -> Inputs {
    let mut r = common::rng(seed);
    let pi = std::f32::consts::PI;
    let mut x_prev = Vec::with_capacity(b * n * 3);
    for _ in 0..b * n {
        x_prev.push(r.gen_range(0.0..1000.0f32));
        x_prev.push(r.gen_range(0.0..700.0f32));
        x_prev.push(r.gen_range(-pi..pi));
    }
    let mut anc = Vec::with_capacity(b * n);
    for _ in 0..b {
        let mut a: Vec<u32> = (0..n).map(|_| r.gen_range(0..n as u32)).collect();
        a.sort();
        anc.extend(a);
    }
    let act = (0..b)
        .flat_map(|_| {
            [
                r.gen_range(0.0..40.0f32),
                r.gen_range(-5.0..5.0f32),
                r.gen_range(-0.4..0.4f32),
            ]
        })
        .collect();
    // encodings after a ReLU: non-negative, about a third of them zero
    let oenc = (0..b * ENC)
        .map(|_| r.gen_range(-0.5..1.0f32).max(0.0))
        .collect();
    Inputs {
        b,
        n,
        t,
        traj0,
        x_prev,
        anc,
        act,
        oenc,
    }
}

impl Inputs {
    fn step(&self) -> MazeStep<'_> {
        MazeStep {
            x_prev: &self.x_prev,
            anc: &self.anc,
            act: &self.act,
            oenc: &self.oenc,
        }
    }
}

/// The CPU twin's x_t (the maze filter's proposal, or x_0 itself at t = 0).
fn cpu_move(c: &Inputs) -> Vec<f32> {
    if c.t == 0 {
        return c.x_prev.clone();
    }
    let rng = Rng::new(SEED).with_traj_offset(c.traj0);
    let mut x = vec![0f32; c.b * c.n * 3];
    for b in 0..c.b {
        let a = [c.act[b * 3], c.act[b * 3 + 1], c.act[b * 3 + 2]];
        for i in 0..c.n {
            let j = b * c.n + c.anc[b * c.n + i] as usize;
            let p = [c.x_prev[j * 3], c.x_prev[j * 3 + 1], c.x_prev[j * 3 + 2]];
            let o = (b * c.n + i) * 3;
            x[o..o + 3].copy_from_slice(&propose_particle(&rng, c.t, b, i, p, a));
        }
    }
    x
}

/// What the CPU twin computes in scalar type F from x_t: the state cache (features,
/// activations, encodings), log r and the cosines.
struct CpuWeigh<F> {
    cache: StateCache<F>,
    logr: Vec<F>,
    cos: Vec<F>,
}

fn cpu_weigh<F: Real>(net: &MazeNet, p: &[F], c: &Inputs, x: &[f32]) -> CpuWeigh<F> {
    let (b, n) = (c.b, c.n);
    let nm = norm();
    let mut cache = StateCache::default();
    cache.reserve(b * n);
    for r in 0..b * n {
        let xr: Vec<F> = x[r * 3..r * 3 + 3].iter().map(|&v| F::f(v)).collect();
        nm.features(&xr, &mut cache.f[r * FEAT..(r + 1) * FEAT]);
    }
    net.encode_states(p, &mut cache, 0, b * n);
    let mut logr = vec![F::zero(); b * n];
    let mut cos = vec![F::zero(); b * n];
    let o: Vec<F> = c.oenc.iter().map(|&v| F::f(v)).collect();
    for bi in 0..b {
        cosine_loglik(
            &o[bi * ENC..(bi + 1) * ENC],
            &cache.s[bi * n * ENC..(bi + 1) * n * ENC],
            &mut logr[bi * n..(bi + 1) * n],
            &mut cos[bi * n..(bi + 1) * n],
        );
    }
    CpuWeigh { cache, logr, cos }
}

/// The CPU twin's backward from dL/dlog r: the parameter gradient and dL/do [B][ENC].
fn cpu_bwd<F: Real>(
    net: &MazeNet,
    p: &[F],
    c: &Inputs,
    w: &mut CpuWeigh<F>,
    glogr: &[f32],
) -> (Vec<f64>, Vec<f64>) {
    let (b, n) = (c.b, c.n);
    let o: Vec<F> = c.oenc.iter().map(|&v| F::f(v)).collect();
    let g: Vec<F> = glogr.iter().map(|&v| F::f(v)).collect();
    let mut go = vec![F::zero(); b * ENC];
    let mut gs = vec![F::zero(); b * n * ENC];
    for bi in 0..b {
        cosine_loglik_bwd(
            &o[bi * ENC..(bi + 1) * ENC],
            &w.cache.s[bi * n * ENC..(bi + 1) * n * ENC],
            &w.cos[bi * n..(bi + 1) * n],
            &g[bi * n..(bi + 1) * n],
            &mut go[bi * ENC..(bi + 1) * ENC],
            &mut gs[bi * n * ENC..(bi + 1) * n * ENC],
        );
    }
    let mut gp = vec![F::zero(); net.n_params()];
    net.encode_states_bwd(p, &mut w.cache, &gs, &mut gp);
    (
        gp.iter().map(|v| v.to64()).collect(),
        go.iter().map(|v| v.to64()).collect(),
    )
}

fn f32s<F: Real>(v: &[F]) -> Vec<f32> {
    v.iter().map(|x| x.to64() as f32).collect()
}

/// Max error of particles [.][3]: positions relative to their scale, headings as wrapped
/// differences (a heading within rounding of -pi may wrap to either end on either path).
fn pose_err(a: &[f32], b: &[f32]) -> f64 {
    let pos = |v: &[f32]| -> Vec<f32> { v.chunks(3).flat_map(|p| [p[0], p[1]]).collect() };
    let mut e = max_rel(&pos(a), &pos(b), 1.0);
    for (p, q) in a.chunks(3).zip(b.chunks(3)) {
        let d = p[2] as f64 - q[2] as f64;
        let w = (d + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
        e = e.max(if w.is_finite() {
            w.abs()
        } else {
            f64::INFINITY
        });
    }
    e
}

fn report(stage: &str, c: &Inputs, err: f64) {
    eprintln!(
        "{stage:>24} B={:<3} N={:<7} t={} rel err {err:.2e}",
        c.b, c.n, c.t
    );
    assert!(
        err <= TOL,
        "{stage} B={} N={}: rel err {err:.3e} > {TOL}",
        c.b,
        c.n
    );
}

/// dL/dlog r with some zeros (particles without adjoint, skipped by both paths).
fn adjoints(c: &Inputs, seed: u64) -> Vec<f32> {
    let mut r = common::rng(seed);
    (0..c.b * c.n)
        .map(|i| {
            if i % 7 == 3 {
                0.0
            } else {
                r.gen_range(-1.0..1.0f32)
            }
        })
        .collect()
}

fn parity_case(gpu: &mut MazeGpu, net: &MazeNet, p: &[f64], c: &Inputs, seed: u64) {
    let se = se(net);
    gpu.setup(&se.layout, c.b, c.n).unwrap();
    gpu.set_params(se.params(p).unwrap(), pos_norm(&norm()))
        .unwrap();
    gpu.propose_weigh(c.t, SEED, c.traj0, &c.step(), true)
        .unwrap();
    let xg = gpu.read_x().unwrap();
    let eg = gpu.read_enc().unwrap();
    let cg = gpu.read_cos().unwrap();
    let lg = gpu.read_logr().unwrap();
    assert_eq!(gpu.read_x_logr().unwrap(), (xg.clone(), lg.clone()));
    let xc = cpu_move(c);
    report("maze motion x_t", c, pose_err(&xg, &xc));
    // the encoder on the GPU's own particles, so a heading that wrapped differently (by 2 pi,
    // the same pose) does not count twice
    let pf: Vec<f32> = p.iter().map(|&v| v as f32).collect();
    let mut w32 = cpu_weigh(net, &pf, c, &xg);
    let mut w64 = cpu_weigh(net, p, c, &xg);
    report(
        "maze state encoder",
        c,
        max_rel(&eg, &f32s(&w32.cache.s[..c.b * c.n * ENC]), 1.0),
    );
    report("maze cosine", c, max_rel(&cg, &f32s(&w32.cos), 1.0));
    report("maze log r", c, max_rel_elem(&lg, &f32s(&w32.logr), 1.0));
    let e64 = max_rel_elem(&lg, &f32s(&w64.logr), 1.0);
    report("maze log r (f64 twin)", c, e64);

    // backward at the same inputs, over two calls (the slices accumulate)
    let gl = adjoints(c, seed);
    gpu.begin_backward().unwrap();
    gpu.propose_weigh_bwd(&gl).unwrap();
    let go1 = gpu.read_go().unwrap();
    let half: Vec<f32> = gl.iter().map(|v| 0.5 * v).collect();
    gpu.propose_weigh_bwd(&half).unwrap();
    let go2 = gpu.read_go().unwrap();
    let gs = gpu.read_grads().unwrap();
    assert_eq!(gs.len(), se.layout.nse());
    let gg = se.scatter(&gs);
    let (gp32, go32) = cpu_bwd(net, &pf, c, &mut w32, &gl);
    let (gp64, go64) = cpu_bwd(net, p, c, &mut w64, &gl);
    let gg1: Vec<f64> = gg.iter().map(|v| v / 1.5).collect();
    let to32 = |v: &[f64]| -> Vec<f32> { v.iter().map(|&x| x as f32).collect() };
    report("maze bwd e_s gradient", c, rel_norm(&gg1, &gp32));
    report("maze bwd e_s (f64 twin)", c, rel_norm(&gg1, &gp64));
    report("maze bwd dL/do", c, max_rel(&go1, &to32(&go32), 1e-6));
    report(
        "maze bwd dL/do (f64 twin)",
        c,
        max_rel(&go1, &to32(&go64), 1e-6),
    );
    let go2x: Vec<f32> = go2.iter().map(|v| 2.0 * v).collect();
    report("maze bwd dL/do, step 2", c, max_rel(&go2x, &go1, 1e-6));
    eprintln!("{:>24} chunks {:?}", "", gpu.chunks().unwrap());
}

#[test]
fn maze_stage_parity() {
    let Some(mut gpu) = maze_gpu(poisoned()) else {
        return;
    };
    eprintln!("adapter: {}", gpu.adapter());
    let net = MazeNet::new();
    let p = params(&net, 3);
    let sizes = [(1, 1), (33, 1), (1, 100), (33, 100), (1, (1 << 17) + 3)];
    for (k, &(b, n)) in sizes.iter().enumerate() {
        let c = inputs(b, n, 3, 5 * k, 100 + k as u64);
        parity_case(&mut gpu, &net, &p, &c, 200 + k as u64);
    }
    // step 0: the uploaded particles themselves
    let c = inputs(33, 100, 0, 0, 120);
    parity_case(&mut gpu, &net, &p, &c, 220);
}

/// Backward chunks of one particle and of a whole trajectory (the kernel's loop over a chunk,
/// the per-trajectory dL/do sums over one or many slices).
#[test]
fn maze_stage_parity_chunk_lengths() {
    let net = MazeNet::new();
    let p = params(&net, 4);
    // (at one particle per chunk, 33 x 100 slices of the gradient would not fit a binding)
    for (b, len) in [(9, 1), (33, 100)] {
        let Some(mut gpu) = maze_gpu(GpuOptions {
            max_chunk_len: Some(len),
            max_chunks: Some(1),
            ..poisoned()
        }) else {
            return;
        };
        let c = inputs(b, 100, 2, 0, 300 + len as u64);
        parity_case(&mut gpu, &net, &p, &c, 310);
        assert_eq!(gpu.chunks(), Some((100 / len, len)));
    }
}

/// L = sum_i g_i log r_i: the GPU backward's gradient against directional central differences
/// of L along random directions, one per state-encoder entry (each layer's weights and bias on
/// their own) and three of the observation encodings. The state encoder's differences are
/// taken of the CPU twin's forward in f64 (on the GPU's x_t) at h = 1e-5: in f32 no step is
/// both past the forward's rounding and short of the ReLU kinks and the likelihood's curvature
/// (at h = 1e-3 hidden-layer directions were 5-19% off in f32 and in f64 alike, and converged
/// to the backward below 1e-4). The observation encodings' differences are of the GPU's own
/// f32 forward too, where h = 1e-2 is in the linear range.
#[test]
fn maze_backward_matches_finite_differences() {
    let Some(mut gpu) = maze_gpu(poisoned()) else {
        return;
    };
    let net = MazeNet::new();
    let p = params(&net, 5);
    let c = inputs(2, 400, 1, 0, 400);
    let gl = adjoints(&c, 401);
    let se = se(&net);
    gpu.setup(&se.layout, c.b, c.n).unwrap();
    let loss = |gpu: &mut MazeGpu, p: &[f64], oenc: &[f32]| -> f64 {
        gpu.set_params(se.params(p).unwrap(), pos_norm(&norm()))
            .unwrap();
        let step = MazeStep { oenc, ..c.step() };
        gpu.propose_weigh(c.t, SEED, 0, &step, false).unwrap();
        let lr = gpu.read_logr().unwrap();
        lr.iter().zip(&gl).map(|(&l, &g)| l as f64 * g as f64).sum()
    };
    let l0 = loss(&mut gpu, &p, &c.oenc);
    assert!(l0.is_finite());
    let xg = gpu.read_x().unwrap();
    gpu.begin_backward().unwrap();
    gpu.propose_weigh_bwd(&gl).unwrap();
    let go = gpu.read_go().unwrap();
    let gp = se.scatter(&gpu.read_grads().unwrap());
    let loss64 = |p: &[f64], oenc: &[f32]| -> f64 {
        let c2 = Inputs {
            oenc: oenc.to_vec(),
            x_prev: vec![],
            anc: vec![],
            act: vec![],
            ..c
        };
        let w = cpu_weigh(&net, p, &c2, &xg);
        w.logr.iter().zip(&gl).map(|(a, &g)| a * g as f64).sum()
    };
    let mut r = common::rng(402);
    let check = |what: &str, fd: f64, an: f64, tol: f64| {
        let err = (fd - an).abs() / an.abs().max(fd.abs());
        eprintln!("{what:>22}: fd {fd:.7e} backward {an:.7e} rel err {err:.2e}");
        assert!(err < tol, "{what}: fd {fd} vs backward {an}");
    };
    for e in net
        .layout
        .entries
        .iter()
        .filter(|e| e.name.starts_with("se."))
    {
        // each parameter moved relative to its own scale
        let mut v = vec![0.0; net.n_params()];
        for k in e.offset..e.offset + e.len() {
            v[k] = r.gen_range(-1.0..1.0) * (p[k].abs() + 0.05);
        }
        let h = 1e-5;
        let pa: Vec<f64> = p.iter().zip(&v).map(|(a, b)| a + h * b).collect();
        let pb: Vec<f64> = p.iter().zip(&v).map(|(a, b)| a - h * b).collect();
        let fd = (loss64(&pa, &c.oenc) - loss64(&pb, &c.oenc)) / (2.0 * h);
        let an: f64 = gp.iter().zip(&v).map(|(g, v)| g * v).sum();
        check(&e.name, fd, an, TOL);
    }
    for trial in 0..3 {
        // observation encodings (kept positive, as after the ReLU)
        let u: Vec<f32> = c
            .oenc
            .iter()
            .map(|&o| r.gen_range(-1.0..1.0f32) * (o + 0.05))
            .collect();
        let h = 1e-2f32;
        let oa: Vec<f32> = c.oenc.iter().zip(&u).map(|(a, b)| a + h * b).collect();
        let ob: Vec<f32> = c.oenc.iter().zip(&u).map(|(a, b)| a - h * b).collect();
        // the step actually taken in f32
        let du: Vec<f64> = oa
            .iter()
            .zip(&ob)
            .map(|(a, b)| (*a as f64 - *b as f64) / 2.0)
            .collect();
        let an: f64 = go.iter().zip(&du).map(|(g, d)| *g as f64 * d).sum();
        let fd = loss(&mut gpu, &p, &oa) - loss(&mut gpu, &p, &ob);
        check(&format!("e_o {trial} (f32, GPU)"), fd / 2.0, an, 1e-3);
        let fd = loss64(&p, &oa) - loss64(&p, &ob);
        check(&format!("e_o {trial} (f64, CPU)"), fd / 2.0, an, 1e-3);
    }
}

/// Bad input is an error that names it, not NaNs downstream.
#[test]
fn maze_stage_rejects_bad_input() {
    let Some(mut gpu) = maze_gpu(poisoned()) else {
        return;
    };
    let net = MazeNet::new();
    let p = params(&net, 6);
    let mut c = inputs(2, 10, 1, 0, 500);
    let se = se(&net);
    gpu.setup(&se.layout, c.b, c.n).unwrap();
    let sp = se.params(&p).unwrap();
    gpu.set_params(sp, pos_norm(&norm())).unwrap();
    c.oenc[7] = f32::NAN;
    let e = gpu.propose_weigh(1, SEED, 0, &c.step(), false).unwrap_err();
    assert!(e.to_string().contains("observation encodings[7]"), "{e}");
    c.oenc[7] = 0.5;
    c.anc[3] = 10;
    let e = gpu.propose_weigh(1, SEED, 0, &c.step(), false).unwrap_err();
    assert!(e.to_string().contains("ancestor 3"), "{e}");
    let mut bad = sp.to_vec();
    bad[5] = f64::INFINITY;
    let e = gpu.set_params(&bad, pos_norm(&norm())).unwrap_err();
    assert!(e.to_string().contains("not a finite number"), "{e}");
    let e = gpu.propose_weigh_bwd(&[0.0; 3]).unwrap_err();
    assert!(e.to_string().contains("expected 20"), "{e}");
    assert!(gpu.setup(&se.layout, 0, 5).is_err());
    // a layout the kernels cannot address
    let odd = sdpf::gpu::maze::MazeLayout {
        widths: [4, 16, 30, 64, 128],
        ..se.layout
    };
    let e = gpu.setup(&odd, 2, 10).unwrap_err();
    assert!(e.to_string().contains("width 30"), "{e}");
}

/// The whole-block tests' data: 4 simulated nav01 trajectories of 6 steps, their
/// normalisation, the net, and a mask labelling two steps in three.
fn block_fixture() -> (sdpf::maze::MazeDataset, MazeNorm, MazeNet, Vec<bool>) {
    let maze = sdpf::maze::Maze::load("nav01").unwrap();
    let data = sdpf::maze::simulate(&maze, 4, 6, 7, sdpf::maze::SimOptions::default());
    let nm = MazeNorm::from_train(&data);
    let mask: Vec<bool> = (0..data.n_traj * data.t_len).map(|k| k % 3 != 1).collect();
    (data, nm, MazeNet::new(), mask)
}

/// Every loss term on: supervised, ELBO, PL and auto-encoder.
fn every_loss() -> sdpf::maze::dpf::LossWeights {
    sdpf::maze::dpf::LossWeights {
        sup: 1.0,
        elbo: 0.5,
        pl: 0.3,
        ae: 0.1,
        nll_std: None,
    }
}

/// A whole block's losses and gradient on the GPU path (the filter's tape, resampling,
/// normalisation, the proposal, the weights and their backward on the device; the images'
/// encoder, the auto-encoder and the mixture NLL's terms on the host) against the CPU path,
/// both in f32 on the same noise. Two cases: every loss term (supervised MSE, ELBO, PL,
/// auto-encoder) with soft resampling at every step and dropout; and the mixture NLL on the
/// labelled steps (the host's per-particle terms of the backward), ELBO and PL with the
/// log-likelihood scaled by 3, starts around the true first poses and resampling by ESS.
/// Resampling on the device from log-weights that differ by rounding may pick another
/// ancestor at a floating-point tie; at these sizes none does, which the particle clouds check.
#[test]
fn maze_whole_loss_gradient_matches_the_cpu_path() {
    use sdpf::maze::dpf::{run_block, Block, DpfConfig, LossWeights, Workspace};
    let Some(gpu) = shared_gpu(poisoned()) else {
        return;
    };
    let (data, nm, net, mask) = block_fixture();
    let p: Vec<f32> = params(&net, 8).iter().map(|&v| v as f32).collect();
    let nll = LossWeights {
        sup: 1.0,
        elbo: 0.5,
        pl: 0.3,
        ae: 0.0,
        nll_std: Some([20.0, 0.5]),
    };
    let cases = [
        ("every loss", every_loss(), 1.0, 1.0, None),
        ("mixture NLL", nll, 0.5, 3.0, Some([30.0, 30.0, 0.3])),
    ];
    for (case, w, kappa, scale, init_std) in cases {
        let blk = Block {
            data: &data,
            trajs: &[0, 2, 3],
            mask: Some(&mask),
            b_all: 4,
            n_lab_all: 14,
            seed: 5,
            traj0: 1,
            dropout_seed: Some(11),
            init_std,
        };
        let cfg = DpfConfig {
            particles: 100,
            kappa,
            alpha: 0.5,
            pl_block: 3,
            dropout: 0.2,
            backend: DpfConfig::default().backend,
            loglik_scale: scale,
        };
        let run = |ws: &mut Workspace| {
            let mut g = vec![0f32; p.len()];
            let st = ws.gpu.clone();
            let out = run_block(&net, &p, &nm, &cfg, &blk, &w, Some(&mut g), true, st).unwrap();
            (out, g)
        };
        let (oc, gc) = run(&mut Workspace::default());
        let mut wsg = Workspace {
            gpu: Some(gpu.clone()),
            opts: Default::default(),
        };
        let (og, gg) = run(&mut wsg);
        eprintln!("{case}:");
        // the same ancestors: particles agree to rounding at every step
        let mut xerr = 0f64;
        for (a, b) in og.particles.iter().zip(&oc.particles) {
            let fa: Vec<f32> = a.iter().flatten().copied().collect();
            let fb: Vec<f32> = b.iter().flatten().copied().collect();
            xerr = xerr.max(pose_err(&fa, &fb));
        }
        eprintln!("particles: max err {xerr:.2e}");
        assert!(xerr <= TOL, "{case}: particle clouds differ: {xerr:.3e}");
        let parts = [
            ("sup", og.loss.sup, oc.loss.sup),
            ("elbo", og.loss.elbo, oc.loss.elbo),
            ("pl", og.loss.pl, oc.loss.pl),
            ("ae", og.loss.ae, oc.loss.ae),
            ("total", og.loss.total, oc.loss.total),
        ];
        for (name, a, b) in parts {
            let err = (a - b).abs() / b.abs().max(1.0);
            eprintln!("loss {name}: gpu {a:.7e} cpu {b:.7e} rel err {err:.2e}");
            assert!(err <= TOL, "{case}: loss {name}: {a} vs {b}");
        }
        assert!(
            oc.loss.sup != 0.0 && oc.loss.pl != 0.0,
            "{case}: {:?}",
            oc.loss
        );
        let g64 = |v: &[f32]| -> Vec<f64> { v.iter().map(|&x| x as f64).collect() };
        let err = rel_norm(&g64(&gg), &g64(&gc));
        eprintln!("whole gradient: rel err {err:.2e}");
        assert!(err <= TOL, "{case}: whole gradient rel err {err:.3e}");
        for e in &net.layout.entries {
            let r = e.offset..e.offset + e.len();
            let err = rel_norm(&g64(&gg[r.clone()]), &g64(&gc[r]));
            eprintln!("{:>14}: rel err {err:.2e}", e.name);
            assert!(err <= TOL, "{case}: {}: rel err {err:.3e}", e.name);
        }
    }
}

/// Everything one dispatch of the stage gives a run: x_t, log r, cosines, state encodings,
/// dL/do after each of two backward calls, and the accumulated state-encoder gradient.
#[derive(Debug, PartialEq)]
struct RunOut {
    x: Vec<f32>,
    logr: Vec<f32>,
    cos: Vec<f32>,
    enc: Vec<f32>,
    go1: Vec<f32>,
    go2: Vec<f32>,
    grads: Vec<f32>,
}

/// The run axis: R runs (their own parameters, normalisation, filter seed and first
/// trajectory) in one dispatch against each run in a dispatch of its own, on NaN-poisoned
/// buffers. The kernels do each run's arithmetic as alone (its block of `sp`, its key, its
/// chunks summed in the same order), so every output and gradient is bit-identical. (The test
/// is `axis::maze_stage_runs_match_single_runs`, main.rs.)
pub fn maze_stage_runs_match_single_runs() {
    let Some(mut multi) = maze_gpu(poisoned()) else {
        return;
    };
    let Some(mut single) = maze_gpu(poisoned()) else {
        return;
    };
    let net = MazeNet::new();
    let se = se(&net);
    // (R, B, N, t): awkward sizes, one large N, one step 0
    let cases = [
        (3, 1, 1, 3),
        (3, 33, 1, 3),
        (3, 1, 100, 3),
        (3, 33, 100, 3),
        (1, 33, 100, 3),
        (3, 33, 100, 0),
        (3, 1, 10_003, 2),
    ];
    for (k, &(nr, b, n, t)) in cases.iter().enumerate() {
        let ps: Vec<Vec<f64>> = (0..nr).map(|r| params(&net, 40 + r as u64)).collect();
        let norms: Vec<MazeNorm> = (0..nr)
            .map(|r| MazeNorm {
                pos_scale: 260.0 + 10.0 * r as f32,
                ..norm()
            })
            .collect();
        let seeds: Vec<u64> = (0..nr).map(|r| SEED + 1000 * r as u64).collect();
        let traj0s: Vec<usize> = (0..nr).map(|r| 7 * r + k).collect();
        let ins: Vec<Inputs> = (0..nr)
            .map(|r| inputs(b, n, t, traj0s[r], 600 + 10 * k as u64 + r as u64))
            .collect();
        let gls: Vec<Vec<f32>> = ins
            .iter()
            .enumerate()
            .map(|(r, c)| adjoints(c, 700 + r as u64))
            .collect();
        // each run alone
        let mut alone = Vec::new();
        for r in 0..nr {
            let c = &ins[r];
            single.setup(&se.layout, b, n).unwrap();
            single
                .set_params(se.params(&ps[r]).unwrap(), pos_norm(&norms[r]))
                .unwrap();
            single
                .propose_weigh(t, seeds[r], traj0s[r], &c.step(), true)
                .unwrap();
            let (x, logr) = single.read_x_logr().unwrap();
            let (cos, enc) = (single.read_cos().unwrap(), single.read_enc().unwrap());
            single.begin_backward().unwrap();
            single.propose_weigh_bwd(&gls[r]).unwrap();
            let go1 = single.read_go().unwrap();
            let half: Vec<f32> = gls[r].iter().map(|v| 0.5 * v).collect();
            single.propose_weigh_bwd(&half).unwrap();
            let go2 = single.read_go().unwrap();
            let grads = single.read_grads().unwrap();
            alone.push(RunOut {
                x,
                logr,
                cos,
                enc,
                go1,
                go2,
                grads,
            });
        }
        // all runs in one dispatch, rows run-major
        let cat =
            |f: &dyn Fn(&Inputs) -> Vec<f32>| -> Vec<f32> { ins.iter().flat_map(f).collect() };
        let x_prev = cat(&|c| c.x_prev.clone());
        let act = cat(&|c| c.act.clone());
        let oenc = cat(&|c| c.oenc.clone());
        let anc: Vec<u32> = ins.iter().flat_map(|c| c.anc.clone()).collect();
        let gl: Vec<f32> = gls.concat();
        let step = MazeStep {
            x_prev: &x_prev,
            anc: &anc,
            act: &act,
            oenc: &oenc,
        };
        multi.setup_runs(&se.layout, nr, b, n).unwrap();
        assert_eq!(multi.runs(), Some(nr));
        let pr: Vec<&[f64]> = ps.iter().map(|p| se.params(p).unwrap()).collect();
        let pn: Vec<_> = norms.iter().map(pos_norm).collect();
        multi.set_params_runs(&pr, &pn).unwrap();
        multi
            .propose_weigh_runs(t, &seeds, &traj0s, &step, true)
            .unwrap();
        let (x, logr) = multi.read_x_logr().unwrap();
        let (cos, enc) = (multi.read_cos().unwrap(), multi.read_enc().unwrap());
        multi.begin_backward().unwrap();
        multi.propose_weigh_bwd(&gl).unwrap();
        let go1 = multi.read_go().unwrap();
        let half: Vec<f32> = gl.iter().map(|v| 0.5 * v).collect();
        multi.propose_weigh_bwd(&half).unwrap();
        let go2 = multi.read_go().unwrap();
        let grads = multi.read_grads_runs().unwrap();
        assert_eq!(grads.len(), nr);
        let (bn, be) = (b * n, b * ENC);
        for (r, want) in alone.iter().enumerate() {
            let got = RunOut {
                x: x[r * bn * 3..(r + 1) * bn * 3].to_vec(),
                logr: logr[r * bn..(r + 1) * bn].to_vec(),
                cos: cos[r * bn..(r + 1) * bn].to_vec(),
                enc: enc[r * bn * ENC..(r + 1) * bn * ENC].to_vec(),
                go1: go1[r * be..(r + 1) * be].to_vec(),
                go2: go2[r * be..(r + 1) * be].to_vec(),
                grads: grads[r].clone(),
            };
            assert!(want.grads.iter().any(|&v| v != 0.0));
            assert!(
                got == *want,
                "R={nr} B={b} N={n} t={t}: run {r} differs from alone"
            );
        }
        // runs differ from each other (their own parameters and noise reached the kernel)
        if nr > 1 {
            assert_ne!(alone[0].logr, alone[1].logr);
        }
        eprintln!(
            "runs R={nr} B={b:<3} N={n:<6} t={t}: bit-identical to alone, chunks {:?}",
            multi.chunks().unwrap()
        );
    }
}

/// A multi-run shape's bad input names what is wrong: the run count of each per-run argument,
/// a run's parameter length, the one-run calls.
#[test]
fn maze_stage_runs_reject_bad_input() {
    let Some(mut gpu) = maze_gpu(poisoned()) else {
        return;
    };
    let net = MazeNet::new();
    let se = se(&net);
    let p = params(&net, 9);
    let sp = se.params(&p).unwrap();
    let nm = pos_norm(&norm());
    gpu.setup_runs(&se.layout, 3, 2, 10).unwrap();
    let e = gpu.set_params_runs(&[sp, sp], &[nm; 3]).unwrap_err();
    assert!(
        e.to_string()
            .contains("the parameter slices (one per run) holds 2 values, expected 3"),
        "{e}"
    );
    let e = gpu.set_params_runs(&[sp; 3], &[nm]).unwrap_err();
    assert!(
        e.to_string()
            .contains("normalisations (one per run) holds 1"),
        "{e}"
    );
    let short = &sp[..sp.len() - 1];
    let e = gpu.set_params_runs(&[sp, short, sp], &[nm; 3]).unwrap_err();
    assert!(
        e.to_string().contains(&format!(
            "run 1's parameter slice holds {} values, expected {}",
            sp.len() - 1,
            sp.len()
        )),
        "{e}"
    );
    let e = gpu.set_params(sp, nm).unwrap_err();
    assert!(e.to_string().contains("expected 3"), "{e}");
    gpu.set_params_runs(&[sp; 3], &[nm; 3]).unwrap();
    let c = inputs(6, 10, 1, 0, 800);
    let e = gpu.propose_weigh(1, SEED, 0, &c.step(), false).unwrap_err();
    assert!(
        e.to_string()
            .contains("the filter seeds (one per run) holds 1 values, expected 3"),
        "{e}"
    );
    let e = gpu
        .propose_weigh_runs(1, &[1, 2, 3], &[0, 0], &c.step(), false)
        .unwrap_err();
    assert!(
        e.to_string().contains("first trajectories (one per run)"),
        "{e}"
    );
    let c2 = inputs(2, 10, 1, 0, 801);
    let e = gpu
        .propose_weigh_runs(1, &[1, 2, 3], &[0; 3], &c2.step(), false)
        .unwrap_err();
    assert!(
        e.to_string()
            .contains("x_prev holds 60 values, expected 180"),
        "{e}"
    );
    gpu.propose_weigh_runs(1, &[1, 2, 3], &[0; 3], &c.step(), false)
        .unwrap();
    gpu.begin_backward().unwrap();
    gpu.propose_weigh_bwd(&vec![0.1; 60]).unwrap();
    let e = gpu.read_grads().unwrap_err();
    assert!(e.to_string().contains("use read_grads_runs"), "{e}");
    assert_eq!(gpu.read_grads_runs().unwrap().len(), 3);
    let e = gpu.setup_runs(&se.layout, 0, 2, 10).unwrap_err();
    assert!(e.to_string().contains("R = 0"), "{e}");
    // each run's gradient slices are partitioned as alone, so three runs of 2^16 + 3
    // particles (alone: a binding's worth of slices on lavapipe) are too many side by side
    if let Err(e) = gpu.setup_runs(&se.layout, 3, 1, (1 << 16) + 3) {
        assert!(e.to_string().contains("use fewer runs side by side"), "{e}");
    }
}

/// Three runs' blocks side by side through one device stage (`maze::dpf::run_blocks`, the
/// driver's run axis: one multi-run call of the stage per step) against each block alone on
/// a one-run stage: losses and gradients bit-identical. The second block holds two runs (as
/// when a run of a group has failed).
#[test]
fn maze_runs_side_by_side_match_blocks_alone() {
    use sdpf::maze::dpf::{run_block, run_blocks, Block, DpfConfig};
    let Some(alone_stage) = shared_gpu(poisoned()) else {
        return;
    };
    let together_stage = shared_gpu(poisoned()).unwrap();
    let (data, nm, net, mask) = block_fixture();
    let cfg = DpfConfig {
        particles: 50,
        kappa: 1.0,
        alpha: 0.5,
        pl_block: 3,
        dropout: 0.2,
        backend: sdpf::backend::BackendOptions {
            backend: sdpf::backend::BackendChoice::Gpu,
            ..Default::default()
        },
        loglik_scale: 1.0,
    };
    let w = every_loss();
    let ps: Vec<Vec<f32>> = (0..3)
        .map(|r| params(&net, 20 + r).iter().map(|&v| v as f32).collect())
        .collect();
    let blocks: [&[usize]; 2] = [&[0, 2], &[1, 3]];
    let blk = |r: usize, k: usize| Block {
        data: &data,
        trajs: blocks[k],
        mask: Some(&mask),
        b_all: 4,
        n_lab_all: 14,
        seed: 5 + 100 * r as u64,
        traj0: 2 * k,
        dropout_seed: Some(11 + r as u64),
        init_std: None,
    };
    let runs_of = |k: usize| if k == 0 { 3 } else { 2 };
    for k in 0..2 {
        let nr = runs_of(k);
        let blks: Vec<Block> = (0..nr).map(|r| blk(r, k)).collect();
        let pr: Vec<&[f32]> = ps[..nr].iter().map(|p| &p[..]).collect();
        let ws = vec![w; nr];
        let together = run_blocks(
            &net,
            &pr,
            &nm,
            &cfg,
            &blks,
            &ws,
            Some(together_stage.clone()),
        )
        .unwrap();
        for r in 0..nr {
            let mut g = vec![0f32; ps[r].len()];
            let o = run_block(
                &net,
                &ps[r],
                &nm,
                &cfg,
                &blks[r],
                &w,
                Some(&mut g),
                false,
                Some(alone_stage.clone()),
            )
            .unwrap();
            let (l, gt) = together[r].as_ref().unwrap();
            assert!(gt.iter().any(|&v| v != 0.0));
            assert_eq!(
                format!("{l:?}"),
                format!("{:?}", o.loss),
                "block {k} run {r}"
            );
            assert!(
                gt == &g,
                "block {k} run {r}: the gradient side by side differs from alone"
            );
        }
    }
}
