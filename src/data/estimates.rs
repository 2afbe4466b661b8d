//! The estimates file of `sdpf filter --out`: the filtering means per trajectory and step and
//! the per-step log-likelihood increments log Zhat_t, as JSON, CSV or `.npy` by the file's
//! extension. Files are written whole or not at all (a temporary file renamed into place).
use super::npy;
use serde_json::json;
use std::path::Path;

/// Filtering output of B trajectories of T steps in dimension d.
#[derive(Clone, Debug, PartialEq)]
pub struct Estimates {
    pub n_traj: usize,
    pub t: usize,
    pub d: usize,
    /// [B][T][d] filtering means E[x_t | y_1:t].
    pub means: Vec<f64>,
    /// [B][T] log Zhat_t: the increments of the log-likelihood estimate.
    pub log_lik_increments: Vec<f64>,
}

/// The file formats, chosen by extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Json,
    Csv,
    Npy,
}

impl Format {
    pub fn of(path: &Path) -> Result<Format, String> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref()
        {
            Some("json") => Ok(Format::Json),
            Some("csv") => Ok(Format::Csv),
            Some("npy") => Ok(Format::Npy),
            other => Err(format!(
                "{}: unknown output format {:?}; the extension must be .json, .csv or .npy",
                path.display(),
                other.unwrap_or("(none)")
            )),
        }
    }
}

/// Create `p`'s parent folder where it is missing.
pub fn ensure_parent(p: &Path) -> Result<(), String> {
    if let Some(dir) = p.parent() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        }
    }
    Ok(())
}

/// Write `bytes` to `path` through a temporary file in the same folder renamed into place, so
/// that a failure leaves no partial file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), String> {
    let name = path
        .file_name()
        .ok_or_else(|| format!("{}: not a file name", path.display()))?;
    let tmp = path.with_file_name(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let r = std::fs::write(&tmp, bytes).and_then(|_| std::fs::rename(&tmp, path));
    if let Err(e) = r {
        let _ = std::fs::remove_file(&tmp);
        return Err(format!("{}: {e}", path.display()));
    }
    Ok(())
}

impl Estimates {
    /// Check the shapes and that every value is finite (no silent NaN in a results file).
    pub fn check(&self) -> Result<(), String> {
        let (b, t, d) = (self.n_traj, self.t, self.d);
        if self.means.len() != b * t * d || self.log_lik_increments.len() != b * t {
            return Err(format!(
                "estimates of {b} x {t} steps in dimension {d} hold {} means and {} increments",
                self.means.len(),
                self.log_lik_increments.len()
            ));
        }
        if let Some(i) = self.means.iter().position(|v| !v.is_finite()) {
            return Err(format!(
                "the filtering mean of trajectory {} step {} coordinate {} is {}",
                i / (t * d),
                i / d % t,
                i % d,
                self.means[i]
            ));
        }
        if let Some(i) = self.log_lik_increments.iter().position(|v| !v.is_finite()) {
            return Err(format!(
                "the log-likelihood increment of trajectory {} step {} is {}",
                i / t,
                i % t,
                self.log_lik_increments[i]
            ));
        }
        Ok(())
    }

    /// The file's bytes in `format`. JSON: `{"trajectories", "steps", "d", "means"
    /// [B][T][d], "log_lik_increments" [B][T], "log_lik" [B]}`. CSV: a header row then one row
    /// per trajectory and step, `traj,t,x_1..x_d,log_lik_increment`. `.npy`: one float64 array
    /// of shape [B, T, d + 1], the means then the increment in the last column.
    pub fn to_bytes(&self, format: Format) -> Vec<u8> {
        let (b, t, d) = (self.n_traj, self.t, self.d);
        match format {
            Format::Json => {
                let means: Vec<Vec<&[f64]>> = (0..b)
                    .map(|i| {
                        (0..t)
                            .map(|s| &self.means[(i * t + s) * d..(i * t + s + 1) * d])
                            .collect()
                    })
                    .collect();
                let inc: Vec<&[f64]> = (0..b)
                    .map(|i| &self.log_lik_increments[i * t..(i + 1) * t])
                    .collect();
                let ll: Vec<f64> = inc.iter().map(|r| r.iter().sum()).collect();
                let v = json!({"trajectories": b, "steps": t, "d": d, "means": means,
                    "log_lik_increments": inc, "log_lik": ll});
                serde_json::to_vec(&v).expect("finite values serialise")
            }
            Format::Csv => {
                let mut s = String::from("traj,t");
                for j in 1..=d {
                    s.push_str(&format!(",x_{j}"));
                }
                s.push_str(",log_lik_increment\n");
                for i in 0..b {
                    for k in 0..t {
                        s.push_str(&format!("{i},{k}"));
                        for v in &self.means[(i * t + k) * d..(i * t + k + 1) * d] {
                            s.push_str(&format!(",{v}"));
                        }
                        s.push_str(&format!(",{}\n", self.log_lik_increments[i * t + k]));
                    }
                }
                s.into_bytes()
            }
            Format::Npy => {
                let mut v = Vec::with_capacity(b * t * (d + 1));
                for k in 0..b * t {
                    v.extend_from_slice(&self.means[k * d..(k + 1) * d]);
                    v.push(self.log_lik_increments[k]);
                }
                npy::to_bytes(&[b, t, d + 1], &v)
            }
        }
    }

