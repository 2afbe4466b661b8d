//! Datasets in the DESIGN's JSON format: `states` [traj][t][d] (optional, entries may be null
//! where unlabelled), `observations` [traj][t][m], optional `actions` [traj][t][k]. Shapes and
//! values are checked on load; errors name the file, field and index.
use serde_json::{json, Value};

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{file}: {msg}")]
    Bad { file: String, msg: String },
    #[error("{file}: {source}")]
    Io {
        file: String,
        source: std::io::Error,
    },
}

#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    pub name: String,
    pub n_traj: usize,
    pub t: usize,
    pub d: usize,
    pub m: usize,
    /// [B][T][d]; entries without a state hold 0 and are false in `state_mask`.
    pub states: Option<Vec<f32>>,
    /// [B][T]: which states are present (None: all).
    pub state_mask: Option<Vec<bool>>,
    pub observations: Vec<f32>,
    pub actions: Option<Vec<f32>>,
}

impl Dataset {
    pub fn obs(&self, b: usize, t: usize) -> &[f32] {
        &self.observations[(b * self.t + t) * self.m..(b * self.t + t + 1) * self.m]
    }

    pub fn state(&self, b: usize, t: usize) -> Option<&[f32]> {
        let present = self.state_mask.as_ref().is_none_or(|m| m[b * self.t + t]);
        match &self.states {
            Some(s) if present => {
                Some(&s[(b * self.t + t) * self.d..(b * self.t + t + 1) * self.d])
            }
            _ => None,
        }
    }

    /// All states, or an error when some are missing (metrics need the truth).
    pub fn full_states(&self) -> Result<&[f32], String> {
        match (&self.states, &self.state_mask) {
            (Some(s), None) => Ok(s),
            (Some(s), Some(m)) if m.iter().all(|&v| v) => Ok(s),
            (Some(_), Some(m)) => {
                let k = m.iter().position(|&v| !v).unwrap();
                Err(format!(
                    "dataset {}: state of trajectory {} step {} is missing",
                    self.name,
                    k / self.t,
                    k % self.t
                ))
            }
            (None, _) => Err(format!("dataset {} has no states", self.name)),
        }
    }

    /// [B][T]: whether the state of (trajectory, step) is present (a label).
    pub fn present(&self) -> Vec<bool> {
        match (&self.states, &self.state_mask) {
            (None, _) => vec![false; self.n_traj * self.t],
            (Some(_), None) => vec![true; self.n_traj * self.t],
            (Some(_), Some(m)) => m.clone(),
        }
    }

    /// How many (trajectory, step) states are present.
    pub fn n_labels(&self) -> usize {
        self.present().iter().filter(|&&v| v).count()
    }

    /// The present states one after another ([k][d] flattened), in (trajectory, step) order.
    pub fn present_states(&self) -> Vec<f32> {
        let mut out = Vec::new();
        for b in 0..self.n_traj {
            for s in 0..self.t {
                if let Some(x) = self.state(b, s) {
                    out.extend_from_slice(x);
                }
            }
        }
        out
    }

    /// Trajectories `range` as a new dataset.
    pub fn subset(&self, range: std::ops::Range<usize>) -> Dataset {
        let (t, d, m) = (self.t, self.d, self.m);
        let k = self
            .actions
            .as_ref()
            .map(|a| a.len() / (self.n_traj * t).max(1))
            .unwrap_or(0);
        Dataset {
            name: format!("{}[{}..{}]", self.name, range.start, range.end),
            n_traj: range.len(),
            t,
            d,
            m,
            states: self
                .states
                .as_ref()
                .map(|s| s[range.start * t * d..range.end * t * d].to_vec()),
            state_mask: self
                .state_mask
                .as_ref()
                .map(|s| s[range.start * t..range.end * t].to_vec()),
            observations: self.observations[range.start * t * m..range.end * t * m].to_vec(),
            actions: self
                .actions
                .as_ref()
                .map(|a| a[range.start * t * k..range.end * t * k].to_vec()),
        }
    }

