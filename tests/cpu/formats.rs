//! Data sets in CSV and NumPy files: round trips through every format, and each bad file gets
//! an error naming the file, the field and the row or index.
use sdpf::data::linear::{simulate, LinearSpec};
use sdpf::data::Dataset;
use std::path::PathBuf;

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sdpf-formats-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// 3 trajectories x 4 steps, d = m = 2, some steps unlabelled, one action column.
fn partial() -> Dataset {
    let mut ds = simulate(&LinearSpec {
        d: 2,
        t: 4,
        trajectories: 3,
        seed: 9,
    });
    let mask: Vec<bool> = (0..12).map(|k| k % 3 != 1).collect();
    for (k, &m) in mask.iter().enumerate() {
        if !m {
            ds.states.as_mut().unwrap()[k * 2..k * 2 + 2].fill(0.0);
        }
    }
    ds.state_mask = Some(mask);
    ds.actions = Some((0..12).map(|k| k as f32 * 0.5 - 2.0).collect());
    ds
}

fn same_data(a: &Dataset, b: &Dataset) {
    assert_eq!((a.n_traj, a.t, a.d, a.m), (b.n_traj, b.t, b.d, b.m));
    assert_eq!(a.observations, b.observations);
    assert_eq!(a.states, b.states);
    assert_eq!(a.state_mask, b.state_mask);
    assert_eq!(a.actions, b.actions);
}

