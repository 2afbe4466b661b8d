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

/// `sdpf` run in `dir` (for commands that write relative paths).
fn sdpf_in(dir: &std::path::Path, args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_sdpf"))
        .args(args)
        .current_dir(dir)
        .env("SDPF_NO_ADAPTER", "1")
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn sha256_hex(path: &std::path::Path) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(std::fs::read(path).unwrap())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// README.md's "Your own data" commands, exactly as written there, from a CSV file to a model
/// to an estimates file; then what the model file records.
#[test]
fn readme_your_own_data_commands_run() {
    let readme =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap();
    let section = &readme[readme.find("## Your own data").expect("the section")..];
    let block = &section[section.find("```sh\n").unwrap() + 6..];
    let block = &block[..block.find("```").unwrap()];
    let lines: Vec<&str> = block.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 4, "four commands: {lines:?}");
    let dir = tmp("own-data");
    std::fs::create_dir_all(&dir).unwrap();
    for line in &lines {
        let (cmd, redirect) = match line.split_once(" > ") {
            Some((c, f)) => (c, Some(f.trim())),
            None => (*line, None),
        };
        let words: Vec<&str> = cmd.split_whitespace().collect();
        assert_eq!(words[0], "sdpf", "{line}");
        let (ok, stdout, err) = sdpf_in(&dir, &words[1..]);
        assert!(ok, "{line}: {err}");
        if let Some(f) = redirect {
            std::fs::write(dir.join(f), stdout).unwrap();
        }
    }
    // the estimates: a header and one row per trajectory and step, finite
    let est = std::fs::read_to_string(dir.join("estimates.csv")).unwrap();
    assert_eq!(
        est.lines().next().unwrap(),
        "traj,t,x_1,x_2,log_lik_increment"
    );
    assert_eq!(est.lines().count(), 1 + 10 * 20);
    let e = sdpf::data::estimates::Estimates::load(&dir.join("estimates.csv")).unwrap();
    assert_eq!((e.n_traj, e.t, e.d), (10, 20, 2));
    // the model's provenance: version, settings of the config, the data file and its hash
    let mf = sdpf::experiment::model_file::ModelFile::load(&dir.join("model.json")).unwrap();
    assert_eq!(mf.format, sdpf::experiment::model_file::MODEL_FORMAT);
    let p = mf.provenance.expect("provenance");
    assert_eq!(p.sdpf_version, env!("CARGO_PKG_VERSION"));
    assert!(p.command.iter().any(|w| w == "run.toml"), "{:?}", p.command);
    assert_eq!(p.settings["iterations"], 20);
    assert_eq!(p.settings["data"], "data.csv");
    assert_eq!(p.data.len(), 1);
    assert_eq!(p.data[0].file, "data.csv");
    assert_eq!(p.data[0].sha256, sha256_hex(&dir.join("data.csv")));
    assert_eq!(p.data[0].labels, 10 * 20);
    assert!(p.metrics["best_val"].as_f64().unwrap().is_finite());
    assert_eq!(p.metrics["val_metric"], "rmse");
}

