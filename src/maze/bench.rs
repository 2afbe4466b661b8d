//! The maze DPF's rows of `sdpf bench`: one training epoch (forward and backward of the
//! supervised and auto-encoder losses), images and particle-steps per second, peak memory; on
//! the CPU path, or on the GPU path with the filter's tape on the device (`DpfConfig::backend`).
use super::dpf::DpfConfig;
use super::model::{MazeNet, MazeNorm};
use super::prof::{self, PartRow};
use super::train::{self as mtrain, label_mask, MazeMethod, MazeTrainConfig};
use super::{simulate, Maze, SimOptions};
use crate::backend::BackendChoice;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MazeBenchRow {
    /// "cpu", or "gpu (adapter)": where the filter ran.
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
    /// The epoch's thread-seconds and operations per layer and stage (`maze::prof`).
    #[serde(default)]
    pub parts: Vec<PartRow>,
}

/// Time one epoch on `trajectories` simulated nav01 trajectories of `steps` steps, with the
/// filter on the GPU path when `backend` is `Gpu` (`Auto`: where there is an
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
            backend: crate::backend::BackendOptions {
                backend: if gpu {
                    BackendChoice::Gpu
                } else {
                    BackendChoice::Cpu
                },
                ..Default::default()
            },
            ..DpfConfig::default()
        },
        block: batch.div_ceil(threads.max(1)),
        ..MazeTrainConfig::default()
    };
    let mask = label_mask(trajectories, steps, 1.0, 0)?;
    let _ = std::fs::write("/proc/self/clear_refs", "5");
    let mut epoch_s = 0.0;
    prof::set(true);
    let trained = mtrain::train(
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
    );
    let parts = prof::rows();
    prof::set(false);
    trained?;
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
            crate::backend::gpu_adapter_summary(&crate::backend::BackendOptions::default())?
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
        parts,
    })
}

/// The one-line summary of a row.
pub fn summary(m: &MazeBenchRow) -> String {
    format!(
        "maze DPF ({}, {} threads): one training epoch of {} trajectories x {} steps x {} particles (DBPF: supervised + AE, batch {}) in {:.1} s: {:.0} images/s through the encoders and decoder, {:.3e} particle-steps/s (forward and backward); forward only {:.1} s; peak RSS {:.0} MB",
        m.backend,
        m.threads,
        m.trajectories,
        m.steps,
        m.particles,
        m.batch,
        m.epoch_s,
        m.images_per_s,
        m.particle_steps_per_s,
        m.forward_s,
        m.peak_rss.unwrap_or(0) as f64 / 1e6
    )
}

/// A row's time per layer and stage as a Markdown table: thread-seconds, share of the epoch's
/// thread-seconds (threads x wall time), operations and the rate of one thread; the rest
/// (batching, the training loop, threads waiting for each other) last.
pub fn parts_table(m: &MazeBenchRow) -> String {
    let all = m.epoch_s * m.threads as f64;
    let mut s = String::from(
        "| part | thread-s | share | GFLOP | GFLOP/s per thread |\n|---|---|---|---|---|\n",
    );
    let mut timed = 0.0;
    for r in &m.parts {
        timed += r.seconds;
        let (g, rate) = if r.gflop > 0.0 {
            (format!("{:.2}", r.gflop), format!("{:.1}", r.gflop_per_s))
        } else {
            ("".into(), "".into())
        };
        s += &format!(
            "| {} | {:.3} | {:.1}% | {g} | {rate} |\n",
            r.part,
            r.seconds,
            100.0 * r.seconds / all
        );
    }
    let flop: f64 = m.parts.iter().map(|r| r.gflop).sum();
    s += &format!(
        "| rest | {:.3} | {:.1}% | | |\n| epoch | {:.3} | 100% | {flop:.1} | {:.1} (both threads: {:.1}) |\n",
        all - timed,
        100.0 * (all - timed) / all,
        all,
        flop / all,
        flop / m.epoch_s
    );
    s
}
