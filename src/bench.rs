//! `sdpf bench`: particle-steps per second of the forward filter and of forward+backward of the
//! ELBO, over backends, models, particle counts and batch sizes, with peak memory.
use crate::backend::{self, BackendChoice, BackendOptions};
use crate::data::linear::{simulate, LinearSpec};
use crate::filter::{self, FilterConfig, LossSpec, Prior, Problem};
use crate::model::{KnownLinear, Model, NfDpf, NfDpfSpec, Proposal};
use serde::{Deserialize, Serialize};
use std::time::Instant;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum BenchModel {
    /// The known linear-Gaussian model with the bootstrap proposal.
    Known,
    /// The normalising-flow DPF.
    Nf,
    /// The maze DPF (CPU path, its own row: `maze::bench`).
    Maze,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BenchConfig {
    pub backends: Vec<BackendChoice>,
    pub models: Vec<BenchModel>,
    pub particles: Vec<usize>,
    pub batches: Vec<usize>,
    pub d: usize,
    pub t: usize,
    /// Repeats per configuration (the fastest is reported).
    pub repeats: usize,
    /// Skip configurations whose tape would exceed this many bytes.
    pub memory_budget: u64,
    /// Gradient checkpointing interval (0: keep every step).
    #[serde(default)]
    pub checkpoint_every: usize,
    /// Skip configurations with more than this many particle-steps (N x B x T) per run, to bound
    /// the benchmark's wall time (0: no limit).
    #[serde(default)]
    pub max_particle_steps: u64,
    /// Configurations over `max_particle_steps` are measured on their first this many
    /// trajectories instead of skipped (0: skip them). The rate is then particle-steps of the
    /// sample over its time; N, T and the per-group shapes are the configuration's own.
    #[serde(default)]
    pub sample_trajectories: usize,
    /// Per-stage device times (GPU path) of the forward+backward run.
    #[serde(default)]
    pub profile: bool,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BenchRow {
    pub backend: String,
    pub model: BenchModel,
    pub n: usize,
    pub b: usize,
    pub forward_s: Option<f64>,
    pub forward_steps_per_s: Option<f64>,
    pub fwd_bwd_s: Option<f64>,
    pub fwd_bwd_steps_per_s: Option<f64>,
    /// Peak resident memory of the process during this configuration's forward+backward
    /// (bytes), where known.
    pub peak_rss: Option<u64>,
    /// The same during its forward alone, which keeps no tape (`filter::forward`).
    #[serde(default)]
    pub forward_peak_rss: Option<u64>,
    /// Checkpoint intervals (outer, inner; 1 = none) the CPU path chose for the budget.
    #[serde(default)]
    pub checkpoint: Option<(usize, usize)>,
    /// Trajectory groups the GPU path planned for the budget (1: one pass), for the
    /// forward+backward and for the forward alone (no tape: larger groups).
    #[serde(default)]
    pub groups: Option<usize>,
    #[serde(default)]
    pub forward_groups: Option<usize>,
    /// Device seconds per stage (and dispatch count) of one forward+backward, with --profile.
    #[serde(default)]
    pub stages: Vec<(String, f64, usize)>,
    /// Trajectories actually run when the configuration was sampled (`sample_trajectories`);
    /// the rates are over these, `b` stays the configuration's.
    #[serde(default)]
    pub sampled_b: Option<usize>,
    /// Matrix-product flops per particle-step of the model (forward, forward+backward;
    /// `NfDpf::matmul_flops`), for the arithmetic rate.
    #[serde(default)]
    pub flops_per_step: Option<(f64, f64)>,
    pub skipped: Option<String>,
}

impl BenchRow {
    /// A configuration with nothing measured yet.
    fn new(backend: String, model: BenchModel, n: usize, b: usize) -> Self {
        BenchRow {
            backend,
            model,
            n,
            b,
            forward_s: None,
            forward_steps_per_s: None,
            fwd_bwd_s: None,
            fwd_bwd_steps_per_s: None,
            peak_rss: None,
            forward_peak_rss: None,
            checkpoint: None,
            groups: None,
            forward_groups: None,
            stages: vec![],
            sampled_b: None,
            flops_per_step: None,
            skipped: None,
        }
    }
}

/// The benchmark's filter: resampling at every step, alpha = 0.5.
fn bench_filter(n: usize) -> FilterConfig {
    FilterConfig {
        n,
        kappa: 1.0,
        alpha: 0.5,
        seed: 1,
        pl_block: 10,
    }
}

/// Share of the memory budget the CPU path may plan its tape and backward buffers in.
const CPU_BUDGET_SHARE: f64 = 0.9;

/// Estimated tape bytes of one forward+backward (particles, weights, ancestors, adjoints).
pub fn tape_bytes(n: usize, b: usize, t: usize, d: usize) -> u64 {
    let bn = (n * b) as u64;
    let per_step = bn * (d as u64 + 3) * 4;
    per_step * (t as u64 + 1) + bn * (4 * d as u64 + 4) * 4
}

/// A byte count from /proc/self/status (`key` as "VmRSS:" or "VmHWM:"; None off Linux).
pub fn read_status(key: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(key))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Reset the kernel's peak-RSS counter so each configuration reports its own peak. The reset
/// sets the peak to the current RSS, so the memory glibc keeps from freed allocations of
/// earlier configurations is first handed back.
fn reset_peak() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        unsafe extern "C" {
            fn malloc_trim(pad: usize) -> i32;
        }
        // SAFETY: glibc's malloc_trim only releases free heap memory
        unsafe {
            malloc_trim(0);
        }
    }
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

pub fn run(
    cfg: &BenchConfig,
    adapter: Option<String>,
    progress: &mut dyn FnMut(&BenchRow),
) -> Result<Vec<BenchRow>, String> {
    let (d, t) = (cfg.d, cfg.t);
    let mut rows = Vec::new();
    for &choice in &cfg.backends {
        // within the memory budget (with a margin for the rest of the process) the CPU path
        // checkpoints and the GPU path runs the trajectories in groups
        let cpu_auto = choice == BackendChoice::Cpu && cfg.checkpoint_every <= 1;
        let gpu_auto = choice == BackendChoice::Gpu;
        let args = BackendOptions {
            backend: choice,
            adapter: adapter.clone(),
            checkpoint_every: cfg.checkpoint_every,
            tape_memory_gb: (cpu_auto || gpu_auto)
                .then(|| CPU_BUDGET_SHARE * cfg.memory_budget as f64 / 1e9),
            profile: cfg.profile,
        };
        let mut bk = match backend::make(&args, true) {
            Ok(b) => b,
            Err(e) => {
                for &model in cfg.models.iter().filter(|&&m| m != BenchModel::Maze) {
                    for &b in &cfg.batches {
                        for &n in &cfg.particles {
                            let row = BenchRow {
                                skipped: Some(e.clone()),
                                ..BenchRow::new(format!("{choice:?}").to_lowercase(), model, n, b)
                            };
                            progress(&row);
                            rows.push(row);
                        }
                    }
                }
                continue;
            }
        };
        for &model_kind in cfg.models.iter().filter(|&&m| m != BenchModel::Maze) {
            let model = match model_kind {
                BenchModel::Known => Model::Known(KnownLinear::paper(d, Proposal::Bootstrap)),
                BenchModel::Nf => Model::Nf(NfDpf::new(NfDpfSpec::new(d, d))),
                BenchModel::Maze => unreachable!("filtered out above"),
            };
            let params: Vec<f64> = match &model {
                Model::Nf(nf) => nf.init_params(0).iter().map(|&v| v as f64).collect(),
                _ => vec![],
            };
            // one small untimed run first: the GPU path compiles its pipelines on first use (the
            // kernels that depend on N compile in each configuration's own warm-up, below)
            {
                let data = simulate(&LinearSpec {
                    d,
                    t: 2,
                    trajectories: 1,
                    seed: 0,
                });
                let pr = Problem {
                    model: &model,
                    params: &params,
                    obs: &data.observations,
                    b: 1,
                    t: 2,
                    cfg: bench_filter(64),
                    prior: Prior::standard_normal(d),
                };
                let spec = LossSpec {
                    w_elbo: 1.0,
                    ..Default::default()
                };
                filter::loss_and_grad(bk.as_mut(), &pr, &spec)
                    .map_err(|e| format!("{} warm-up: {e}", bk.name()))?;
            }
            for &b in &cfg.batches {
                let data = simulate(&LinearSpec {
                    d,
                    t,
                    trajectories: b,
                    seed: 0,
                });
                for &n in &cfg.particles {
                    let mut row = BenchRow::new(bk.name(), model_kind, n, b);
                    let steps_per_run = (n * b * t) as u64;
                    let over = cfg.max_particle_steps > 0 && steps_per_run > cfg.max_particle_steps;
                    // the trajectories this run times: all, or the sample of an oversized one
                    row.sampled_b = (over && cfg.sample_trajectories > 0)
                        .then(|| cfg.sample_trajectories.min(b));
                    let br = row.sampled_b.unwrap_or(b);
                    if over && row.sampled_b.is_none() {
                        row.skipped = Some(format!(
                            "{steps_per_run:.1e} particle-steps per run, over --max-particle-steps {:.1e}",
                            cfg.max_particle_steps as f64
                        ));
                        progress(&row);
                        rows.push(row);
                        continue;
                    }
                    let cpu_budget = (CPU_BUDGET_SHARE * cfg.memory_budget as f64) as usize;
                    let need = if cpu_auto {
                        // one trajectory's checkpointed pass is the least the CPU path can hold
                        // (it runs larger problems in groups)
                        crate::cpu::plan_memory(n, d, t, 10, 4, cpu_budget).bytes as u64
                    } else if gpu_auto {
                        // one trajectory's pass is the least the GPU path can hold (its
                        // gradient slices in the GPU's padded layout)
                        let np = crate::gpu::backend::grad_layout(&model).len;
                        crate::gpu::backend::gpu_buffer_bytes(1, n, d, d, t, np).1
                    } else {
                        let kept = if cfg.checkpoint_every > 1 {
                            t / cfg.checkpoint_every + cfg.checkpoint_every + 1
                        } else {
                            t
                        };
                        tape_bytes(n, b, kept, d)
                    };
                    if need > cfg.memory_budget {
                        row.skipped = Some(format!(
                            "needs about {:.1} GB of tape, over the {:.1} GB budget",
                            need as f64 / 1e9,
                            cfg.memory_budget as f64 / 1e9
                        ));
                        progress(&row);
                        rows.push(row);
                        continue;
                    }
                    // the whole configuration (its memory plan) and the part of it that is run
                    let full = Problem {
                        model: &model,
                        params: &params,
                        obs: &data.observations,
                        b,
                        t,
                        cfg: bench_filter(n),
                        prior: Prior::standard_normal(d),
                    };
                    let pr = Problem {
                        obs: &data.observations[..br * t * d],
                        b: br,
                        ..full.clone()
                    };
                    let spec = LossSpec {
                        labels: None,
                        w_mse: 0.0,
                        w_elbo: 1.0,
                        w_pl: 0.0,
                        batch: None,
                    };
                    let name = bk.name();
                    let err = |e: filter::FilterError| format!("{name} N={n} B={b}: {e}");
                    let group = |gs: usize| Problem {
                        obs: &data.observations[..gs * t * d],
                        b: gs,
                        ..pr.clone()
                    };
                    let steps = (n * br * t) as f64;
                    let repeats = cfg.repeats.max(1);
                    // buffers are allocated once per shape (the GPU path keeps them between calls,
                    // as in training): not part of the timed runs. The forward alone keeps no
                    // tape (filter::forward), so it has its own shape and groups.
                    // a configuration that fails (a buffer over the adapter's binding limit,
                    // a numerical failure) is reported in its row; the matrix goes on
                    let mut measure = || -> Result<(), String> {
                        // an untimed run at this N (one trajectory, two steps): the GPU path's
                        // kernels depend on N (per-trajectory workgroup widths), and one
                        // compiled on first use would otherwise be timed
                        let warm = Problem {
                            obs: &data.observations[..2 * d],
                            b: 1,
                            t: 2,
                            ..pr.clone()
                        };
                        filter::loss_and_grad(bk.as_mut(), &warm, &spec)
                            .map_err(|e| format!("{name} N={n} warm-up: {e}"))?;
                        reset_peak();
                        bk.set_keep_tape(false);
                        let gf = bk.max_trajectories(&full).clamp(1, b);
                        let set = bk.setup(&group(gf.min(br))).map_err(err);
                        bk.set_keep_tape(true);
                        set?;
                        let mut best_f = f64::INFINITY;
                        for _ in 0..repeats {
                            let t0 = Instant::now();
                            filter::forward(bk.as_mut(), &pr).map_err(err)?;
                            best_f = best_f.min(t0.elapsed().as_secs_f64());
                        }
                        row.forward_peak_rss = read_status("VmHWM:");
                        reset_peak();
                        let gs = bk.max_trajectories(&full).clamp(1, b);
                        bk.setup(&group(gs.min(br))).map_err(err)?;
                        if cpu_auto {
                            let plan =
                                crate::cpu::plan_memory(n * gs.min(br), d, t, 10, 4, cpu_budget);
                            row.checkpoint = Some((plan.k, plan.k2));
                        }
                        if cpu_auto || gpu_auto {
                            row.groups = Some(b.div_ceil(gs));
                            row.forward_groups = Some(b.div_ceil(gf));
                        }
                        let mut best_fb = f64::INFINITY;
                        for _ in 0..repeats {
                            bk.reset_stage_times();
                            let t0 = Instant::now();
                            filter::loss_and_grad(bk.as_mut(), &pr, &spec).map_err(err)?;
                            best_fb = best_fb.min(t0.elapsed().as_secs_f64());
                            row.stages = bk.stage_times();
                        }
                        row.forward_s = Some(best_f);
                        row.forward_steps_per_s = Some(steps / best_f);
                        row.fwd_bwd_s = Some(best_fb);
                        row.fwd_bwd_steps_per_s = Some(steps / best_fb);
                        row.peak_rss = read_status("VmHWM:");
                        Ok(())
                    };
                    if let Model::Nf(nf) = &model {
                        row.flops_per_step = Some(nf.matmul_flops());
                    }
                    if let Err(e) = measure() {
                        bk.set_keep_tape(true);
                        row.skipped = Some(format!("failed: {e}"));
                    }
                    progress(&row);
                    rows.push(row);
                }
            }
        }
    }
    Ok(rows)
}

/// The table with the GPU/CPU ratio of configurations measured on both, in this run.
pub fn table(rows: &[BenchRow]) -> String {
    let mut s = format!(
        "{:<28} {:>5} {:>8} {:>3} {:>13} {:>13} {:>9} {:>9} {:>10} {:>16}\n",
        "backend",
        "model",
        "N",
        "B",
        "fwd steps/s",
        "f+b steps/s",
        "gpu/cpu f",
        "gpu/cpu fb",
        "peak RSS",
        "plan"
    );
    for r in rows {
        if let Some(why) = &r.skipped {
            s += &format!(
                "{:<28} {:>5} {:>8} {:>3} skipped: {why}\n",
                r.backend,
                format!("{:?}", r.model).to_lowercase(),
                r.n,
                r.b
            );
            continue;
        }
        let cpu = rows.iter().find(|c| {
            c.backend.starts_with("cpu")
                && c.model == r.model
                && c.n == r.n
                && c.b == r.b
                && c.skipped.is_none()
        });
        let ratio = |g: Option<f64>, c: Option<f64>| match (g, c) {
            (Some(g), Some(c)) if !r.backend.starts_with("cpu") => format!("{:.2}", g / c),
            _ => "-".into(),
        };
        let (rf, rfb) = match cpu {
            Some(c) => (
                ratio(r.forward_steps_per_s, c.forward_steps_per_s),
                ratio(r.fwd_bwd_steps_per_s, c.fwd_bwd_steps_per_s),
            ),
            None => ("-".into(), "-".into()),
        };
        s += &format!(
            "{:<28} {:>5} {:>8} {:>3} {:>13.3e} {:>13.3e} {:>9} {:>9} {:>8.0}MB {:>16}\n",
            r.backend.chars().take(28).collect::<String>(),
            format!("{:?}", r.model).to_lowercase(),
            r.n,
            r.b,
            r.forward_steps_per_s.unwrap_or(f64::NAN),
            r.fwd_bwd_steps_per_s.unwrap_or(f64::NAN),
            rf,
            rfb,
            r.peak_rss.unwrap_or(0) as f64 / 1e6,
            plan_text(r)
        );
    }
    s
}

/// The CPU's peak f32 rate in GFLOP/s: threads x 32 flops per cycle (two 8-lane AVX2 FMA units)
/// x the clock /proc/cpuinfo reports; None where it reports none.
pub fn cpu_peak_gflops(threads: usize) -> Option<(f64, f64)> {
    let info = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let mhz: f64 = info
        .lines()
        .find(|l| l.starts_with("cpu MHz"))?
        .split(':')
        .nth(1)?
        .trim()
        .parse()
        .ok()?;
    Some((mhz / 1e3, threads as f64 * 32.0 * mhz / 1e3))
}

/// The arithmetic rate of rows with a flop count: GFLOP/s of the matrix products, and for CPU
/// rows the share of the CPU's peak (`cpu_peak_gflops`).
pub fn arithmetic(rows: &[BenchRow]) -> String {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let peak = cpu_peak_gflops(threads);
    let mut s = String::new();
    for r in rows.iter().filter(|r| r.skipped.is_none()) {
        let (Some((ff, ffb)), Some(f), Some(fb)) = (
            r.flops_per_step,
            r.forward_steps_per_s,
            r.fwd_bwd_steps_per_s,
        ) else {
            continue;
        };
        if s.is_empty() {
            s += &format!(
                "matrix arithmetic ({:.0} / {:.0} flop per particle-step forward / forward+backward)\n",
                ff, ffb
            );
        }
        let (gf, gfb) = (f * ff / 1e9, fb * ffb / 1e9);
        let share = match peak {
            Some((_, p)) if r.backend.starts_with("cpu") => {
                format!(
                    " ({:.1}% / {:.1}% of peak)",
                    100.0 * gf / p,
                    100.0 * gfb / p
                )
            }
            _ => String::new(),
        };
        s += &format!(
            "  {:<28} N={:<8} B={:<3} {:>6.1} / {:>6.1} GFLOP/s{share}\n",
            r.backend.chars().take(28).collect::<String>(),
            r.n,
            r.b,
            gf,
            gfb
        );
    }
    if let (false, Some((ghz, p))) = (s.is_empty(), peak) {
        s += &format!(
            "  CPU peak: {threads} threads x 32 flop/cycle (AVX2 FMA) x {ghz:.2} GHz = {p:.0} GFLOP/s\n"
        );
    }
    s
}

/// The memory plan of a row: checkpoint intervals (outer/inner) and trajectory groups
/// (forward alone / forward+backward), "-" when neither applies.
fn plan_text(r: &BenchRow) -> String {
    let mut parts = vec![];
    match r.checkpoint {
        Some((k, 1)) if k > 1 => parts.push(format!("ckpt {k}")),
        Some((k, k2)) if k > 1 => parts.push(format!("ckpt {k}/{k2}")),
        _ => {}
    }
    if let Some(g) = r.groups {
        let f = r.forward_groups.unwrap_or(g);
        if g > 1 || f > 1 {
            parts.push(format!("{f}/{g} groups"));
        }
    }
    if let Some(sb) = r.sampled_b {
        parts.push(format!("ran {sb} of {}", r.b));
    }
    if parts.is_empty() {
        "-".into()
    } else {
        parts.join(", ")
    }
}

/// One shipped kernel compiled from a cold cache (`sdpf bench --compile`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CompileRow {
    /// The model and kernel shapes it was compiled for.
    pub model: String,
    pub stage: String,
    /// Lines of the expanded WGSL source.
    pub lines: usize,
    /// Pipeline creation (naga's translation and the driver's own front end).
    pub create_s: f64,
    /// The first dispatch, submitted and waited for alone: llvmpipe compiles the kernel to
    /// machine code there, so on a software adapter this is the compile itself.
    pub first_dispatch_s: f64,
}

