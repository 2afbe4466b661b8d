//! The command line's arguments: clap's types for every command and flag, converted into the
//! library's plain settings (`into` and the `*_config` functions here).
use clap::{Args, Parser, Subcommand, ValueEnum};
use sdpf::backend::{BackendChoice, BackendOptions};
use sdpf::bench::BenchModel;
use sdpf::maze::train::MazeMethod;
use sdpf::train::Method;
use std::path::PathBuf;

/// A clap value enum with the variants (and their help) of a library enum, and its conversion
/// into it: the library has no clap.
macro_rules! value_enum {
    ($name:ident => $lib:ident { $($(#[$vm:meta])* $v:ident),* $(,)? }) => {
        #[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
        pub enum $name {
            $($(#[$vm])* $v),*
        }
        impl From<$name> for $lib {
            fn from(x: $name) -> $lib {
                match x {
                    $($name::$v => $lib::$v),*
                }
            }
        }
    };
}

value_enum!(BackendChoiceArg => BackendChoice {
    /// The GPU path when an adapter exists, else the CPU path (with a message).
    Auto,
    Gpu,
    Cpu,
});

value_enum!(BenchModelArg => BenchModel {
    /// The known linear-Gaussian model with the bootstrap proposal.
    Known,
    /// The normalising-flow DPF.
    Nf,
    /// The maze DPF (CPU path, its own row: `maze::bench`).
    Maze,
});

value_enum!(MethodArg => Method {
    /// MSE on the labelled steps only.
    Dpf,
    /// MSE + lambda x (minus ELBO).
    SdpfElbo,
    /// MSE + lambda x (minus pseudo-likelihood).
    SdpfPl,
});

value_enum!(MazeMethodArg => MazeMethod {
    /// Supervised + auto-encoder.
    Dbpf,
    /// Supervised only.
    DbpfVanilla,
    /// Supervised + lambda x ELBO + auto-encoder.
    SdbpfElbo,
    /// Supervised + lambda x PL + auto-encoder.
    SdbpfPl,
    /// Supervised + lambda x PL.
    SdbpfPlVanilla,
});

/// The library values of a list of value-enum arguments.
pub fn all<A: Copy + Into<L>, L>(v: &[A]) -> Vec<L> {
    v.iter().map(|&a| a.into()).collect()
}

#[derive(Parser)]
#[command(
    name = "sdpf",
    version,
    about = "Semi-supervised differentiable particle filters (GPU and CPU paths)"
)]
pub struct Cli {
    #[command(subcommand)]
    pub cmd: Option<Cmd>,
}

#[derive(Subcommand)]
pub enum Cmd {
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
pub struct BenchArgs {
    #[arg(long, value_delimiter = ',', value_enum, default_values = ["cpu", "gpu"])]
    pub backends: Vec<BackendChoiceArg>,
    #[arg(long, value_delimiter = ',', value_enum, default_values = ["known", "nf"])]
    pub models: Vec<BenchModelArg>,
    #[arg(long, value_delimiter = ',', default_values_t = [100usize, 1000, 10000, 100000, 1000000])]
    pub particles: Vec<usize>,
    #[arg(long, value_delimiter = ',', default_values_t = [1usize, 32])]
    pub batches: Vec<usize>,
    #[arg(long, default_value_t = 10)]
    pub dim: usize,
    #[arg(long, default_value_t = 100)]
    pub steps: usize,
    #[arg(long, default_value_t = 1)]
    pub repeats: usize,
    /// Skip configurations whose tape exceeds this many GB.
    #[arg(long, default_value_t = 8.0)]
    pub memory_gb: f64,
    /// Gradient checkpointing: keep every K-th step (0: all).
    #[arg(long, default_value_t = 0)]
    pub checkpoint_every: usize,
    #[arg(long)]
    pub adapter: Option<String>,
    /// Skip configurations with more than this many particle-steps (N x B x T) per run (0: none).
    #[arg(long, default_value_t = 0.0)]
    pub max_particle_steps: f64,
    /// Measure configurations over --max-particle-steps on their first S trajectories instead
    /// of skipping them (0: skip); the table marks them "ran S of B".
    #[arg(long, default_value_t = 0)]
    pub sample_trajectories: usize,
    /// Time each GPU stage with timestamp queries (printed and written to the JSON).
    #[arg(long)]
    pub profile: bool,
    #[arg(long, default_value = "results/bench.json")]
    pub out: PathBuf,
    /// Training trajectories of the maze row (--models maze; the paper's split has 900).
    #[arg(long, default_value_t = 900)]
    pub maze_trajectories: usize,
    /// Particles of the maze row.
    #[arg(long, default_value_t = 100)]
    pub maze_particles: usize,
    /// Instead of throughput: compile every kernel of the default models (at --dim) with the
    /// driver's shader cache off and print each one's time (BENCHMARKS.md, "Kernel compile
    /// times"); the JSON goes to <out>_compile.json.
    #[arg(long)]
    pub compile: bool,
    /// With --compile: a hardware GPU's kernel shapes, with the NF-DPF backward's subgroup
    /// sums (on lavapipe these compile for minutes).
    #[arg(long, requires = "compile")]
    pub hardware_shapes: bool,
    /// With --compile: only the models whose name contains this text (e.g. maze, nf-dpf,
    /// known-linear).
    #[arg(long, requires = "compile")]
    pub compile_only: Option<String>,
}

#[derive(Subcommand)]
pub enum ExperimentCmd {
    /// Experiment 1: DPF vs SDPF-PL vs SDPF-ELBO on the linear-Gaussian model over labelled ratios.
    Linear(ExpLinearArgs),
    /// Experiment 2: robot localisation in a maze from images and odometry, five methods.
    Maze(ExpMazeArgs),
}

#[derive(Args, Default)]
pub struct ExpMazeArgs {
    #[arg(long, value_enum)]
    pub preset: Option<MazePreset>,
    /// Bundled maze: nav01, nav02 or nav03.
    #[arg(long)]
    pub maze: Option<String>,
    /// A data file from `sdpf simulate maze` instead of simulating (split by --split).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Train, validation and test trajectories (or proportions of --data), e.g. 900,100,1000.
    #[arg(long, value_delimiter = ',')]
    pub split: Option<Vec<usize>>,
    /// Steps per simulated trajectory.
    #[arg(long)]
    pub steps: Option<usize>,
    /// Labelled ratios in (0, 1], e.g. 0.001,0.01,1.
    #[arg(long, value_delimiter = ',')]
    pub ratios: Option<Vec<f64>>,
    /// Number of seeds (0, 1, ..., n-1): initialisation, label set, filter noise, batch order.
    #[arg(long)]
    pub seeds: Option<u64>,
    #[arg(long, value_delimiter = ',', value_enum)]
    pub methods: Option<Vec<MazeMethodArg>>,
    /// Candidate lambdas, chosen per method and ratio by validation position RMSE.
    #[arg(long, value_delimiter = ',')]
    pub lambdas: Option<Vec<f64>>,
    /// Particles per trajectory.
    #[arg(long)]
    pub particles: Option<usize>,
    /// Training epochs (passes over the training trajectories).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Particles of the test evaluation (default: --particles), e.g. 1000 to evaluate filters
    /// trained with 100 as the field does.
    #[arg(long)]
    pub test_particles: Option<usize>,
    /// Adam learning rate.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Weight of the auto-encoder loss (methods with AE).
    #[arg(long)]
    pub ae_weight: Option<f64>,
    /// Dropout rate on the image encoder's flattened features while training.
    #[arg(long)]
    pub dropout: Option<f64>,
    /// Train on random subsequences of L steps (drawn anew each epoch) started around the
    /// true pose; 0: whole trajectories from global localisation.
    #[arg(long, value_name = "L")]
    pub window: Option<usize>,
    /// Standard deviations x,y,heading of a subsequence's initial particles.
    #[arg(long, value_delimiter = ',', value_name = "SX,SY,SH")]
    pub window_init_std: Option<Vec<f32>>,
    /// Adam steps of measurement-model pretraining on (image, pose) pairs first.
    #[arg(long, value_name = "STEPS")]
    pub pretrain_steps: Option<usize>,
    /// Supervise with the negative log of a Gaussian mixture over the particles (standard
    /// deviations position,heading) instead of the MSE of the estimate.
    #[arg(long, value_delimiter = ',', value_name = "SP,SH")]
    pub nll_std: Option<Vec<f64>>,
    /// Cosine decay of the learning rate to this value over the training.
    #[arg(long)]
    pub lr_min: Option<f64>,
    /// Scale of the measurement log-likelihood (a temperature on the weights; 1: Wen et al.'s).
    #[arg(long)]
    pub loglik_scale: Option<f64>,
    /// cpu, or gpu: the filter on the GPU path with its tape on the device (resampling,
    /// normalisation, motion, state encoder, cosine likelihood and their backward as kernels;
    /// the image encoder and decoder and the PL on the CPU).
    #[arg(long, value_enum, default_value = "cpu")]
    pub backend: MazeBackend,
    /// With --backend gpu: the adapter whose name contains this text.
    #[arg(long)]
    pub adapter: Option<String>,
    /// CPU path: gradient checkpointing of each block's filter, keeping every K-th step of the
    /// tape and recomputing the rest in the backward pass (0: keep all; the same results).
    #[arg(long, default_value_t = 0, value_name = "K")]
    pub checkpoint_every: usize,
    /// Keep a block's filter under this many GB: the CPU path chooses checkpoint intervals, the
    /// GPU path runs the block's trajectories in groups that fit.
    #[arg(long, value_name = "GB")]
    pub tape_memory_gb: Option<f64>,
    /// Train up to K consecutive unfinished runs side by side; each run's result is the same as
    /// alone. On the CPU path one thread each; on the GPU path the K runs train in lock step
    /// through the filter driver's run axis: each maze kernel dispatched once per filter step
    /// for all of them (the image encoder and decoder per run); a run that fails drops out.
    /// On lavapipe this is slower than K = 1 (BENCHMARKS.md, "Maze DPF"). Default: on the CPU
    /// path one run per core at once, each on a thread of its own (the next run starts as one
    /// finishes); on the GPU path 1.
    #[arg(long, value_name = "K")]
    pub batch_runs: Option<usize>,
    /// Output folder; a sweep started again with the same folder resumes.
    #[arg(long, default_value = "results/maze")]
    pub out: PathBuf,
    /// Train only the K-th of N disjoint slices of the runs (run i belongs to slice
    /// i mod N + 1) into --out, e.g. one slice per Slurm array task; then merge with
    /// --report-only. A shard writes runs/ (and models/) only, no report.
    #[arg(long, value_name = "K/N", value_parser = sdpf::experiment::sweep::Shard::parse)]
    pub shard: Option<sdpf::experiment::sweep::Shard>,
    /// Train nothing: write the report (results.json, summary.md, figures) over the finished
    /// runs in --out, e.g. after the shards of a sweep have run. Give the sweep's own flags.
    #[arg(long, conflicts_with = "shard")]
    pub report_only: bool,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum MazePreset {
    /// About 10 minutes on a 2-core CPU: 150/20/100 trajectories, 50 particles, ratios 1% and
    /// 100%, one seed, lambda 0.1, 8 epochs.
    Default,
    /// The paper's setting: 900/100/1000 x 100 steps, 100 particles, seven ratios, 20 seeds.
    Paper,
}

#[derive(Clone, Copy, Default, PartialEq, Eq, ValueEnum)]
pub enum MazeBackend {
    #[default]
    Cpu,
    Gpu,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum Preset {
    /// Reduced: d = 10, seven ratios, three seeds, five lambdas, 231 runs; under 15 minutes
    /// on 2 free cores (EXPERIMENTS.md, "The default").
    Default,
    /// The paper's full setting: d = 10, 5, 2; seven ratios; lambda 1e3..1e-6; 20 seeds.
    Paper,
}

#[derive(Args, Default, Clone)]
pub struct ExpLinearArgs {
    #[arg(long, value_enum)]
    pub preset: Option<Preset>,
    /// State dimensions, e.g. 10,5,2.
    #[arg(long, value_delimiter = ',')]
    pub dims: Option<Vec<usize>>,
    /// Labelled ratios in (0, 1], e.g. 0.001,0.01,0.1,1.
    #[arg(long, value_delimiter = ',')]
    pub ratios: Option<Vec<f64>>,
    /// Number of seeds (0, 1, ..., n-1): each a new data set, initialisation and filter noise.
    #[arg(long)]
    pub seeds: Option<u64>,
    #[arg(long, value_delimiter = ',', value_enum)]
    pub methods: Option<Vec<MethodArg>>,
    /// Candidate lambdas, chosen per method and ratio by validation RMSE.
    #[arg(long, value_delimiter = ',')]
    pub lambdas: Option<Vec<f64>>,
    #[arg(long)]
    pub particles: Option<usize>,
    #[arg(long)]
    pub iterations: Option<usize>,
    #[arg(long)]
    pub lr: Option<f64>,
    /// Hidden widths of every coupling layer's network, e.g. 32 (default) or 16,16.
    #[arg(long, value_delimiter = ',')]
    pub hidden: Option<Vec<usize>>,
    /// Scale each run's gradient down to this norm when longer (0: off; default: 10).
    #[arg(long)]
    pub clip: Option<f64>,
    /// Ramp each run's learning rate up over its first this many iterations (default: 50 in
    /// the paper preset, 20 in the default).
    #[arg(long)]
    pub warmup: Option<usize>,
    /// Training trajectories per mini-batch of each run (0: all 30; default: 8 in the default,
    /// all in the paper preset).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Stop the gradient through the particles' states every this many steps (truncated
    /// backpropagation through time; 0: the whole chain; default: 10 in the
    /// default, 0 in the paper preset).
    #[arg(long)]
    pub bptt: Option<usize>,
    /// Output folder; a sweep started again with the same folder resumes.
    #[arg(long, default_value = "results/linear")]
    pub out: PathBuf,
    /// Train up to K runs of one state dimension side by side: on the GPU path one batched pass
    /// per iteration fills the device with all K models (each run's result is the same as
    /// alone); on the CPU path they run one after another. Default: 16 on a hardware GPU, 1 on
    /// a software adapter (lavapipe: measured slower batched, EXPERIMENTS.md) and the CPU path.
    #[arg(long, value_name = "K")]
    pub batch_runs: Option<usize>,
    /// Train only the K-th of N disjoint slices of the runs (run i belongs to slice
    /// i mod N + 1) into --out, e.g. one slice per Slurm array task; then merge with
    /// --report-only. A shard writes runs/ only, no report.
    #[arg(long, value_name = "K/N", value_parser = sdpf::experiment::sweep::Shard::parse)]
    pub shard: Option<sdpf::experiment::sweep::Shard>,
    /// Train nothing: write the report (results.json, summary.md, figures) over the finished
    /// runs in --out, e.g. after the shards of a sweep have run. Give the sweep's own flags.
    #[arg(long, conflicts_with = "shard")]
    pub report_only: bool,
    #[command(flatten)]
    pub backend: BackendArgs,
}

#[derive(Subcommand)]
pub enum RenderCmd {
    /// The maze from above with a trajectory, and a strip of its clean and noisy views.
    Maze(RenderMazeArgs),
}

#[derive(Subcommand)]
pub enum SimCmd {
    /// The paper's linear-Gaussian model.
    Linear(SimLinearArgs),
    /// Robot trajectories in a maze with first-person images and odometry.
    Maze(SimulateMazeArgs),
}

#[derive(Args)]
pub struct SimLinearArgs {
    #[arg(long, default_value_t = 10)]
    pub dim: usize,
    #[arg(long, default_value_t = 100)]
    pub steps: usize,
    #[arg(long, default_value_t = 50)]
    pub trajectories: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output JSON file.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Args)]
pub struct KalmanArgs {
    #[arg(long)]
    pub data: PathBuf,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum ProposalArg {
    Bootstrap,
    Optimal,
}

#[derive(Args)]
pub struct FilterArgs {
    /// `known-linear` (the paper's model with its true parameters) or a model JSON file.
    #[arg(long, default_value = "known-linear")]
    pub model: String,
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long, default_value_t = 1000)]
    pub particles: usize,
    /// Proposal of the known model.
    #[arg(long, value_enum, default_value = "bootstrap")]
    pub proposal: ProposalArg,
    #[arg(long, default_value_t = 0.5)]
    pub kappa: f64,
    #[arg(long, default_value_t = 1.0)]
    pub alpha: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write the filtering means per trajectory and step and the per-step log-likelihood
    /// increments to this file: .json, .csv or .npy by its extension (README.md).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write the weighted particle clouds of the --particle-steps to this file (.json, .csv or
    /// .npy; CPU path).
    #[arg(long, requires = "particle_steps")]
    pub particles_out: Option<PathBuf>,
    /// The 0-based steps whose clouds --particles-out writes, e.g. 0,10,99.
    #[arg(long, value_delimiter = ',')]
    pub particle_steps: Vec<usize>,
    #[command(flatten)]
    pub backend: BackendArgs,
}

#[derive(Args)]
pub struct TrainArgs {
    /// Training data set (default: the paper's linear-Gaussian data simulated with --seed). Its
    /// present states are the labels; null (unlabelled) steps feed only the unsupervised term.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Validation data set (default: the training file's trajectories split 3:1:1 into
    /// training, validation and test). Without labels, the best parameters are chosen by -ELBO.
    #[arg(long)]
    pub valid: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "sdpf-elbo")]
    pub method: MethodArg,
    /// Keep this fraction of the training data's labels (its present states), drawn once per
    /// --seed, in (0, 1]; 1 keeps them all.
    #[arg(long, default_value_t = 1.0)]
    pub ratio: f64,
    #[arg(long, default_value_t = 1.0)]
    pub lambda: f64,
    // The defaults are the d = 10 study's (EXPERIMENTS.md, "Training at d = 10 with every step
    // labelled", row 15: 1.06 times the Kalman filter's RMSE with every step labelled).
    #[arg(long, default_value_t = 300)]
    pub iterations: usize,
    #[arg(long, default_value_t = 64)]
    pub particles: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = 0.005)]
    pub lr: f64,
    /// Trajectories per mini-batch (0: all training trajectories).
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Scale each gradient down to at most this Euclidean norm (0: never). The gradient through
    /// the particle filter has rare spikes 1e3-1e8 times its usual norm (EXPERIMENTS.md).
    #[arg(long, default_value_t = 10.0)]
    pub clip: f64,
    /// Ramp the learning rate up linearly over the first this many iterations (0: none).
    #[arg(long, default_value_t = 50)]
    pub warmup: usize,
    /// Stop the gradient through the particles' states every this many steps (truncated
    /// backpropagation through time; 0: the whole chain).
    #[arg(long, default_value_t = 0)]
    pub bptt: usize,
    #[arg(long, default_value_t = 10)]
    pub val_every: usize,
    #[arg(long, default_value_t = 0)]
    pub patience: usize,
    #[arg(long, default_value_t = 0.5)]
    pub kappa: f64,
    #[arg(long, default_value_t = 0.5)]
    pub alpha: f64,
    /// State dimension of the simulated data (when --data is not given).
    #[arg(long, default_value_t = 10)]
    pub dim: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Learnable bootstrap DPF instead of the NF-DPF.
    #[arg(long)]
    pub bootstrap: bool,
    /// Result JSON.
    #[arg(long, default_value = "results/train/result.json")]
    pub out: PathBuf,
    /// Where to save the trained model.
    #[arg(long)]
    pub model_out: Option<PathBuf>,
    /// Read settings from this TOML file: every flag of `sdpf train` is a key (`lr = 0.003`,
    /// `data = "train.csv"`); flags on the command line override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Print the effective configuration as TOML (usable as --config) and exit.
    #[arg(long)]
    pub print_config: bool,
    #[command(flatten)]
    pub backend: BackendArgs,
}