    /// Check, then write to `path` in the format of its extension (all or nothing).
    pub fn save(&self, path: &Path) -> Result<(), String> {
        let format = Format::of(path)?;
        self.check()
            .map_err(|e| format!("{}: not written: {e}", path.display()))?;
        write_atomic(path, &self.to_bytes(format))
    }

    /// Read an estimates file back (any of the three formats).
    pub fn load(path: &Path) -> Result<Estimates, String> {
        let file = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|e| format!("{file}: {e}"))?;
        let bad = |m: String| format!("{file}: {m}");
        match Format::of(path)? {
            Format::Json => {
                let v: serde_json::Value =
                    serde_json::from_slice(&bytes).map_err(|e| bad(e.to_string()))?;
                let n = |k: &str| {
                    v[k].as_u64()
                        .map(|x| x as usize)
                        .ok_or_else(|| bad(format!("missing `{k}`")))
                };
                let (b, t, d) = (n("trajectories")?, n("steps")?, n("d")?);
                let flat = |x: &serde_json::Value| -> Vec<f64> {
                    fn go(x: &serde_json::Value, out: &mut Vec<f64>) {
                        match x {
                            serde_json::Value::Array(a) => a.iter().for_each(|y| go(y, out)),
                            y => out.push(y.as_f64().unwrap_or(f64::NAN)),
                        }
                    }
                    let mut out = vec![];
                    go(x, &mut out);
                    out
                };
                let e = Estimates {
                    n_traj: b,
                    t,
                    d,
                    means: flat(&v["means"]),
                    log_lik_increments: flat(&v["log_lik_increments"]),
                };
                e.check().map_err(bad)?;
                Ok(e)
            }
            Format::Csv => {
                let text = String::from_utf8(bytes).map_err(|e| bad(e.to_string()))?;
                let mut lines = text.lines();
                let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
                let d = header.len().saturating_sub(3);
                let mut rows: Vec<Vec<f64>> = vec![];
                for (r, l) in lines.enumerate() {
                    let row: Result<Vec<f64>, _> = l.split(',').map(str::parse).collect();
                    rows.push(row.map_err(|e| bad(format!("row {}: {e}", r + 2)))?);
                }
                let b = rows.iter().map(|r| r[0] as usize + 1).max().unwrap_or(0);
                let t = rows.len() / b.max(1);
                let e = Estimates {
                    n_traj: b,
                    t,
                    d,
                    means: rows
                        .iter()
                        .flat_map(|r| r[2..2 + d].iter().copied())
                        .collect(),
                    log_lik_increments: rows.iter().map(|r| r[2 + d]).collect(),
                };
                e.check().map_err(bad)?;
                Ok(e)
            }
            Format::Npy => {
                let a = npy::parse(&bytes).map_err(bad)?;
                if a.shape.len() != 3 || a.shape[2] == 0 {
                    return Err(bad(format!("shape {:?}, expected [B, T, d + 1]", a.shape)));
                }
                let (b, t, w) = (a.shape[0], a.shape[1], a.shape[2]);
                let e = Estimates {
                    n_traj: b,
                    t,
                    d: w - 1,
                    means: a
                        .data
                        .chunks(w)
                        .flat_map(|c| c[..w - 1].iter().copied())
                        .collect(),
                    log_lik_increments: a.data.chunks(w).map(|c| c[w - 1]).collect(),
                };
                e.check().map_err(bad)?;
                Ok(e)
            }
        }
    }
}

