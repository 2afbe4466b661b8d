//! `sdpf experiment maze` end to end on a tiny problem: the files, resume, the model picture,
//! and the clear errors for bad input.
use crate::gpu_common;

use sdpf::experiment::maze::MazeReport;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sdpf-mazeexp-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

const TINY: &[&str] = &[
    "experiment",
    "maze",
    "--split",
    "6,3,3",
    "--steps",
    "12",
    "--ratios",
    "0.5,1",
    "--lambdas",
    "0.1,1",
    "--particles",
    "8",
    "--epochs",
    "1",
    // the default's 2000 pretraining steps would dominate a test of the sweep
    "--pretrain-steps",
    "0",
];

fn sdpf(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_sdpf"))
        .args(args)
        .output()
        .unwrap()
}

fn sweep(out: &Path) -> Output {
    let mut a: Vec<&str> = TINY.to_vec();
    a.extend(["--out", out.to_str().unwrap()]);
    sdpf(&a)
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn tiny_sweep_files_resume_and_model_picture() {
    let out = tmp("sweep");
    let o = sweep(&out);
    assert!(o.status.success(), "{}", stderr(&o));
    let rep: MazeReport =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    // DBPF and DBPF-vanilla once per ratio, the three others once per (ratio, lambda)
    assert_eq!(rep.runs.len(), 2 * 2 + 3 * 2 * 2);
    assert_eq!(rep.selected.len(), 5 * 2);
    assert!(rep.dead_reckoning_test.pos_rmse.is_finite());
    assert_eq!(rep.untrained_test.len(), 1);
    for r in &rep.runs {
        assert!(r.test.pos_rmse.is_finite() && r.curve.len() == 2, "{r:?}");
        // the per-step curve (12 steps) and the late and last-step errors
        assert_eq!(r.test_pos_by_step.len(), 12);
        assert!(r.test.pos_rmse_late.is_finite() && r.test.pos_rmse_last.is_finite());
    }
    assert_eq!(rep.dead_reckoning_test_by_step.len(), 12);
    for f in [
        "summary.md",
        "curves.csv",
        "fig2a.svg",
        "fig2b.svg",
        "fig2c.svg",
    ] {
        assert!(out.join(f).exists(), "{f}");
    }
    for f in ["fig2a.png", "fig2b.png", "fig2c.png"] {
        assert_eq!(&std::fs::read(out.join(f)).unwrap()[1..4], b"PNG");
    }
    let summary = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(summary.contains("SDBPF-PL-vanilla") && summary.contains("Dead reckoning"));
    assert!(summary.contains("position, last step"), "{summary}");

    // --test-particles: the same training (validation), a test evaluation with more particles
    let out16 = tmp("sweep-test16");
    let mut a: Vec<&str> = TINY.to_vec();
    a.extend(["--test-particles", "64", "--out", out16.to_str().unwrap()]);
    let o = sdpf(&a);
    assert!(o.status.success(), "{}", stderr(&o));
    let rep16: MazeReport =
        serde_json::from_str(&std::fs::read_to_string(out16.join("results.json")).unwrap())
            .unwrap();
    assert_eq!(rep16.config.test_particles, Some(64));
    let mut differ = 0;
    for (r, r16) in rep.runs.iter().zip(&rep16.runs) {
        assert_eq!(r.key, r16.key);
        assert_eq!(r.best_val, r16.best_val, "{:?}", r.key);
        differ += (r.test != r16.test) as usize;
    }
    assert_eq!(
        differ,
        rep.runs.len(),
        "every test evaluation used 64 particles"
    );

    // a second start reuses every run
    let o = sweep(&out);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(s.contains("resumed: 16 of 16"), "{s}");

    // the picture of a trained model filtering a trajectory
    let model = out.join("models").join("dbpf-r1e0-l0e0-s0.json");
    assert!(model.exists());
    let png = out.join("png");
    let o = sdpf(&[
        "render",
        "maze",
        "--steps",
        "12",
        "--model",
        model.to_str().unwrap(),
        "--out-dir",
        png.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        &std::fs::read(png.join("nav01_filter.png")).unwrap()[1..4],
        b"PNG"
    );
}

#[test]
fn bad_input_gets_a_clear_error() {
    let out = tmp("bad");
    let o_str = out.to_str().unwrap();
    let run = |extra: &[&str]| {
        // TINY with the flags of `extra` replaced
        let mut a: Vec<&str> = TINY[..2].to_vec();
        for pair in TINY[2..].chunks(2) {
            if !extra.contains(&pair[0]) {
                a.extend(pair);
            }
        }
        a.extend(extra);
        a.extend(["--out", o_str]);
        let o = sdpf(&a);
        assert!(!o.status.success());
        stderr(&o)
    };
    assert!(run(&["--ratios", "0"]).contains("(0, 1]"));
    assert!(run(&["--ratios", "1.5"]).contains("(0, 1]"));
    assert!(run(&["--particles", "0"]).contains("particle count"));
    assert!(run(&["--ratios", "0.001"]).contains("labels no step"));
    // an adapter is the GPU path's: named when none matches, refused on the CPU path
    assert!(run(&["--adapter", "cpu-path"]).contains("give it with --backend gpu"));
    // checkpointing is the CPU path's; a memory bound is a positive number of GB
    let e = run(&["--backend", "gpu", "--checkpoint-every", "2"]);
    assert!(e.contains("CPU path only"), "{e}");
    assert!(run(&["--tape-memory-gb", "0"]).contains("positive number of GB"));
    if gpu_common::or_skip(sdpf::gpu::adapter_summary()).is_some() {
        let e = run(&["--backend", "gpu", "--adapter", "no-such-adapter"]);
        assert!(
            e.contains("matching adapter name \"no-such-adapter\""),
            "{e}"
        );
    }
    // a maze data file of the wrong shape
    let bad = out.join("bad.bin");
    std::fs::write(&bad, b"SDPFMAZE\x01\x00\x00\x00garbage").unwrap();
    let e = run(&["--data", bad.to_str().unwrap()]);
    assert!(e.contains("bad.bin"), "{e}");
    // a model file for another model
    let other = out.join("other.json");
    std::fs::write(&other, r#"{"model": "nf-dpf", "params": [1.0]}"#).unwrap();
    let o = sdpf(&[
        "render",
        "maze",
        "--steps",
        "5",
        "--model",
        other.to_str().unwrap(),
        "--out-dir",
        o_str,
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("not a maze DPF model file"),
        "{}",
        stderr(&o)
    );
}

/// `--backend gpu` (the filter with its tape on the device) gives the CPU path's results:
/// every run's curve, best epoch and test metrics, to f32 rounding. The test evaluation runs
/// 100 particles rather than the preset's 1000: the device resamples from its own CDF (another
/// summation order), so where a systematic position falls within rounding of a CDF boundary it
/// takes the neighbouring ancestor; at 1000 particles over these 3 x 12 test steps one particle
/// does (step 10), which moves the test RMSE by 2e-4 relative, and at 100 none does.
#[test]
fn gpu_backend_gives_the_cpu_results() {
    if gpu_common::or_skip(sdpf::gpu::adapter_summary()).is_none() {
        return;
    }
    let load = |out: &Path| -> MazeReport {
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap()
    };
    let (oc, og) = (tmp("cpu"), tmp("gpu"));
    // one ratio and lambda, every method: the labelled and unlabelled losses all run
    let base: Vec<&str> = TINY
        .iter()
        .copied()
        .map(|a| match a {
            "0.5,1" => "1",
            "0.1,1" => "0.1",
            a => a,
        })
        .collect();
    let run = |out: &Path, backend: &str| {
        let mut a = base.clone();
        a.extend(["--test-particles", "100"]);
        a.extend(["--backend", backend, "--out", out.to_str().unwrap()]);
        let o = sdpf(&a);
        assert!(o.status.success(), "{}", stderr(&o));
        load(out)
    };
    let (rc, rg) = (run(&oc, "cpu"), run(&og, "gpu"));
    assert!(rg.backend.starts_with("gpu"), "{}", rg.backend);
    assert_eq!(rc.runs.len(), rg.runs.len());
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-4 * b.abs().max(1.0);
    let mut worst = 0f64;
    for (c, g) in rc.runs.iter().zip(&rg.runs) {
        assert_eq!(c.key, g.key);
        assert_eq!(c.best_epoch, g.best_epoch, "{:?}", c.key);
        for (pc, pg) in c.curve.iter().zip(&g.curve) {
            for (a, b) in [
                (pg.val.pos_rmse, pc.val.pos_rmse),
                (pg.val.heading_rmse, pc.val.heading_rmse),
                (pg.train_loss, pc.train_loss),
            ] {
                worst = worst.max((a - b).abs() / b.abs().max(1.0));
                assert!(
                    close(a, b),
                    "{:?} epoch {}: gpu {a} cpu {b}",
                    c.key,
                    pc.epoch
                );
            }
        }
        for (a, b) in [
            (g.test.pos_rmse, c.test.pos_rmse),
            (g.test.heading_rmse, c.test.heading_rmse),
        ] {
            worst = worst.max((a - b).abs() / b.abs().max(1.0));
            assert!(close(a, b), "{:?} test: gpu {a} cpu {b}", c.key);
        }
    }
    eprintln!("largest relative difference of the GPU runs from the CPU runs: {worst:.2e}");
}

/// `sdpf bench --models maze` writes one row per path asked for (the GPU row where an adapter
/// exists), each naming its path.
#[test]
fn bench_rows_for_both_paths() {
    let out = tmp("bench");
    let json = out.join("b.json");
    let gpu = sdpf::gpu::adapter_summary().is_ok();
    let backends = if gpu { "cpu,gpu" } else { "cpu" };
    let o = sdpf(&[
        "bench",
        "--models",
        "maze",
        "--backends",
        backends,
        "--maze-trajectories",
        "2",
        "--steps",
        "4",
        "--maze-particles",
        "5",
        "--out",
        json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let rows: Vec<sdpf::maze::bench::MazeBenchRow> =
        serde_json::from_str(&std::fs::read_to_string(out.join("b_maze.json")).unwrap()).unwrap();
    assert_eq!(rows.len(), 1 + gpu as usize);
    assert_eq!(rows[0].backend, "cpu");
    if gpu {
        assert!(rows[1].backend.starts_with("gpu ("), "{}", rows[1].backend);
    }
    for r in &rows {
        assert!(
            r.epoch_s > 0.0 && r.particle_steps_per_s.is_finite(),
            "{r:?}"
        );
    }
}

/// TINY with one ratio and one lambda (every method: five runs), on `backend` with
/// `--batch-runs k`, into `out`.
fn sweep_runs(out: &Path, backend: &str, k: &str) -> MazeReport {
    sweep_runs_with(out, backend, Some(k), None).0
}

/// The sweep of `sweep_runs` with `--batch-runs k` where given (else the default), on `threads`
/// threads where given; its report and its standard output.
fn sweep_runs_with(
    out: &Path,
    backend: &str,
    k: Option<&str>,
    threads: Option<&str>,
) -> (MazeReport, String) {
    let mut a: Vec<&str> = TINY
        .iter()
        .copied()
        .map(|a| match a {
            "0.5,1" => "1",
            "0.1,1" => "0.1",
            a => a,
        })
        .collect();
    a.extend(["--backend", backend, "--out", out.to_str().unwrap()]);
    if let Some(k) = k {
        a.extend(["--batch-runs", k]);
    }
    let mut c = Command::new(env!("CARGO_BIN_EXE_sdpf"));
    c.args(&a);
    if let Some(t) = threads {
        c.env("RAYON_NUM_THREADS", t);
    }
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let rep = std::fs::read_to_string(out.join("results.json")).unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout).to_string();
    (serde_json::from_str(&rep).unwrap(), stdout)
}

/// Every run of `b` (trained beside others) is bit for bit the run of `a` (trained alone):
/// curve, best epoch, test metrics, label count; and the saved models are the same files.
fn same_runs(a: &MazeReport, b: &MazeReport, oa: &Path, ob: &Path) {
    assert_eq!(a.runs.len(), 5);
    assert_eq!(a.runs.len(), b.runs.len());
    for (x, y) in a.runs.iter().zip(&b.runs) {
        assert_eq!(x.key, y.key);
        assert_eq!(
            (x.best_epoch, x.labels, x.best_val, x.test, x.initial_val),
            (y.best_epoch, y.labels, y.best_val, y.test, y.initial_val),
            "{:?}",
            x.key
        );
        assert_eq!(x.curve.len(), y.curve.len());
        for (p, q) in x.curve.iter().zip(&y.curve) {
            assert_eq!((p.train_loss, p.val), (q.train_loss, q.val), "{:?}", x.key);
        }
        let f = format!("{}.json", x.key.id());
        assert_eq!(
            std::fs::read(oa.join("models").join(&f)).unwrap(),
            std::fs::read(ob.join("models").join(&f)).unwrap(),
            "{f}"
        );
    }
    assert_eq!(a.selected, b.selected);
}

/// `--batch-runs 3` (runs of three and two trained side by side) gives every run the result
/// of `--batch-runs 1`, exactly, on the CPU path; 0 is a clear error.
#[test]
fn batch_runs_give_the_results_alone_cpu() {
    let (o1, o3) = (tmp("k1cpu"), tmp("k3cpu"));
    let (a, b) = (sweep_runs(&o1, "cpu", "1"), sweep_runs(&o3, "cpu", "3"));
    same_runs(&a, &b, &o1, &o3);
    let mut args: Vec<&str> = TINY.to_vec();
    args.extend(["--batch-runs", "0", "--out", o1.to_str().unwrap()]);
    let o = sdpf(&args);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("--batch-runs must be at least 1"),
        "{}",
        stderr(&o)
    );
}

/// The CPU path's default trains one run per core at once, each on a thread of its own (here
/// three): every run's result and model file are those of runs trained one at a time.
#[test]
fn runs_at_once_give_the_results_alone_cpu() {
    let (o1, ow) = (tmp("w1cpu"), tmp("w3cpu"));
    let a = sweep_runs(&o1, "cpu", "1");
    let (b, stdout) = sweep_runs_with(&ow, "cpu", None, Some("3"));
    assert!(
        stdout.contains("3 runs at once, one thread each"),
        "{stdout}"
    );
    same_runs(&a, &b, &o1, &ow);
}

/// As `batch_runs_give_the_results_alone_cpu`, on the GPU path.
#[test]
fn batch_runs_give_the_results_alone_gpu() {
    if gpu_common::or_skip(sdpf::gpu::adapter_summary()).is_none() {
        return;
    }
    let (o1, o3) = (tmp("k1gpu"), tmp("k3gpu"));
    let (a, b) = (sweep_runs(&o1, "gpu", "1"), sweep_runs(&o3, "gpu", "3"));
    assert!(b.backend.starts_with("gpu"), "{}", b.backend);
    same_runs(&a, &b, &o1, &o3);
}