/// Options shared by every command that filters or trains.
#[derive(Clone, Debug, Args)]
pub struct BackendArgs {
    /// Which path runs the filter.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: BackendChoiceArg,
    /// Pick the adapter whose name contains this text (GPU path).
    #[arg(long)]
    pub adapter: Option<String>,
    /// Gradient checkpointing: keep every K-th step of the tape and recompute the rest in the
    /// backward pass (0: keep all).
    #[arg(long, default_value_t = 0)]
    pub checkpoint_every: usize,
    /// Keep the filter's memory under this many GB: the CPU path chooses checkpoint intervals,
    /// the GPU path runs the trajectories in groups that fit.
    #[arg(long)]
    pub tape_memory_gb: Option<f64>,
    /// Per-stage device timing on the GPU path (timestamp queries); set by `sdpf bench`.
    #[arg(skip)]
    pub profile: bool,
}

impl Default for BackendArgs {
    fn default() -> Self {
        BackendArgs {
            backend: BackendChoiceArg::Auto,
            adapter: None,
            checkpoint_every: 0,
            tape_memory_gb: None,
            profile: false,
        }
    }
}

/// `sdpf simulate maze`: generate a data set and write it to a file.
#[derive(Args, Debug, Clone)]
pub struct SimulateMazeArgs {
    /// Maze name (nav01, nav02, nav03).
    #[arg(long, default_value = "nav01")]
    pub maze: String,
    /// Number of trajectories (the paper uses 2000 = 900 + 100 + 1000).
    #[arg(long, default_value_t = 2000)]
    pub trajectories: usize,
    /// Steps per trajectory.
    #[arg(long, default_value_t = 100)]
    pub steps: usize,
    /// Random seed; the same seed gives byte-identical data.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output file.
    #[arg(long)]
    pub out: PathBuf,
    /// Std of the multiplicative odometry noise N(1, sigma^2).
    #[arg(long, default_value_t = 0.1)]
    pub odometry_noise: f32,
    /// Std of the additive pixel noise (0..255 scale).
    #[arg(long, default_value_t = 20.0)]
    pub pixel_noise: f32,
    /// Also store the clean 32x32 views.
    #[arg(long)]
    pub keep_clean: bool,
}

