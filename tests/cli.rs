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
