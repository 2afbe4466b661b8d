//! The jobs of `sdpf simulate maze` and `sdpf render maze`: their settings and runs.

use super::render::{render_strip, render_topdown, render_view, write_png, CLEAN_SIZE};
use super::sim::{simulate, MazeDataset, SimOptions};
use super::Maze;
use std::path::PathBuf;
use std::time::Instant;

/// `sdpf simulate maze`: generate a data set and write it to a file.
#[derive(Debug, Clone)]
pub struct SimulateMaze {
    /// Maze name (nav01, nav02, nav03).
    pub maze: String,
    /// Number of trajectories (the paper uses 2000 = 900 + 100 + 1000).
    pub trajectories: usize,
    /// Steps per trajectory.
    pub steps: usize,
    /// Random seed; the same seed gives byte-identical data.
    pub seed: u64,
    /// Output file.
    pub out: PathBuf,
    /// Std of the multiplicative odometry noise N(1, sigma^2).
    pub odometry_noise: f32,
    /// Std of the additive pixel noise (0..255 scale).
    pub pixel_noise: f32,
    /// Also store the clean 32x32 views.
    pub keep_clean: bool,
}

/// `sdpf render maze`: top-down map with a trajectory and a strip of views.
#[derive(Debug, Clone)]
pub struct RenderMaze {
    /// Maze name, used when simulating (ignored with --data).
    pub maze: String,
    /// Seed of the simulated trajectory (ignored with --data).
    pub seed: u64,
    /// Steps of the simulated trajectory (ignored with --data).
    pub steps: usize,
    /// Render a trajectory from this data file instead of simulating one.
    pub data: Option<PathBuf>,
    /// Trajectory index within --data.
    pub trajectory: usize,
    /// Output directory (created if missing).
    pub out_dir: PathBuf,
    /// Show every n-th step in the view strip.
    pub every: usize,
    /// Upscaling factor of the views.
    pub scale: usize,
    /// A trained maze DPF (from a `models/*.json` of `sdpf experiment maze`): also filter the
    /// trajectory and draw `<maze>_filter.png` with the estimate and the particle clouds.
    pub model: Option<TrainedMaze>,
    /// Steps whose particle clouds are drawn (default: 0 and three more spread over the
    /// trajectory).
    pub clouds: Option<Vec<usize>>,
}

/// A trained maze DPF: what filtering with it needs.
#[derive(Debug, Clone)]
pub struct TrainedMaze {
    pub net: super::model::MazeNet,
    pub params: Vec<f32>,
    pub norm: super::model::MazeNorm,
    pub dpf: super::dpf::DpfConfig,
}

/// Run `sdpf simulate maze`.
pub fn run_simulate(args: &SimulateMaze) -> Result<(), String> {
    let maze = Maze::load(&args.maze).map_err(|e| e.to_string())?;
    let opts = SimOptions {
        odometry_noise: args.odometry_noise,
        pixel_noise: args.pixel_noise,
        keep_clean: args.keep_clean,
        ..SimOptions::default()
    };
    let t0 = Instant::now();
    let ds = simulate(&maze, args.trajectories, args.steps, args.seed, opts);
    let gen_s = t0.elapsed().as_secs_f64();
    ds.save(&args.out).map_err(|e| e.to_string())?;
    let bytes = std::fs::metadata(&args.out).map(|m| m.len()).unwrap_or(0);
    println!(
        "maze {}: {} trajectories x {} steps generated in {:.2} s, wrote {} ({:.1} MB)",
        args.maze,
        args.trajectories,
        args.steps,
        gen_s,
        args.out.display(),
        bytes as f64 / 1e6
    );
    Ok(())
}