/// `sdpf render maze`: top-down map with a trajectory and a strip of views.
#[derive(Args, Debug, Clone)]
pub struct RenderMazeArgs {
    /// Maze name, used when simulating (ignored with --data).
    #[arg(long, default_value = "nav01")]
    pub maze: String,
    /// Seed of the simulated trajectory (ignored with --data).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Steps of the simulated trajectory (ignored with --data).
    #[arg(long, default_value_t = 100)]
    pub steps: usize,
    /// Render a trajectory from this data file instead of simulating one.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Trajectory index within --data.
    #[arg(long, default_value_t = 0)]
    pub trajectory: usize,
    /// Output directory (created if missing).
    #[arg(long)]
    pub out_dir: PathBuf,
    /// Show every n-th step in the view strip.
    #[arg(long, default_value_t = 5)]
    pub every: usize,
    /// Upscaling factor of the views.
    #[arg(long, default_value_t = 4)]
    pub scale: usize,
    /// A trained maze DPF (`models/*.json` of `sdpf experiment maze`): also filter the
    /// trajectory and draw `<maze>_filter.png` with the estimate and the particle clouds.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Steps whose particle clouds are drawn (default: 0 and three more spread over the
    /// trajectory).
    #[arg(long, value_delimiter = ',')]
    pub clouds: Option<Vec<usize>>,
}

