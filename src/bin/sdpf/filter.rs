//! `sdpf simulate linear`, `sdpf kalman` and `sdpf filter`: their runs and what they print.
use crate::args::{FilterArgs, KalmanArgs, ProposalArg, SimLinearArgs};
use sdpf::backend;
use sdpf::data::estimates::ensure_parent;
use sdpf::data::kalman;
use sdpf::data::linear::{self, LinearSpec};
use sdpf::data::Dataset;
use sdpf::experiment::model_file::ModelFile;
use sdpf::filter::{self, FilterConfig, Prior, Problem};
use sdpf::model::{KnownLinear, Model, Proposal};
use sdpf::train;

pub fn load_data(path: &std::path::Path) -> Result<Dataset, String> {
    Dataset::load(path).map_err(|e| e.to_string())
}

fn paper_model_for(data: &Dataset, proposal: Proposal) -> Result<KnownLinear, String> {
    if data.d != data.m {
        return Err(format!("{}: the paper's linear model needs state and observation dimensions equal, got d = {} and m = {}", data.name, data.d, data.m));
    }
    Ok(KnownLinear::paper(data.m, proposal))
}

pub fn simulate_linear(a: &SimLinearArgs) -> Result<(), String> {
    if a.dim == 0 || a.steps == 0 || a.trajectories == 0 {
        return Err(format!(
            "--dim, --steps and --trajectories must be at least 1 (got {}, {}, {})",
            a.dim, a.steps, a.trajectories
        ));
    }
    let ds = linear::simulate(&LinearSpec {
        d: a.dim,
        t: a.steps,
        trajectories: a.trajectories,
        seed: a.seed,
    });
    ensure_parent(&a.out)?;
    ds.save(&a.out).map_err(|e| e.to_string())?;
    println!(
        "wrote {} trajectories x {} steps (d = {}) to {}",
        a.trajectories,
        a.steps,
        a.dim,
        a.out.display()
    );
    Ok(())
}

pub fn kalman(a: &KalmanArgs) -> Result<(), String> {
    let data = load_data(&a.data)?;
    let km = paper_model_for(&data, Proposal::Bootstrap)?;
    let kf = kalman::filter_std_prior(&km, &data);
    let ll: f64 = kf.log_lik.iter().sum::<f64>() / data.n_traj as f64;
    println!(
        "exact log p(y_1:T): mean {:.4} per trajectory over {} trajectories",
        ll, data.n_traj
    );
    if let Ok(s) = data.full_states() {
        println!(
            "Kalman RMSE against the truth: {:.5}",
            filter::rmse(&kf.means, s)
        );
    }
    Ok(())
}

