//! Finite-difference checks (f64) of every backward: the model parts and whole-filter losses.
use crate::common;
use common::*;
use rand::Rng;
use sdpf::cpu::CpuBackend;
use sdpf::filter::{loss_and_grad, Backend, FilterConfig, Labels, LossSpec, Prior, Problem};
use sdpf::model::gaussian::{diag_logpdf, diag_logpdf_bwd};
use sdpf::model::realnvp::{Flow, FlowCache};
use sdpf::model::{KnownLinear, Layout, Model, Proposal, Scratch};

const H: f64 = 1e-6;
const TOL: f64 = 1e-6;

fn rand_vec(r: &mut impl Rng, n: usize, s: f64) -> Vec<f64> {
    (0..n).map(|_| r.gen_range(-s..s)).collect()
}

#[test]
fn gaussian_backward() {
    let mut r = rng(1);
    let (x, mu, ls) = (
        rand_vec(&mut r, 4, 2.0),
        rand_vec(&mut r, 4, 1.0),
        rand_vec(&mut r, 4, 0.5),
    );
    let mut all = [x.clone(), mu.clone(), ls.clone()].concat();
    let mut f = |v: &[f64]| diag_logpdf(&v[0..4], &v[4..8], &v[8..12]);
    let fd = fd_grad(&mut f, &all, H);
    let (mut gx, mut gm, mut gl) = (vec![0.0; 4], vec![0.0; 4], vec![0.0; 4]);
    diag_logpdf_bwd(&x, &mu, &ls, 1.0, &mut gx, &mut gm, &mut gl);
    let an = [gx, gm, gl].concat();
    let e = rel_err(&an, &fd);
    println!("gaussian rel err {e:.2e}");
    assert!(e < TOL, "{e}");
    all.clear();
}

/// L = c . y + c_ld * logdet for flows, both directions; gradient in (params, x, context).
fn check_flow(d: usize, ctx: usize, layers: usize, inverse: bool) {
    let mut layout = Layout::default();
    // an expansion bound unlike the contraction side's, so both branches of s are checked
    let flow = Flow::new(&mut layout, "f", d, ctx, layers, &[5, 4], 0.5);
    let np = layout.len;
    let mut r = rng(7 + d as u64 + 10 * inverse as u64);
    let p = rand_vec(&mut r, np, 0.5);
    let x = rand_vec(&mut r, d, 1.5);
    let c = rand_vec(&mut r, ctx, 1.0);
    let coef = rand_vec(&mut r, d, 1.0);
    let cld = 0.7;
    let eval = |p: &[f64], x: &[f64], c: &[f64]| {
        let mut y = vec![0.0; d];
        let mut cache = FlowCache::default();
        let ld = if inverse {
            flow.inverse(p, x, c, &mut y, &mut cache)
        } else {
            flow.forward(p, x, c, &mut y, &mut cache)
        };
        y.iter().zip(&coef).map(|(a, b)| a * b).sum::<f64>() + cld * ld
    };
    let all = [p.clone(), x.clone(), c.clone()].concat();
    let mut f = |v: &[f64]| eval(&v[..np], &v[np..np + d], &v[np + d..]);
    let fd = fd_grad(&mut f, &all, H);
    let mut y = vec![0.0; d];
    let mut cache = FlowCache::default();
    let mut gp = vec![0.0; np];
    let mut gc = vec![0.0; ctx];
    let mut g = coef.clone();
    if inverse {
        flow.inverse(&p, &x, &c, &mut y, &mut cache);
        flow.inverse_bwd(&p, &cache, &mut g, cld, &mut gp, &mut gc);
    } else {
        flow.forward(&p, &x, &c, &mut y, &mut cache);
        flow.forward_bwd(&p, &cache, &mut g, cld, &mut gp, &mut gc);
    }
    let an = [gp, g, gc].concat();
    let e = rel_err(&an, &fd);
    println!("flow d={d} ctx={ctx} layers={layers} inverse={inverse}: rel err {e:.2e}");
    assert!(e < TOL, "{e}");
    // the inverse undoes the forward
    let mut back = vec![0.0; d];
    let mut c2 = FlowCache::default();
    flow.forward(&p, &x, &c, &mut y, &mut c2);
    flow.inverse(&p, &y, &c, &mut back, &mut c2);
    assert!(rel_err(&back, &x) < 1e-12);
}