/// Compiles every kernel the default models run (the known model with both proposals, the
/// NF-DPF and the bootstrap DPF at dimension `d`, the maze DPF's stage) for the shapes this
/// adapter runs by default, or with `hardware` for a hardware GPU's shapes with subgroup
/// gradient sums (what the test suite also runs on lavapipe), timing each kernel's creation and
/// first dispatch. For a cold measurement the caller turns the driver's shader cache off before
/// the first GPU call (MESA_SHADER_CACHE_DISABLE=true on Mesa).
/// `only`: just the models whose name contains it.
pub fn kernel_compiles(
    adapter: Option<String>,
    d: usize,
    hardware: bool,
    only: Option<&str>,
    progress: &mut dyn FnMut(&CompileRow),
) -> Result<Vec<CompileRow>, String> {
    use crate::gpu::{GpuBackend, GpuContext, GpuOptions};
    let base = GpuOptions {
        adapter,
        ..Default::default()
    };
    let ctx = GpuContext::get(&base).map_err(|e| e.to_string())?;
    ctx.set_time_first_dispatches(true);
    let variants = if !hardware {
        vec![("default shapes", base.clone())]
    } else if ctx.has_subgroups() {
        vec![(
            "hardware shapes, subgroup sums",
            GpuOptions {
                hardware_shapes: true,
                subgroup_grads: Some(true),
                ..base.clone()
            },
        )]
    } else {
        return Err(format!(
            "{} has no subgroup operations: a hardware GPU's NF-DPF backward cannot be compiled \
             here",
            ctx.summary()
        ));
    };
    let mut rows = Vec::new();
    let mut take = |model: String, rows: &mut Vec<CompileRow>| {
        let seen = rows.len();
        for f in ctx.first_dispatches().iter().skip(seen) {
            let row = CompileRow {
                model: model.clone(),
                stage: f.stage.clone(),
                lines: f.lines,
                create_s: f.create_s,
                first_dispatch_s: f.first_s,
            };
            progress(&row);
            rows.push(row);
        }
    };
    let data = simulate(&LinearSpec {
        d,
        t: 3,
        trajectories: 2,
        seed: 1,
    });
    let states = data.full_states().map_err(|e| e.to_string())?;
    let mask = vec![true; 2 * 3];
    // every loss term, so the backward's kernels and loss_pl compile too
    let spec = LossSpec {
        labels: Some(crate::filter::Labels {
            states,
            mask: &mask,
        }),
        w_mse: 1.0,
        w_elbo: 1.0,
        w_pl: 1.0,
        batch: None,
    };
    for (vname, opts) in &variants {
        let models = [
            Model::Known(KnownLinear::paper(d, Proposal::Bootstrap)),
            Model::Known(KnownLinear::paper(d, Proposal::Optimal)),
            Model::Nf(NfDpf::new(NfDpfSpec::new(d, d))),
            Model::Nf(NfDpf::new(NfDpfSpec {
                bootstrap: true,
                ..NfDpfSpec::new(d, d)
            })),
        ];
        let wanted = |name: &str| only.is_none_or(|o| name.contains(o));
        for model in &models {
            if !wanted(&model.name()) {
                continue;
            }
            let params: Vec<f64> = match model {
                Model::Nf(nf) => nf.init_params(1).iter().map(|&v| v as f64).collect(),
                Model::Known(_) | Model::Custom(_) => vec![],
            };
            // one run, then two side by side (the run axis: its own kernels where the model
            // has parameters)
            for nr in [1, 2] {
                let mut gpu = GpuBackend::new(opts).map_err(|e| e.to_string())?;
                let runs = crate::filter::Runs {
                    model,
                    b: 2,
                    t: 3,
                    cfg: bench_filter(100),
                    runs: (0..nr)
                        .map(|r| crate::filter::Run {
                            params: &params,
                            obs: &data.observations,
                            prior: Prior::standard_normal(d),
                            seed: r as u64,
                            model: None,
                        })
                        .collect(),
                };
                let specs = vec![spec.clone(); nr];
                for r in filter::loss_and_grad_runs(&mut gpu, &runs, &specs)
                    .map_err(|e| e.to_string())?
                {
                    r.map_err(|e| e.to_string())?;
                }
                take(
                    format!("{}, {nr} run(s) ({vname})", model.name()),
                    &mut rows,
                );
            }
        }
        if wanted("maze DPF") {
            for nr in [1, 2] {
                maze_stage_once(opts, nr).map_err(|e| e.to_string())?;
                take(format!("maze DPF, {nr} run(s) ({vname})"), &mut rows);
            }
        }
    }
    Ok(rows)
}

