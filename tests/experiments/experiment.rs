//! The linear sweep end to end: files, one entry per (method, ratio, seed), and resume after a kill.
use sdpf::experiment::types::SweepReport;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sdpf-exp-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

const TINY: &[&str] = &[
    "experiment",
    "linear",
    "--dims",
    "2",
    "--ratios",
    "0.01,1",
    "--seeds",
    "2",
    "--lambdas",
    "1,0.01",
    "--particles",
    "8",
    "--iterations",
    "4",
];

fn cmd(out: &Path, backend: &str) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_sdpf"));
    c.args(TINY).args(["--backend", backend, "--out"]).arg(out);
    c
}

fn load(out: &Path) -> SweepReport {
    serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap()
}

fn check_files(out: &Path) -> SweepReport {
    for f in [
        "results.json",
        "summary.md",
        "curves.csv",
        "fig1a_d2.svg",
        "fig1a_d2.png",
        "fig1b_d2.svg",
        "fig1b_d2.png",
    ] {
        assert!(out.join(f).exists(), "missing {f}");
    }
    let rep = load(out);
    // 3 methods x 2 ratios selected, each with both seeds; DPF has 1 lambda, the others 2
    assert_eq!(rep.selected.len(), 6);
    for s in &rep.selected {
        assert_eq!(s.seeds, vec![0, 1], "{:?} {}", s.method, s.ratio);
        assert!(s.test_rmse.iter().all(|v| v.is_finite()));
    }
    assert_eq!(rep.runs.len(), 2 * (2 + 2 * 2 + 2 * 2));
    rep
}

#[test]
fn tiny_sweep_on_cpu() {
    let out = tmp("cpu");
    let o = cmd(&out, "cpu").output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    check_files(&out);
}

#[test]
fn killed_sweep_resumes_without_redoing_runs() {
    let full = tmp("full");
    assert!(cmd(&full, "cpu").output().unwrap().status.success());
    let reference = load(&full);

    let out = tmp("killed");
    let mut child = cmd(&out, "cpu")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let runs = out.join("runs");
    let t0 = Instant::now();
    let count = |p: &Path| {
        std::fs::read_dir(p)
            .map(|d| {
                d.filter(|e| {
                    e.as_ref()
                        .unwrap()
                        .path()
                        .extension()
                        .is_some_and(|x| x == "json")
                })
                .count()
            })
            .unwrap_or(0)
    };
    while count(&runs) < 3 && t0.elapsed() < Duration::from_secs(300) {
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let done_before = count(&runs);
    assert!(
        done_before >= 3 && done_before < reference.runs.len(),
        "killed after {done_before} runs"
    );
    let mtimes: Vec<_> = std::fs::read_dir(&runs)
        .unwrap()
        .map(|e| e.unwrap())
        .map(|e| (e.path(), e.metadata().unwrap().modified().unwrap()))
        .collect();

    let o = cmd(&out, "cpu").output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains(&format!("resumed: {done_before} of")),
        "{stdout}"
    );
    // finished runs were not redone: their files are untouched
    for (p, t) in mtimes {
        if p.extension().is_some_and(|x| x == "json") {
            assert_eq!(
                std::fs::metadata(&p).unwrap().modified().unwrap(),
                t,
                "{} rewritten",
                p.display()
            );
        }
    }
    let resumed = check_files(&out);
    for (a, b) in resumed.runs.iter().zip(&reference.runs) {
        assert_eq!(a.key, b.key);
        assert_eq!(a.test_rmse, b.test_rmse, "{:?}", a.key);
        assert_eq!(a.best_val_rmse, b.best_val_rmse, "{:?}", a.key);
    }
}

#[test]
fn two_shards_merged_give_the_unsharded_results() {
    let full = tmp("unsharded");
    let o = cmd(&full, "cpu").output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let reference = load(&full);

    let out = tmp("sharded");
    for shard in ["1/2", "2/2"] {
        let o = cmd(&out, "cpu").args(["--shard", shard]).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(
            stdout.contains(&format!("shard {shard}: 10 runs done")),
            "{stdout}"
        );
        // a shard writes runs only, no report
        assert!(!out.join("results.json").exists());
    }
    let o = cmd(&out, "cpu").arg("--report-only").output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let merged = check_files(&out);
    assert_eq!(merged.runs.len(), reference.runs.len());
    for (a, b) in merged.runs.iter().zip(&reference.runs) {
        assert_eq!(a.key, b.key);
        assert_eq!(a.test_rmse, b.test_rmse, "{:?}", a.key);
        assert_eq!(a.best_val_rmse, b.best_val_rmse, "{:?}", a.key);
    }
    assert_eq!(
        serde_json::to_value(&merged.selected).unwrap(),
        serde_json::to_value(&reference.selected).unwrap()
    );
    assert_eq!(merged.kalman_test_rmse, reference.kalman_test_rmse);

    // bad shards and an empty folder are named errors
    for bad in ["0/2", "3/2", "2", "a/b"] {
        let o = cmd(&out, "cpu").args(["--shard", bad]).output().unwrap();
        assert!(!o.status.success());
        assert!(
            String::from_utf8_lossy(&o.stderr).contains("--shard"),
            "{bad}"
        );
    }
    let empty = tmp("empty");
    let o = cmd(&empty, "cpu").arg("--report-only").output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--report-only"));
}

