//! The `sdpf` command line.
use clap::{Args, Parser, Subcommand};
use sdpf::backend::{self, BackendArgs};
use sdpf::data::kalman;
use sdpf::data::linear::{self, LinearSpec};
use sdpf::data::Dataset;
use sdpf::filter::{self, FilterConfig, Prior, Problem};
use sdpf::model::{KnownLinear, Model, NfDpf, NfDpfSpec, Proposal};
use sdpf::train::{self, Method, ModelFile, TrainConfig};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "sdpf",
    version,
    about = "Semi-supervised differentiable particle filters (GPU and CPU paths)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
}

#[derive(Subcommand)]
enum Cmd {
    /// Simulate a dataset.
    #[command(subcommand)]
    Simulate(SimCmd),
    /// Exact Kalman filter of the paper's linear-Gaussian model on a dataset.
    Kalman(KalmanArgs),
    /// Run a particle filter on a dataset.
    Filter(FilterArgs),
    /// Train a DPF (DPF, SDPF-ELBO or SDPF-PL).
    #[command(args_override_self = true)]
    Train(TrainArgs),
    /// Adapters found, the one chosen, its limits and features.
    Info,
    /// Particle-steps per second, GPU path vs CPU path, with peak memory.
    Bench(BenchArgs),
    /// The paper's experiments.
    #[command(subcommand)]
    Experiment(ExperimentCmd),
    /// Render an environment to PNG.
    #[command(subcommand)]
    Render(RenderCmd),
}

#[derive(Args)]
struct BenchArgs {
    #[arg(long, value_delimiter = ',', value_enum, default_values = ["cpu", "gpu"])]
    backends: Vec<backend::BackendChoice>,
    #[arg(long, value_delimiter = ',', value_enum, default_values = ["known", "nf"])]
    models: Vec<sdpf::bench::BenchModel>,
    #[arg(long, value_delimiter = ',', default_values_t = [100usize, 1000, 10000, 100000, 1000000])]
    particles: Vec<usize>,
    #[arg(long, value_delimiter = ',', default_values_t = [1usize, 32])]
    batches: Vec<usize>,
    #[arg(long, default_value_t = 10)]
    dim: usize,
    #[arg(long, default_value_t = 100)]
    steps: usize,
    #[arg(long, default_value_t = 1)]
    repeats: usize,
    /// Skip configurations whose tape exceeds this many GB.
    #[arg(long, default_value_t = 8.0)]
    memory_gb: f64,
    /// Gradient checkpointing: keep every K-th step (0: all).
    #[arg(long, default_value_t = 0)]
    checkpoint_every: usize,
    #[arg(long)]
    adapter: Option<String>,
    /// Skip configurations with more than this many particle-steps (N x B x T) per run (0: none).
    #[arg(long, default_value_t = 0.0)]
    max_particle_steps: f64,
    /// Measure configurations over --max-particle-steps on their first S trajectories instead
    /// of skipping them (0: skip); the table marks them "ran S of B".
    #[arg(long, default_value_t = 0)]
    sample_trajectories: usize,
    /// Time each GPU stage with timestamp queries (printed and written to the JSON).
    #[arg(long)]
    profile: bool,
    #[arg(long, default_value = "results/bench.json")]
    out: PathBuf,
    /// Training trajectories of the maze row (--models maze; the paper's split has 900).
    #[arg(long, default_value_t = 900)]
    maze_trajectories: usize,
    /// Particles of the maze row.
    #[arg(long, default_value_t = 100)]
    maze_particles: usize,
    /// Instead of throughput: compile every kernel of the default models (at --dim) with the
    /// driver's shader cache off and print each one's time (BENCHMARKS.md, "Kernel compile
    /// times"); the JSON goes to <out>_compile.json.
    #[arg(long)]
    compile: bool,
    /// With --compile: a hardware GPU's kernel shapes, with the NF-DPF backward's subgroup
    /// sums (on lavapipe these compile for minutes).
    #[arg(long, requires = "compile")]
    hardware_shapes: bool,
    /// With --compile: only the models whose name contains this text (e.g. maze, nf-dpf,
    /// known-linear).
    #[arg(long, requires = "compile")]
    compile_only: Option<String>,
}

/// `<out's stem>_<what>.json` beside `out`: the bench's other tables.
fn beside(out: &std::path::Path, what: &str) -> PathBuf {
    out.with_file_name(format!(
        "{}_{what}.json",
        out.file_stem().and_then(|s| s.to_str()).unwrap_or("bench")
    ))
}

fn cmd_bench_compile(a: &BenchArgs) -> Result<(), String> {
    // before the first GPU call: Mesa reads it when the device is created. A cold cache is
    // what a new user's machine and every fresh CI machine compile with.
    std::env::set_var("MESA_SHADER_CACHE_DISABLE", "true");
    let rows = sdpf::bench::kernel_compiles(
        a.adapter.clone(),
        a.dim,
        a.hardware_shapes,
        a.compile_only.as_deref(),
        &mut |r| {
            eprintln!(
                "{}: {} ({} lines) created in {:.2} s, first dispatch {:.2} s",
                r.model, r.stage, r.lines, r.create_s, r.first_dispatch_s
            )
        },
    )?;
    println!(
        "{}",
        sdpf::gpu::adapter_summary_for(&sdpf::gpu::GpuOptions {
            adapter: a.adapter.clone(),
            ..Default::default()
        })
        .map_err(|e| e.to_string())?
    );
    print!("{}", sdpf::bench::compile_table(&rows));
    ensure_parent(&a.out)?;
    let p = beside(&a.out, "compile");
    let json = serde_json::json!({"dim": a.dim, "hardware_shapes": a.hardware_shapes,
        "rows": rows, "version": env!("CARGO_PKG_VERSION")});
    std::fs::write(&p, serde_json::to_string_pretty(&json).unwrap())
        .map_err(|e| format!("{}: {e}", p.display()))?;
    println!("wrote {}", p.display());
    Ok(())
}

