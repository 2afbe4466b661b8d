//! The report of Experiment 1 (semi-supervised DPF objectives on the linear-Gaussian model):
//! `results.json`, `curves.csv`, `summary.md` and Figures 1a / 1b (SVG and PNG) per state
//! dimension, plus a plain-text table for the terminal.
//!
//! Everything is drawn from a [`SweepReport`]. Non-finite values (a diverged run) are skipped
//! wherever statistics are taken, and every place that skipped one says so. Statistics over seeds
//! are the mean and the sample standard deviation (zero for a single seed).
pub mod maze;
mod plot;

use crate::experiment::types::{select, RunResult, Selected, SweepReport};
use crate::train::Method;
use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The fixed order (and colour index) of the methods in tables and figures.
pub(crate) const METHOD_ORDER: [Method; 3] = [Method::Dpf, Method::SdpfElbo, Method::SdpfPl];

/// Index of a method in [`METHOD_ORDER`]; fixes its colour and marker in every figure.
pub(crate) fn method_index(m: Method) -> usize {
    METHOD_ORDER.iter().position(|&x| x == m).unwrap_or(0)
}

/// Mean, sample standard deviation, min and max of the finite values, and how many values were
/// not finite.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Stat {
    pub mean: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
    /// Number of finite values the statistics are over.
    pub n: usize,
    /// Number of non-finite values skipped.
    pub skipped: usize,
}

pub(crate) fn stat(values: &[f64]) -> Option<Stat> {
    let finite: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    let skipped = values.len() - finite.len();
    if finite.is_empty() {
        return None;
    }
    let n = finite.len();
    let mean = finite.iter().sum::<f64>() / n as f64;
    let var = if n > 1 {
        finite.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64
    } else {
        0.0
    };
    let min = finite.iter().copied().fold(f64::INFINITY, f64::min);
    let max = finite.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    Some(Stat {
        mean,
        std: var.sqrt(),
        min,
        max,
        n,
        skipped,
    })
}

/// A labelled ratio as a percentage: 0.001 -> "0.1%", 1.0 -> "100%", 0.0005 -> "0.05%".
pub fn fmt_ratio(ratio: f64) -> String {
    fmt_percent(ratio * 100.0)
}

/// A value already in percent, with at most 6 decimals and no trailing zeros.
pub(crate) fn fmt_percent(p: f64) -> String {
    let s = format!("{p:.6}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    format!("{s}%")
}

/// A lambda as `1e-2`, `3e-1`, `0`.
pub fn fmt_lambda(l: f64) -> String {
    if l == 0.0 {
        "0".to_string()
    } else {
        format!("{l:e}")
    }
}

/// Decimals giving four significant digits for `v` (in the plain-decimal range).
fn decimals_for(v: f64) -> Option<usize> {
    let a = v.abs();
    if a == 0.0 {
        return Some(4);
    }
    if !(1e-3..1e5).contains(&a) {
        return None;
    }
    Some((3 - a.log10().floor() as i64).max(0) as usize)
}

pub(crate) fn fmt_num(v: f64) -> String {
    match decimals_for(v) {
        _ if !v.is_finite() => format!("{v}"),
        Some(d) => format!("{v:.d$}"),
        None => format!("{v:.3e}"),
    }
}

/// "mean ± std", the std at the precision of the mean.
pub(crate) fn fmt_mean_std(s: &Stat) -> String {
    match decimals_for(s.mean) {
        Some(d) => format!("{:.d$} ± {:.d$}", s.mean, s.std),
        None => format!("{:.3e} ± {:.2e}", s.mean, s.std),
    }
}

/// The sweep, grouped the way the tables and figures read it.
pub(crate) struct View<'a> {
    pub rep: &'a SweepReport,
    /// `rep.selected`, or computed from the runs where the report has none.
    pub selected: Vec<Selected>,
}

impl<'a> View<'a> {
    pub fn new(rep: &'a SweepReport) -> Self {
        let selected = if rep.selected.is_empty() && !rep.runs.is_empty() {
            select(&rep.runs)
        } else {
            rep.selected.clone()
        };
        View { rep, selected }
    }

