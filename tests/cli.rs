//! The built binary: success paths, and bad input gives a clear message and a non-zero exit.
use std::path::PathBuf;
use std::process::Command;

fn sdpf(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_sdpf"))
        .args(args)
        .env("SDPF_NO_ADAPTER", "1")
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sdpf-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn write(name: &str, text: &str) -> String {
    let p = tmp(name);
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

fn fails_with(args: &[&str], needle: &str) {
    let (ok, _, err) = sdpf(args);
    assert!(!ok, "{args:?} should fail");
    assert!(
        err.contains(needle),
        "{args:?}: expected `{needle}` in: {err}"
    );
}

#[test]
fn simulate_kalman_filter_roundtrip() {
    let data = tmp("lin.json").display().to_string();
    let (ok, out, err) = sdpf(&[
        "simulate",
        "linear",
        "--dim",
        "3",
        "--steps",
        "20",
        "--trajectories",
        "4",
        "--out",
        &data,
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("wrote 4 trajectories"));
    let (ok, out, err) = sdpf(&["kalman", "--data", &data]);
    assert!(ok, "{err}");
    assert!(out.contains("exact log p(y_1:T)"), "{out}");
    let (ok, out, err) = sdpf(&[
        "filter",
        "--data",
        &data,
        "--particles",
        "200",
        "--proposal",
        "optimal",
        "--backend",
        "cpu",
    ]);
    assert!(ok, "{err}");
    for k in [
        "ELBO",
        "exact log-likelihood",
        "RMSE against the truth",
        "RMSE against the Kalman mean",
    ] {
        assert!(out.contains(k), "missing {k}: {out}");
    }
}

#[test]
fn bad_datasets_name_the_problem() {
    let nan = write("nan.json", r#"{"observations": [[[1.0, NaN]]]}"#);
    fails_with(&["filter", "--data", &nan, "--backend", "cpu"], "NaN");
    let ragged = write(
        "ragged.json",
        r#"{"observations": [[[1.0], [2.0]], [[1.0]]]}"#,
    );
    fails_with(
        &["filter", "--data", &ragged, "--backend", "cpu"],
        "ragged arrays: `observations[1]` has 1 steps, expected 2",
    );
    let wrongdim = write("dim.json", r#"{"observations": [[[1.0, 2.0], [2.0]]]}"#);
    fails_with(
        &["filter", "--data", &wrongdim, "--backend", "cpu"],
        "wrong dimension: `observations[0][1]` has 1 values, expected 2",
    );
    let t0 = write("t0.json", r#"{"observations": [[]]}"#);
    fails_with(&["filter", "--data", &t0, "--backend", "cpu"], "T = 0");
    let states = write(
        "states.json",
        r#"{"observations": [[[1.0]]], "states": [[[1.0, 2.0]], [[1.0, 2.0]]]}"#,
    );
    fails_with(
        &["filter", "--data", &states, "--backend", "cpu"],
        "`states` has 2 trajectories, `observations` has 1",
    );
    fails_with(
        &[
            "filter",
            "--data",
            "/nonexistent/x.json",
            "--backend",
            "cpu",
        ],
        "/nonexistent/x.json",
    );
}

#[test]
fn bad_options_name_the_problem() {
    let sweep = tmp("sweep0").display().to_string();
    fails_with(
        &[
            "experiment",
            "linear",
            "--batch-runs",
            "0",
            "--backend",
            "cpu",
            "--out",
            &sweep,
        ],
        "--batch-runs must be at least 1, got 0",
    );
    let data = tmp("lin2.json").display().to_string();
    assert!(
        sdpf(&[
            "simulate",
            "linear",
            "--dim",
            "2",
            "--steps",
            "5",
            "--trajectories",
            "5",
            "--out",
            &data
        ])
        .0
    );
    fails_with(
        &[
            "filter",
            "--data",
            &data,
            "--particles",
            "0",
            "--backend",
            "cpu",
        ],
        "particle count must be at least 1, got 0",
    );
    fails_with(
        &["train", "--data", &data, "--ratio", "0", "--backend", "cpu"],
        "labelled ratio must lie in (0, 1], got 0",
    );
    fails_with(
        &[
            "train",
            "--data",
            &data,
            "--ratio",
            "1.5",
            "--backend",
            "cpu",
        ],
        "labelled ratio must lie in (0, 1], got 1.5",
    );
    fails_with(
        &[
            "train",
            "--data",
            &data,
            "--particles",
            "0",
            "--backend",
            "cpu",
        ],
        "--particles must be at least 1",
    );
    fails_with(
        &["simulate", "linear", "--steps", "0", "--out", &data],
        "must be at least 1",
    );
}

#[test]
fn train_writes_a_result() {
    let out = tmp("train.json").display().to_string();
    let model = tmp("model.json").display().to_string();
    let (ok, stdout, err) = sdpf(&[
        "train",
        "--dim",
        "2",
        "--iterations",
        "3",
        "--particles",
        "16",
        "--backend",
        "cpu",
        "--out",
        &out,
        "--model-out",
        &model,
        "--method",
        "sdpf-pl",
    ]);
    assert!(ok, "{err}");
    assert!(stdout.contains("test RMSE"), "{stdout}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(v["method"], "SDPF-PL");
    assert!(v["test_rmse"].as_f64().unwrap().is_finite());
    // the saved model filters new data
    let data = tmp("lin3.json").display().to_string();
    assert!(
        sdpf(&[
            "simulate",
            "linear",
            "--dim",
            "2",
            "--steps",
            "10",
            "--trajectories",
            "2",
            "--out",
            &data
        ])
        .0
    );
    let (ok, stdout, err) = sdpf(&[
        "filter",
        "--model",
        &model,
        "--data",
        &data,
        "--particles",
        "50",
        "--backend",
        "cpu",
    ]);
    assert!(ok, "{err}");
    assert!(stdout.contains("nf-dpf"), "{stdout}");
}

#[test]
fn bench_samples_oversized_configurations() {
    // N x B x T = 20 x 4 x 3 = 240 is over the limit of 100: measured on 1 trajectory of 4
    let out = tmp("bench_sampled.json").display().to_string();
    let (ok, stdout, err) = sdpf(&[
        "bench",
        "--backends",
        "cpu",
        "--models",
        "known",
        "--particles",
        "5,20",
        "--batches",
        "4",
        "--steps",
        "3",
        "--dim",
        "2",
        "--max-particle-steps",
        "100",
        "--sample-trajectories",
        "1",
        "--out",
        &out,
    ]);
    assert!(ok, "{err}");
    assert!(stdout.contains("ran 1 of 4"), "{stdout}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(v["complete"], true);
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for r in rows {
        assert!(r["skipped"].is_null(), "{r}");
        assert_eq!(r["b"], 4);
        assert!(r["fwd_bwd_steps_per_s"].as_f64().is_some_and(|x| x > 0.0));
        let sampled = r["n"] == 20;
        assert_eq!(r["sampled_b"].as_u64(), sampled.then_some(1), "{r}");
        // forward seconds of N x sampled trajectories x T particle-steps
        let br = if sampled { 1.0 } else { 4.0 };
        let steps = r["n"].as_f64().unwrap() * br * 3.0;
        let rate = steps / r["forward_s"].as_f64().unwrap();
        let got = r["forward_steps_per_s"].as_f64().unwrap();
        assert!((rate / got - 1.0).abs() < 1e-9, "{rate} vs {got}");
    }
}

#[test]
fn bench_writes_every_configuration() {
    let out = tmp("bench.json").display().to_string();
    let (ok, stdout, err) = sdpf(&[
        "bench",
        "--backends",
        "cpu,gpu",
        "--models",
        "known,nf",
        "--particles",
        "10,20",
        "--batches",
        "1,2",
        "--steps",
        "3",
        "--dim",
        "2",
        "--out",
        &out,
    ]);
    assert!(ok, "{err}");
    assert!(stdout.contains("f+b steps/s"), "{stdout}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(v["complete"], true);
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(
        rows.len(),
        2 * 2 * 2 * 2,
        "one row per (backend, model, N, B)"
    );
    for r in rows {
        let measured = r["forward_steps_per_s"].as_f64().is_some_and(|x| x > 0.0)
            && r["fwd_bwd_steps_per_s"].as_f64().is_some_and(|x| x > 0.0);
        let skipped = r["skipped"].as_str().is_some_and(|s| !s.is_empty());
        assert!(measured || skipped, "{r}");
    }
    // the CPU rows are always measured
    assert!(rows
        .iter()
        .filter(|r| r["backend"].as_str().unwrap().starts_with("cpu"))
        .all(|r| r["skipped"].is_null()));
}

#[test]
fn partly_labelled_states_load() {
    // null states mark unlabelled steps, also before the first labelled one
    let text = r#"{"observations": [[[0.1], [0.2], [0.3]]], "states": [[null, [1.5], null]]}"#;
    let ds = sdpf::data::Dataset::from_json_str(text, "inline").unwrap();
    assert_eq!(ds.d, 1);
    assert_eq!(ds.state(0, 0), None);
    assert_eq!(ds.state(0, 1), Some(&[1.5f32][..]));
    assert_eq!(ds.state(0, 2), None);
    assert!(ds
        .full_states()
        .unwrap_err()
        .contains("trajectory 0 step 0 is missing"));
    // a save/load round trip keeps the gaps
    let p = tmp("partial.json");
    ds.save(&p).unwrap();
    assert_eq!(
        sdpf::data::Dataset::load(&p).unwrap().state_mask,
        ds.state_mask
    );
}