fn cmd_bench(a: &BenchArgs) -> Result<(), String> {
    if a.compile {
        return cmd_bench_compile(a);
    }
    if a.particles.contains(&0) || a.batches.contains(&0) || a.steps == 0 || a.dim == 0 {
        return Err("--particles, --batches, --steps and --dim must all be at least 1".into());
    }
    let cfg = sdpf::bench::BenchConfig {
        backends: a.backends.clone(),
        models: a.models.clone(),
        particles: a.particles.clone(),
        batches: a.batches.clone(),
        d: a.dim,
        t: a.steps,
        repeats: a.repeats,
        memory_budget: (a.memory_gb * 1e9) as u64,
        checkpoint_every: a.checkpoint_every,
        profile: a.profile,
        max_particle_steps: a.max_particle_steps as u64,
        sample_trajectories: a.sample_trajectories,
    };
    ensure_parent(&a.out)?;
    // the JSON is rewritten after every configuration, so a long run that is stopped keeps
    // what it measured ("complete": false until the end)
    let write = |rows: &[sdpf::bench::BenchRow], complete: bool| {
        let json = serde_json::json!({"config": cfg, "rows": rows, "complete": complete,
            "version": env!("CARGO_PKG_VERSION")});
        std::fs::write(&a.out, serde_json::to_string_pretty(&json).unwrap())
            .map_err(|e| format!("{}: {e}", a.out.display()))
    };
    let mut done: Vec<sdpf::bench::BenchRow> = vec![];
    let mut write_err = None;
    let rows = sdpf::bench::run(&cfg, a.adapter.clone(), &mut |r| {
        done.push(r.clone());
        if let Err(e) = write(&done, false) {
            write_err.get_or_insert(e);
        }
        eprintln!(
            "{} {:?} N={} B={}: {}",
            r.backend,
            r.model,
            r.n,
            r.b,
            match (&r.skipped, r.forward_steps_per_s, r.fwd_bwd_steps_per_s) {
                (Some(w), _, _) => format!("skipped ({w})"),
                (_, Some(f), Some(fb)) => format!("forward {f:.3e}/s, forward+backward {fb:.3e}/s"),
                _ => String::new(),
            }
        );
        if !r.stages.is_empty() {
            let total: f64 = r.stages.iter().map(|s| s.1).sum();
            let parts: Vec<String> = r
                .stages
                .iter()
                .map(|(s, sec, c)| format!("{s} {:.1} ms ({c})", sec * 1e3))
                .collect();
            eprintln!(
                "    device time of forward+backward {:.1} ms: {}",
                total * 1e3,
                parts.join(", ")
            );
        }
    })?;
    if let Some(e) = write_err {
        return Err(e);
    }
    if !rows.is_empty() {
        println!("{}", sdpf::bench::table(&rows));
        print!("{}", sdpf::bench::arithmetic(&rows));
        write(&rows, true)?;
    }
    if a.models.contains(&sdpf::bench::BenchModel::Maze) {
        // one row per path asked for (auto: the GPU path where there is an adapter)
        let mut paths: Vec<bool> = vec![];
        for b in &a.backends {
            let gpu = match b {
                sdpf::backend::BackendChoice::Cpu => false,
                sdpf::backend::BackendChoice::Gpu => true,
                sdpf::backend::BackendChoice::Auto => sdpf::gpu::adapter_summary().is_ok(),
            };
            if !paths.contains(&gpu) {
                paths.push(gpu);
            }
        }
        let mut maze_rows = vec![];
        for gpu in paths {
            let m = sdpf::maze::bench::run(a.maze_trajectories, a.steps, a.maze_particles, gpu)?;
            println!("{}", sdpf::maze::bench::summary(&m));
            if !m.parts.is_empty() {
                print!("{}", sdpf::maze::bench::parts_table(&m));
            }
            maze_rows.push(m);
        }
        let p = beside(&a.out, "maze");
        std::fs::write(&p, serde_json::to_string_pretty(&maze_rows).unwrap())
            .map_err(|e| format!("{}: {e}", p.display()))?;
        println!("wrote {}", p.display());
    }
    if !rows.is_empty() {
        println!("wrote {}", a.out.display());
    }
    Ok(())
}

#[derive(Subcommand)]
enum ExperimentCmd {
    /// Experiment 1: DPF vs SDPF-PL vs SDPF-ELBO on the linear-Gaussian model over labelled ratios.
    Linear(ExpLinearArgs),
    /// Experiment 2: robot localisation in a maze from images and odometry, five methods.
    Maze(ExpMazeArgs),
}

