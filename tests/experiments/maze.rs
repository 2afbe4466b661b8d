//! Tests of the maze environment (deterministic seeds, no timing).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use sdpf::maze::jobs::{run_render, run_simulate, RenderMaze, SimulateMaze};
use sdpf::maze::*;
use std::path::PathBuf;

fn tmp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sdpf_maze_{}_{tag}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn no_noise() -> SimOptions {
    SimOptions {
        odometry_noise: 0.0,
        ..SimOptions::default()
    }
}

#[test]
fn load_names_and_bounds() {
    assert_eq!(Maze::names(), &["nav01", "nav02", "nav03"]);
    let m = Maze::load("nav01").unwrap();
    assert_eq!((m.width, m.height), (1000.0, 500.0));
    assert_eq!(m.walls.len(), 24);
    let b = m.bounds();
    assert_eq!(b.lo, [0.0, 0.0, -std::f32::consts::PI]);
    assert_eq!(b.hi, [1000.0, 500.0, std::f32::consts::PI]);
    for name in Maze::names() {
        assert!(Maze::load(name).unwrap().walls.len() > 20);
    }
    match Maze::load("nav04") {
        Err(MazeError::UnknownMaze { name, .. }) => assert_eq!(name, "nav04"),
        other => panic!("expected UnknownMaze, got {other:?}"),
    }
}

#[test]
fn segment_hits_finds_walls() {
    let m = Maze::load("nav01").unwrap();
    // Crosses the outer wall x = 0 only.
    assert_eq!(m.segment_hits([50.0, 50.0], [-10.0, 50.0]), vec![10]);
    // Inside the bottom-left cell, nothing.
    assert!(m.segment_hits([50.0, 50.0], [150.0, 50.0]).is_empty());
}

#[test]
fn sample_free_is_free_and_in_bounds() {
    for name in Maze::names() {
        let m = Maze::load(name).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let ps = m.sample_free(&mut rng, 2000);
        assert_eq!(ps.len(), 2000);
        let b = m.bounds();
        for p in &ps {
            for k in 0..3 {
                assert!(p[k] >= b.lo[k] && p[k] < b.hi[k] + 1e-6, "{p:?}");
            }
            assert!(m.wall_distance([p[0], p[1]]) >= DEFAULT_CLEARANCE);
        }
        // Spread over the whole box, not clumped.
        let mean_x = ps.iter().map(|p| p[0]).sum::<f32>() / ps.len() as f32;
        assert!((mean_x - m.width / 2.0).abs() < 0.1 * m.width);
    }
}

#[test]
fn trajectories_never_cross_walls_and_explore() {
    for name in Maze::names() {
        let m = Maze::load(name).unwrap();
        let (n, t) = (300, 100);
        let ds = simulate(&m, n, t, 11, no_noise());
        let mut stalled = 0usize;
        let mut spans = Vec::new();
        let mut fwd_sum = 0.0f64;
        for i in 0..n {
            for k in 0..t {
                let s = ds.state(i, k);
                assert!(
                    s[0] > 0.0 && s[1] > 0.0 && s[0] < m.width && s[1] < m.height,
                    "{name} traj {i} step {k} left the maze: {s:?}"
                );
                assert!(
                    m.wall_distance([s[0], s[1]]) >= DEFAULT_CLEARANCE - 1e-3,
                    "{name} traj {i} step {k} within clearance: {s:?}"
                );
                let a = ds.actions_true[ds.index(i, k)];
                assert!(a[2].abs() <= 0.61, "turn too large: {a:?}");
                assert!(
                    a[0] >= 0.0 && a[0] <= 40.0,
                    "forward step out of range: {a:?}"
                );
                fwd_sum += a[0] as f64;
                stalled += (a[0] < 1.0) as usize;
                if k > 0 {
                    let p = ds.state(i, k - 1);
                    let hits = m.segment_hits([p[0], p[1]], [s[0], s[1]]);
                    assert!(
                        hits.is_empty(),
                        "{name} traj {i} step {k} crosses walls {hits:?}"
                    );
                }
            }
            let xs: Vec<f32> = (0..t).map(|k| ds.state(i, k)[0]).collect();
            let ys: Vec<f32> = (0..t).map(|k| ds.state(i, k)[1]).collect();
            let span = |v: &[f32]| {
                v.iter().cloned().fold(f32::MIN, f32::max)
                    - v.iter().cloned().fold(f32::MAX, f32::min)
            };
            spans.push(span(&xs).max(span(&ys)));
        }
        // Not stuck: every trajectory covers ground, most cover a lot.
        let small = spans.iter().filter(|&&s| s < 200.0).count();
        let min_span = spans.iter().cloned().fold(f32::MAX, f32::min);
        println!("{name}: min span {min_span:.0}, {small}/{n} trajectories span < 200");
        assert!(
            min_span > 100.0,
            "{name}: a trajectory stays within {min_span} units"
        );
        assert!(
            small < n / 10,
            "{name}: {small} trajectories span < 200 units"
        );
        let mean_fwd = fwd_sum / (n * t) as f64;
        println!(
            "{name}: mean forward step {mean_fwd:.1}, {stalled} of {} steps stalled",
            n * t
        );
        assert!(
            (10.0..40.0).contains(&mean_fwd),
            "{name}: mean step {mean_fwd}"
        );
        assert!(stalled < n * t / 5, "{name}: {stalled} stalled steps");
    }
}

