//! Data sets from CSV and NumPy files, into the same `Dataset` as the JSON loader, with errors
//! that name the file, the field (column or array), the row or index, and what was expected.
//!
//! CSV: a header row, then one row per trajectory and step. Columns `traj` (0..B-1), `t`
//! (0..T-1), `y_1..y_m` observations, optional `x_1..x_d` states (all empty or NaN: unlabelled)
//! and `a_1..a_k` actions; rows in any order, every (traj, t) once. State columns without any
//! label still give the state dimension.
//!
//! `Dataset::load` and `Dataset::save` (here) choose the format by the extension: CSV, NumPy or
//! JSON (`data::dataset`).
//!
//! NumPy: `.npz` with `observations` [B, T, m], optional `states` [B, T, d] (a step whose values
//! are all NaN is unlabelled) and `actions` [B, T, k]; a lone `.npy` holds the observations.
use super::dataset::{Dataset, DatasetError};
use super::npy::{self, NpyArray};
use std::io::Read;
use std::path::Path;

fn bad(file: &str, msg: String) -> DatasetError {
    DatasetError::Bad {
        file: file.to_string(),
        msg,
    }
}

fn io(file: &str, e: std::io::Error) -> DatasetError {
    DatasetError::Io {
        file: file.to_string(),
        source: e,
    }
}

/// The columns of one kind: `prefix_1..prefix_n` at these positions (in index order).
fn numbered(header: &[String], prefix: &str, file: &str) -> Result<Vec<usize>, DatasetError> {
    let mut found: Vec<(usize, usize)> = vec![];
    for (c, h) in header.iter().enumerate() {
        if let Some(rest) = h.strip_prefix(prefix).and_then(|r| r.strip_prefix('_')) {
            let i: usize = rest.parse().map_err(|_| {
                bad(
                    file,
                    format!("header: column `{h}` should be {prefix}_1, {prefix}_2, ..."),
                )
            })?;
            found.push((i, c));
        }
    }
    found.sort();
    for (k, &(i, _)) in found.iter().enumerate() {
        if i != k + 1 {
            return Err(bad(
                file,
                format!(
                    "header: the `{prefix}_` columns must be numbered 1..{} without gaps or repeats, found {prefix}_{i} where {prefix}_{} was expected",
                    found.len(),
                    k + 1
                ),
            ));
        }
    }
    Ok(found.into_iter().map(|(_, c)| c).collect())
}