    pub fn dims(&self) -> Vec<usize> {
        let mut d: Vec<usize> = self
            .selected
            .iter()
            .map(|s| s.dim)
            .chain(self.rep.runs.iter().map(|r| r.key.dim))
            .collect();
        d.sort_unstable();
        d.dedup();
        d
    }

    /// Labelled ratios of a dimension, ascending.
    pub fn ratios(&self, dim: usize) -> Vec<f64> {
        let mut r: Vec<f64> = self
            .selected
            .iter()
            .filter(|s| s.dim == dim)
            .map(|s| s.ratio)
            .chain(
                self.rep
                    .runs
                    .iter()
                    .filter(|r| r.key.dim == dim)
                    .map(|r| r.key.ratio),
            )
            .collect();
        r.sort_by(f64::total_cmp);
        r.dedup();
        r
    }

    /// Methods of a dimension, in [`METHOD_ORDER`].
    pub fn methods(&self, dim: usize) -> Vec<Method> {
        METHOD_ORDER
            .iter()
            .copied()
            .filter(|&m| {
                self.selected.iter().any(|s| s.dim == dim && s.method == m)
                    || self
                        .rep
                        .runs
                        .iter()
                        .any(|r| r.key.dim == dim && r.key.method == m)
            })
            .collect()
    }

    pub fn selected(&self, dim: usize, method: Method, ratio: f64) -> Option<&Selected> {
        self.selected
            .iter()
            .find(|s| s.dim == dim && s.method == method && s.ratio == ratio)
    }

    /// Distinct seeds among the runs (or selections) of a dimension.
    pub fn n_seeds(&self, dim: usize) -> usize {
        let mut s: Vec<u64> = self
            .rep
            .runs
            .iter()
            .filter(|r| r.key.dim == dim)
            .map(|r| r.key.seed)
            .collect();
        if s.is_empty() {
            s = self
                .selected
                .iter()
                .filter(|x| x.dim == dim)
                .flat_map(|x| x.seeds.iter().copied())
                .collect();
        }
        s.sort_unstable();
        s.dedup();
        s.len()
    }

    /// The runs of one (dim, method, ratio, lambda), by seed.
    pub fn runs_at(
        &self,
        dim: usize,
        method: Method,
        ratio: f64,
        lambda: f64,
    ) -> Vec<&'a RunResult> {
        let mut v: Vec<&RunResult> = self
            .rep
            .runs
            .iter()
            .filter(|r| {
                r.key.dim == dim
                    && r.key.method == method
                    && r.key.ratio == ratio
                    && r.key.lambda == lambda
            })
            .collect();
        v.sort_by_key(|r| r.key.seed);
        v
    }

    pub fn kalman(&self, dim: usize) -> Option<Stat> {
        let v: Vec<f64> = self
            .rep
            .kalman_test_rmse
            .iter()
            .filter(|k| k.0 == dim)
            .map(|k| k.2)
            .collect();
        stat(&v)
    }
}

/// One point of a line with its band over seeds.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Pt {
    pub x: f64,
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
}

/// One method's line: runs of consecutive points (split where a point had no finite value).
#[derive(Clone, Debug)]
pub(crate) struct Line {
    /// Colour and marker index (the method's place in its experiment's fixed order).
    pub style: usize,
    pub label: String,
    pub segments: Vec<Vec<Pt>>,
}