#[test]
fn true_odometry_reproduces_trajectory_exactly() {
    let m = Maze::load("nav02").unwrap();
    let ds = simulate(&m, 50, 100, 5, no_noise());
    assert_eq!(ds.actions, ds.actions_true);
    for i in 0..ds.n_traj {
        for t in 1..ds.t_len {
            let pred = motion_model(ds.state(i, t - 1), ds.action(i, t));
            assert_eq!(pred, ds.state(i, t), "traj {i} step {t}");
        }
    }
}

#[test]
fn motion_model_sign_conventions() {
    use std::f32::consts::FRAC_PI_2;
    // Heading +y: forward moves +y, sideways (to the right) moves +x.
    let p = motion_model([0.0, 0.0, FRAC_PI_2], [10.0, 5.0, 0.25]);
    assert!((p[0] - 5.0).abs() < 1e-5 && (p[1] - 10.0).abs() < 1e-5);
    assert!((p[2] - (FRAC_PI_2 + 0.25)).abs() < 1e-6);
    // Heading wraps into [-pi, pi).
    let p = motion_model([0.0, 0.0, 3.0], [0.0, 0.0, 0.5]);
    assert!((p[2] - (3.5 - 2.0 * std::f32::consts::PI)).abs() < 1e-5);
}

#[test]
fn odometry_noise_statistics_and_residuals() {
    let m = Maze::load("nav01").unwrap();
    let ds = simulate(&m, 300, 100, 8, SimOptions::default());
    // Noise does not change the trajectories (separate random streams).
    let clean = simulate(&m, 300, 100, 8, no_noise());
    assert_eq!(ds.states, clean.states);
    assert_eq!(ds.actions_true, clean.actions_true);

    let mut ratios = Vec::new();
    for (a, b) in ds.actions.iter().zip(&ds.actions_true) {
        for c in 0..3 {
            if b[c].abs() > 1e-3 {
                ratios.push((a[c] / b[c]) as f64);
            }
        }
    }
    let n = ratios.len() as f64;
    let mean = ratios.iter().sum::<f64>() / n;
    let std = (ratios.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
    // Sampling error of the mean is 0.1 / sqrt(n) ~ 3e-4 for n ~ 9e4.
    assert!(n > 50_000.0);
    assert!((mean - 1.0).abs() < 5.0 * 0.1 / n.sqrt(), "mean {mean}");
    assert!((std - 0.1).abs() < 0.003, "std {std}");

    // Residual of the model on noisy odometry is exactly A_t (a_true - a_noisy),
    // well inside the model's xi.
    let mut sq = [0.0f64; 3];
    let mut count = 0.0;
    for i in 0..ds.n_traj {
        for t in 1..ds.t_len {
            let prev = ds.state(i, t - 1);
            let pred = motion_model(prev, ds.action(i, t));
            let s = ds.state(i, t);
            let r = [s[0] - pred[0], s[1] - pred[1], wrap_angle(s[2] - pred[2])];
            let k = ds.index(i, t);
            let d = [
                ds.actions_true[k][0] - ds.actions[k][0],
                ds.actions_true[k][1] - ds.actions[k][1],
                ds.actions_true[k][2] - ds.actions[k][2],
            ];
            let (sn, cs) = prev[2].sin_cos();
            let expect = [d[0] * cs + d[1] * sn, d[0] * sn - d[1] * cs, d[2]];
            for c in 0..3 {
                assert!((r[c] - expect[c]).abs() < 1e-3, "{r:?} vs {expect:?}");
                sq[c] += (r[c] as f64).powi(2);
            }
            count += 1.0;
        }
    }
    for c in 0..3 {
        let rms = (sq[c] / count).sqrt();
        assert!(
            rms > 0.0 && rms < MOTION_NOISE_STD[c] as f64 / 2.0,
            "rms {c}: {rms}"
        );
    }
}

#[test]
fn images_have_paper_shapes_and_noise() {
    let m = Maze::load("nav01").unwrap();
    let opts = SimOptions {
        keep_clean: true,
        ..SimOptions::default()
    };
    let ds = simulate(&m, 4, 20, 1, opts);
    assert_eq!(ds.images.len(), 4 * 20 * 24 * 24 * 3);
    let clean = ds.images_clean.as_ref().unwrap();
    assert_eq!(clean.len(), 4 * 20 * 32 * 32 * 3);
    // The clean view is the renderer's output.
    assert_eq!(
        ds.image_clean(2, 7).unwrap(),
        render_view(&m, ds.state(2, 7), 32, 32).as_slice()
    );
    // The noisy image is some 24x24 crop plus noise of std ~20: find the
    // crop offset with the smallest error and check the residual spread.
    let mut sum = 0.0f64;
    let mut cnt = 0.0f64;
    for i in 0..4 {
        for t in 0..20 {
            let c = ds.image_clean(i, t).unwrap();
            let o = ds.image(i, t);
            let mut best = f64::MAX;
            for oy in 0..=8 {
                for ox in 0..=8 {
                    let mut e = 0.0f64;
                    for r in 0..24 {
                        for k in 0..72 {
                            let cv = c[((oy + r) * 32 + ox) * 3 + k] as f64;
                            e += (o[r * 72 + k] as f64 - cv).powi(2);
                        }
                    }
                    best = best.min(e);
                }
            }
            sum += best;
            cnt += (24 * 24 * 3) as f64;
        }
    }
    let sd = (sum / cnt).sqrt();
    // Clamping at 0/255 shrinks it a little.
    assert!((17.0..21.0).contains(&sd), "pixel noise sd {sd}");
}

#[test]
fn deterministic_and_thread_independent() {
    let m = Maze::load("nav03").unwrap();
    let a = simulate(&m, 16, 30, 42, SimOptions::default()).to_bytes();
    let b = simulate(&m, 16, 30, 42, SimOptions::default()).to_bytes();
    assert_eq!(a, b);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let c = pool.install(|| simulate(&m, 16, 30, 42, SimOptions::default()).to_bytes());
    assert_eq!(a, c);
    let d = simulate(&m, 16, 30, 43, SimOptions::default()).to_bytes();
    assert_ne!(a, d);
    // A prefix of trajectories does not depend on how many are generated.
    let e = simulate(&m, 8, 30, 42, SimOptions::default());
    let f = simulate(&m, 16, 30, 42, SimOptions::default()).subset(0..8);
    assert_eq!(e, f);
}

#[test]
fn file_round_trip_is_exact() {
    let dir = tmp_dir("rt");
    let m = Maze::load("nav02").unwrap();
    for keep_clean in [false, true] {
        let opts = SimOptions {
            keep_clean,
            ..SimOptions::default()
        };
        let ds = simulate(&m, 5, 17, 9, opts);
        let path = dir.join(format!("rt_{keep_clean}.bin"));
        ds.save(&path).unwrap();
        let back = MazeDataset::load(&path).unwrap();
        assert_eq!(back, ds);
        assert_eq!(std::fs::read(&path).unwrap(), ds.to_bytes());
    }
}

#[test]
fn bad_files_give_named_errors() {
    let dir = tmp_dir("bad");
    let m = Maze::load("nav01").unwrap();
    let bytes = simulate(&m, 2, 5, 1, SimOptions::default()).to_bytes();
    let write = |name: &str, b: &[u8]| {
        let p = dir.join(name);
        std::fs::write(&p, b).unwrap();
        p
    };

    let mut bad = bytes.clone();
    bad[..8].copy_from_slice(b"NOTAMAZE");
    let p = write("magic.bin", &bad);
    let e = MazeDataset::load(&p).unwrap_err();
    assert!(matches!(e, MazeError::BadMagic { .. }), "{e}");
    let msg = e.to_string();
    assert!(msg.contains("magic.bin") && msg.contains("SDPFMAZE") && msg.contains("NOTAMAZE"));

    let p = write("trunc.bin", &bytes[..bytes.len() - 10]);
    let e = MazeDataset::load(&p).unwrap_err();
    match &e {
        MazeError::Truncated {
            expected, found, ..
        } => {
            assert_eq!(*expected, bytes.len() as u64);
            assert_eq!(*found, bytes.len() as u64 - 10);
        }
        other => panic!("expected Truncated, got {other}"),
    }
    assert!(e.to_string().contains("trunc.bin"));

    // Truncated inside the header.
    let p = write("short.bin", &bytes[..20]);
    assert!(matches!(
        MazeDataset::load(&p).unwrap_err(),
        MazeError::Truncated { .. }
    ));

    // state_dim sits after magic, version, name length, "nav01", seed and
    // three f32 options and n_traj, t_len.
    let off = 8 + 4 + 4 + 5 + 8 + 12 + 8;
    let mut bad = bytes.clone();
    bad[off..off + 4].copy_from_slice(&4u32.to_le_bytes());
    let p = write("shape.bin", &bad);
    let e = MazeDataset::load(&p).unwrap_err();
    match &e {
        MazeError::ShapeMismatch {
            field,
            expected,
            found,
            ..
        } => {
            assert_eq!(
                (field.as_str(), expected.as_str(), found.as_str()),
                ("state_dim", "3", "4")
            );
        }
        other => panic!("expected ShapeMismatch, got {other}"),
    }
    assert!(e.to_string().contains("shape.bin"));

    let mut bad = bytes.clone();
    bad.extend_from_slice(&[0, 0, 0]);
    let p = write("trail.bin", &bad);
    assert!(matches!(
        MazeDataset::load(&p).unwrap_err(),
        MazeError::TrailingBytes { found: 3, .. }
    ));

    let mut bad = bytes.clone();
    bad[8..12].copy_from_slice(&7u32.to_le_bytes());
    let p = write("version.bin", &bad);
    assert!(matches!(
        MazeDataset::load(&p).unwrap_err(),
        MazeError::BadVersion { found: 7, .. }
    ));

    let e = MazeDataset::load(dir.join("missing.bin")).unwrap_err();
    assert!(matches!(e, MazeError::Io { .. }) && e.to_string().contains("missing.bin"));
}

#[test]
fn split_follows_paper_proportions() {
    let m = Maze::load("nav01").unwrap();
    let ds = simulate(&m, 40, 3, 2, SimOptions::default());
    let (tr, va, te) = ds.split();
    assert_eq!((tr.n_traj, va.n_traj, te.n_traj), (18, 2, 20));
    assert_eq!(tr.states[..], ds.states[..18 * 3]);
    assert_eq!(va.states[..], ds.states[18 * 3..20 * 3]);
    assert_eq!(te.images[..], ds.images[20 * 3 * 24 * 24 * 3..]);
    let (a, b, c) = ds.split_with([1, 1, 2]);
    assert_eq!((a.n_traj, b.n_traj, c.n_traj), (10, 10, 20));
}

/// Sum of squared differences between two images.
fn ssd(a: &[u8], b: &[u8]) -> u32 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| {
            let d = x as i32 - y as i32;
            (d * d) as u32
        })
        .sum()
}