impl From<&BackendArgs> for BackendOptions {
    fn from(a: &BackendArgs) -> BackendOptions {
        BackendOptions {
            backend: a.backend.into(),
            adapter: a.adapter.clone(),
            checkpoint_every: a.checkpoint_every,
            tape_memory_gb: a.tape_memory_gb,
            profile: a.profile,
        }
    }
}

impl From<&SimulateMazeArgs> for sdpf::maze::jobs::SimulateMaze {
    fn from(a: &SimulateMazeArgs) -> Self {
        sdpf::maze::jobs::SimulateMaze {
            maze: a.maze.clone(),
            trajectories: a.trajectories,
            steps: a.steps,
            seed: a.seed,
            out: a.out.clone(),
            odometry_noise: a.odometry_noise,
            pixel_noise: a.pixel_noise,
            keep_clean: a.keep_clean,
        }
    }
}

impl RenderMazeArgs {
    /// The render job, with the model file (if any) loaded.
    pub fn job(&self) -> Result<sdpf::maze::jobs::RenderMaze, String> {
        let a = self;
        let model = match &a.model {
            Some(path) => {
                let m = sdpf::experiment::model_file::MazeModelFile::load(path)?;
                Some(sdpf::maze::jobs::TrainedMaze {
                    net: m.net,
                    params: m.params,
                    norm: m.norm,
                    dpf: m.dpf,
                })
            }
            None => None,
        };
        Ok(sdpf::maze::jobs::RenderMaze {
            maze: a.maze.clone(),
            seed: a.seed,
            steps: a.steps,
            data: a.data.clone(),
            trajectory: a.trajectory,
            out_dir: a.out_dir.clone(),
            every: a.every,
            scale: a.scale,
            model,
            clouds: a.clouds.clone(),
        })
    }
}