/// Parse a CSV data set (see the module comment).
pub fn from_csv_reader<R: Read>(rd: R, file: &str) -> Result<Dataset, DatasetError> {
    let mut r = csv::ReaderBuilder::new()
        .has_headers(true)
        .flexible(true)
        .trim(csv::Trim::All)
        .from_reader(rd);
    let header: Vec<String> = r
        .headers()
        .map_err(|e| bad(file, format!("header: {e}")))?
        .iter()
        .map(|s| s.to_string())
        .collect();
    let known =
        |h: &str| h == "traj" || h == "t" || ["y_", "x_", "a_"].iter().any(|p| h.starts_with(p));
    if let Some(h) = header.iter().find(|h| !known(h)) {
        return Err(bad(
            file,
            format!(
                "header: unknown column `{h}`; the columns are traj, t, y_1..y_m, optionally x_1..x_d and a_1..a_k"
            ),
        ));
    }
    let col = |name: &str| header.iter().position(|h| h == name);
    let (ct, cs) = match (col("traj"), col("t")) {
        (Some(a), Some(b)) => (a, b),
        _ => {
            return Err(bad(
                file,
                "header: the columns `traj` and `t` are required".into(),
            ))
        }
    };
    let ys = numbered(&header, "y", file)?;
    let xs = numbered(&header, "x", file)?;
    let acts = numbered(&header, "a", file)?;
    if ys.is_empty() {
        return Err(bad(file, "header: no observation columns y_1..y_m".into()));
    }
    let (m, d, k) = (ys.len(), xs.len(), acts.len());
    struct Row {
        line: u64,
        b: usize,
        t: usize,
        y: Vec<f32>,
        x: Option<Vec<f32>>,
        a: Vec<f32>,
    }
    let mut rows: Vec<Row> = vec![];
    for rec in r.records() {
        let rec = rec.map_err(|e| bad(file, e.to_string()))?;
        let line = rec.position().map(|p| p.line()).unwrap_or(0);
        if rec.len() != header.len() {
            return Err(bad(
                file,
                format!(
                    "line {line}: ragged row: {} fields, the header has {}",
                    rec.len(),
                    header.len()
                ),
            ));
        }
        let at = |c: usize| format!("line {line}, column `{}`", header[c]);
        let index = |c: usize| -> Result<usize, DatasetError> {
            rec[c].parse::<usize>().map_err(|_| {
                bad(
                    file,
                    format!("{}: `{}` is not a whole number >= 0", at(c), &rec[c]),
                )
            })
        };
        let number = |c: usize| -> Result<Option<f32>, DatasetError> {
            let s = &rec[c];
            if s.is_empty() {
                return Ok(None);
            }
            let v: f32 = s
                .parse()
                .map_err(|_| bad(file, format!("{}: `{s}` is not a number", at(c))))?;
            if v.is_nan() {
                return Ok(None);
            }
            if !v.is_finite() {
                return Err(bad(file, format!("{}: {s} is not a finite f32", at(c))));
            }
            Ok(Some(v))
        };
        let must = |c: usize, what: &str| -> Result<f32, DatasetError> {
            number(c)?.ok_or_else(|| {
                bad(
                    file,
                    format!("{}: empty or NaN; {what} must be finite numbers", at(c)),
                )
            })
        };
        let y = ys
            .iter()
            .map(|&c| must(c, "observations"))
            .collect::<Result<Vec<_>, _>>()?;
        let a = acts
            .iter()
            .map(|&c| must(c, "actions"))
            .collect::<Result<Vec<_>, _>>()?;
        let xv = xs
            .iter()
            .map(|&c| number(c))
            .collect::<Result<Vec<_>, _>>()?;
        let x = if xv.iter().all(|v| v.is_none()) {
            None
        } else if let Some(j) = xv.iter().position(|v| v.is_none()) {
            return Err(bad(
                file,
                format!(
                    "{}: label of the wrong width: {} of the {d} state values are given; a labelled step has all of x_1..x_{d}, an unlabelled one none",
                    at(xs[j]),
                    xv.iter().filter(|v| v.is_some()).count()
                ),
            ));
        } else {
            Some(xv.into_iter().map(|v| v.unwrap()).collect())
        };
        rows.push(Row {
            line,
            b: index(ct)?,
            t: index(cs)?,
            y,
            x,
            a,
        });
    }
    if rows.is_empty() {
        return Err(bad(file, "no data rows after the header".into()));
    }
    let n_traj = rows.iter().map(|r| r.b).max().unwrap() + 1;
    let t_max = rows.iter().map(|r| r.t).max().unwrap() + 1;
    // (guards the allocations below against ids far beyond the number of rows)
    if n_traj > rows.len() || t_max > rows.len() {
        let r = rows
            .iter()
            .find(|r| r.b + 1 == n_traj || r.t + 1 == t_max)
            .unwrap();
        return Err(bad(
            file,
            format!(
                "line {}: trajectory {} step {} with {} rows in all: trajectories must be numbered 0..B-1 and steps 0..T-1, every (traj, t) present",
                r.line,
                r.b,
                r.t,
                rows.len()
            ),
        ));
    }
    let mut steps = vec![0usize; n_traj];
    for r in &rows {
        steps[r.b] = steps[r.b].max(r.t + 1);
    }
    let t_len = steps[0];
    if let Some(b) = steps.iter().position(|&s| s == 0) {
        return Err(bad(
            file,
            format!(
                "column `traj`: trajectory {b} has no rows (trajectories are numbered 0..{})",
                n_traj - 1
            ),
        ));
    }
    if let Some(b) = steps.iter().position(|&s| s != t_len) {
        return Err(bad(
            file,
            format!(
                "ragged trajectories: trajectory {b} has steps up to t = {}, trajectory 0 up to t = {}",
                steps[b] - 1,
                t_len - 1
            ),
        ));
    }
    let mut seen: Vec<Option<u64>> = vec![None; n_traj * t_len];
    let mut observations = vec![0.0f32; n_traj * t_len * m];
    let mut states = vec![0.0f32; n_traj * t_len * d];
    let mut mask = vec![false; n_traj * t_len];
    let mut actions = vec![0.0f32; n_traj * t_len * k];
    for r in &rows {
        let i = r.b * t_len + r.t;
        if let Some(l) = seen[i] {
            return Err(bad(
                file,
                format!(
                    "line {}: trajectory {} step {} appears again (first at line {l})",
                    r.line, r.b, r.t
                ),
            ));
        }
        seen[i] = Some(r.line);
        observations[i * m..(i + 1) * m].copy_from_slice(&r.y);
        actions[i * k..(i + 1) * k].copy_from_slice(&r.a);
        if let Some(x) = &r.x {
            states[i * d..(i + 1) * d].copy_from_slice(x);
            mask[i] = true;
        }
    }
    if let Some(i) = seen.iter().position(|s| s.is_none()) {
        return Err(bad(
            file,
            format!(
                "trajectory {} has no row for step {} (every trajectory needs t = 0..{})",
                i / t_len,
                i % t_len,
                t_len - 1
            ),
        ));
    }
    // state columns without a single label still fix d (all steps unlabelled)
    let ds = Dataset {
        name: file.to_string(),
        n_traj,
        t: t_len,
        d,
        m,
        states: (d > 0).then_some(states),
        state_mask: (d > 0 && !mask.iter().all(|&v| v)).then_some(mask),
        observations,
        actions: (k > 0).then_some(actions),
    };
    ds.validate(file)?;
    Ok(ds)
}