#[test]
fn views_carry_pose_information() {
    let m = Maze::load("nav01").unwrap();
    // Reference views on a grid: every 25 units, 12 headings.
    let mut grid = Vec::new();
    let mut y = 12.5;
    while y < m.height {
        let mut x = 12.5;
        while x < m.width {
            if m.is_free([x, y], DEFAULT_CLEARANCE) {
                for h in 0..12 {
                    let w = wrap_angle(h as f32 * std::f32::consts::TAU / 12.0);
                    grid.push([x, y, w]);
                }
            }
            x += 25.0;
        }
        y += 25.0;
    }
    let views: Vec<Vec<u8>> = grid
        .par_iter()
        .map(|&p| render_view(&m, p, 32, 32))
        .collect();
    let positions: Vec<[f32; 2]> = grid.iter().step_by(12).map(|p| [p[0], p[1]]).collect();

    let ds = simulate(&m, 30, 100, 77, SimOptions::default());
    let queries: Vec<[f32; 3]> = (0..ds.n_traj)
        .flat_map(|i| (0..ds.t_len).step_by(20).map(move |t| (i, t)))
        .map(|(i, t)| ds.state(i, t))
        .collect();
    let dist = |a: [f32; 2], b: [f32; 2]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
    let results: Vec<(bool, f64)> = queries
        .par_iter()
        .map(|&q| {
            let v = render_view(&m, q, 32, 32);
            let best = (0..grid.len()).min_by_key(|&k| ssd(&v, &views[k])).unwrap();
            let hit = dist([grid[best][0], grid[best][1]], [q[0], q[1]]) < 100.0;
            // Chance: share of free grid positions within 100 units.
            let near = positions
                .iter()
                .filter(|&&p| dist(p, [q[0], q[1]]) < 100.0)
                .count();
            (hit, near as f64 / positions.len() as f64)
        })
        .collect();
    let n = results.len() as f64;
    let frac = results.iter().filter(|r| r.0).count() as f64 / n;
    let chance = results.iter().map(|r| r.1).sum::<f64>() / n;
    println!(
        "nearest-neighbour view matching on nav01: {:.1}% of {} queries within 100 units (chance {:.1}%), {} grid views",
        100.0 * frac,
        results.len(),
        100.0 * chance,
        grid.len()
    );
    assert!(
        frac > 0.5 && frac > 5.0 * chance,
        "frac {frac} chance {chance}"
    );
}

#[test]
fn cli_simulate_and_render_write_files() {
    let dir = tmp_dir("cli");
    let out = dir.join("small.bin");
    run_simulate(&SimulateMaze {
        maze: "nav01".into(),
        trajectories: 3,
        steps: 20,
        seed: 4,
        out: out.clone(),
        odometry_noise: 0.1,
        pixel_noise: 20.0,
        keep_clean: false,
    })
    .unwrap();
    let ds = MazeDataset::load(&out).unwrap();
    assert_eq!((ds.n_traj, ds.t_len), (3, 20));
    let args = RenderMaze {
        maze: "nav01".into(),
        seed: 0,
        steps: 100,
        data: Some(out.clone()),
        trajectory: 2,
        out_dir: dir.join("png"),
        every: 5,
        scale: 4,
        model: None,
        clouds: None,
    };
    run_render(&args).unwrap();
    for f in ["nav01_topdown.png", "nav01_views.png"] {
        let b = std::fs::read(dir.join("png").join(f)).unwrap();
        assert_eq!(&b[1..4], b"PNG");
    }
    let bad = RenderMaze {
        trajectory: 3,
        ..args
    };
    assert!(run_render(&bad).unwrap_err().contains("trajectory 3"));
}
