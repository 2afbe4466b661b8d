//! The maze DPF's rows of `sdpf bench`: one training epoch (forward and backward of the
//! supervised and auto-encoder losses), images and particle-steps per second, peak memory; on
//! the CPU path, or with the filter's per-particle stage on the GPU path (`DpfConfig::gpu`).
use super::dpf::DpfConfig;
use super::model::{MazeNet, MazeNorm};
use super::train::{self as mtrain, label_mask, MazeMethod, MazeTrainConfig};
use super::{simulate, Maze, SimOptions};
use crate::backend::BackendChoice;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MazeBenchRow {
    /// "cpu", or "gpu (adapter)": where the per-particle stage ran.
    #[serde(default)]
    pub backend: String,
    pub trajectories: usize,
    pub steps: usize,
    pub particles: usize,
    pub batch: usize,
    pub threads: usize,
    /// Wall time of one training epoch (DBPF: supervised + AE, every step labelled).
    pub epoch_s: f64,
    /// Observations through the encoder and decoder, forward and backward, per second.
    pub images_per_s: f64,
    /// Particle-steps of the filter (forward and backward) per second.
    pub particle_steps_per_s: f64,
    /// Wall time of a forward-only pass (no dropout, no AE) over the same trajectories.
    pub forward_s: f64,
    /// Peak resident memory of the process (bytes), where known.
    pub peak_rss: Option<u64>,
}

/// Time one epoch on `trajectories` simulated nav01 trajectories of `steps` steps, with the
/// per-particle stage on the GPU path when `backend` is `Gpu` (`Auto`: where there is an
/// adapter, `BackendChoice::or_any_adapter`).
pub fn run(
    trajectories: usize,
    steps: usize,
    particles: usize,
    backend: BackendChoice,
) -> Result<MazeBenchRow, String> {
    let gpu = backend.or_any_adapter().is_gpu();
    if trajectories == 0 || steps == 0 || particles == 0 {
        return Err("the maze bench needs at least one trajectory, step and particle".into());
    }
    let maze = Maze::load("nav01").map_err(|e| e.to_string())?;
    let d = simulate(&maze, trajectories + 1, steps, 0, SimOptions::default());
    let (train, val, _) = d.split_with([trajectories, 1, 0]);
    let norm = MazeNorm::from_train(&train);
    let net = MazeNet::new();
    let batch = 8;
    let threads = rayon::current_num_threads();
    let cfg = MazeTrainConfig {
        epochs: 1,
        batch,
        dpf: DpfConfig {
            particles,
            gpu,
            ..DpfConfig::default()
        },
        block: batch.div_ceil(threads.max(1)),
        ..MazeTrainConfig::default()
    };
    let mask = label_mask(trajectories, steps, 1.0, 0)?;
    let _ = std::fs::write("/proc/self/clear_refs", "5");
    let mut epoch_s = 0.0;
    mtrain::train(
        &net,
        &norm,
        &train,
        &val,
        &mask,
        MazeMethod::Dbpf,
        &cfg,
        &mut |p| {
            if p.epoch == 1 {
                epoch_s = p.seconds;
            }
        },
    )?;
    let peak_rss = crate::bench::read_status("VmHWM:");
    let p = net.init_params(0);
    let t0 = std::time::Instant::now();
    mtrain::estimate(&net, &p, &norm, &train, &cfg.dpf, cfg.block, 0)?;
    let forward_s = t0.elapsed().as_secs_f64();
    // the epoch point's time includes the epoch-0 validation of one trajectory (negligible)
    let steps_all = (trajectories * steps) as f64;
    let backend = if gpu {
        format!(
            "gpu ({})",
            crate::gpu::adapter_summary().map_err(|e| e.to_string())?
        )
    } else {
        "cpu".into()
    };
    Ok(MazeBenchRow {
        backend,
        trajectories,
        steps,
        particles,
        batch,
        threads,
        epoch_s,
        images_per_s: steps_all / epoch_s,
        particle_steps_per_s: steps_all * particles as f64 / epoch_s,
        forward_s,
        peak_rss,
    })
}