impl From<MazeBackend> for BackendChoice {
    fn from(b: MazeBackend) -> BackendChoice {
        match b {
            MazeBackend::Cpu => BackendChoice::Cpu,
            MazeBackend::Gpu => BackendChoice::Gpu,
        }
    }
}

/// The one override of a setting by a flag: `slot` takes the flag's value where it was given.
fn set<T>(slot: &mut T, given: Option<T>) {
    if let Some(v) = given {
        *slot = v;
    }
}

/// A flag's list of exactly K values, or the error `what(count)`.
fn exactly<T: Copy, const K: usize>(
    given: &Option<Vec<T>>,
    what: impl Fn(usize) -> String,
) -> Result<Option<[T; K]>, String> {
    given
        .as_ref()
        .map(|v| <[T; K]>::try_from(&v[..]).map_err(|_| what(v.len())))
        .transpose()
}

/// The linear sweep's settings: the preset with the flags given over it.
pub fn linear_config(a: &ExpLinearArgs) -> sdpf::experiment::linear::LinearConfig {
    use sdpf::experiment::linear::LinearConfig;
    let mut cfg = match a.preset.unwrap_or(Preset::Default) {
        Preset::Default => LinearConfig::reduced(),
        Preset::Paper => LinearConfig::paper(),
    };
    set(&mut cfg.dims, a.dims.clone());
    set(&mut cfg.ratios, a.ratios.clone());
    set(&mut cfg.seeds, a.seeds.map(|n| (0..n).collect()));
    set(&mut cfg.methods, a.methods.as_deref().map(all));
    set(&mut cfg.lambdas, a.lambdas.clone());
    set(&mut cfg.particles, a.particles);
    set(&mut cfg.iterations, a.iterations);
    set(&mut cfg.lr, a.lr);
    set(&mut cfg.hidden, a.hidden.clone());
    set(&mut cfg.clip, a.clip);
    set(&mut cfg.warmup, a.warmup);
    set(&mut cfg.batch, a.batch);
    set(&mut cfg.bptt, a.bptt);
    cfg
}