/// One array of a NumPy data set as [B][T][w] f32, checked against (B, T) where given.
fn array3(
    a: &NpyArray,
    field: &str,
    expect: Option<(usize, usize)>,
    file: &str,
) -> Result<(Vec<f32>, usize, usize, usize), DatasetError> {
    if a.shape.len() != 3 || a.shape.contains(&0) {
        return Err(bad(
            file,
            format!(
                "`{field}` has shape {:?}, expected [trajectories, steps, dimension] with every size at least 1",
                a.shape
            ),
        ));
    }
    let (b, t, w) = (a.shape[0], a.shape[1], a.shape[2]);
    if let Some((eb, et)) = expect {
        if (b, t) != (eb, et) {
            return Err(bad(
                file,
                format!(
                    "`{field}` has shape {:?}: {b} trajectories of {t} steps, `observations` has {eb} of {et}",
                    a.shape
                ),
            ));
        }
    }
    let mut out = Vec::with_capacity(a.data.len());
    for (i, &v) in a.data.iter().enumerate() {
        if v.is_infinite() || (v.is_finite() && (v as f32).is_infinite()) {
            return Err(bad(
                file,
                format!(
                    "`{field}`[{}][{}][{}] = {v} is not a finite f32",
                    i / (t * w),
                    i / w % t,
                    i % w
                ),
            ));
        }
        out.push(v as f32);
    }
    Ok((out, b, t, w))
}