#[derive(Args, Default)]
struct ExpMazeArgs {
    #[arg(long, value_enum)]
    preset: Option<MazePreset>,
    /// Bundled maze: nav01, nav02 or nav03.
    #[arg(long)]
    maze: Option<String>,
    /// A data file from `sdpf simulate maze` instead of simulating (split by --split).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Train, validation and test trajectories (or proportions of --data), e.g. 900,100,1000.
    #[arg(long, value_delimiter = ',')]
    split: Option<Vec<usize>>,
    /// Steps per simulated trajectory.
    #[arg(long)]
    steps: Option<usize>,
    /// Labelled ratios in (0, 1], e.g. 0.001,0.01,1.
    #[arg(long, value_delimiter = ',')]
    ratios: Option<Vec<f64>>,
    /// Number of seeds (0, 1, ..., n-1): initialisation, label set, filter noise, batch order.
    #[arg(long)]
    seeds: Option<u64>,
    #[arg(long, value_delimiter = ',', value_enum)]
    methods: Option<Vec<sdpf::maze::train::MazeMethod>>,
    /// Candidate lambdas, chosen per method and ratio by validation position RMSE.
    #[arg(long, value_delimiter = ',')]
    lambdas: Option<Vec<f64>>,
    /// Particles per trajectory.
    #[arg(long)]
    particles: Option<usize>,
    /// Training epochs (passes over the training trajectories).
    #[arg(long)]
    epochs: Option<usize>,
    /// Particles of the test evaluation (default: --particles), e.g. 1000 to evaluate filters
    /// trained with 100 as the field does.
    #[arg(long)]
    test_particles: Option<usize>,
    /// Adam learning rate.
    #[arg(long)]
    lr: Option<f64>,
    /// Weight of the auto-encoder loss (methods with AE).
    #[arg(long)]
    ae_weight: Option<f64>,
    /// Dropout rate on the image encoder's flattened features while training.
    #[arg(long)]
    dropout: Option<f64>,
    /// Train on random subsequences of L steps (drawn anew each epoch) started around the
    /// true pose; 0: whole trajectories from global localisation.
    #[arg(long, value_name = "L")]
    window: Option<usize>,
    /// Standard deviations x,y,heading of a subsequence's initial particles.
    #[arg(long, value_delimiter = ',', value_name = "SX,SY,SH")]
    window_init_std: Option<Vec<f32>>,
    /// Adam steps of measurement-model pretraining on (image, pose) pairs first.
    #[arg(long, value_name = "STEPS")]
    pretrain_steps: Option<usize>,
    /// Supervise with the negative log of a Gaussian mixture over the particles (standard
    /// deviations position,heading) instead of the MSE of the estimate.
    #[arg(long, value_delimiter = ',', value_name = "SP,SH")]
    nll_std: Option<Vec<f64>>,
    /// Cosine decay of the learning rate to this value over the training.
    #[arg(long)]
    lr_min: Option<f64>,
    /// Scale of the measurement log-likelihood (a temperature on the weights; 1: Wen et al.'s).
    #[arg(long)]
    loglik_scale: Option<f64>,
    /// cpu, or gpu: the filter's per-particle stage (motion, state encoder, cosine
    /// likelihood and their backward) on the GPU path, the rest on the CPU.
    #[arg(long, value_enum, default_value = "cpu")]
    backend: MazeBackend,
    /// Train up to K consecutive unfinished runs side by side, one thread each; each run's
    /// result is the same as alone. On the GPU path the K runs step through training together:
    /// one multi-run dispatch of the per-particle stage per filter step for all of them (the
    /// image encoder and decoder and the CPU-side stages per run); a finished run drops out.
    /// On lavapipe this is slower than K = 1 (BENCHMARKS.md, "Maze DPF").
    #[arg(long, value_name = "K", default_value_t = 1)]
    batch_runs: usize,
    /// Output folder; a sweep started again with the same folder resumes.
    #[arg(long, default_value = "results/maze")]
    out: PathBuf,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum MazePreset {
    /// About 10 minutes on a 2-core CPU: 150/20/100 trajectories, 50 particles, ratios 1% and
    /// 100%, one seed, lambda 0.1, 8 epochs.
    Default,
    /// The paper's setting: 900/100/1000 x 100 steps, 100 particles, seven ratios, 20 seeds.
    Paper,
}

#[derive(Clone, Copy, Default, clap::ValueEnum)]
enum MazeBackend {
    #[default]
    Cpu,
    Gpu,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum Preset {
    /// Reduced: d = 10, seven ratios, three seeds, five lambdas, 231 runs; under 15 minutes
    /// on 2 free cores (EXPERIMENTS.md, "The default").
    Default,
    /// The paper's full setting: d = 10, 5, 2; seven ratios; lambda 1e3..1e-6; 20 seeds.
    Paper,
}

#[derive(Args, Default, Clone)]
struct ExpLinearArgs {
    #[arg(long, value_enum)]
    preset: Option<Preset>,
    /// State dimensions, e.g. 10,5,2.
    #[arg(long, value_delimiter = ',')]
    dims: Option<Vec<usize>>,
    /// Labelled ratios in (0, 1], e.g. 0.001,0.01,0.1,1.
    #[arg(long, value_delimiter = ',')]
    ratios: Option<Vec<f64>>,
    /// Number of seeds (0, 1, ..., n-1): each a new data set, initialisation and filter noise.
    #[arg(long)]
    seeds: Option<u64>,
    #[arg(long, value_delimiter = ',', value_enum)]
    methods: Option<Vec<Method>>,
    /// Candidate lambdas, chosen per method and ratio by validation RMSE.
    #[arg(long, value_delimiter = ',')]
    lambdas: Option<Vec<f64>>,
    #[arg(long)]
    particles: Option<usize>,
    #[arg(long)]
    iterations: Option<usize>,
    #[arg(long)]
    lr: Option<f64>,
    /// Hidden widths of every coupling layer's network, e.g. 32 (default) or 16,16.
    #[arg(long, value_delimiter = ',')]
    hidden: Option<Vec<usize>>,
    /// Scale each run's gradient down to this norm when longer (0: off; default: 10).
    #[arg(long)]
    clip: Option<f64>,
    /// Ramp each run's learning rate up over its first this many iterations (default: 50 in
    /// the paper preset, 20 in the default).
    #[arg(long)]
    warmup: Option<usize>,
    /// Training trajectories per mini-batch of each run (0: all 30; default: 8 in the default,
    /// all in the paper preset).
    #[arg(long)]
    batch: Option<usize>,
    /// Stop the gradient through the particles' states every this many steps (truncated
    /// backpropagation through time; 0: the whole chain; default: 10 in the
    /// default, 0 in the paper preset).
    #[arg(long)]
    bptt: Option<usize>,
    /// Output folder; a sweep started again with the same folder resumes.
    #[arg(long, default_value = "results/linear")]
    out: PathBuf,
    /// Train up to K runs of one state dimension side by side: on the GPU path one batched pass
    /// per iteration fills the device with all K models (each run's result is the same as
    /// alone); on the CPU path they run one after another. Default: 16 on a hardware GPU, 1 on
    /// a software adapter (lavapipe: measured slower batched, EXPERIMENTS.md) and the CPU path.
    #[arg(long, value_name = "K")]
    batch_runs: Option<usize>,
    /// Train only the K-th of N disjoint slices of the runs (run i belongs to slice
    /// i mod N + 1) into --out, e.g. one slice per Slurm array task; then merge with
    /// --report-only. A shard writes runs/ only, no report.
    #[arg(long, value_name = "K/N", value_parser = sdpf::experiment::linear::Shard::parse)]
    shard: Option<sdpf::experiment::linear::Shard>,
    /// Train nothing: write the report (results.json, summary.md, figures) over the finished
    /// runs in --out, e.g. after the shards of a sweep have run. Give the sweep's own flags.
    #[arg(long, conflicts_with = "shard")]
    report_only: bool,
    #[command(flatten)]
    backend: BackendArgs,
}

#[derive(Subcommand)]
enum RenderCmd {
    /// The maze from above with a trajectory, and a strip of its clean and noisy views.
    Maze(sdpf::maze::cli::RenderMazeArgs),
}

#[derive(Subcommand)]
enum SimCmd {
    /// The paper's linear-Gaussian model.
    Linear(SimLinearArgs),
    /// Robot trajectories in a maze with first-person images and odometry.
    Maze(sdpf::maze::cli::SimulateMazeArgs),
}

#[derive(Args)]
struct SimLinearArgs {
    #[arg(long, default_value_t = 10)]
    dim: usize,
    #[arg(long, default_value_t = 100)]
    steps: usize,
    #[arg(long, default_value_t = 50)]
    trajectories: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output JSON file.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct KalmanArgs {
    #[arg(long)]
    data: PathBuf,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum ProposalArg {
    Bootstrap,
    Optimal,
}

#[derive(Args)]
struct FilterArgs {
    /// `known-linear` (the paper's model with its true parameters) or a model JSON file.
    #[arg(long, default_value = "known-linear")]
    model: String,
    #[arg(long)]
    data: PathBuf,
    #[arg(long, default_value_t = 1000)]
    particles: usize,
    /// Proposal of the known model.
    #[arg(long, value_enum, default_value = "bootstrap")]
    proposal: ProposalArg,
    #[arg(long, default_value_t = 0.5)]
    kappa: f64,
    #[arg(long, default_value_t = 1.0)]
    alpha: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write the filtering means per trajectory and step and the per-step log-likelihood
    /// increments to this file: .json, .csv or .npy by its extension (README.md).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write the weighted particle clouds of the --particle-steps to this file (.json, .csv or
    /// .npy; CPU path).
    #[arg(long, requires = "particle_steps")]
    particles_out: Option<PathBuf>,
    /// The 0-based steps whose clouds --particles-out writes, e.g. 0,10,99.
    #[arg(long, value_delimiter = ',')]
    particle_steps: Vec<usize>,
    #[command(flatten)]
    backend: BackendArgs,
}

#[derive(Args)]
struct TrainArgs {
    /// Training data set (default: the paper's linear-Gaussian data simulated with --seed). Its
    /// present states are the labels; null (unlabelled) steps feed only the unsupervised term.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Validation data set (default: the training file's trajectories split 3:1:1 into
    /// training, validation and test). Without labels, the best parameters are chosen by -ELBO.
    #[arg(long)]
    valid: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "sdpf-elbo")]
    method: Method,
    /// Keep this fraction of the training data's labels (its present states), drawn once per
    /// --seed, in (0, 1]; 1 keeps them all.
    #[arg(long, default_value_t = 1.0)]
    ratio: f64,
    #[arg(long, default_value_t = 1.0)]
    lambda: f64,
    // The defaults are the d = 10 study's (EXPERIMENTS.md, "Training at d = 10 with every step
    // labelled", row 15: 1.06 times the Kalman filter's RMSE with every step labelled).
    #[arg(long, default_value_t = 300)]
    iterations: usize,
    #[arg(long, default_value_t = 64)]
    particles: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = 0.005)]
    lr: f64,
    /// Trajectories per mini-batch (0: all training trajectories).
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Scale each gradient down to at most this Euclidean norm (0: never). The gradient through
    /// the particle filter has rare spikes 1e3-1e8 times its usual norm (EXPERIMENTS.md).
    #[arg(long, default_value_t = 10.0)]
    clip: f64,
    /// Ramp the learning rate up linearly over the first this many iterations (0: none).
    #[arg(long, default_value_t = 50)]
    warmup: usize,
    /// Stop the gradient through the particles' states every this many steps (truncated
    /// backpropagation through time; 0: the whole chain).
    #[arg(long, default_value_t = 0)]
    bptt: usize,
    #[arg(long, default_value_t = 10)]
    val_every: usize,
    #[arg(long, default_value_t = 0)]
    patience: usize,
    #[arg(long, default_value_t = 0.5)]
    kappa: f64,
    #[arg(long, default_value_t = 0.5)]
    alpha: f64,
    /// State dimension of the simulated data (when --data is not given).
    #[arg(long, default_value_t = 10)]
    dim: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Learnable bootstrap DPF instead of the NF-DPF.
    #[arg(long)]
    bootstrap: bool,
    /// Result JSON.
    #[arg(long, default_value = "results/train/result.json")]
    out: PathBuf,
    /// Where to save the trained model.
    #[arg(long)]
    model_out: Option<PathBuf>,
    /// Read settings from this TOML file: every flag of `sdpf train` is a key (`lr = 0.003`,
    /// `data = "train.csv"`); flags on the command line override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print the effective configuration as TOML (usable as --config) and exit.
    #[arg(long)]
    print_config: bool,
    #[command(flatten)]
    backend: BackendArgs,
}