#[test]
fn coupling_and_flow_backward() {
    for &(d, ctx, layers) in &[(1, 0, 1), (3, 0, 1), (4, 2, 3), (5, 3, 2)] {
        check_flow(d, ctx, layers, false);
        check_flow(d, ctx, layers, true);
    }
}

/// L = c . x + c_r * log r of one particle; gradient in (params, parent).
fn check_propose(model: &Model, seed: u64) {
    let (d, m, np) = (model.d(), model.m(), model.n_params());
    let mut r = rng(seed);
    let p = random_params(model, seed, 0.4);
    let parent = rand_vec(&mut r, d, 1.0);
    let y = rand_vec(&mut r, m, 1.0);
    let eps = rand_vec(&mut r, d, 1.0);
    let coef = rand_vec(&mut r, d, 1.0);
    let cr = 0.9;
    let mut f = |v: &[f64]| {
        let mut x = vec![0.0; d];
        let mut s = Scratch::default();
        let lr = model.propose_weigh(&v[..np], &v[np..], &y, &eps, &mut x, &mut s);
        x.iter().zip(&coef).map(|(a, b)| a * b).sum::<f64>() + cr * lr
    };
    let fd = fd_grad(&mut f, &[p.clone(), parent.clone()].concat(), H);
    let mut gp = vec![0.0; np];
    let mut gpar = vec![0.0; d];
    let mut s = Scratch::default();
    let mut x = vec![0.0; d];
    model.propose_weigh(&p, &parent, &y, &eps, &mut x, &mut s);
    model.propose_weigh_bwd(
        &p, &parent, &y, &eps, &x, &coef, cr, &mut s, &mut gpar, &mut gp,
    );
    let e = rel_err(&[gp, gpar].concat(), &fd);
    println!("{} propose_weigh rel err {e:.2e}", model.name());
    assert!(e < TOL, "{}: {e}", model.name());
}

#[test]
fn propose_weigh_backward() {
    check_propose(&nf_model(3, 2, false), 3);
    check_propose(&nf_model(4, 4, false), 4);
    check_propose(&nf_model(3, 2, true), 5);
    check_propose(&Model::Known(KnownLinear::paper(3, Proposal::Bootstrap)), 6);
    check_propose(&Model::Known(KnownLinear::paper(3, Proposal::Optimal)), 7);
}

#[test]
fn log_density_backward() {
    let model = nf_model(3, 2, false);
    let np = model.n_params();
    let mut r = rng(11);
    let p = random_params(&model, 11, 0.4);
    let (x0, x1, y) = (
        rand_vec(&mut r, 3, 1.0),
        rand_vec(&mut r, 3, 1.0),
        rand_vec(&mut r, 2, 1.0),
    );
    let mut s = Scratch::default();
    let mut f = |v: &[f64]| {
        let mut s = Scratch::default();
        model.log_dyn(v, &x0, &x1, &mut s) + 0.5 * model.log_obs(v, &x1, &y, &mut s)
    };
    let fd = fd_grad(&mut f, &p, H);
    let mut gp = vec![0.0; np];
    model.log_dyn_bwd(&p, &x0, &x1, 1.0, &mut s, &mut gp);
    model.log_obs_bwd(&p, &x1, &y, 0.5, &mut s, &mut gp);
    let e = rel_err(&gp, &fd);
    println!("log densities rel err {e:.2e}");
    assert!(e < TOL, "{e}");
}

struct Case {
    obs: Vec<f32>,
    states: Vec<f32>,
    mask: Vec<bool>,
}