/// Figure 1a data: validation RMSE against iteration per method at `ratio`, with notes.
pub(crate) fn fig1a_lines(view: &View, dim: usize, ratio: f64) -> (Vec<Line>, Vec<String>, usize) {
    let mut lines = Vec::new();
    let mut notes = Vec::new();
    let mut max_seeds = 0;
    for m in view.methods(dim) {
        let Some(sel) = view.selected(dim, m, ratio) else {
            continue;
        };
        let runs = view.runs_at(dim, m, ratio, sel.lambda);
        if runs.is_empty() {
            notes.push(format!("{}: no runs at the chosen λ", m.name()));
            continue;
        }
        max_seeds = max_seeds.max(runs.len());
        let maps: Vec<HashMap<usize, f64>> = runs
            .iter()
            .map(|r| r.curve.iter().map(|p| (p.iter, p.val_rmse)).collect())
            .collect();
        let mut common: Vec<usize> = maps[0].keys().copied().collect();
        common.sort_unstable();
        for mp in &maps[1..] {
            common.retain(|i| mp.contains_key(i));
        }
        if maps.iter().any(|mp| mp.len() > common.len()) {
            notes.push(format!(
                "{}: curves cut to the {} iterations common to all seeds",
                m.name(),
                common.len()
            ));
        }
        let mut segments: Vec<Vec<Pt>> = vec![Vec::new()];
        let mut skipped = 0;
        for &it in &common {
            let vals: Vec<f64> = maps.iter().map(|mp| mp[&it]).collect();
            match stat(&vals) {
                Some(s) => {
                    skipped += s.skipped;
                    segments.last_mut().unwrap().push(Pt {
                        x: it as f64,
                        mean: s.mean,
                        lo: s.mean - s.std,
                        hi: s.mean + s.std,
                    });
                }
                None => {
                    skipped += vals.len();
                    if !segments.last().unwrap().is_empty() {
                        segments.push(Vec::new());
                    }
                }
            }
        }
        segments.retain(|s| !s.is_empty());
        if skipped > 0 {
            notes.push(format!(
                "{}: {} non-finite validation value(s) skipped",
                m.name(),
                skipped
            ));
        }
        let label = if m.uses_lambda() {
            format!("{} (λ={})", m.name(), fmt_lambda(sel.lambda))
        } else {
            m.name().to_string()
        };
        lines.push(Line {
            style: method_index(m),
            label,
            segments,
        });
    }
    (lines, notes, max_seeds)
}

/// Figure 1b data: test RMSE against labelled ratio (in percent) per method, with notes.
pub(crate) fn fig1b_lines(view: &View, dim: usize) -> (Vec<Line>, Vec<String>) {
    let mut lines = Vec::new();
    let mut notes = Vec::new();
    for m in view.methods(dim) {
        let mut segments: Vec<Vec<Pt>> = vec![Vec::new()];
        let mut skipped = 0;
        for r in view.ratios(dim) {
            let Some(sel) = view.selected(dim, m, r) else {
                continue;
            };
            match stat(&sel.test_rmse) {
                Some(s) => {
                    skipped += s.skipped;
                    segments.last_mut().unwrap().push(Pt {
                        x: r * 100.0,
                        mean: s.mean,
                        lo: s.mean - s.std,
                        hi: s.mean + s.std,
                    });
                }
                None => {
                    skipped += sel.test_rmse.len();
                    if !segments.last().unwrap().is_empty() {
                        segments.push(Vec::new());
                    }
                }
            }
        }
        segments.retain(|s| !s.is_empty());
        if skipped > 0 {
            notes.push(format!(
                "{}: {} non-finite test value(s) skipped",
                m.name(),
                skipped
            ));
        }
        lines.push(Line {
            style: method_index(m),
            label: m.name().to_string(),
            segments,
        });
    }
    (lines, notes)
}

/// The table cell of one (dim, method, ratio).
fn cell(view: &View, dim: usize, m: Method, r: f64) -> String {
    let Some(sel) = view.selected(dim, m, r) else {
        return "—".to_string();
    };
    let Some(s) = stat(&sel.test_rmse) else {
        return format!("no finite values ({} seeds)", sel.test_rmse.len());
    };
    let mut extra = Vec::new();
    if m.uses_lambda() {
        extra.push(format!("λ={}", fmt_lambda(sel.lambda)));
    }
    if s.skipped > 0 {
        extra.push(format!("{}/{} seeds finite", s.n, s.n + s.skipped));
    }
    if extra.is_empty() {
        fmt_mean_std(&s)
    } else {
        format!("{} ({})", fmt_mean_std(&s), extra.join("; "))
    }
}

fn kalman_line(view: &View, dim: usize) -> String {
    match view.kalman(dim) {
        Some(k) => {
            let skipped = if k.skipped > 0 {
                format!(", {} non-finite skipped", k.skipped)
            } else {
                String::new()
            };
            format!(
                "Kalman filter (true parameters), test RMSE: {} over {} seeds{}",
                fmt_mean_std(&k),
                k.n,
                skipped
            )
        }
        None => "Kalman filter (true parameters), test RMSE: not available".to_string(),
    }
}