/// The `sdpf train` flags that are not settings (never read from or written to a config).
const NOT_SETTINGS: [&str; 3] = ["config", "print-config", "help"];

/// The arguments of `sdpf train` with the keys of its --config file put before the command
/// line's own (later occurrences override), and the effective settings as a TOML table.
fn train_command_line(argv: Vec<std::ffi::OsString>) -> Result<(TrainArgs, toml::Table), String> {
    use clap::{CommandFactory, FromArgMatches};
    let first = Cli::try_parse_from(&argv).map_err(|e| e.to_string())?;
    let Some(Cmd::Train(a)) = first.cmd else {
        unreachable!("called for `sdpf train`")
    };
    let at = argv.iter().position(|s| s == "train").unwrap_or(1);
    let mut full: Vec<std::ffi::OsString> = argv[..=at].to_vec();
    if let Some(cfg) = &a.config {
        let f = cfg.display();
        let text = std::fs::read_to_string(cfg).map_err(|e| format!("{f}: {e}"))?;
        let table: toml::Table = text
            .parse()
            .map_err(|e| format!("{f}: not valid TOML: {e}"))?;
        let cmd = Cli::command();
        let train_cmd = cmd.find_subcommand("train").unwrap();
        let longs: Vec<&str> = train_cmd
            .get_arguments()
            .filter_map(|x| x.get_long())
            .filter(|l| !NOT_SETTINGS.contains(l))
            .collect();
        for (key, value) in &table {
            let flag = key.replace('_', "-");
            if !longs.contains(&flag.as_str()) {
                return Err(format!(
                    "{f}: unknown key `{key}`; the keys are the flags of `sdpf train`: {}",
                    longs.join(", ")
                ));
            }
            let text = match value {
                toml::Value::Boolean(true) => {
                    full.push(format!("--{flag}").into());
                    continue;
                }
                toml::Value::Boolean(false) => continue,
                toml::Value::String(v) => v.clone(),
                toml::Value::Integer(v) => v.to_string(),
                toml::Value::Float(v) => v.to_string(),
                other => {
                    return Err(format!(
                        "{f}: key `{key}` is {other}; expected a string, number or boolean"
                    ))
                }
            };
            full.push(format!("--{flag}={text}").into());
        }
    }
    full.extend(argv[at + 1..].iter().cloned());
    let m = Cli::command()
        .try_get_matches_from(&full)
        .map_err(|e| match &a.config {
            Some(c) => format!(
                "{} (with the settings of {})",
                e.to_string().trim_end(),
                c.display()
            ),
            None => e.to_string(),
        })?;
    let cli = Cli::from_arg_matches(&m).map_err(|e| e.to_string())?;
    let Some(Cmd::Train(a)) = cli.cmd else {
        unreachable!()
    };
    let tm = m.subcommand_matches("train").unwrap();
    let cmd = Cli::command();
    let mut settings = toml::Table::new();
    for arg in cmd.find_subcommand("train").unwrap().get_arguments() {
        let (Some(long), id) = (arg.get_long(), arg.get_id().as_str()) else {
            continue;
        };
        if NOT_SETTINGS.contains(&long) {
            continue;
        }
        let Some(raw) = tm.get_raw(id) else {
            continue;
        };
        let vals: Vec<String> = raw.map(|v| v.to_string_lossy().into_owned()).collect();
        let Some(v) = vals.last() else { continue };
        let value = if matches!(arg.get_action(), clap::ArgAction::SetTrue) {
            toml::Value::Boolean(v == "true")
        } else if let Ok(i) = v.parse::<i64>() {
            toml::Value::Integer(i)
        } else if let Ok(x) = v.parse::<f64>() {
            toml::Value::Float(x)
        } else {
            toml::Value::String(v.clone())
        };
        settings.insert(long.to_string(), value);
    }
    Ok((a, settings))
}

