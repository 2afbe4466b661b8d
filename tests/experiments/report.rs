//! The Experiment 1 report: files written, readable back, tables complete, figures non-trivial.
use sdpf::experiment::types::{select, RunKey, RunResult, SweepReport};
use sdpf::report::{terminal_table, write_report};
use sdpf::train::{CurvePoint, Method};
use std::path::{Path, PathBuf};

const METHODS: [Method; 3] = [Method::Dpf, Method::SdpfElbo, Method::SdpfPl];

/// Deterministic noise in [-1, 1].
fn noise(a: u64, b: u64) -> f64 {
    let mut x = a.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ b.wrapping_mul(0xc2b2_ae3d_27d4_eb4f);
    x ^= x >> 31;
    x = x.wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x ^= x >> 29;
    (x % 20001) as f64 / 10000.0 - 1.0
}

/// Final test RMSE of a method at a ratio: fewer labels hurt DPF most.
fn level(m: Method, ratio: f64, lambda: f64) -> f64 {
    let scarcity = -ratio.log10(); // 3 at 0.1%, 0 at 100%
    let gain = match m {
        Method::Dpf => 0.0,
        Method::SdpfElbo => 0.09,
        Method::SdpfPl => 0.07,
    };
    let lam_pen = if lambda == 0.1 { 0.02 } else { 0.0 };
    0.45 + scarcity * (0.22 - gain) + lam_pen
}

fn run(
    dim: usize,
    method: Method,
    ratio: f64,
    lambda: f64,
    seed: u64,
    n_points: usize,
) -> RunResult {
    let lv = level(method, ratio, lambda) * (1.0 + 0.1 * (dim as f64 - 2.0));
    let tag = (dim as u64) << 40 | (method as u64) << 32 | ((ratio * 1e4) as u64) << 8 | seed;
    let curve: Vec<CurvePoint> = (0..n_points)
        .map(|i| {
            let iter = i * 25;
            let val = lv + 1.6 * (-(iter as f64) / 60.0).exp() + 0.03 * noise(tag, i as u64);
            CurvePoint {
                iter,
                loss: 2.0 * val + 0.1,
                val_rmse: val,
            }
        })
        .collect();
    let best = curve
        .iter()
        .map(|p| p.val_rmse)
        .fold(f64::INFINITY, f64::min);
    RunResult {
        key: RunKey {
            dim,
            method,
            ratio,
            lambda,
            seed,
        },
        initial_val_rmse: curve[0].val_rmse,
        best_val_rmse: best,
        best_iter: curve
            .iter()
            .min_by(|a, b| a.val_rmse.total_cmp(&b.val_rmse))
            .unwrap()
            .iter,
        test_rmse: lv + 0.04 * noise(tag, 999),
        labels: ((ratio * 2000.0).round() as usize).max(1),
        iterations_run: curve.last().unwrap().iter,
        seconds: 1.5,
        recoveries: vec![],
        curve,
    }
}

fn synthetic(dims: &[usize], ratios: &[f64], lambdas: &[f64], seeds: &[u64]) -> SweepReport {
    let mut runs = Vec::new();
    for &dim in dims {
        for &m in &METHODS {
            for &ratio in ratios {
                let ls: Vec<f64> = if m.uses_lambda() {
                    lambdas.to_vec()
                } else {
                    vec![0.0]
                };
                for &lambda in &ls {
                    for &seed in seeds {
                        // Seed 1 stops early: its curve is shorter than the others.
                        let n = if seed == 1 { 8 } else { 10 };
                        runs.push(run(dim, m, ratio, lambda, seed, n));
                    }
                }
            }
        }
    }
    let selected = select(&runs);
    let kalman_test_rmse = dims
        .iter()
        .flat_map(|&d| {
            seeds
                .iter()
                .map(move |&s| (d, s, 0.42 + 0.01 * noise(d as u64, s)))
        })
        .collect();
    SweepReport {
        experiment: "Experiment 1 (linear-Gaussian)".into(),
        config: serde_json::json!({"dims": dims, "ratios": ratios, "lambdas": lambdas, "seeds": seeds}),
        backend: "cpu".into(),
        version: "test".into(),
        wall_seconds: 12.5,
        runs,
        selected,
        kalman_test_rmse,
    }
}