/// Header row and body rows of one dimension's table.
fn table_rows(view: &View, dim: usize) -> (Vec<String>, Vec<Vec<String>>) {
    let ratios = view.ratios(dim);
    let mut header = vec!["method".to_string()];
    header.extend(ratios.iter().map(|&r| fmt_ratio(r)));
    let rows = view
        .methods(dim)
        .into_iter()
        .map(|m| {
            let mut row = vec![m.name().to_string()];
            row.extend(ratios.iter().map(|&r| cell(view, dim, m, r)));
            row
        })
        .collect();
    (header, rows)
}

fn summary_md(view: &View, figures: &[(usize, Vec<String>)]) -> String {
    let rep = view.rep;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# {}: test RMSE by labelled ratio\n",
        if rep.experiment.is_empty() {
            "Experiment 1"
        } else {
            &rep.experiment
        }
    );
    let _ = writeln!(
        s,
        "Backend `{}`, version {}, {} runs, wall time {:.1} s.\n",
        rep.backend,
        rep.version,
        rep.runs.len(),
        rep.wall_seconds
    );
    let _ = writeln!(
        s,
        "Cells: test RMSE (state units), mean ± sample std over seeds, at the λ chosen per (method, ratio) \
         by the mean best validation RMSE over seeds. DPF has no λ.\n"
    );
    if view.dims().is_empty() {
        let _ = writeln!(s, "No runs.");
    }
    for dim in view.dims() {
        let _ = writeln!(s, "## State dimension {dim}\n");
        let (header, rows) = table_rows(view, dim);
        let _ = writeln!(s, "| {} |", header.join(" | "));
        let _ = writeln!(s, "|{}", "---|".repeat(header.len()));
        for row in &rows {
            let _ = writeln!(s, "| {} |", row.join(" | "));
        }
        let _ = writeln!(s, "\n{}.\n", kalman_line(view, dim));
        let _ = writeln!(s, "Seeds: {}.\n", view.n_seeds(dim));

        // Validation RMSE per lambda (the selection).
        let mut sel_lines = Vec::new();
        for m in view.methods(dim).into_iter().filter(|m| m.uses_lambda()) {
            for r in view.ratios(dim) {
                if let Some(sel) = view.selected(dim, m, r) {
                    let vals: Vec<String> = sel
                        .val_by_lambda
                        .iter()
                        .map(|&(l, v)| {
                            let t = format!("λ={}: {}", fmt_lambda(l), fmt_num(v));
                            if l == sel.lambda {
                                format!("**{t}**")
                            } else {
                                t
                            }
                        })
                        .collect();
                    sel_lines.push(format!(
                        "| {} | {} | {} |",
                        m.name(),
                        fmt_ratio(r),
                        vals.join(", ")
                    ));
                }
            }
        }
        if !sel_lines.is_empty() {
            let _ = writeln!(s, "Mean best validation RMSE per λ (chosen in bold):\n");
            let _ = writeln!(
                s,
                "| method | ratio | validation RMSE by λ |\n|---|---|---|"
            );
            for l in sel_lines {
                let _ = writeln!(s, "{l}");
            }
            let _ = writeln!(s);
        }
        if let Some((_, notes)) = figures.iter().find(|f| f.0 == dim) {
            for n in notes {
                let _ = writeln!(s, "- {n}");
            }
            if !notes.is_empty() {
                let _ = writeln!(s);
            }
        }
        let _ = writeln!(
            s,
            "Figures: [fig1a_d{dim}.png](fig1a_d{dim}.png) ([svg](fig1a_d{dim}.svg)), \
             [fig1b_d{dim}.png](fig1b_d{dim}.png) ([svg](fig1b_d{dim}.svg)).\n"
        );
    }
    s
}

fn curves_csv(rep: &SweepReport) -> String {
    let mut s = String::from("dim,method,ratio,lambda,seed,iter,val_rmse,loss\n");
    for r in &rep.runs {
        let k = &r.key;
        for p in &r.curve {
            let _ = writeln!(
                s,
                "{},{},{},{},{},{},{},{}",
                k.dim,
                k.method.name(),
                k.ratio,
                k.lambda,
                k.seed,
                p.iter,
                p.val_rmse,
                p.loss
            );
        }
    }
    s
}

pub(crate) fn write_file(path: &Path, contents: &str) -> Result<(), String> {
    std::fs::write(path, contents).map_err(|e| format!("writing {}: {e}", path.display()))
}

