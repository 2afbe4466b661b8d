//! The GPU path's tests, in one binary (one link of wgpu; a device per test thread,
//! `gpu_common::per_thread_devices`): every stage against its CPU twin, whole filters,
//! gradients, the run axis, trajectory groups, the maze stage, training, `sdpf experiment maze`
//! on both paths, the GL backend. The GPU tests run on the adapter the options choose
//! (lavapipe in CI); without one they skip loudly, or fail where CI=true.
#[path = "../common/mod.rs"]
mod common;
#[path = "../gpu_common/mod.rs"]
mod gpu_common;

/// The maze stage's run axis, first in the binary's order: its multi-run kernels are the
/// suite's slowest to compile on lavapipe (about 4 minutes), so one test thread starts on them
/// while the other runs the rest, and later tests of those kernels find them compiled.
mod axis {
    #[test]
    fn maze_stage_runs_match_single_runs() {
        crate::maze::maze_stage_runs_match_single_runs()
    }
}
mod bench;
mod env;
mod filter;
mod forward_only;
mod gl;
mod groups;
mod maze;
mod maze_experiment;
mod mem;
mod rng;
mod runs;
mod stages;
mod train;

/// Whether this process is the child that `run_alone(path, ..)` started for test `path`.
pub fn alone(path: &str) -> bool {
    std::env::var("SDPF_TEST_ALONE").is_ok_and(|v| v == path)
}

/// Runs test `path` (`module::name`) of this binary alone in a child process, with `env` set
/// there: for a test that sets process-wide state or reads the process's resident memory, which
/// the other tests of this binary running beside it would disturb. Fails when the child does.
pub fn run_alone(path: &str, env: &[(&str, &str)]) {
    let exe = std::env::current_exe().expect("this test binary's path");
    let out = std::process::Command::new(exe)
        .args([path, "--exact", "--nocapture", "--test-threads=1"])
        .env("SDPF_TEST_ALONE", path)
        .envs(env.iter().copied())
        .output()
        .expect("start this test binary again");
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{}", String::from_utf8_lossy(&out.stderr));
    println!("{stdout}");
    assert!(out.status.success(), "{path} alone: {}", out.status);
    assert!(
        stdout.contains("1 passed"),
        "{path} alone ran no test: {stdout}"
    );
}