/// The maze DPF's GPU stage forward and backward once for `nr` runs, on small made-up inputs.
fn maze_stage_once(opts: &crate::gpu::GpuOptions, nr: usize) -> Result<(), crate::gpu::GpuError> {
    use crate::gpu::maze::{MazeGpu, MazeStep};
    use crate::gpu::GpuError;
    use crate::maze::filter_model::{pos_norm, SeSlice};
    use crate::maze::model::{MazeNet, MazeNorm, ENC, IMG};
    let (b, n) = (2, 100);
    let rb = nr * b;
    let net = MazeNet::new();
    let p: Vec<f64> = net.init_params(1).iter().map(|&v| v as f64).collect();
    let norm = MazeNorm {
        pix_mean: vec![0.0; IMG],
        chan_std: [1.0; 3],
        pos_mean: [500.0, 250.0],
        pos_scale: 250.0,
        step_len: 30.0,
    };
    let se = SeSlice::of(&net).map_err(GpuError::Usage)?;
    let mut gpu = MazeGpu::new(opts)?;
    gpu.setup_runs(&se.layout, nr, b, n)?;
    let sp = se.params(&p).map_err(GpuError::Usage)?;
    gpu.set_params_runs(&vec![sp; nr], &vec![pos_norm(&norm); nr])?;
    let x_prev: Vec<f32> = (0..rb * n * 3).map(|i| (i % 97) as f32).collect();
    let anc: Vec<u32> = (0..rb * n).map(|i| (i % n) as u32).collect();
    let act: Vec<f32> = (0..rb).flat_map(|_| [10.0, 1.0, 0.1]).collect();
    let step = MazeStep {
        x_prev: &x_prev,
        anc: &anc,
        act: &act,
        oenc: &vec![0.5; rb * ENC],
    };
    let seeds: Vec<u64> = (0..nr as u64).collect();
    let traj0s = vec![0; nr];
    gpu.propose_weigh_runs(1, &seeds, &traj0s, &step, true)?;
    gpu.begin_backward()?;
    gpu.propose_weigh_bwd(&vec![1.0; rb * n])?;
    gpu.read_grads_runs()?;
    Ok(())
}

/// The compile table: one row per kernel, slowest first within each model.
pub fn compile_table(rows: &[CompileRow]) -> String {
    let mut s = String::from(
        "| model | kernel | WGSL lines | create (s) | first dispatch (s) |\n|---|---|---|---|---|\n",
    );
    let mut models: Vec<&str> = vec![];
    for r in rows {
        if !models.contains(&r.model.as_str()) {
            models.push(&r.model);
        }
    }
    for m in models {
        let mut rs: Vec<&CompileRow> = rows.iter().filter(|r| r.model == m).collect();
        rs.sort_by(|a, b| b.first_dispatch_s.total_cmp(&a.first_dispatch_s));
        for r in rs {
            s.push_str(&format!(
                "| {} | {} | {} | {:.2} | {:.2} |\n",
                r.model, r.stage, r.lines, r.create_s, r.first_dispatch_s
            ));
        }
    }
    let total: f64 = rows.iter().map(|r| r.create_s + r.first_dispatch_s).sum();
    s.push_str(&format!("\n{} kernels, {total:.1} s in all\n", rows.len()));
    s
}