fn case(b: usize, t: usize, d: usize, m: usize) -> Case {
    let mut r = rng(99);
    Case {
        obs: (0..b * t * m).map(|_| r.gen_range(-1.0..1.0f32)).collect(),
        states: (0..b * t * d).map(|_| r.gen_range(-1.0..1.0f32)).collect(),
        mask: (0..b * t).map(|k| k % 2 == 0).collect(),
    }
}

/// Whole-filter gradient of w_mse L_MSE + w_elbo L_ELBO + w_pl L_PL against finite differences.
fn check_filter(kappa: f64, alpha: f64, w: (f64, f64, f64), bootstrap: bool) -> f64 {
    let (b, t, d, m, n) = (2, 5, 3, 2, 8);
    let model = nf_model(d, m, bootstrap);
    let c = case(b, t, d, m);
    let p0 = random_params(&model, 21, 0.3);
    let cfg = FilterConfig {
        n,
        kappa,
        alpha,
        seed: 5,
        pl_block: 2,
    };
    let labels = Labels {
        states: &c.states,
        mask: &c.mask,
    };
    let spec = LossSpec {
        labels: Some(labels.clone()),
        w_mse: w.0,
        w_elbo: w.1,
        w_pl: w.2,
        batch: None,
    };
    let run = |p: &[f64]| {
        let pr = Problem {
            model: &model,
            params: p,
            obs: &c.obs,
            b,
            t,
            cfg: cfg.clone(),
            prior: Prior::standard_normal(d),
        };
        let mut bk = CpuBackend::<f64>::new();
        loss_and_grad(&mut bk, &pr, &spec).unwrap()
    };
    let (lv, g, out) = run(&p0);
    if kappa >= 1.0 {
        assert_eq!(out.resampled, b * t, "every step resamples");
    } else if kappa == 0.0 {
        assert_eq!(out.resampled, 0);
    }
    let fd = if w.2 == 0.0 {
        let mut f = |p: &[f64]| run(p).0.total;
        fd_grad(&mut f, &p0, H)
    } else {
        // L_PL is the EM-style Q(theta, theta_k): particles, ancestors and weights come from
        // the current parameters and are held fixed, so differentiate with the tape frozen.
        assert_eq!((w.0, w.1), (0.0, 0.0));
        let pr = Problem {
            model: &model,
            params: &p0,
            obs: &c.obs,
            b,
            t,
            cfg: cfg.clone(),
            prior: Prior::standard_normal(d),
        };
        let mut bk = CpuBackend::<f64>::new();
        loss_and_grad(&mut bk, &pr, &spec).unwrap();
        let mut f = |p: &[f64]| {
            bk.set_params(p);
            w.2 * bk.loss_pl(0.0).unwrap()
        };
        fd_grad(&mut f, &p0, H)
    };
    let e = rel_err(&g, &fd);
    println!("filter kappa={kappa} alpha={alpha} w={w:?} bootstrap={bootstrap}: loss {:.4} |g| {:.3e} rel err {e:.2e}", lv.total, fd.iter().map(|v| v * v).sum::<f64>().sqrt());
    e
}

#[test]
fn filter_gradients_without_resampling() {
    for w in [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)] {
        let e = check_filter(0.0, 0.5, w, false);
        assert!(e < 1e-5, "{w:?}: {e}");
    }
}

#[test]
fn filter_gradients_resampling_every_step() {
    for w in [
        (1.0, 0.0, 0.0),
        (0.0, 1.0, 0.0),
        (0.0, 0.0, 1.0),
        (1.0, 0.1, 0.0),
    ] {
        let e = check_filter(1.0, 0.5, w, false);
        assert!(e < 1e-5, "{w:?}: {e}");
    }
}

#[test]
fn bootstrap_dpf_gradients() {
    let e = check_filter(1.0, 0.5, (1.0, 1.0, 0.0), true);
    assert!(e < 1e-5, "{e}");
}