fn load_data(path: &std::path::Path) -> Result<Dataset, String> {
    Dataset::load(path).map_err(|e| e.to_string())
}

fn paper_model_for(data: &Dataset, proposal: Proposal) -> Result<KnownLinear, String> {
    if data.d != data.m {
        return Err(format!("{}: the paper's linear model needs state and observation dimensions equal, got d = {} and m = {}", data.name, data.d, data.m));
    }
    Ok(KnownLinear::paper(data.m, proposal))
}

fn cmd_simulate_linear(a: &SimLinearArgs) -> Result<(), String> {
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

fn cmd_kalman(a: &KalmanArgs) -> Result<(), String> {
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

fn cmd_filter(a: &FilterArgs) -> Result<(), String> {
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
    let mut bk = backend::make_for(&a.backend, false, Some(work))?;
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

fn ensure_parent(p: &std::path::Path) -> Result<(), String> {
    if let Some(dir) = p.parent() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        }
    }
    Ok(())
}

fn cmd_train(a: &TrainArgs, settings: &toml::Table) -> Result<(), String> {
    if a.print_config {
        print!("{}", toml::to_string(settings).map_err(|e| e.to_string())?);
        return Ok(());
    }
    let data = match &a.data {
        Some(p) => load_data(p)?,
        None => linear::simulate(&LinearSpec {
            d: a.dim,
            seed: a.seed,
            ..Default::default()
        }),
    };
    let data_name = a
        .data
        .as_ref()
        .map(|p| p.display().to_string())
        .unwrap_or_else(|| data.name.clone());
    if data.states.is_none() {
        return Err(format!(
            "{data_name}: no `states`: training needs the state dimension, so label at least \
             one step (the other steps may be null)"
        ));
    }
    train::training_labels(&data, a.ratio, 0)?;
    if a.particles == 0 {
        return Err("--particles must be at least 1, got 0".into());
    }
    let (tr, va, te) = match &a.valid {
        Some(vp) => {
            let va = load_data(vp)?;
            if va.m != data.m || (va.states.is_some() && va.d != data.d) {
                return Err(format!(
                    "{}: dimensions (state d, observation m) = ({}, {}), the training data {} has ({}, {})",
                    vp.display(),
                    va.d,
                    va.m,
                    data_name,
                    data.d,
                    data.m
                ));
            }
            (data.clone(), va, None)
        }
        None => {
            let mut parts = data.split(&[3, 1, 1]);
            if parts.iter().any(|p| p.n_traj == 0) {
                return Err(format!(
                    "{} has {} trajectories: too few for a 3:1:1 train/validation/test split \
                     (give --valid to validate on another file)",
                    data_name, data.n_traj
                ));
            }
            let te = parts.pop();
            let va = parts.pop().unwrap();
            (parts.pop().unwrap(), va, te)
        }
    };
    let (tr, va) = (&tr, &va);
    let mut spec = NfDpfSpec::new(data.d, data.m);
    spec.bootstrap = a.bootstrap;
    let model = Model::Nf(NfDpf::new(spec));
    let Model::Nf(nf) = &model else {
        unreachable!()
    };
    let p0: Vec<f64> = nf.init_params(a.seed).iter().map(|&v| v as f64).collect();
    // the initial particles: uniform over the box of the labelled training states (of the whole
    // file where the training part has none)
    let labelled = if tr.n_labels() > 0 {
        tr.present_states()
    } else {
        data.present_states()
    };
    let prior = if labelled.is_empty() {
        println!(
            "{data_name} has no labels: the initial particles are standard normal in each \
             state coordinate"
        );
        Prior::standard_normal(data.d)
    } else {
        Prior::uniform_box(&labelled, data.d)
    };
    let metric = train::ValMetric::of(va);
    if metric == train::ValMetric::NegElbo {
        println!(
            "the validation data has no labels: the best parameters are chosen by the \
             unsupervised objective (-ELBO per trajectory) instead of the validation RMSE"
        );
    }
    let cfg = TrainConfig {
        method: a.method,
        ratio: a.ratio,
        lambda: a.lambda,
        iterations: a.iterations,
        lr: a.lr,
        batch: a.batch,
        filter: FilterConfig {
            n: a.particles,
            kappa: a.kappa,
            alpha: a.alpha,
            seed: a.seed,
            pl_block: 10,
        },
        val_every: a.val_every,
        patience: a.patience,
        seed: a.seed,
        clip: a.clip,
        warmup: a.warmup,
        bptt: a.bptt,
        ..Default::default()
    };
    let mut bk = backend::make(&a.backend, false)?;
    let bar = indicatif::ProgressBar::new(a.iterations as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} iterations, {elapsed} (left {eta}) {msg}",
        )
        .unwrap(),
    );
    let mut last_val = f64::NAN;
    let t0 = std::time::Instant::now();
    let res = train::train(
        bk.as_mut(),
        &model,
        p0,
        tr,
        va,
        &prior,
        &cfg,
        &mut |it, loss, val| {
            if let Some(v) = val {
                last_val = v;
            }
            bar.set_position(it as u64);
            bar.set_message(format!(
                "loss {loss:.4} val {} {last_val:.4}",
                metric.name()
            ));
        },
    )
    .map_err(|e| e.to_string())?;
    bar.finish();
    for r in &res.recoveries {
        eprintln!("warning: numerical failure during training, recovered: {r}");
    }
    let secs = t0.elapsed().as_secs_f64();
    let test_cfg = FilterConfig {
        seed: a.seed + 12345,
        ..cfg.filter.clone()
    };
    let test_rmse = match &te {
        Some(te) if te.n_labels() > 0 => Some(
            train::evaluate(bk.as_mut(), &model, &res.best_params, te, &prior, &test_cfg)
                .map_err(|e| e.to_string())?,
        ),
        _ => None,
    };
    let test_text = match (&te, test_rmse) {
        (_, Some(r)) => format!("test RMSE {r:.4}"),
        (Some(_), None) => "no test RMSE (the test part has no labels)".to_string(),
        (None, None) => "no test set (--valid given)".to_string(),
    };
    println!(
        "{} ratio {} lambda {}: validation {} {:.4} -> {:.4} (best at iteration {}), {}, {} labels, {:.1} s on {}",
        a.method.name(),
        a.ratio,
        a.lambda,
        metric.name(),
        res.initial_val_rmse,
        res.best_val_rmse,
        res.best_iter,
        test_text,
        res.labels,
        secs,
        bk.name()
    );
    ensure_parent(&a.out)?;
    let out = serde_json::json!({
        "method": a.method.name(), "ratio": a.ratio, "lambda": a.lambda, "config": cfg,
        "dataset": data.name, "backend": bk.name(), "seconds": secs,
        "initial_val_rmse": res.initial_val_rmse, "best_val_rmse": res.best_val_rmse, "best_iter": res.best_iter,
        "test_rmse": test_rmse, "labels": res.labels, "val_metric": metric, "curve": res.curve, "recoveries": res.recoveries, "clipped": res.clipped,
        "version": env!("CARGO_PKG_VERSION"),
    });
    sdpf::data::estimates::write_atomic(
        &a.out,
        serde_json::to_string_pretty(&out).unwrap().as_bytes(),
    )?;
    println!("wrote {}", a.out.display());
    if let Some(mp) = &a.model_out {
        ensure_parent(mp)?;
        let mut data_records = vec![];
        if let Some(p) = &a.data {
            data_records.push(train::DataRecord::of("train", p, &data)?);
        }
        if let Some(p) = &a.valid {
            data_records.push(train::DataRecord::of("valid", p, va)?);
        }
        let mf = ModelFile {
            format: train::MODEL_FORMAT,
            layout: model.layout(),
            model: model.clone(),
            params: res.best_params.clone(),
            provenance: Some(train::Provenance {
                sdpf_version: env!("CARGO_PKG_VERSION").into(),
                command: std::env::args().collect(),
                settings: serde_json::to_value(settings).map_err(|e| e.to_string())?,
                data: data_records,
                metrics: serde_json::json!({
                    "val_metric": metric, "initial_val": res.initial_val_rmse,
                    "best_val": res.best_val_rmse, "best_iter": res.best_iter,
                    "test_rmse": test_rmse, "labels": res.labels,
                    "iterations_run": res.iterations_run,
                }),
            }),
        };
        mf.save(mp)?;
        println!("wrote {}", mp.display());
    }
    Ok(())
}