/// A fresh output folder under the target tmp dir (kept, so the figures can be looked at).
fn out_dir(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("report")
        .join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Decode a PNG and check it is a full-size picture with more than a handful of colours.
fn check_png(path: &Path) {
    let bytes = std::fs::read(path).unwrap();
    assert!(
        bytes.len() > 10_000,
        "{} is only {} bytes",
        path.display(),
        bytes.len()
    );
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert!(
        info.width >= 800 && info.height >= 400,
        "{}x{}",
        info.width,
        info.height
    );
    let ch = info.color_type.samples();
    let mut colours: Vec<&[u8]> = buf[..info.buffer_size()].chunks(ch).collect();
    colours.sort_unstable();
    colours.dedup();
    assert!(
        colours.len() > 20,
        "{} has only {} colours",
        path.display(),
        colours.len()
    );
    let non_white = buf[..info.buffer_size()]
        .chunks(ch)
        .filter(|p| p.iter().take(3).any(|&v| v < 200))
        .count();
    assert!(
        non_white > 5_000,
        "{} is nearly blank ({non_white} dark pixels)",
        path.display()
    );
}

fn check_svg(path: &Path) {
    let s = std::fs::read_to_string(path).unwrap();
    assert!(
        s.starts_with("<svg") || s.contains("<svg"),
        "{} is not SVG",
        path.display()
    );
    assert!(s.contains("</svg>"));
    assert!(s.len() > 5_000);
}

#[test]
fn full_report() {
    let ratios = [0.001, 0.01, 0.1, 1.0];
    let rep = synthetic(&[2, 8], &ratios, &[1e-2, 1e-1], &[0, 1, 2]);
    let dir = out_dir("full");
    let written = write_report(&rep, &dir).unwrap();

    let mut expected = vec![
        "results.json".to_string(),
        "curves.csv".into(),
        "summary.md".into(),
    ];
    for d in [2, 8] {
        for f in ["fig1a", "fig1b"] {
            for ext in ["svg", "png"] {
                expected.push(format!("{f}_d{d}.{ext}"));
            }
        }
    }
    for name in &expected {
        let p = dir.join(name);
        assert!(p.is_file(), "{name} missing");
        assert!(written.contains(&p), "{name} not in the returned list");
    }
    assert_eq!(written.len(), expected.len());

    let back: SweepReport =
        serde_json::from_str(&std::fs::read_to_string(dir.join("results.json")).unwrap()).unwrap();
    assert_eq!(back.runs.len(), rep.runs.len());
    assert_eq!(back.selected.len(), rep.selected.len());
    assert_eq!(
        back.runs.iter().map(|r| r.key.clone()).collect::<Vec<_>>(),
        rep.runs.iter().map(|r| r.key.clone()).collect::<Vec<_>>()
    );
    // serde_json without `float_roundtrip` may parse the last bit differently.
    assert_eq!(back.kalman_test_rmse.len(), rep.kalman_test_rmse.len());
    for (a, b) in back.kalman_test_rmse.iter().zip(&rep.kalman_test_rmse) {
        assert_eq!((a.0, a.1), (b.0, b.1));
        assert!((a.2 - b.2).abs() < 1e-12);
    }
    for (a, b) in back.runs.iter().zip(&rep.runs) {
        assert_eq!(a.curve.len(), b.curve.len());
        assert!((a.test_rmse - b.test_rmse).abs() < 1e-12);
    }

    let csv = std::fs::read_to_string(dir.join("curves.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next().unwrap(),
        "dim,method,ratio,lambda,seed,iter,val_rmse,loss"
    );
    let n_points: usize = rep.runs.iter().map(|r| r.curve.len()).sum();
    let body: Vec<&str> = lines.collect();
    assert_eq!(body.len(), n_points);
    assert!(body.iter().all(|l| l.split(',').count() == 8));
    assert!(body
        .iter()
        .any(|l| l.starts_with("2,SDPF-ELBO,0.001,0.01,")));

    let md = std::fs::read_to_string(dir.join("summary.md")).unwrap();
    for m in METHODS {
        assert!(
            md.contains(&format!("| {} |", m.name())),
            "summary lacks {}",
            m.name()
        );
    }
    for r in ["0.1%", "1%", "10%", "100%"] {
        assert!(md.contains(&format!(" {r} |")), "summary lacks {r}");
    }
    assert!(md.contains("## State dimension 2") && md.contains("## State dimension 8"));
    assert!(md.contains("Kalman filter (true parameters)"));
    assert!(md.contains("Seeds: 3"));
    assert!(md.contains("(λ=1e-2)"));
    assert!(md.contains(" ± "));

    let t = terminal_table(&rep);
    for m in METHODS {
        assert!(t.contains(m.name()));
    }
    assert!(t.contains("0.1%") && t.contains("100%") && t.contains("Kalman"));

    for name in expected.iter().filter(|n| n.ends_with(".png")) {
        check_png(&dir.join(name));
    }
    for name in expected.iter().filter(|n| n.ends_with(".svg")) {
        check_svg(&dir.join(name));
    }
    let svg = std::fs::read_to_string(dir.join("fig1b_d2.svg")).unwrap();
    assert!(svg.contains("Kalman filter (true parameters)"));
    assert!(svg.contains("0.1%") && svg.contains("100%"));
    let svg = std::fs::read_to_string(dir.join("fig1a_d2.svg")).unwrap();
    assert!(svg.contains("training iteration") && svg.contains("validation RMSE (state units)"));
}

#[test]
fn single_seed_single_ratio() {
    let rep = synthetic(&[4], &[0.01], &[1e-2], &[0]);
    let dir = out_dir("single");
    let written = write_report(&rep, &dir).unwrap();
    assert_eq!(written.len(), 7);
    for name in ["fig1a_d4.png", "fig1b_d4.png"] {
        check_png(&dir.join(name));
    }
    let md = std::fs::read_to_string(dir.join("summary.md")).unwrap();
    assert!(md.contains("| 1% |") && md.contains("Seeds: 1"));
    assert!(md.contains("± 0.0000"));
    assert!(terminal_table(&rep).contains("SDPF-PL"));
}

#[test]
fn non_finite_values_are_skipped_and_noted() {
    let mut rep = synthetic(&[2], &[0.001, 1.0], &[1e-2], &[0, 1, 2]);
    for r in rep
        .runs
        .iter_mut()
        .filter(|r| r.key.method == Method::SdpfPl && r.key.seed == 2)
    {
        r.test_rmse = f64::NAN;
        for p in r.curve.iter_mut().skip(5) {
            p.val_rmse = f64::NAN;
        }
    }
    rep.selected = select(&rep.runs);
    rep.kalman_test_rmse.push((2, 9, f64::INFINITY));
    let dir = out_dir("nan");
    write_report(&rep, &dir).unwrap();
    let md = std::fs::read_to_string(dir.join("summary.md")).unwrap();
    assert!(md.contains("2/3 seeds finite"), "{md}");
    assert!(
        md.contains("non-finite validation value(s) skipped"),
        "{md}"
    );
    check_png(&dir.join("fig1a_d2.png"));
    check_png(&dir.join("fig1b_d2.png"));
    let csv = std::fs::read_to_string(dir.join("curves.csv")).unwrap();
    assert!(csv.contains("NaN"));
}

#[test]
fn empty_and_selection_less_reports() {
    let mut rep = synthetic(&[2], &[0.1], &[1e-2], &[0, 1]);
    rep.selected.clear(); // computed from the runs
    for r in rep.runs.iter_mut() {
        r.curve[0].val_rmse *= 30.0; // a wide range: log y axis
    }
    let dir = out_dir("unselected");
    write_report(&rep, &dir).unwrap();
    assert!(std::fs::read_to_string(dir.join("summary.md"))
        .unwrap()
        .contains("| SDPF-ELBO |"));

    rep.runs.clear();
    rep.kalman_test_rmse.clear();
    let dir = out_dir("empty");
    let written = write_report(&rep, &dir).unwrap();
    assert_eq!(written.len(), 3);
    assert_eq!(terminal_table(&rep), "no runs\n");
}