/// Each bad file gets its named error through the CLI and leaves no output file behind.
#[test]
fn bad_files_leave_no_output() {
    let h = "traj,t,y_1,y_2,x_1,x_2\n";
    let cases = [
        (
            "ragged.csv",
            format!("{h}0,0,1,2,3,4\n0,1,1,2\n"),
            "line 3: ragged row",
        ),
        (
            "width.csv",
            format!("{h}0,0,1,2,3,4\n0,1,1,2,,4\n"),
            "line 3, column `x_1`: label of the wrong width",
        ),
        (
            "nanobs.csv",
            format!("{h}0,0,1,nan,3,4\n"),
            "line 2, column `y_2`: empty or NaN",
        ),
        (
            "unknown.csv",
            "traj,t,y_1,z\n0,0,1,2\n".to_string(),
            "unknown column `z`",
        ),
    ];
    for (name, text, needle) in cases {
        let data = write(name, &text);
        let model = tmp(&format!("{name}.model.json"));
        let result = tmp(&format!("{name}.result.json"));
        let est = tmp(&format!("{name}.est.csv"));
        let train = [
            "train",
            "--data",
            &data,
            "--iterations",
            "1",
            "--particles",
            "8",
            "--backend",
            "cpu",
            "--out",
            result.to_str().unwrap(),
            "--model-out",
            model.to_str().unwrap(),
        ];
        fails_with(&train, needle);
        fails_with(&train, &data);
        let filter = [
            "filter",
            "--data",
            &data,
            "--backend",
            "cpu",
            "--out",
            est.to_str().unwrap(),
        ];
        fails_with(&filter, needle);
        for f in [&model, &result, &est] {
            assert!(!f.exists(), "{name}: {} was written", f.display());
        }
    }
    // a NumPy archive with NaN in the observations
    let mut ds = sdpf::data::linear::simulate(&sdpf::data::linear::LinearSpec {
        d: 2,
        t: 3,
        trajectories: 5,
        seed: 0,
    });
    ds.observations[7] = f32::NAN;
    let nan_npz = tmp("nanobs.npz");
    std::fs::write(&nan_npz, sdpf::data::formats::to_npz(&ds)).unwrap();
    let est = tmp("nanobs.est.json");
    fails_with(
        &[
            "filter",
            "--data",
            nan_npz.to_str().unwrap(),
            "--backend",
            "cpu",
            "--out",
            est.to_str().unwrap(),
        ],
        "`observations`[1][0][1] is NaN",
    );
    assert!(!est.exists());

    // an unknown output format fails before filtering, writing nothing
    let good = write("good.csv", "traj,t,y_1\n0,0,1\n0,1,2\n");
    fails_with(
        &[
            "filter",
            "--data",
            &good,
            "--backend",
            "cpu",
            "--out",
            "x.xlsx",
        ],
        ".json, .csv or .npy",
    );
    assert!(!std::path::Path::new("x.xlsx").exists());
}