/// The maze sweep's settings: the preset with the flags given over it.
pub fn maze_config(a: &ExpMazeArgs) -> Result<sdpf::experiment::maze::MazeConfig, String> {
    use sdpf::experiment::maze::MazeConfig;
    let mut cfg = match a.preset.unwrap_or(MazePreset::Default) {
        MazePreset::Default => MazeConfig::reduced(),
        MazePreset::Paper => MazeConfig::paper(),
    };
    cfg.backend = a.backend.into();
    cfg.adapter = a.adapter.clone();
    if a.backend == MazeBackend::Gpu {
        sdpf::backend::gpu_checkpointing(&sdpf::backend::BackendOptions {
            checkpoint_every: a.checkpoint_every,
            ..Default::default()
        })?;
    }
    if let Some(gb) = a.tape_memory_gb.filter(|g| !(g.is_finite() && *g > 0.0)) {
        return Err(format!(
            "--tape-memory-gb must be a positive number of GB, got {gb}"
        ));
    }
    cfg.checkpoint_every = a.checkpoint_every;
    cfg.tape_memory_gb = a.tape_memory_gb;
    set(&mut cfg.maze, a.maze.clone());
    set(&mut cfg.data, a.data.clone().map(Some));
    let split = exactly(&a.split, |n| {
        format!("--split takes three counts (train,validation,test), got {n} value(s)")
    })?;
    set(&mut cfg.split, split);
    set(&mut cfg.steps, a.steps);
    set(&mut cfg.ratios, a.ratios.clone());
    set(&mut cfg.seeds, a.seeds.map(|n| (0..n).collect()));
    set(&mut cfg.methods, a.methods.as_deref().map(all));
    set(&mut cfg.lambdas, a.lambdas.clone());
    set(&mut cfg.particles, a.particles);
    set(&mut cfg.epochs, a.epochs);
    set(&mut cfg.test_particles, a.test_particles.map(Some));
    set(&mut cfg.lr, a.lr);
    set(&mut cfg.ae_weight, a.ae_weight);
    set(&mut cfg.dropout, a.dropout);
    set(&mut cfg.recipe.window, a.window);
    let init_std = exactly(&a.window_init_std, |n| {
        format!("--window-init-std takes three values (x,y,heading), got {n}")
    })?;
    set(&mut cfg.recipe.window_init_std, init_std);
    set(&mut cfg.recipe.pretrain_steps, a.pretrain_steps);
    let nll_std = exactly(&a.nll_std, |n| {
        format!("--nll-std takes two values (position,heading), got {n}")
    })?;
    set(&mut cfg.recipe.nll_std, nll_std.map(Some));
    set(&mut cfg.recipe.lr_min, a.lr_min.map(Some));
    set(&mut cfg.loglik_scale, a.loglik_scale);
    Ok(cfg)
}
