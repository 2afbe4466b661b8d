//! `sdpf experiment linear` and `sdpf experiment maze`: the sweep's settings from the flags,
//! its progress and report.
use crate::args::{self, ExpLinearArgs, ExpMazeArgs, MazeBackend, Preset};
use sdpf::experiment::sweep::Shard;

pub fn linear(a: &ExpLinearArgs) -> Result<(), String> {
    use sdpf::experiment::linear::{
        choose_batching, run_sweep_with, Batching, LinearConfig, SweepOptions,
    };
    let preset = a.preset.unwrap_or(Preset::Default);
    let cfg = args::linear_config(a);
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
    let total = shard_total(cfg.runs().len(), a.shard);
    let (batch_runs, workers) = if a.report_only {
        println!(
            "experiment linear: report over the finished runs of {} in {}",
            total,
            a.out.display()
        );
        (1, 1)
    } else {
        let be = (&a.backend).into();
        let Batching {
            batch_runs: k,
            workers,
            backend,
        } = choose_batching(&be, a.batch_runs)?;
        let slice = a
            .shard
            .map(|sh| format!(" (shard {}/{})", sh.k, sh.n))
            .unwrap_or_default();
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
            backend,
            a.out.display()
        );
        (k, workers)
    };
    let bar = progress_bar(total);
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
        &(&a.backend).into(),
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
    if after_sweep(
        "linear",
        a.shard,
        a.report_only,
        (rep.runs.len(), outcome.total, outcome.missing),
        reused,
        &a.out,
        rep.wall_seconds,
    ) {
        return Ok(());
    }
    let files = sdpf::report::write_report(&rep, &a.out)?;
    println!("{}", sdpf::report::terminal_table(&rep));
    print_wrote(rep.wall_seconds, &files);
    Ok(())
}

pub fn maze(a: &ExpMazeArgs) -> Result<(), String> {
    use sdpf::experiment::maze::{run_sweep_opts, MazeConfig};
    use sdpf::experiment::sweep::SweepOptions;
    let cfg = args::maze_config(a)?;
    if a.backend == MazeBackend::Gpu && !a.report_only {
        // fail now, with the reason, rather than inside the first run
        let opts = sdpf::backend::BackendOptions {
            adapter: a.adapter.clone(),
            ..Default::default()
        };
        let adapter = sdpf::backend::gpu_adapter_summary(&opts)?;
        println!("maze DPF: the filter on {adapter}");
    } else if a.adapter.is_some() {
        return Err("--adapter picks the GPU path's adapter: give it with --backend gpu".into());
    }
    let on_default = MazeConfig {
        adapter: None,
        ..cfg.clone()
    };
    if on_default == MazeConfig::reduced() && !a.report_only {
        println!(
            "the default: Experiment 2 on nav01, reduced from the paper preset to under 20 \
             minutes on 2 free cores: {} (EXPERIMENTS.md, \"The reduced default\")",
            cfg.reduction()
        );
    }
    if a.batch_runs == Some(0) {
        return Err("--batch-runs must be at least 1, got 0".into());
    }
    cfg.validate()?;
    // on the CPU path runs train at once on threads of their own (a run's pretraining is
    // single-threaded); on the GPU path side by side only when asked
    let (batch_runs, workers) = match a.batch_runs {
        Some(k) => (k, 1),
        None if a.backend == MazeBackend::Cpu => (1, rayon::current_num_threads()),
        None => (1, 1),
    };
    let total = shard_total(cfg.runs().len(), a.shard);
    if a.report_only {
        println!(
            "experiment maze: report over the finished runs of {} in {}",
            total,
            a.out.display()
        );
    } else {
        let slice = a
            .shard
            .map(|sh| format!(" (shard {}/{})", sh.k, sh.n))
            .unwrap_or_default();
        let side = if workers > 1 {
            format!("{workers} runs at once, one thread each")
        } else {
            format!("up to {batch_runs} runs side by side")
        };
        println!(
            "experiment maze: {}{slice} runs ({}, split {:?}, ratios {:?}, {} seeds, lambdas {:?}), N = {}, {} epochs, backend {}, {side}; results in {}",
            total,
            cfg.data.as_ref().map_or(cfg.maze.clone(), |p| p.display().to_string()),
            cfg.split,
            cfg.ratios,
            cfg.seeds.len(),
            cfg.lambdas,
            cfg.particles,
            cfg.epochs,
            cfg.backend.name(),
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
    }
    let bar = progress_bar(total);
    let mut reused = 0;
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let opts = SweepOptions {
        batch_runs,
        workers,
        shard: a.shard,
        report_only: a.report_only,
    };
    let outcome = run_sweep_opts(&cfg, &a.out, opts, &mut |done, total, r, was_reused| {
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
    })?;
    bar.finish_and_clear();
    let rep = outcome.report;
    if after_sweep(
        "maze",
        a.shard,
        a.report_only,
        (rep.runs.len(), outcome.total, outcome.missing),
        reused,
        &a.out,
        rep.wall_seconds,
    ) {
        return Ok(());
    }
    let files = sdpf::report::maze::write_report(&rep, &a.out)?;
    println!("{}", sdpf::report::maze::terminal_table(&rep));
    print_wrote(rep.wall_seconds, &files);
    Ok(())
}

/// The runs of a slice of `all` runs (all of them without a shard).
fn shard_total(all: usize, shard: Option<Shard>) -> usize {
    Shard::select(shard, (0..all).collect()).len()
}

/// The progress bar of a sweep of `total` runs.
fn progress_bar(total: usize) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(total as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} runs, {elapsed} (left {eta}) {msg}",
        )
        .unwrap(),
    );
    bar
}

/// The lines after a sweep: a shard's (then true: a shard writes no report), a report's over
/// missing runs, or a resumed sweep's. `runs` is (runs present, runs total, runs missing).
fn after_sweep(
    experiment: &str,
    shard: Option<Shard>,
    report_only: bool,
    (present, total, missing): (usize, usize, usize),
    reused: usize,
    out: &std::path::Path,
    wall_seconds: f64,
) -> bool {
    if let Some(sh) = shard {
        println!(
            "shard {}/{}: {} runs done in {} ({reused} were already there, {:.1} s); merge all \
             shards with `sdpf experiment {experiment} --report-only --out {}` and the sweep's flags",
            sh.k,
            sh.n,
            present,
            out.display(),
            wall_seconds,
            out.display()
        );
        return true;
    }
    if report_only {
        if missing > 0 {
            println!("report over {present} of {total} runs: {missing} not finished yet");
        }
    } else if reused > 0 {
        println!(
            "resumed: {reused} of {total} runs were already done in {}",
            out.display()
        );
    }
    false
}

/// The last line of a sweep: its wall time and the files of its report.
fn print_wrote(wall_seconds: f64, files: &[std::path::PathBuf]) {
    println!(
        "wall time {:.1} s; wrote {}",
        wall_seconds,
        files
            .iter()
            .map(|f| f.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
}