/// Write `results.json`, `curves.csv`, `summary.md`, and `fig1a_d{dim}` / `fig1b_d{dim}` as
/// `.svg` and `.png` for every state dimension into `out_dir` (created if missing). Returns the
/// paths written.
///
/// Non-finite numbers are written to `results.json` as `null` by serde_json (and so do not read
/// back into `f64`); `curves.csv` writes them as `NaN`.
pub fn write_report(rep: &SweepReport, out_dir: &Path) -> Result<Vec<PathBuf>, String> {
    std::fs::create_dir_all(out_dir).map_err(|e| format!("creating {}: {e}", out_dir.display()))?;
    let mut written = Vec::new();

    let json =
        serde_json::to_string_pretty(rep).map_err(|e| format!("serialising the report: {e}"))?;
    let p = out_dir.join("results.json");
    write_file(&p, &json)?;
    written.push(p);

    let p = out_dir.join("curves.csv");
    write_file(&p, &curves_csv(rep))?;
    written.push(p);

    let view = View::new(rep);
    let mut figure_notes = Vec::new();
    for dim in view.dims() {
        let (paths, notes) = plot::figures(&view, dim, out_dir)?;
        written.extend(paths);
        figure_notes.push((dim, notes));
    }

    let p = out_dir.join("summary.md");
    write_file(&p, &summary_md(&view, &figure_notes))?;
    written.push(p);
    Ok(written)
}

/// A plain-text version of the `summary.md` tables, for the terminal.
pub fn terminal_table(rep: &SweepReport) -> String {
    let view = View::new(rep);
    let mut s = String::new();
    if view.dims().is_empty() {
        return "no runs\n".to_string();
    }
    let _ = writeln!(
        s,
        "Test RMSE (mean ± std over seeds) at the λ chosen by validation RMSE"
    );
    for dim in view.dims() {
        let (header, rows) = table_rows(&view, dim);
        let width = |c: usize| {
            std::iter::once(&header)
                .chain(rows.iter())
                .map(|r| r[c].chars().count())
                .max()
                .unwrap_or(0)
        };
        let widths: Vec<usize> = (0..header.len()).map(width).collect();
        let fmt_row = |r: &[String]| {
            r.iter()
                .zip(&widths)
                .enumerate()
                .map(|(i, (c, &w))| {
                    let pad = w - c.chars().count();
                    if i == 0 {
                        format!("{c}{}", " ".repeat(pad))
                    } else {
                        format!("{}{c}", " ".repeat(pad))
                    }
                })
                .collect::<Vec<_>>()
                .join("  ")
        };
        let _ = writeln!(s, "\nstate dimension {dim} ({} seeds)", view.n_seeds(dim));
        let head = fmt_row(&header);
        let _ = writeln!(s, "{head}");
        let _ = writeln!(s, "{}", "-".repeat(head.chars().count()));
        for r in &rows {
            let _ = writeln!(s, "{}", fmt_row(r));
        }
        let _ = writeln!(s, "{}", kalman_line(&view, dim));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ratio_and_lambda_formats() {
        assert_eq!(fmt_ratio(0.001), "0.1%");
        assert_eq!(fmt_ratio(0.01), "1%");
        assert_eq!(fmt_ratio(0.1), "10%");
        assert_eq!(fmt_ratio(1.0), "100%");
        assert_eq!(fmt_ratio(0.07), "7%");
        assert_eq!(fmt_ratio(0.0005), "0.05%");
        assert_eq!(fmt_lambda(0.01), "1e-2");
        assert_eq!(fmt_lambda(0.0), "0");
        assert_eq!(fmt_lambda(1.0), "1e0");
    }

    #[test]
    fn stat_skips_nan() {
        let s = stat(&[1.0, f64::NAN, 3.0]).unwrap();
        assert_eq!((s.mean, s.n, s.skipped), (2.0, 2, 1));
        assert!((s.std - 2f64.sqrt()).abs() < 1e-12);
        assert_eq!(stat(&[5.0]).unwrap().std, 0.0);
        assert!(stat(&[f64::NAN]).is_none());
        assert_eq!(
            fmt_mean_std(&stat(&[0.5, 0.52]).unwrap()),
            "0.5100 ± 0.0141"
        );
    }
}