/// A data set from NumPy arrays by name (`observations`, optional `states`, `actions`).
pub fn from_arrays(
    get: &mut dyn FnMut(&str) -> Result<Option<NpyArray>, DatasetError>,
    file: &str,
) -> Result<Dataset, DatasetError> {
    let obs = get("observations")?.ok_or_else(|| bad(file, "no array `observations`".into()))?;
    let (observations, n_traj, t, m) = array3(&obs, "observations", None, file)?;
    if let Some(i) = observations.iter().position(|v| v.is_nan()) {
        return Err(bad(
            file,
            format!(
                "`observations`[{}][{}][{}] is NaN; observations must be finite (NaN marks unlabelled steps in `states` only)",
                i / (t * m),
                i / m % t,
                i % m
            ),
        ));
    }
    let (states, state_mask, d) = match get("states")? {
        None => (None, None, 0),
        Some(sa) => {
            let (mut s, _, _, d) = array3(&sa, "states", Some((n_traj, t)), file)?;
            let mut mask = vec![true; n_traj * t];
            for (i, row) in s.chunks_mut(d).enumerate() {
                let nans = row.iter().filter(|v| v.is_nan()).count();
                if nans == d {
                    mask[i] = false;
                    row.iter_mut().for_each(|v| *v = 0.0);
                } else if nans > 0 {
                    let j = row.iter().position(|v| v.is_nan()).unwrap();
                    return Err(bad(
                        file,
                        format!(
                            "`states`[{}][{}][{j}] is NaN but {} of the step's {d} values are not: a label has all d values or, NaN throughout, none",
                            i / t,
                            i % t,
                            d - nans
                        ),
                    ));
                }
            }
            if mask.iter().all(|&v| v) {
                (Some(s), None, d)
            } else {
                (Some(s), Some(mask), d)
            }
        }
    };
    let actions = match get("actions")? {
        None => None,
        Some(aa) => {
            let (a, _, _, k) = array3(&aa, "actions", Some((n_traj, t)), file)?;
            if let Some(i) = a.iter().position(|v| v.is_nan()) {
                return Err(bad(
                    file,
                    format!(
                        "`actions`[{}][{}][{}] is NaN; actions must be finite",
                        i / (t * k),
                        i / k % t,
                        i % k
                    ),
                ));
            }
            Some(a)
        }
    };
    let ds = Dataset {
        name: file.to_string(),
        n_traj,
        t,
        d,
        m,
        states,
        state_mask,
        observations,
        actions,
    };
    ds.validate(file)?;
    Ok(ds)
}

/// Read a `.npz` archive's arrays (unknown array names are an error, as unknown CSV columns are).
pub fn load_npz(path: &Path) -> Result<Dataset, DatasetError> {
    let file = path.display().to_string();
    let f = std::fs::File::open(path).map_err(|e| io(&file, e))?;
    let mut z = zip::ZipArchive::new(f)
        .map_err(|e| bad(&file, format!("not a NumPy .npz (zip) archive: {e}")))?;
    let names: Vec<String> = z
        .file_names()
        .map(|s| s.map(|s| s.to_string()))
        .collect::<Result<_, _>>()
        .map_err(|e| bad(&file, format!("the archive's names: {e}")))?;
    if let Some(n) = names
        .iter()
        .find(|n| !["observations.npy", "states.npy", "actions.npy"].contains(&n.as_str()))
    {
        return Err(bad(
            &file,
            format!(
                "unknown array `{}`; a data set holds `observations` and optionally `states` and `actions`",
                n.trim_end_matches(".npy")
            ),
        ));
    }
    let mut get = |name: &str| -> Result<Option<NpyArray>, DatasetError> {
        let mut entry = match z.by_name(&format!("{name}.npy")) {
            Ok(e) => e,
            Err(zip::result::ZipError::FileNotFound) => return Ok(None),
            Err(e) => return Err(bad(&file, format!("`{name}`: {e}"))),
        };
        let mut bytes = vec![];
        entry
            .read_to_end(&mut bytes)
            .map_err(|e| bad(&file, format!("`{name}`: {e}")))?;
        npy::parse(&bytes)
            .map(Some)
            .map_err(|e| bad(&file, format!("`{name}`: {e}")))
    };
    from_arrays(&mut get, &file)
}

/// A lone `.npy` array: the observations [B, T, m] (no labels).
pub fn load_npy(path: &Path) -> Result<Dataset, DatasetError> {
    let file = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| io(&file, e))?;
    let a = npy::parse(&bytes).map_err(|e| bad(&file, format!("`observations`: {e}")))?;
    let mut a = Some(a);
    from_arrays(
        &mut |name| {
            Ok(if name == "observations" {
                a.take()
            } else {
                None
            })
        },
        &file,
    )
}

pub fn load_csv(path: &Path) -> Result<Dataset, DatasetError> {
    let file = path.display().to_string();
    let f = std::fs::File::open(path).map_err(|e| io(&file, e))?;
    from_csv_reader(std::io::BufReader::new(f), &file)
}