#[test]
fn every_format_round_trips() {
    let ds = partial();
    for ext in ["json", "csv", "npz"] {
        let p = tmp(&format!("partial.{ext}"));
        ds.save(&p).unwrap();
        same_data(&Dataset::load(&p).unwrap(), &ds);
    }
    // fully labelled and without actions
    let mut full = simulate(&LinearSpec {
        d: 3,
        t: 5,
        trajectories: 2,
        seed: 1,
    });
    full.actions = None;
    for ext in ["csv", "npz"] {
        let p = tmp(&format!("full.{ext}"));
        full.save(&p).unwrap();
        same_data(&Dataset::load(&p).unwrap(), &full);
    }
    // the CSV layout: empty x cells at the unlabelled steps
    let csv = std::fs::read_to_string(tmp("partial.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines[0], "traj,t,y_1,y_2,x_1,x_2,a_1");
    assert!(
        lines[2].starts_with("0,1,") && lines[2].contains(",,,"),
        "{}",
        lines[2]
    );
    assert_eq!(lines.len(), 13);
}

/// Rows in any order, surrounding spaces and NaN cells as unlabelled; a lone .npy holds the
/// observations.
#[test]
fn csv_rows_in_any_order_and_npy_observations() {
    let p = tmp("shuffled.csv");
    std::fs::write(
        &p,
        "traj, t, y_1, x_1\n1, 1, 4.0, \n0, 1, 2.0, NaN\n1, 0, 3.0, 30\n0, 0, 1.0, 10\n",
    )
    .unwrap();
    let ds = Dataset::load(&p).unwrap();
    assert_eq!((ds.n_traj, ds.t, ds.d, ds.m), (2, 2, 1, 1));
    assert_eq!(ds.observations, vec![1.0, 2.0, 3.0, 4.0]);
    assert_eq!(ds.state(1, 0), Some(&[30.0f32][..]));
    assert_eq!(ds.state(0, 1), None);
    assert_eq!(ds.n_labels(), 2);
    let q = tmp("obs.npy");
    std::fs::write(
        &q,
        sdpf::data::npy::to_bytes(&[2, 2, 1], &[1.0, 2.0, 3.0, 4.0]),
    )
    .unwrap();
    let o = Dataset::load(&q).unwrap();
    assert_eq!(o.observations, ds.observations);
    assert!(o.states.is_none());
}

/// A deflated archive as `numpy.savez_compressed` writes it (float32 observations, float64
/// states with NaN rows), made with Python's zipfile (tests/data/partial_deflated.npz).
#[test]
fn reads_a_deflated_npz() {
    let ds = Dataset::load(std::path::Path::new("tests/data/partial_deflated.npz")).unwrap();
    assert_eq!((ds.n_traj, ds.t, ds.d, ds.m), (2, 3, 1, 1));
    assert_eq!(ds.observations, vec![0.5, -1.25, 2.0, 0.0, 3.5, -0.75]);
    assert_eq!(
        ds.state_mask,
        Some(vec![true, false, true, false, false, true])
    );
    assert_eq!(ds.state(1, 2), Some(&[-4.0f32][..]));
}

fn load_err(name: &str, text: &str) -> String {
    let p = tmp(name);
    std::fs::write(&p, text).unwrap();
    let e = Dataset::load(&p).unwrap_err().to_string();
    assert!(e.contains(&p.display().to_string()), "names the file: {e}");
    e
}

#[test]
fn bad_csv_files_name_the_problem() {
    let h = "traj,t,y_1,y_2,x_1,x_2\n";
    let e = load_err("ragged.csv", &format!("{h}0,0,1,2,3,4\n0,1,1,2,3\n"));
    assert!(
        e.contains("line 3: ragged row: 5 fields, the header has 6"),
        "{e}"
    );
    let e = load_err("width.csv", &format!("{h}0,0,1,2,3,4\n0,1,1,2,3,\n"));
    assert!(
        e.contains("line 3, column `x_2`: label of the wrong width: 1 of the 2"),
        "{e}"
    );
    let e = load_err("nan.csv", &format!("{h}0,0,1,2,3,4\n0,1,1,NaN,3,4\n"));
    assert!(
        e.contains("line 3, column `y_2`: empty or NaN; observations"),
        "{e}"
    );
    let e = load_err("unknown.csv", "traj,t,y_1,speed\n0,0,1,2\n");
    assert!(e.contains("unknown column `speed`"), "{e}");
    let e = load_err("gap.csv", "traj,t,y_1,y_3\n0,0,1,2\n");
    assert!(e.contains("found y_3 where y_2 was expected"), "{e}");
    let e = load_err("steps.csv", "traj,t,y_1\n0,0,1\n0,1,1\n1,0,1\n");
    assert!(e.contains("ragged trajectories: trajectory 1"), "{e}");
    let e = load_err("twice.csv", "traj,t,y_1\n0,0,1\n0,0,2\n");
    assert!(
        e.contains("line 3: trajectory 0 step 0 appears again (first at line 2)"),
        "{e}"
    );
    let e = load_err("text.csv", "traj,t,y_1\n0,0,abc\n");
    assert!(
        e.contains("line 2, column `y_1`: `abc` is not a number"),
        "{e}"
    );
    let e = load_err("inf.csv", "traj,t,y_1\n0,0,1e39\n");
    assert!(e.contains("not a finite f32"), "{e}");
}

fn npz_of(arrays: &[(&str, Vec<usize>, Vec<f64>)]) -> Vec<u8> {
    use std::io::Write;
    let mut z = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, shape, data) in arrays {
        z.start_file(format!("{name}.npy"), opts).unwrap();
        z.write_all(&sdpf::data::npy::to_bytes(shape, data))
            .unwrap();
    }
    z.finish().unwrap().into_inner()
}

fn npz_err(name: &str, arrays: &[(&str, Vec<usize>, Vec<f64>)]) -> String {
    let p = tmp(name);
    std::fs::write(&p, npz_of(arrays)).unwrap();
    let e = Dataset::load(&p).unwrap_err().to_string();
    assert!(e.contains(&p.display().to_string()), "names the file: {e}");
    e
}

#[test]
fn bad_npz_files_name_the_problem() {
    let obs = ("observations", vec![1, 2, 2], vec![1.0, 2.0, 3.0, 4.0]);
    let mut nan = obs.clone();
    nan.2[3] = f64::NAN;
    let e = npz_err("nan.npz", &[nan]);
    assert!(e.contains("`observations`[0][1][1] is NaN"), "{e}");
    let e = npz_err(
        "width.npz",
        &[
            obs.clone(),
            ("states", vec![1, 2, 2], vec![1.0, f64::NAN, 3.0, 4.0]),
        ],
    );
    assert!(
        e.contains("`states`[0][0][1] is NaN but 1 of the step's 2 values"),
        "{e}"
    );
    let e = npz_err(
        "shape.npz",
        &[obs.clone(), ("states", vec![1, 3, 1], vec![1.0, 2.0, 3.0])],
    );
    assert!(
        e.contains("`states` has shape [1, 3, 1]: 1 trajectories of 3 steps"),
        "{e}"
    );
    let e = npz_err("unknown.npz", &[obs.clone(), ("speed", vec![1], vec![1.0])]);
    assert!(e.contains("unknown array `speed`"), "{e}");
    let e = npz_err("noobs.npz", &[("states", vec![1, 1, 1], vec![1.0])]);
    assert!(e.contains("no array `observations`"), "{e}");
    let e = npz_err("flat.npz", &[("observations", vec![4], vec![1.0; 4])]);
    assert!(e.contains("`observations` has shape [4], expected"), "{e}");
}