pub fn run(a: &FilterArgs) -> Result<(), String> {
    for o in a.out.iter().chain(&a.particles_out) {
        // a bad extension fails before anything runs
        sdpf::data::estimates::Format::of(o)?;
    }
    let data = load_data(&a.data)?;
    let proposal = match a.proposal {
        ProposalArg::Bootstrap => Proposal::Bootstrap,
        ProposalArg::Optimal => Proposal::Optimal,
    };
    let mut model_file = None;
    let (model, params, known) = if a.model == "known-linear" {
        (
            Model::Known(paper_model_for(&data, proposal)?),
            vec![],
            true,
        )
    } else {
        let mf = ModelFile::load(std::path::Path::new(&a.model))?;
        model_file = Some(a.model.clone());
        (mf.model, mf.params, false)
    };
    let built = model_file
        .map(|f| format!("the model {f} was built for"))
        .unwrap_or_else(|| "the model expects".into());
    if model.m() != data.m {
        return Err(format!(
            "{}: observations have dimension {}, {built} m = {}",
            a.data.display(),
            data.m,
            model.m()
        ));
    }
    if data.states.is_some() && data.d != model.d() {
        return Err(format!(
            "{}: states have dimension {}, {built} d = {}",
            a.data.display(),
            data.d,
            model.d()
        ));
    }
    let prior = Prior::standard_normal(model.d());
    let pr = Problem {
        model: &model,
        params: &params,
        obs: &data.observations,
        b: data.n_traj,
        t: data.t,
        cfg: FilterConfig {
            n: a.particles,
            kappa: a.kappa,
            alpha: a.alpha,
            seed: a.seed,
            pl_block: 10,
        },
        prior,
    };
    let work = backend::Workload {
        learnt: !known,
        particles: a.particles,
        trajectories: data.n_traj,
    };
    let mut bk = backend::make_for(&(&a.backend).into(), false, Some(work))?;
    let t0 = std::time::Instant::now();
    let (out, clouds) = match &a.particles_out {
        Some(_) => {
            let (o, c) = filter::forward_with_clouds(bk.as_mut(), &pr, &a.particle_steps)
                .map_err(|e| e.to_string())?;
            (o, Some(c))
        }
        None => (
            filter::forward(bk.as_mut(), &pr).map_err(|e| e.to_string())?,
            None,
        ),
    };
    let secs = t0.elapsed().as_secs_f64();
    let ll = out.log_lik(data.n_traj, data.t);
    let mean_ll = ll.iter().sum::<f64>() / ll.len() as f64;
    println!(
        "model {} on {} ({} trajectories x {} steps), N = {}, backend {}",
        model.name(),
        data.name,
        data.n_traj,
        data.t,
        a.particles,
        bk.name()
    );
    println!(
        "ELBO (log Zhat): mean {:.4} per trajectory; resampled at {} of {} steps",
        mean_ll,
        out.resampled,
        data.n_traj * data.t
    );
    if known {
        let Model::Known(km) = &model else {
            unreachable!()
        };
        let kf = kalman::filter_std_prior(km, &data);
        let ex = kf.log_lik.iter().sum::<f64>() / ll.len() as f64;
        let gaps: Vec<f64> = kf.log_lik.iter().zip(&ll).map(|(e, a)| e - a).collect();
        let gm = gaps.iter().sum::<f64>() / gaps.len() as f64;
        let gs = (gaps.iter().map(|g| (g - gm).powi(2)).sum::<f64>()
            / (gaps.len() as f64 - 1.0).max(1.0))
        .sqrt();
        println!("exact log-likelihood: mean {ex:.4}; gap (exact - ELBO) {gm:.4} +- {gs:.4} nats per trajectory (mean +- std over trajectories)");
        let km32: Vec<f32> = kf.means.iter().map(|&v| v as f32).collect();
        println!(
            "RMSE against the Kalman mean: {:.5}",
            filter::rmse(&out.xhat, &km32)
        );
        if let Ok(s) = data.full_states() {
            println!(
                "Kalman RMSE against the truth: {:.5}",
                filter::rmse(&kf.means, s)
            );
        }
    }
    if let Ok(s) = data.full_states() {
        println!("RMSE against the truth: {:.5}", filter::rmse(&out.xhat, s));
    } else if data.n_labels() > 0 {
        println!(
            "RMSE over the {} labelled steps: {:.5}",
            data.n_labels(),
            train::score(&out, &data)
        );
    }
    println!(
        "{:.3} s, {:.3e} particle-steps/s",
        secs,
        (a.particles * data.n_traj * data.t) as f64 / secs
    );
    if let Some(o) = &a.out {
        ensure_parent(o)?;
        let est = sdpf::data::estimates::Estimates {
            n_traj: data.n_traj,
            t: data.t,
            d: model.d(),
            means: out.xhat.clone(),
            log_lik_increments: out.logz.clone(),
        };
        est.save(o)?;
        println!("wrote {}", o.display());
    }
    if let (Some(o), Some(c)) = (&a.particles_out, &clouds) {
        ensure_parent(o)?;
        let f = sdpf::data::estimates::Format::of(o)?;
        let bytes = sdpf::data::estimates::clouds_to_bytes(c, f)
            .map_err(|e| format!("{}: not written: {e}", o.display()))?;
        sdpf::data::estimates::write_atomic(o, &bytes)?;
        println!("wrote {}", o.display());
    }
    Ok(())
}