/// The bytes of a particle-cloud file (`sdpf filter --particles-out`) in `format`. JSON:
/// `{"steps", "trajectories", "particles", "d", "clouds": [{"t", "particles" [B][N][d],
/// "log_weights" [B][N]}]}`. CSV: `t,traj,particle,log_weight,x_1..x_d`. `.npy`: float64
/// [S, B, N, d + 1], the particle then its normalised log-weight in the last column.
pub fn clouds_to_bytes(c: &crate::filter::Clouds, format: Format) -> Result<Vec<u8>, String> {
    let (b, n, d) = (c.b, c.n, c.d);
    if let Some(i) = c
        .particles
        .iter()
        .chain(&c.log_weights)
        .position(|v| v.is_nan())
    {
        return Err(format!("the particle clouds hold NaN (value {i})"));
    }
    Ok(match format {
        Format::Json => {
            let clouds: Vec<serde_json::Value> = c
                .steps
                .iter()
                .enumerate()
                .map(|(k, &t)| {
                    let x: Vec<Vec<&[f64]>> = (0..b)
                        .map(|i| {
                            (0..n)
                                .map(|j| {
                                    let o = ((k * b + i) * n + j) * d;
                                    &c.particles[o..o + d]
                                })
                                .collect()
                        })
                        .collect();
                    let lw: Vec<&[f64]> = (0..b)
                        .map(|i| &c.log_weights[(k * b + i) * n..(k * b + i + 1) * n])
                        .collect();
                    json!({"t": t, "particles": x, "log_weights": lw})
                })
                .collect();
            // -inf log-weights (particles of weight 0) have no JSON number: null
            serde_json::to_vec(&json!({"steps": c.steps, "trajectories": b, "particles": n,
                "d": d, "clouds": clouds}))
            .expect("serialisable")
        }
        Format::Csv => {
            let mut s = String::from("t,traj,particle,log_weight");
            for j in 1..=d {
                s.push_str(&format!(",x_{j}"));
            }
            s.push('\n');
            for (k, &t) in c.steps.iter().enumerate() {
                for i in 0..b {
                    for j in 0..n {
                        let r = (k * b + i) * n + j;
                        s.push_str(&format!("{t},{i},{j},{}", c.log_weights[r]));
                        for v in &c.particles[r * d..(r + 1) * d] {
                            s.push_str(&format!(",{v}"));
                        }
                        s.push('\n');
                    }
                }
            }
            s.into_bytes()
        }
        Format::Npy => {
            let mut v = Vec::with_capacity(c.log_weights.len() * (d + 1));
            for r in 0..c.log_weights.len() {
                v.extend_from_slice(&c.particles[r * d..(r + 1) * d]);
                v.push(c.log_weights[r]);
            }
            npy::to_bytes(&[c.steps.len(), b, n, d + 1], &v)
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Estimates {
        Estimates {
            n_traj: 2,
            t: 3,
            d: 2,
            means: (0..12).map(|i| i as f64 * 0.25 - 1.0 + 1e-9).collect(),
            log_lik_increments: (0..6).map(|i| -(i as f64) - 0.125).collect(),
        }
    }

    #[test]
    fn estimates_round_trip_in_every_format() {
        let dir = std::env::temp_dir().join(format!("sdpf-est-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for ext in ["json", "csv", "npy"] {
            let p = dir.join(format!("est.{ext}"));
            sample().save(&p).unwrap();
            assert_eq!(Estimates::load(&p).unwrap(), sample(), "{ext}");
        }
        // the CSV's rows
        let csv = std::fs::read_to_string(dir.join("est.csv")).unwrap();
        assert!(
            csv.starts_with("traj,t,x_1,x_2,log_lik_increment\n0,0,"),
            "{csv}"
        );
        assert_eq!(csv.lines().count(), 7);
    }

    #[test]
    fn non_finite_estimates_are_not_written() {
        let dir = std::env::temp_dir().join(format!("sdpf-est-nan-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut e = sample();
        e.means[7] = f64::NAN;
        let p = dir.join("bad.csv");
        let err = e.save(&p).unwrap_err();
        assert!(err.contains("trajectory 1 step 0 coordinate 1"), "{err}");
        assert!(!p.exists());
        assert_eq!(
            std::fs::read_dir(&dir).unwrap().count(),
            0,
            "no temporary file left"
        );
        assert!(sample()
            .save(&dir.join("x.txt"))
            .unwrap_err()
            .contains(".json, .csv or .npy"));
    }
}
