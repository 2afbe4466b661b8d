//! The CPU path's blocked NF-DPF stage (propose_weigh and its backward in blocks of
//! `propose_weigh::CHUNK` particles, gradients reduced per block) against the model's
//! per-particle functions, at particle counts whose blocks and backward tasks end in awkward
//! tails, with finite and -inf log-weights and idle particles (no adjoint).
use rand::{Rng as _, SeedableRng};
use sdpf::cpu::propose_weigh::{bwd, run, Dims};
use sdpf::model::{Model, NfDpf, NfDpfSpec, Scratch};
use sdpf::rng::{Rng, STREAM_PROPOSAL};

fn check(n: usize, b: usize, bootstrap: bool) {
    let (d, m, t_len, t) = (4, 3, 3, 2);
    let mut spec = NfDpfSpec::new(d, m);
    spec.bootstrap = bootstrap;
    spec.hidden = vec![8];
    let nf = NfDpf::new(spec);
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(n as u64);
    let p: Vec<f64> = nf
        .init_params(4)
        .iter()
        .map(|&v| v as f64 + r.gen_range(-0.2..0.2))
        .collect();
    let model = Model::Nf(nf);
    let rng = Rng::new(11);
    let dims = Dims { n, d, m, t_len };
    let bn = b * n;
    let obs: Vec<f64> = (0..b * t_len * m).map(|_| r.gen_range(-1.0..1.0)).collect();
    let x_prev: Vec<f64> = (0..bn * d).map(|_| r.gen_range(-2.0..2.0)).collect();
    let anc: Vec<u32> = (0..bn).map(|_| r.gen_range(0..n as u32)).collect();
    let mut x = vec![f64::NAN; bn * d];
    let mut logr = vec![f64::NAN; bn];
    run(
        &model, &p, &rng, t, dims, &obs, &x_prev, &anc, &mut x, &mut logr,
    );
    // adjoints: every 5th particle idle, every 7th with a -inf log-weight
    let lw: Vec<f64> = (0..bn)
        .map(|g| if g % 7 == 6 { f64::NEG_INFINITY } else { -1.0 })
        .collect();
    let idle = |g: usize| g % 5 == 2;
    let dx: Vec<f64> = (0..bn * d)
        .map(|q| {
            if idle(q / d) {
                0.0
            } else {
                r.gen_range(-1.0..1.0)
            }
        })
        .collect();
    let du: Vec<f64> = (0..bn)
        .map(|g| if idle(g) { 0.0 } else { r.gen_range(-1.0..1.0) })
        .collect();
    let mut gpar = vec![f64::NAN; bn * d];
    let gp = bwd(
        &model, &p, &rng, t, dims, &obs, &x_prev, &anc, &x, &lw, &dx, &du, &mut gpar,
    );
    // the per-particle reference
    let mut s = Scratch::<f64>::default();
    let mut gp_ref = vec![0.0; p.len()];
    let (mut raw, mut eps) = (vec![0f32; d], vec![0.0; d]);
    for g in 0..bn {
        let (bi, i) = (g / n, g % n);
        let j = bi * n + anc[g] as usize;
        let parent = &x_prev[j * d..(j + 1) * d];
        let y = &obs[(bi * t_len + t - 1) * m..(bi * t_len + t) * m];
        // the blocked path's proposal noise (Box-Muller in AVX2 lanes where present)
        rng.normals_fast(STREAM_PROPOSAL, t as u32, bi as u32, i as u32, &mut raw);
        for k in 0..d {
            eps[k] = raw[k] as f64;
        }
        let mut xr = vec![0.0; d];
        let lr = model.propose_weigh(&p, parent, y, &eps, &mut xr, &mut s);
        assert!(
            (lr - logr[g]).abs() < 1e-10,
            "N={n} particle {g}: log r {lr} vs {}",
            logr[g]
        );
        for k in 0..d {
            assert!(
                (xr[k] - x[g * d + k]).abs() < 1e-10,
                "N={n} particle {g}: x"
            );
        }
        let mut gref = vec![0.0; d];
        if lw[g] != f64::NEG_INFINITY && !idle(g) {
            model.propose_weigh_bwd(
                &p,
                parent,
                y,
                &eps,
                &xr,
                &dx[g * d..(g + 1) * d],
                du[g],
                &mut s,
                &mut gref,
                &mut gp_ref,
            );
        }
        for k in 0..d {
            let (a, bb) = (gref[k], gpar[g * d + k]);
            assert!(
                (a - bb).abs() < 1e-9 * (1.0 + a.abs()),
                "N={n} particle {g}: dparent {a} vs {bb}"
            );
        }
    }
    let scale = gp_ref.iter().fold(0f64, |a, &v| a.max(v.abs()));
    assert!(scale > 0.0);
    for (k, (a, bb)) in gp_ref.iter().zip(&gp).enumerate() {
        assert!(
            (a - bb).abs() < 1e-10 * scale * (bn as f64).sqrt(),
            "N={n} B={b} bootstrap={bootstrap} param {k}: {a} vs {bb}"
        );
    }
}

#[test]
fn blocked_stage_matches_per_particle_at_awkward_sizes() {
    for &(n, b) in &[(1, 1), (63, 2), (65, 3), (257, 1)] {
        check(n, b, false);
        check(n, b, true);
    }
}

#[test]
fn blocked_stage_matches_per_particle_at_2_pow_17_plus_3() {
    check((1 << 17) + 3, 1, false);
}