/// Run `sdpf render maze`: writes `<maze>_topdown.png` and `<maze>_views.png`
/// into `out_dir`.
pub fn run_render(args: &RenderMaze) -> Result<(), String> {
    let (ds, k) = match &args.data {
        Some(path) => {
            let ds = MazeDataset::load(path).map_err(|e| e.to_string())?;
            if args.trajectory >= ds.n_traj {
                return Err(format!(
                    "{}: trajectory {} requested, file has {}",
                    path.display(),
                    args.trajectory,
                    ds.n_traj
                ));
            }
            (ds, args.trajectory)
        }
        None => {
            let maze = Maze::load(&args.maze).map_err(|e| e.to_string())?;
            let opts = SimOptions {
                keep_clean: true,
                ..SimOptions::default()
            };
            (simulate(&maze, 1, args.steps, args.seed, opts), 0)
        }
    };
    std::fs::create_dir_all(&args.out_dir)
        .map_err(|e| format!("{}: {e}", args.out_dir.display()))?;
    let traj: Vec<[f32; 3]> = (0..ds.t_len).map(|t| ds.state(k, t)).collect();
    let every = args.every.max(1);
    let name = &ds.maze.name;

    let (w, h, px) = render_topdown(&ds.maze, &traj, every);
    let top = args.out_dir.join(format!("{name}_topdown.png"));
    write_png(&top, w, h, &px).map_err(|e| e.to_string())?;

    let shown: Vec<usize> = (0..ds.t_len).step_by(every).collect();
    // Files may lack clean views; rendering is deterministic, so redo them.
    let clean: Vec<Vec<u8>> = shown
        .iter()
        .map(|&t| match ds.image_clean(k, t) {
            Some(c) => c.to_vec(),
            None => render_view(&ds.maze, ds.state(k, t), CLEAN_SIZE, CLEAN_SIZE),
        })
        .collect();
    let clean_refs: Vec<&[u8]> = clean.iter().map(|v| v.as_slice()).collect();
    let noisy: Vec<&[u8]> = shown.iter().map(|&t| ds.image(k, t)).collect();
    let (w, h, px) = render_strip(&clean_refs, &noisy, args.scale.max(1));
    let strip = args.out_dir.join(format!("{name}_views.png"));
    write_png(&strip, w, h, &px).map_err(|e| e.to_string())?;
    println!("wrote {} and {}", top.display(), strip.display());
    if let Some(m) = &args.model {
        let f = render_model(args, m, &ds, k, &traj)?;
        println!("wrote {}", f.display());
    }
    Ok(())
}

/// Filter trajectory `k` of `ds` with a trained model and draw it from above.
fn render_model(
    args: &RenderMaze,
    m: &TrainedMaze,
    ds: &MazeDataset,
    k: usize,
    traj: &[[f32; 3]],
) -> Result<PathBuf, String> {
    use crate::maze::dpf::{run_block, Block, LossWeights};
    let one = [k];
    let blk = Block {
        data: ds,
        trajs: &one,
        mask: None,
        b_all: 1,
        n_lab_all: 0,
        seed: crate::maze::train::EVAL_SEED,
        traj0: k,
        dropout_seed: None,
        init_std: None,
    };
    let out = run_block(
        &m.net,
        &m.params,
        &m.norm,
        &m.dpf,
        &blk,
        &LossWeights::default(),
        None,
        true,
        None,
    )?;
    let t_len = ds.t_len;
    let steps = match &args.clouds {
        Some(v) => {
            if let Some(&t) = v.iter().find(|&&t| t >= t_len) {
                return Err(format!(
                    "--clouds: step {t} is past the trajectory's {t_len} steps"
                ));
            }
            v.clone()
        }
        None => {
            let mut v = vec![0, t_len / 10, t_len / 3, t_len - 1];
            v.dedup();
            v
        }
    };
    let clouds: Vec<crate::maze::render::Cloud> = steps
        .iter()
        .map(|&t| {
            let w = out.log_weights[t].iter().map(|l| l.exp()).collect();
            (t, out.particles[t].clone(), w)
        })
        .collect();
    let est: Vec<[f32; 3]> = out
        .xhat
        .iter()
        .map(|e| [e[0] as f32, e[1] as f32, e[2] as f32])
        .collect();
    let met = crate::maze::train::metrics(&out.xhat, &ds.subset(k..k + 1));
    let (w, h, px) = crate::maze::render_filter(&ds.maze, traj, &est, &clouds);
    let p = args.out_dir.join(format!("{}_filter.png", ds.maze.name));
    write_png(&p, w, h, &px).map_err(|e| e.to_string())?;
    println!(
        "trajectory {k}: position RMSE {:.1}, heading RMSE {:.3} rad; clouds at steps {:?}",
        met.pos_rmse, met.heading_rmse, steps
    );
    Ok(p)
}
