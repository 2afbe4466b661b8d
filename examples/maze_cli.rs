//! Stand-in for the main CLI while it is being written:
//! `cargo run --release --example maze_cli -- simulate --out F ...` or
//! `cargo run --release --example maze_cli -- render --out-dir D ...`.
use clap::{Parser, Subcommand};
use sdpf::maze::cli::{run_render, run_simulate, RenderMazeArgs, SimulateMazeArgs};

#[derive(Parser)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    Simulate(SimulateMazeArgs),
    Render(RenderMazeArgs),
}

fn main() {
    let r = match Cli::parse().cmd {
        Cmd::Simulate(a) => run_simulate(&a),
        Cmd::Render(a) => run_render(&a),
    };
    if let Err(e) = r {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