/// Runs trained one at a time on the shared pool and three at once, each on a thread of its
/// own (the CPU path's workers, `CpuBackend::inline_stages`), give the same results.
#[test]
fn runs_at_once_give_the_results_of_runs_one_at_a_time() {
    let mut reports = vec![];
    for threads in ["1", "3"] {
        let out = tmp(&format!("threads{threads}"));
        let o = cmd(&out, "cpu")
            .env("RAYON_NUM_THREADS", threads)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let stdout = String::from_utf8_lossy(&o.stdout);
        let want = if threads == "1" {
            "up to 1 runs side by side"
        } else {
            "3 runs at once, one thread each"
        };
        assert!(stdout.contains(want), "{stdout}");
        reports.push(check_files(&out));
    }
    for (a, b) in reports[0].runs.iter().zip(&reports[1].runs) {
        assert_eq!(a.key, b.key);
        assert_eq!(a.test_rmse, b.test_rmse, "{:?}", a.key);
        assert_eq!(a.best_val_rmse, b.best_val_rmse, "{:?}", a.key);
    }
}

/// The maze sweep on the shared engine: two shards and a report over them give the report of
/// the whole sweep; a second start reuses every run; its model files carry format 2
/// provenance, and a model file without (format 1) still loads.
#[test]
fn maze_shards_merge_and_models_carry_provenance() {
    use sdpf::experiment::maze::MazeReport;
    use sdpf::experiment::model_file::{MazeModelFile, MODEL_FORMAT};
    let maze = |out: &Path, extra: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_sdpf"))
            .args([
                "experiment",
                "maze",
                "--split",
                "6,3,3",
                "--steps",
                "12",
                "--ratios",
                "1",
                "--methods",
                "dbpf",
                "--epochs",
                "1",
                "--seeds",
                "3",
                // the default's 2000 pretraining steps would dominate a test of the sweep
                "--pretrain-steps",
                "0",
                "--out",
            ])
            .arg(out)
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).to_string()
    };
    let load = |out: &Path| -> MazeReport {
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap()
    };
    let (full, parts) = (tmp("maze-full"), tmp("maze-shards"));
    maze(&full, &[]);
    assert!(maze(&full, &[]).contains("resumed: 3 of 3"));
    for k in ["1/2", "2/2"] {
        let s = maze(&parts, &["--shard", k]);
        assert!(s.contains(&format!("shard {k}")), "{s}");
        assert!(
            !parts.join("results.json").exists(),
            "a shard writes no report"
        );
    }
    maze(&parts, &["--report-only"]);
    let (a, b) = (load(&full), load(&parts));
    assert_eq!(b.backend, "none (report only)");
    assert_eq!(a.runs.len(), 3);
    for (x, y) in a.runs.iter().zip(&b.runs) {
        assert_eq!((x.key, x.best_val, x.test), (y.key, y.best_val, y.test));
    }
    assert_eq!(a.selected, b.selected);

    let model = full.join("models").join("dbpf-r1e0-l0e0-s0.json");
    let m = MazeModelFile::load(&model).unwrap();
    assert_eq!(m.format, MODEL_FORMAT);
    let p = m.provenance.as_ref().unwrap();
    assert_eq!(p.settings["run"]["seed"], 0);
    assert_eq!(p.metrics["labels"], a.runs[0].labels);
    // the same model as a format-1 file: no format, no provenance
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&model).unwrap()).unwrap();
    let o = v.as_object_mut().unwrap();
    o.remove("format");
    o.remove("provenance");
    let old = full.join("old_model.json");
    std::fs::write(&old, serde_json::to_string(&v).unwrap()).unwrap();
    let m1 = MazeModelFile::load(&old).unwrap();
    assert_eq!((m1.format, m1.provenance.is_none()), (1, true));
    assert_eq!(m1.params, m.params);
    // a newer format is refused with its version
    v["format"] = (MODEL_FORMAT + 1).into();
    std::fs::write(&old, serde_json::to_string(&v).unwrap()).unwrap();
    let e = MazeModelFile::load(&old).unwrap_err();
    assert!(e.contains("newer"), "{e}");
    for d in [full, parts] {
        let _ = std::fs::remove_dir_all(d);
    }
}