fn cmd_experiment_linear(a: &ExpLinearArgs) -> Result<(), String> {
    use sdpf::experiment::linear::{run_sweep_with, LinearConfig, SweepOptions};
    let preset = a.preset.unwrap_or(Preset::Default);
    let mut cfg = match preset {
        Preset::Default => LinearConfig::reduced(),
        Preset::Paper => LinearConfig::paper(),
    };
    if let Some(v) = &a.dims {
        cfg.dims = v.clone();
    }
    if let Some(v) = &a.ratios {
        cfg.ratios = v.clone();
    }
    if let Some(n) = a.seeds {
        cfg.seeds = (0..n).collect();
    }
    if let Some(v) = &a.methods {
        cfg.methods = v.clone();
    }
    if let Some(v) = &a.lambdas {
        cfg.lambdas = v.clone();
    }
    if let Some(v) = a.particles {
        cfg.particles = v;
    }
    if let Some(v) = a.iterations {
        cfg.iterations = v;
    }
    if let Some(v) = a.lr {
        cfg.lr = v;
    }
    if let Some(v) = &a.hidden {
        cfg.hidden = v.clone();
    }
    if let Some(v) = a.clip {
        cfg.clip = v;
    }
    if let Some(v) = a.warmup {
        cfg.warmup = v;
    }
    if let Some(v) = a.batch {
        cfg.batch = v;
    }
    if let Some(v) = a.bptt {
        cfg.bptt = v;
    }
    cfg.validate()?;
    if matches!(preset, Preset::Default) && cfg == LinearConfig::reduced() && !a.report_only {
        let (r, p) = (LinearConfig::reduced(), LinearConfig::paper());
        println!(
            "the default: Experiment 1 at d = 10, reduced from the paper preset to under 15 \
             minutes on 2 free cores ({} of {} seeds, {} of {} lambdas, N = {} of {}, {} of up to \
             {} iterations on mini-batches of {} trajectories; EXPERIMENTS.md, \"The default\")",
            r.seeds.len(),
            p.seeds.len(),
            r.lambdas.len(),
            p.lambdas.len(),
            r.particles,
            p.particles,
            r.iterations,
            p.iterations,
            r.batch
        );
    }
    let total = match a.shard {
        Some(sh) => (0..cfg.runs().len()).filter(|&i| sh.owns(i)).count(),
        None => cfg.runs().len(),
    };
    let (batch_runs, workers) = if a.report_only {
        println!(
            "experiment linear: report over the finished runs of {} in {}",
            total,
            a.out.display()
        );
        (1, 1)
    } else {
        let bk = backend::make(&a.backend, false)?;
        let k = match a.batch_runs {
            Some(k) => k,
            None if bk.has_run_axis() && !backend::software_adapter(&a.backend) => {
                sdpf::experiment::linear::GPU_BATCH_RUNS
            }
            None => 1,
        };
        let slice = a
            .shard
            .map(|sh| format!(" (shard {}/{})", sh.k, sh.n))
            .unwrap_or_default();
        // the CPU path: one run per core at a time (SweepOptions::workers)
        let workers = if !bk.has_run_axis() && k == 1 {
            rayon::current_num_threads()
        } else {
            1
        };
        let side = if workers > 1 {
            format!("{workers} runs at once, one thread each")
        } else {
            format!("up to {k} runs side by side")
        };
        println!(
            "experiment linear: {}{slice} runs (dims {:?}, ratios {:?}, {} seeds, lambdas {:?}), N = {}, {} iterations, mini-batch {}, clip {}, warm-up {}, truncated backpropagation {}, backend {}, {side}; results in {}",
            total,
            cfg.dims,
            cfg.ratios,
            cfg.seeds.len(),
            cfg.lambdas,
            cfg.particles,
            cfg.iterations,
            if cfg.batch == 0 { "all".to_string() } else { cfg.batch.to_string() },
            cfg.clip,
            cfg.warmup,
            if cfg.bptt == 0 { "off".to_string() } else { format!("every {} steps", cfg.bptt) },
            bk.name(),
            a.out.display()
        );
        (k, workers)
    };
    let bar = indicatif::ProgressBar::new(total as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} runs, {elapsed} (left {eta}) {msg}",
        )
        .unwrap(),
    );
    let mut reused = 0;
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let opts = SweepOptions {
        batch_runs,
        workers,
        shard: a.shard,
        report_only: a.report_only,
    };
    let outcome = run_sweep_with(
        &cfg,
        &a.out,
        &a.backend,
        opts,
        &mut |done, total, r, was_reused| {
            reused += was_reused as usize;
            if !tty {
                // no progress bar without a terminal: one line per run for logs
                eprintln!(
                    "[{done}/{total}] {} {} ratio {} lambda {:e} seed {}: test RMSE {:.4}",
                    if was_reused { "reused" } else { "done" },
                    r.key.method.name(),
                    r.key.ratio,
                    r.key.lambda,
                    r.key.seed,
                    r.test_rmse
                );
            }
            bar.set_position(done as u64);
            bar.set_message(format!(
                "{} ratio {} lambda {:e} seed {}: test RMSE {:.4}",
                r.key.method.name(),
                r.key.ratio,
                r.key.lambda,
                r.key.seed,
                r.test_rmse
            ));
        },
    )?;
    bar.finish_and_clear();
    let rep = outcome.report;
    if let Some(sh) = a.shard {
        println!(
            "shard {}/{}: {} runs done in {} ({reused} were already there, {:.1} s); merge all \
             shards with `sdpf experiment linear --report-only --out {}` and the sweep's flags",
            sh.k,
            sh.n,
            rep.runs.len(),
            a.out.display(),
            rep.wall_seconds,
            a.out.display()
        );
        return Ok(());
    }
    if a.report_only {
        if outcome.missing > 0 {
            println!(
                "report over {} of {} runs: {} not finished yet",
                rep.runs.len(),
                outcome.total,
                outcome.missing
            );
        }
    } else if reused > 0 {
        println!(
            "resumed: {reused} of {total} runs were already done in {}",
            a.out.display()
        );
    }
    let files = sdpf::report::write_report(&rep, &a.out)?;
    println!("{}", sdpf::report::terminal_table(&rep));
    println!(
        "wall time {:.1} s; wrote {}",
        rep.wall_seconds,
        files
            .iter()
            .map(|f| f.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}

fn cmd_experiment_maze(a: &ExpMazeArgs) -> Result<(), String> {
    use sdpf::experiment::maze::{run_sweep_with, MazeConfig};
    let mut cfg = match a.preset.unwrap_or(MazePreset::Default) {
        MazePreset::Default => MazeConfig::reduced(),
        MazePreset::Paper => MazeConfig::paper(),
    };
    if matches!(a.backend, MazeBackend::Gpu) {
        // fail now, with the reason, rather than inside the first run
        let adapter = sdpf::gpu::adapter_summary().map_err(|e| e.to_string())?;
        println!("maze DPF: per-particle stage on {adapter}");
        cfg.gpu = true;
    }
    if let Some(v) = &a.maze {
        cfg.maze = v.clone();
    }
    if a.data.is_some() {
        cfg.data = a.data.clone();
    }
    if let Some(v) = &a.split {
        let [tr, va, te] = v[..] else {
            return Err(format!(
                "--split takes three counts (train,validation,test), got {} value(s)",
                v.len()
            ));
        };
        cfg.split = [tr, va, te];
    }
    if let Some(v) = a.steps {
        cfg.steps = v;
    }
    if let Some(v) = &a.ratios {
        cfg.ratios = v.clone();
    }
    if let Some(n) = a.seeds {
        cfg.seeds = (0..n).collect();
    }
    if let Some(v) = &a.methods {
        cfg.methods = v.clone();
    }
    if let Some(v) = &a.lambdas {
        cfg.lambdas = v.clone();
    }
    if let Some(v) = a.particles {
        cfg.particles = v;
    }
    if let Some(v) = a.epochs {
        cfg.epochs = v;
    }
    if a.test_particles.is_some() {
        cfg.test_particles = a.test_particles;
    }
    if let Some(v) = a.lr {
        cfg.lr = v;
    }
    if let Some(v) = a.ae_weight {
        cfg.ae_weight = v;
    }
    if let Some(v) = a.dropout {
        cfg.dropout = v;
    }
    if let Some(v) = a.window {
        cfg.recipe.window = v;
    }
    if let Some(v) = &a.window_init_std {
        let [x, y, h] = v[..] else {
            return Err(format!(
                "--window-init-std takes three values (x,y,heading), got {}",
                v.len()
            ));
        };
        cfg.recipe.window_init_std = [x, y, h];
    }
    if let Some(v) = a.pretrain_steps {
        cfg.recipe.pretrain_steps = v;
    }
    if let Some(v) = &a.nll_std {
        let [sp, sh] = v[..] else {
            return Err(format!(
                "--nll-std takes two values (position,heading), got {}",
                v.len()
            ));
        };
        cfg.recipe.nll_std = Some([sp, sh]);
    }
    if a.lr_min.is_some() {
        cfg.recipe.lr_min = a.lr_min;
    }
    if let Some(v) = a.loglik_scale {
        cfg.loglik_scale = v;
    }
    if a.batch_runs == 0 {
        return Err("--batch-runs must be at least 1, got 0".into());
    }
    cfg.validate()?;
    let total = cfg.runs().len();
    println!(
        "experiment maze: {} runs ({}, split {:?}, ratios {:?}, {} seeds, lambdas {:?}), N = {}, {} epochs, backend {}, up to {} runs side by side; results in {}",
        total,
        cfg.data.as_ref().map_or(cfg.maze.clone(), |p| p.display().to_string()),
        cfg.split,
        cfg.ratios,
        cfg.seeds.len(),
        cfg.lambdas,
        cfg.particles,
        cfg.epochs,
        if cfg.gpu { "gpu" } else { "cpu" },
        a.batch_runs,
        a.out.display()
    );
    println!(
        "training: Adam {}, auto-encoder weight {}, dropout {}, log-likelihood scale {}, {}",
        cfg.lr,
        cfg.ae_weight,
        cfg.dropout,
        cfg.loglik_scale,
        cfg.recipe.describe()
    );
    let bar = indicatif::ProgressBar::new(total as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} runs, {elapsed} (left {eta}) {msg}",
        )
        .unwrap(),
    );
    let mut reused = 0;
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let rep = run_sweep_with(
        &cfg,
        &a.out,
        a.batch_runs,
        &mut |done, total, r, was_reused| {
            reused += was_reused as usize;
            let msg = format!(
                "{} ratio {} lambda {:e} seed {}: test position RMSE {:.1}",
                r.key.method.name(),
                r.key.ratio,
                r.key.lambda,
                r.key.seed,
                r.test.pos_rmse
            );
            if !tty {
                eprintln!(
                    "[{done}/{total}] {} {msg} ({:.0} s)",
                    if was_reused { "reused" } else { "done" },
                    r.seconds
                );
            }
            bar.set_position(done as u64);
            bar.set_message(msg);
        },
    )?;
    bar.finish_and_clear();
    if reused > 0 {
        println!(
            "resumed: {reused} of {total} runs were already done in {}",
            a.out.display()
        );
    }
    let files = sdpf::report::maze::write_report(&rep, &a.out)?;
    println!("{}", sdpf::report::maze::terminal_table(&rep));
    println!(
        "wall time {:.1} s; wrote {}",
        rep.wall_seconds,
        files
            .iter()
            .map(|f| f.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}

/// Mesa's window-system code prints "error: XDG_RUNTIME_DIR is invalid" on every adapter probe
/// when the variable is unset (headless machines, CI); sdpf never presents to a window, so give
/// it a private directory instead of letting that read like a failure.
fn quiet_headless_mesa() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_some() {
        return;
    }
    let who = std::env::var("USER").unwrap_or_else(|_| "user".into());
    let dir = std::env::temp_dir().join(format!("sdpf-xdg-{who}"));
    if std::fs::create_dir_all(&dir).is_ok() {
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
        }
        std::env::set_var("XDG_RUNTIME_DIR", &dir);
    }
}