    /// Split by trajectories in proportions `parts` (e.g. [3, 1, 1]).
    pub fn split(&self, parts: &[usize]) -> Vec<Dataset> {
        let total: usize = parts.iter().sum();
        let mut out = Vec::new();
        let mut start = 0;
        let mut acc = 0;
        for &p in parts {
            acc += p;
            let end = (self.n_traj * acc + total / 2) / total;
            out.push(self.subset(start..end));
            start = end;
        }
        out
    }

    /// Check finite values and consistent shapes (for data built in memory).
    pub fn validate(&self, file: &str) -> Result<(), DatasetError> {
        let bad = |msg: String| DatasetError::Bad {
            file: file.to_string(),
            msg,
        };
        if self.n_traj == 0 {
            return Err(bad("dataset has no trajectories".into()));
        }
        if self.t == 0 {
            return Err(bad("trajectories have length T = 0".into()));
        }
        if self.observations.len() != self.n_traj * self.t * self.m {
            return Err(bad(format!(
                "observations hold {} values, expected {}",
                self.observations.len(),
                self.n_traj * self.t * self.m
            )));
        }
        let check = |field: &str, v: &[f32], w: usize| -> Result<(), DatasetError> {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                let (row, k) = (i / w, i % w);
                return Err(bad(format!(
                    "{field}[{}][{}][{}] is {} (not finite)",
                    row / self.t,
                    row % self.t,
                    k,
                    v[i]
                )));
            }
            Ok(())
        };
        check("observations", &self.observations, self.m)?;
        if let Some(s) = &self.states {
            check("states", s, self.d)?;
        }
        Ok(())
    }

    pub fn to_json(&self) -> Value {
        let (t, d, m) = (self.t, self.d, self.m);
        let traj3 = |v: &[f32], w: usize, b: usize, mask: Option<&Vec<bool>>| -> Value {
            Value::Array(
                (0..t)
                    .map(|s| {
                        if mask.is_some_and(|mk| !mk[b * t + s]) {
                            Value::Null
                        } else {
                            json!(v[(b * t + s) * w..(b * t + s + 1) * w])
                        }
                    })
                    .collect(),
            )
        };
        let mut obj = serde_json::Map::new();
        obj.insert("name".into(), json!(self.name));
        if let Some(s) = &self.states {
            obj.insert(
                "states".into(),
                Value::Array(
                    (0..self.n_traj)
                        .map(|b| traj3(s, d, b, self.state_mask.as_ref()))
                        .collect(),
                ),
            );
        }
        obj.insert(
            "observations".into(),
            Value::Array(
                (0..self.n_traj)
                    .map(|b| traj3(&self.observations, m, b, None))
                    .collect(),
            ),
        );
        if let Some(a) = &self.actions {
            let k = a.len() / (self.n_traj * t);
            obj.insert(
                "actions".into(),
                Value::Array((0..self.n_traj).map(|b| traj3(a, k, b, None)).collect()),
            );
        }
        Value::Object(obj)
    }

    pub fn from_json_str(text: &str, file: &str) -> Result<Dataset, DatasetError> {
        let bad = |msg: String| DatasetError::Bad {
            file: file.to_string(),
            msg,
        };
        let v: Value = serde_json::from_str(text).map_err(|e| {
            let lower = text.to_ascii_lowercase();
            if lower.contains("nan") || lower.contains("infinity") {
                bad(format!("not valid JSON ({e}); the file seems to hold NaN or Infinity, which JSON cannot represent and sdpf does not accept"))
            } else {
                bad(format!("not valid JSON: {e}"))
            }
        })?;
        let obj = v
            .as_object()
            .ok_or_else(|| bad("top level must be an object with `observations`".into()))?;
        let name = obj
            .get("name")
            .and_then(|n| n.as_str())
            .unwrap_or(file)
            .to_string();
        let obs_v = obj
            .get("observations")
            .ok_or_else(|| bad("missing field `observations`".into()))?;
        let (observations, n_traj, t, m, _) =
            parse3(obs_v, "observations", None, false).map_err(bad)?;
        let (states, state_mask, d) = match obj.get("states") {
            None | Some(Value::Null) => (None, None, 0),
            Some(sv) => {
                let (s, nb, nt, d, mask) =
                    parse3(sv, "states", Some((n_traj, t)), true).map_err(bad)?;
                debug_assert_eq!((nb, nt), (n_traj, t));
                let mask = if mask.iter().all(|&x| x) {
                    None
                } else {
                    Some(mask)
                };
                (Some(s), mask, d)
            }
        };
        let actions = match obj.get("actions") {
            None | Some(Value::Null) => None,
            Some(av) => Some(
                parse3(av, "actions", Some((n_traj, t)), false)
                    .map_err(bad)?
                    .0,
            ),
        };
        let ds = Dataset {
            name,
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
}

type Parsed = (Vec<f32>, usize, usize, usize, Vec<bool>);

/// Parse [traj][t][k] numbers; `expect` fixes (traj, t); `allow_null` lets whole entries be null.
fn parse3(
    v: &Value,
    field: &str,
    expect: Option<(usize, usize)>,
    allow_null: bool,
) -> Result<Parsed, String> {
    let trajs = v
        .as_array()
        .ok_or_else(|| format!("`{field}` must be an array of trajectories"))?;
    if trajs.is_empty() {
        return Err(format!("`{field}` holds no trajectories"));
    }
    if let Some((nb, _)) = expect {
        if trajs.len() != nb {
            return Err(format!(
                "`{field}` has {} trajectories, `observations` has {nb}",
                trajs.len()
            ));
        }
    }
    let mut width: Option<usize> = None;
    let mut t_len: Option<usize> = expect.map(|e| e.1);
    let mut out = Vec::new();
    let mut mask = Vec::new();
    for (b, tr) in trajs.iter().enumerate() {
        let steps = tr
            .as_array()
            .ok_or_else(|| format!("`{field}[{b}]` must be an array of time steps"))?;
        match t_len {
            None => {
                if steps.is_empty() {
                    return Err(format!(
                        "`{field}[{b}]` has T = 0 steps; T must be at least 1"
                    ));
                }
                t_len = Some(steps.len())
            }
            Some(t) if t != steps.len() => {
                return Err(format!(
                    "ragged arrays: `{field}[{b}]` has {} steps, expected {t}",
                    steps.len()
                ));
            }
            _ => {}
        }
        for (s, st) in steps.iter().enumerate() {
            if st.is_null() && allow_null {
                mask.push(false);
                let w = width.unwrap_or(0);
                out.extend(std::iter::repeat_n(0.0, w));
                continue;
            }
            let vals = st
                .as_array()
                .ok_or_else(|| format!("`{field}[{b}][{s}]` must be an array of numbers"))?;
            match width {
                None => {
                    if vals.is_empty() {
                        return Err(format!(
                            "`{field}[{b}][{s}]` is empty; the dimension must be at least 1"
                        ));
                    }
                    width = Some(vals.len());
                    // every earlier row was null (a present row fixes the width), written
                    // with width 0: give them their zeros now
                    out = vec![0.0; mask.len() * vals.len()];
                }
                Some(w) if w != vals.len() => {
                    return Err(format!(
                        "wrong dimension: `{field}[{b}][{s}]` has {} values, expected {w}",
                        vals.len()
                    ));
                }
                _ => {}
            }
            for (k, x) in vals.iter().enumerate() {
                let f = x
                    .as_f64()
                    .ok_or_else(|| format!("`{field}[{b}][{s}][{k}]` is {x}, not a number"))?;
                if !f.is_finite() || (f as f32).is_infinite() {
                    return Err(format!(
                        "`{field}[{b}][{s}][{k}]` = {f} is not a finite f32"
                    ));
                }
                out.push(f as f32);
            }
            mask.push(true);
        }
    }
    let w = width.ok_or_else(|| format!("`{field}` holds no values"))?;
    Ok((out, trajs.len(), t_len.unwrap(), w, mask))
}
