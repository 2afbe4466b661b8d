//! The `sdpf` command line: the arguments (`args`), and one module per command that runs the
//! library's jobs and prints what they did.
mod args;
mod bench;
mod experiment;
mod filter;
mod train;

use args::{Cli, Cmd, ExpLinearArgs, ExperimentCmd, RenderCmd, SimCmd};
use clap::Parser;
use std::path::PathBuf;
use std::process::ExitCode;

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
        None => experiment::linear(&ExpLinearArgs {
            out: PathBuf::from("results/linear"),
            ..Default::default()
        }),
        Some(Cmd::Experiment(ExperimentCmd::Linear(a))) => experiment::linear(a),
        Some(Cmd::Experiment(ExperimentCmd::Maze(a))) => experiment::maze(a),
        Some(Cmd::Bench(a)) => bench::run(a),
        Some(Cmd::Info) => {
            println!("{}", sdpf::gpu::info());
            println!("CPU path: {} threads (rayon)", rayon::current_num_threads());
            Ok(())
        }
        Some(Cmd::Simulate(SimCmd::Linear(a))) => filter::simulate_linear(a),
        Some(Cmd::Kalman(a)) => filter::kalman(a),
        Some(Cmd::Filter(a)) => filter::run(a),
        Some(Cmd::Train(_)) => train::command_line(std::env::args_os().collect())
            .and_then(|(a, settings)| train::run(&a, &settings)),
        Some(Cmd::Simulate(SimCmd::Maze(a))) => sdpf::maze::jobs::run_simulate(&a.into()),
        Some(Cmd::Render(RenderCmd::Maze(a))) => {
            a.job().and_then(|j| sdpf::maze::jobs::run_render(&j))
        }
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
