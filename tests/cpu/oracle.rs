//! The known linear-Gaussian model against the exact Kalman filter.
use nalgebra::{DMatrix, DVector};
use sdpf::cpu::CpuBackend;
use sdpf::data::kalman;
use sdpf::data::linear::{simulate, simulate_model, LinearSpec};
use sdpf::filter::{forward, rmse, FilterConfig, Prior, Problem};
use sdpf::model::{KnownLinear, Model, Proposal};

#[test]
fn kalman_matches_brute_force_joint_gaussian() {
    // tiny non-diagonal model: d = 2, m = 1, T = 3
    let (d, m, t) = (2, 1, 3);
    let km = KnownLinear::new(
        d,
        m,
        vec![0.9, 0.2, -0.1, 0.7],
        vec![1.0, -0.5],
        vec![0.5, 0.1, 0.1, 0.3],
        vec![0.2],
        Proposal::Bootstrap,
    );
    let data = simulate_model(
        &km,
        &LinearSpec {
            d,
            t,
            trajectories: 3,
            seed: 4,
        },
    );
    let kf = kalman::filter_std_prior(&km, &data);
    let a = DMatrix::from_row_slice(d, d, &km.a);
    let b = DMatrix::from_row_slice(m, d, &km.b);
    let q = DMatrix::from_row_slice(d, d, &km.q);
    let r = DMatrix::from_row_slice(m, m, &km.r);
    // Cov(x_s, x_u) for s <= u: A^(u-s) P_s with P_s = A P_{s-1} A^T + Q, P_0 = I
    let mut p = vec![DMatrix::<f64>::identity(d, d)];
    for s in 1..=t {
        let prev = &p[s - 1];
        p.push(&a * prev * a.transpose() + &q);
    }
    let mut cov = DMatrix::<f64>::zeros(t * m, t * m);
    for s in 1..=t {
        for u in 1..=t {
            let (lo, hi) = (s.min(u), s.max(u));
            let cx = a.pow((hi - lo) as u32) * &p[lo];
            let cx = if s <= u { cx.transpose() } else { cx };
            let mut blk = &b * cx * b.transpose();
            if s == u {
                blk += &r;
            }
            cov.view_mut(((s - 1) * m, (u - 1) * m), (m, m))
                .copy_from(&blk);
        }
    }
    let ch = cov.clone().cholesky().unwrap();
    let logdet = 2.0 * ch.l().diagonal().iter().map(|v| v.ln()).sum::<f64>();
    for bi in 0..3 {
        let y = DVector::from_iterator(
            t * m,
            (0..t)
                .flat_map(|s| data.obs(bi, s).to_vec())
                .map(|v| v as f64),
        );
        let ll = -0.5
            * (y.dot(&ch.solve(&y)) + logdet + (t * m) as f64 * (2.0 * std::f64::consts::PI).ln());
        assert!(
            (ll - kf.log_lik[bi]).abs() < 1e-9,
            "traj {bi}: brute {ll} kalman {}",
            kf.log_lik[bi]
        );
    }
}

struct Run {
    gap_mean: f64,
    rmse: f64,
    kalman_rmse: f64,
    rmse_vs_kalman: f64,
}

fn run_known(proposal: Proposal, n: usize, b: usize, seed: u64) -> Run {
    let data = simulate(&LinearSpec {
        d: 10,
        t: 100,
        trajectories: b,
        seed,
    });
    let km = KnownLinear::paper(10, proposal);
    let kf = kalman::filter_std_prior(&km, &data);
    let model = Model::Known(km);
    let pr = Problem {
        model: &model,
        params: &[],
        obs: &data.observations,
        b,
        t: 100,
        cfg: FilterConfig {
            n,
            kappa: 0.5,
            alpha: 1.0,
            seed: seed + 100,
            pl_block: 10,
        },
        prior: Prior::standard_normal(10),
    };
    let mut bk = CpuBackend::<f32>::new();
    let out = forward(&mut bk, &pr).unwrap();
    let ll = out.log_lik(b, 100);
    let gaps: Vec<f64> = ll.iter().zip(&kf.log_lik).map(|(a, e)| e - a).collect();
    let states = data.full_states().unwrap();
    let km_f32: Vec<f32> = kf.means.iter().map(|&v| v as f32).collect();
    Run {
        gap_mean: gaps.iter().sum::<f64>() / b as f64,
        rmse: rmse(&out.xhat, states),
        kalman_rmse: rmse(&kf.means, states),
        rmse_vs_kalman: rmse(&out.xhat, &km_f32),
    }
}

#[test]
fn optimal_proposal_approaches_the_exact_filter() {
    let r = run_known(Proposal::Optimal, 1000, 16, 1);
    println!(
        "optimal N=1000: gap {:.3} rmse {:.4} kalman {:.4} vs-kalman {:.4}",
        r.gap_mean, r.rmse, r.kalman_rmse, r.rmse_vs_kalman
    );
    assert!(r.gap_mean.abs() < 1.0, "mean ELBO gap {} nats", r.gap_mean);
    assert!(
        (r.rmse / r.kalman_rmse - 1.0).abs() < 0.02,
        "rmse {} vs kalman {}",
        r.rmse,
        r.kalman_rmse
    );
}

#[test]
fn bootstrap_gap_shrinks_with_particles() {
    let gaps: Vec<f64> = [100, 1000, 10000]
        .iter()
        .map(|&n| run_known(Proposal::Bootstrap, n, 8, 2).gap_mean)
        .collect();
    println!("bootstrap gaps N=100,1000,10000: {gaps:?}");
    assert!(gaps[0] > gaps[1] && gaps[1] > gaps[2], "{gaps:?}");
    assert!(
        gaps[2] > -0.5,
        "the ELBO is a lower bound in expectation: {gaps:?}"
    );
}