fn nan_where_unlabelled(ds: &Dataset) -> Option<Vec<f64>> {
    let s = ds.states.as_ref()?;
    let present = ds.present();
    Some(
        s.iter()
            .enumerate()
            .map(|(i, &v)| {
                if present[i / ds.d] {
                    v as f64
                } else {
                    f64::NAN
                }
            })
            .collect(),
    )
}

fn n_actions(ds: &Dataset) -> usize {
    ds.actions
        .as_ref()
        .map(|a| a.len() / (ds.n_traj * ds.t))
        .unwrap_or(0)
}

/// The data set as CSV (see the module comment): unlabelled steps have empty `x_` cells.
pub fn to_csv(ds: &Dataset) -> String {
    let (d, m, k) = (ds.d, ds.m, n_actions(ds));
    let mut s = String::from("traj,t");
    for j in 1..=m {
        s.push_str(&format!(",y_{j}"));
    }
    if ds.states.is_some() {
        for j in 1..=d {
            s.push_str(&format!(",x_{j}"));
        }
    }
    for j in 1..=k {
        s.push_str(&format!(",a_{j}"));
    }
    s.push('\n');
    for b in 0..ds.n_traj {
        for t in 0..ds.t {
            s.push_str(&format!("{b},{t}"));
            for v in ds.obs(b, t) {
                s.push_str(&format!(",{v}"));
            }
            if ds.states.is_some() {
                match ds.state(b, t) {
                    Some(x) => x.iter().for_each(|v| s.push_str(&format!(",{v}"))),
                    None => s.push_str(&",".repeat(d)),
                }
            }
            if let Some(a) = &ds.actions {
                let i = b * ds.t + t;
                for v in &a[i * k..(i + 1) * k] {
                    s.push_str(&format!(",{v}"));
                }
            }
            s.push('\n');
        }
    }
    s
}

/// The data set as a `.npz` archive (stored, as `numpy.savez` writes): float64 arrays,
/// NaN in `states` at the unlabelled steps.
pub fn to_npz(ds: &Dataset) -> Vec<u8> {
    use std::io::Write;
    let mut z = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let f64s = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
    let mut put = |name: &str, w: usize, data: &[f64]| {
        z.start_file(format!("{name}.npy"), opts).unwrap();
        z.write_all(&npy::to_bytes(&[ds.n_traj, ds.t, w], data))
            .unwrap();
    };
    put("observations", ds.m, &f64s(&ds.observations));
    if let Some(s) = nan_where_unlabelled(ds) {
        put("states", ds.d, &s);
    }
    if let Some(a) = &ds.actions {
        put("actions", n_actions(ds), &f64s(a));
    }
    z.finish().unwrap().into_inner()
}

impl Dataset {
    /// Write as JSON, or as CSV or NumPy `.npz` by the extension (`data::formats`), through a
    /// temporary file renamed into place.
    pub fn save(&self, path: &Path) -> Result<(), DatasetError> {
        let bytes = match extension(path).as_deref() {
            Some("csv") => to_csv(self).into_bytes(),
            Some("npz") => to_npz(self),
            _ => serde_json::to_vec(&self.to_json()).expect("serialisable"),
        };
        super::estimates::write_atomic(path, &bytes).map_err(|msg| DatasetError::Bad {
            file: path.display().to_string(),
            msg,
        })
    }

    /// Read a data set: CSV (`.csv`), NumPy (`.npz`, or `.npy` observations alone) by the
    /// extension (`data::formats`), else JSON.
    pub fn load(path: &Path) -> Result<Dataset, DatasetError> {
        match extension(path).as_deref() {
            Some("csv") => return load_csv(path),
            Some("npz") => return load_npz(path),
            Some("npy") => return load_npy(path),
            _ => {}
        }
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| DatasetError::Io {
            file: file.clone(),
            source: e,
        })?;
        Self::from_json_str(&text, &file)
    }
}

fn extension(path: &Path) -> Option<String> {
    path.extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
}