/// A partially labelled file trains (issue 20's reproduction); validation without labels
/// selects by -ELBO and says so; filter --out writes every format.
#[test]
fn partially_labelled_file_trains_and_filters_into_files() {
    use sdpf::data::linear::{simulate, LinearSpec};
    let mut ds = simulate(&LinearSpec {
        d: 2,
        t: 6,
        trajectories: 5,
        seed: 2,
    });
    // labels only in trajectory 1, every other step
    ds.state_mask = Some((0..30).map(|k| k / 6 == 1 && k % 2 == 0).collect());
    let data = tmp("partial5.json");
    ds.save(&data).unwrap();
    let mut unlabelled = ds.subset(0..2);
    unlabelled.states = None;
    unlabelled.state_mask = None;
    unlabelled.d = 0;
    let valid = tmp("valid_nolabels.npz");
    unlabelled.save(&valid).unwrap();
    let model = tmp("partial5.model.json");
    let (ok, stdout, err) = sdpf(&[
        "train",
        "--data",
        data.to_str().unwrap(),
        "--valid",
        valid.to_str().unwrap(),
        "--iterations",
        "2",
        "--particles",
        "8",
        "--backend",
        "cpu",
        "--out",
        tmp("partial5.result.json").to_str().unwrap(),
        "--model-out",
        model.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(
        stdout.contains("chosen by the unsupervised objective"),
        "{stdout}"
    );
    assert!(stdout.contains(", 3 labels,"), "{stdout}");
    assert!(stdout.contains("no test set"), "{stdout}");
    let mf = sdpf::experiment::model_file::ModelFile::load(&model).unwrap();
    let p = mf.provenance.unwrap();
    assert_eq!(p.data[1].role, "valid");
    assert_eq!(p.data[1].sha256, sha256_hex(&valid));
    assert_eq!(p.metrics["val_metric"], "neg_elbo");
    for ext in ["json", "csv", "npy"] {
        let out = tmp(&format!("partial5.est.{ext}"));
        let (ok, stdout, err) = sdpf(&[
            "filter",
            "--model",
            model.to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
            "--particles",
            "16",
            "--backend",
            "cpu",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
        assert!(stdout.contains("wrote"), "{stdout}");
        assert!(
            stdout.contains("RMSE over the 3 labelled steps"),
            "{stdout}"
        );
        let e = sdpf::data::estimates::Estimates::load(&out).unwrap();
        assert_eq!((e.n_traj, e.t, e.d), (5, 6, 2), "{ext}");
    }
    // a CSV whose state columns are all empty trains the unsupervised term alone
    let mut csv = String::from("traj,t,y_1,y_2,x_1,x_2\n");
    for b in 0..5 {
        for t in 0..6 {
            csv.push_str(&format!(
                "{b},{t},{},{},,\n",
                ds.obs(b, t)[0],
                ds.obs(b, t)[1]
            ));
        }
    }
    let nolabels = write("nolabels.csv", &csv);
    let (ok, stdout, err) = sdpf(&[
        "train",
        "--data",
        &nolabels,
        "--iterations",
        "1",
        "--particles",
        "8",
        "--backend",
        "cpu",
        "--out",
        tmp("nolabels.result.json").to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(
        stdout.contains("has no labels: the initial particles are standard normal"),
        "{stdout}"
    );
    assert!(
        stdout.contains("no test RMSE (the test part has no labels), 0 labels"),
        "{stdout}"
    );
    // DPF has nothing to learn from a file without labels
    let (ok, _, err) = sdpf(&[
        "train",
        "--data",
        valid.to_str().unwrap(),
        "--method",
        "dpf",
        "--backend",
        "cpu",
    ]);
    assert!(!ok && err.contains("no `states`"), "{err}");
}

/// Model files: a newer format and other dimensions are refused by name.
#[test]
fn model_files_of_other_versions_or_dimensions_are_refused() {
    use sdpf::model::{Model, NfDpf, NfDpfSpec};
    let nf = NfDpf::new(NfDpfSpec::new(2, 2));
    let params: Vec<f64> = nf.init_params(0).iter().map(|&v| v as f64).collect();
    let model = Model::Nf(nf);
    let mf = sdpf::experiment::model_file::ModelFile {
        format: sdpf::experiment::model_file::MODEL_FORMAT,
        layout: model.layout(),
        model,
        params,
        provenance: None,
    };
    let good = tmp("m2.json");
    mf.save(&good).unwrap();
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&good).unwrap()).unwrap();
    v["format"] = 99.into();
    let newer = write("m99.json", &v.to_string());
    let data3 = tmp("d3.json");
    sdpf::data::linear::simulate(&sdpf::data::linear::LinearSpec {
        d: 3,
        t: 4,
        trajectories: 2,
        seed: 0,
    })
    .save(&data3)
    .unwrap();
    let d3 = data3.to_str().unwrap();
    fails_with(
        &[
            "filter",
            "--model",
            &newer,
            "--data",
            d3,
            "--backend",
            "cpu",
        ],
        "model file format 99",
    );
    fails_with(
        &[
            "filter",
            "--model",
            good.to_str().unwrap(),
            "--data",
            d3,
            "--backend",
            "cpu",
        ],
        "observations have dimension 3, the model",
    );
    // same observations, other state dimension
    let mut ds = sdpf::data::linear::simulate(&sdpf::data::linear::LinearSpec {
        d: 2,
        t: 4,
        trajectories: 2,
        seed: 0,
    });
    ds.d = 1;
    ds.states = Some(ds.states.unwrap()[..8].to_vec());
    let d1 = tmp("d1.json");
    ds.save(&d1).unwrap();
    fails_with(
        &[
            "filter",
            "--model",
            good.to_str().unwrap(),
            "--data",
            d1.to_str().unwrap(),
            "--backend",
            "cpu",
        ],
        "states have dimension 1, the model",
    );
    // a file from before provenance (format 1, no `format` field) still loads
    v.as_object_mut().unwrap().remove("format");
    let old = write("m1.json", &v.to_string());
    assert_eq!(
        sdpf::experiment::model_file::ModelFile::load(std::path::Path::new(&old))
            .unwrap()
            .format,
        1
    );
}

/// --config: every key a flag, the command line overrides it, unknown keys are named;
/// --print-config writes what --config reads.
#[test]
fn train_config_file_and_print_config() {
    let cfg = write(
        "run.toml",
        "iterations = 7\nlr = 0.25\nmethod = \"sdpf-pl\"\nbootstrap = true\nval_every = 3\n",
    );
    let (ok, stdout, err) = sdpf(&["train", "--config", &cfg, "--lr", "0.5", "--print-config"]);
    assert!(ok, "{err}");
    let t: toml::Table = stdout.parse().unwrap();
    assert_eq!(t["iterations"].as_integer(), Some(7));
    assert_eq!(t["lr"].as_float(), Some(0.5), "the flag overrides the file");
    assert_eq!(t["method"].as_str(), Some("sdpf-pl"));
    assert_eq!(t["bootstrap"].as_bool(), Some(true));
    assert_eq!(t["val-every"].as_integer(), Some(3));
    assert_eq!(t["particles"].as_integer(), Some(64), "defaults included");
    assert!(!t.contains_key("print-config") && !t.contains_key("config"));
    // the printed file reads back to the same settings
    let again = write("again.toml", &stdout);
    let (ok, stdout2, err) = sdpf(&["train", "--config", &again, "--print-config"]);
    assert!(ok, "{err}");
    assert_eq!(stdout2, stdout);
    let bad = write("bad.toml", "iterations = 7\nlearning_rate = 0.1\n");
    fails_with(
        &["train", "--config", &bad, "--print-config"],
        "unknown key `learning_rate`",
    );
    let badv = write("badv.toml", "iterations = \"many\"\n");
    fails_with(&["train", "--config", &badv, "--print-config"], "many");
    let syntax = write("syntax.toml", "iterations = \n");
    fails_with(&["train", "--config", &syntax], "not valid TOML");
}

/// --particles-out: the clouds of the chosen steps, whose weights sum to 1 and whose weighted
/// means are the estimates of those steps; steps beyond T are named.
#[test]
fn filter_writes_particle_clouds() {
    let data = tmp("clouds.json");
    sdpf::data::linear::simulate(&sdpf::data::linear::LinearSpec {
        d: 2,
        t: 5,
        trajectories: 3,
        seed: 1,
    })
    .save(&data)
    .unwrap();
    let (est, clouds) = (tmp("clouds.est.json"), tmp("clouds.npy"));
    let args = |steps: &str| {
        vec![
            "filter".to_string(),
            "--data".into(),
            data.display().to_string(),
            "--particles".into(),
            "7".into(),
            "--backend".into(),
            "cpu".into(),
            "--out".into(),
            est.display().to_string(),
            "--particles-out".into(),
            clouds.display().to_string(),
            "--particle-steps".into(),
            steps.into(),
        ]
    };
    let a = args("4,1");
    let (ok, _, err) = sdpf(&a.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    assert!(ok, "{err}");
    let c = sdpf::data::npy::parse(&std::fs::read(&clouds).unwrap()).unwrap();
    assert_eq!(c.shape, vec![2, 3, 7, 3]);
    let e = sdpf::data::estimates::Estimates::load(&est).unwrap();
    for (k, step) in [1usize, 4].into_iter().enumerate() {
        for b in 0..3 {
            let rows = &c.data[(k * 3 + b) * 7 * 3..(k * 3 + b + 1) * 7 * 3];
            let w: Vec<f64> = rows.chunks(3).map(|r| r[2].exp()).collect();
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-5);
            for j in 0..2 {
                let mean: f64 = rows.chunks(3).zip(&w).map(|(r, w)| w * r[j]).sum();
                let want = e.means[(b * 5 + step) * 2 + j];
                assert!(
                    (mean - want).abs() < 1e-5,
                    "step {step} traj {b}: {mean} vs {want}"
                );
            }
        }
    }
    std::fs::remove_file(&clouds).unwrap();
    let a = args("5");
    fails_with(
        &a.iter().map(|s| s.as_str()).collect::<Vec<_>>(),
        "particle step 5 is beyond the data's 5 steps",
    );
    assert!(!clouds.exists());
}