fn main() -> ExitCode {
    quiet_headless_mesa();
    let cli = Cli::parse();
    let r = match &cli.cmd {
        None => cmd_experiment_linear(&ExpLinearArgs {
            out: PathBuf::from("results/linear"),
            ..Default::default()
        }),
        Some(Cmd::Experiment(ExperimentCmd::Linear(a))) => cmd_experiment_linear(a),
        Some(Cmd::Experiment(ExperimentCmd::Maze(a))) => cmd_experiment_maze(a),
        Some(Cmd::Bench(a)) => cmd_bench(a),
        Some(Cmd::Info) => {
            println!("{}", sdpf::gpu::info());
            println!("CPU path: {} threads (rayon)", rayon::current_num_threads());
            Ok(())
        }
        Some(Cmd::Simulate(SimCmd::Linear(a))) => cmd_simulate_linear(a),
        Some(Cmd::Kalman(a)) => cmd_kalman(a),
        Some(Cmd::Filter(a)) => cmd_filter(a),
        Some(Cmd::Train(_)) => train_command_line(std::env::args_os().collect())
            .and_then(|(a, settings)| cmd_train(&a, &settings)),
        Some(Cmd::Simulate(SimCmd::Maze(a))) => sdpf::maze::cli::run_simulate(a),
        Some(Cmd::Render(RenderCmd::Maze(a))) => sdpf::maze::cli::run_render(a),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
