//! The report of Experiment 2 (maze localisation): `results.json`, `curves.csv`, `summary.md`
//! and Figures 2a / 2b (SVG and PNG) through the shared figure code, plus a terminal table.
use super::plot::{draw_both, Figure};
use super::{fmt_lambda, fmt_mean_std, fmt_ratio, stat, write_file, Line, Pt};
use crate::experiment::maze::{MazeReport, MazeSelected};
use crate::maze::train::MazeMethod;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

fn style(m: MazeMethod) -> usize {
    MazeMethod::ALL.iter().position(|&x| x == m).unwrap_or(0)
}

fn methods(rep: &MazeReport) -> Vec<MazeMethod> {
    MazeMethod::ALL
        .iter()
        .copied()
        .filter(|m| rep.runs.iter().any(|r| r.key.method == *m))
        .collect()
}

fn ratios(rep: &MazeReport) -> Vec<f64> {
    let mut r: Vec<f64> = rep.runs.iter().map(|r| r.key.ratio).collect();
    r.sort_by(f64::total_cmp);
    r.dedup();
    r
}

fn selected(rep: &MazeReport, m: MazeMethod, r: f64) -> Option<&MazeSelected> {
    rep.selected.iter().find(|s| s.method == m && s.ratio == r)
}

fn n_seeds(rep: &MazeReport) -> usize {
    let mut s: Vec<u64> = rep.runs.iter().map(|r| r.key.seed).collect();
    s.sort_unstable();
    s.dedup();
    s.len()
}

fn label(m: MazeMethod, sel: &MazeSelected) -> String {
    if m.uses_lambda() {
        format!("{} (λ={})", m.name(), fmt_lambda(sel.lambda))
    } else {
        m.name().to_string()
    }
}

/// Points from per-x values over seeds, split where no value is finite; also the count of
/// non-finite values skipped.
fn segments(points: Vec<(f64, Vec<f64>)>) -> (Vec<Vec<Pt>>, usize) {
    let mut segs: Vec<Vec<Pt>> = vec![vec![]];
    let mut skipped = 0;
    for (x, v) in points {
        match stat(&v) {
            Some(s) => {
                skipped += s.skipped;
                segs.last_mut().unwrap().push(Pt {
                    x,
                    mean: s.mean,
                    lo: s.mean - s.std,
                    hi: s.mean + s.std,
                });
            }
            None => {
                skipped += v.len();
                if !segs.last().unwrap().is_empty() {
                    segs.push(vec![]);
                }
            }
        }
    }
    segs.retain(|s| !s.is_empty());
    (segs, skipped)
}

/// A method's line through per-x values over seeds; a note where non-finite values were skipped.
fn method_line(
    m: MazeMethod,
    label: String,
    pts: Vec<(f64, Vec<f64>)>,
    notes: &mut Vec<String>,
) -> Line {
    let (segments, skipped) = segments(pts);
    if skipped > 0 {
        notes.push(format!(
            "{}: {skipped} non-finite value(s) skipped",
            m.name()
        ));
    }
    Line {
        style: style(m),
        label,
        segments,
    }
}

fn band_note(seeds: usize, what: &str) -> String {
    if seeds <= 1 {
        format!("{what}: one seed (no band).")
    } else {
        format!("{what}: mean over {seeds} seeds. Shaded: mean ± 1 s.d. over seeds.")
    }
}

fn figures(rep: &MazeReport, out: &Path) -> Result<(Vec<PathBuf>, Vec<String>), String> {
    let mut paths = Vec::new();
    let mut notes_all = Vec::new();
    let rs = ratios(rep);
    let seeds = n_seeds(rep);
    // Figure 2a: validation position RMSE against epoch at the smallest ratio
    let r0 = rs.first().copied().unwrap_or(f64::NAN);
    let mut lines = Vec::new();
    let mut notes = Vec::new();
    for m in methods(rep) {
        let Some(sel) = selected(rep, m, r0) else {
            continue;
        };
        let mut by_epoch: BTreeMap<usize, Vec<f64>> = BTreeMap::new();
        for r in rep
            .runs
            .iter()
            .filter(|r| r.key.method == m && r.key.ratio == r0 && r.key.lambda == sel.lambda)
        {
            for p in &r.curve {
                by_epoch.entry(p.epoch).or_default().push(p.val.pos_rmse);
            }
        }
        let pts = by_epoch
            .into_iter()
            .map(|(e, v)| (e as f64, v))
            .collect::<Vec<_>>();
        lines.push(method_line(m, label(m, sel), pts, &mut notes));
    }
    let fig = Figure {
        title: format!(
            "Fig. 2a: validation position RMSE during training ({} labelled)",
            fmt_ratio(r0)
        ),
        x_label: "training epoch (0: untrained)",
        y_label: "validation position RMSE (maze units)",
        x_log: false,
        x_percent: false,
        markers: false,
        lines,
        hlines: vec![(
            rep.dead_reckoning_val.pos_rmse,
            "dead reckoning (true start, noisy odometry)".into(),
        )],
        band_note: band_note(seeds, "Lines"),
        notes: notes.clone(),
    };
    notes_all.extend(notes.into_iter().map(|n| format!("Fig. 2a: {n}")));
    paths.extend(draw_both(&fig, out, "fig2a")?);

    // Figure 2b: test position RMSE against the labelled ratio
    let mut lines = Vec::new();
    let mut notes = Vec::new();
    for m in methods(rep) {
        let pts: Vec<(f64, Vec<f64>)> = rs
            .iter()
            .filter_map(|&r| selected(rep, m, r).map(|s| (r * 100.0, s.test_pos_rmse.clone())))
            .collect();
        lines.push(method_line(m, m.name().into(), pts, &mut notes));
    }
    let mut hlines = Vec::new();
    let un: Vec<f64> = rep.untrained_test.iter().map(|u| u.1.pos_rmse).collect();
    if let Some(s) = stat(&un) {
        hlines.push((s.mean, "untrained filter".to_string()));
    }
    hlines.push((
        rep.dead_reckoning_test.pos_rmse,
        "dead reckoning (true start, noisy odometry)".to_string(),
    ));
    let fig = Figure {
        title: "Fig. 2b: test position RMSE against labelled ratio".into(),
        x_label: "labelled ratio (% of time steps, log scale)",
        y_label: "test position RMSE (maze units)",
        x_log: true,
        x_percent: true,
        markers: true,
        lines,
        hlines,
        band_note: band_note(seeds, "Markers: test RMSE at the λ chosen by validation"),
        notes: notes.clone(),
    };
    notes_all.extend(notes.into_iter().map(|n| format!("Fig. 2b: {n}")));
    paths.extend(draw_both(&fig, out, "fig2b")?);

    // Figure 2c: test position RMSE per step at the largest ratio, and dead reckoning's
    let rmax = rs.last().copied().unwrap_or(f64::NAN);
    let mut lines = Vec::new();
    let mut notes = Vec::new();
    for m in methods(rep) {
        let Some(sel) = selected(rep, m, rmax) else {
            continue;
        };
        let curves: Vec<&Vec<f64>> = rep
            .runs
            .iter()
            .filter(|r| r.key.method == m && r.key.ratio == rmax && r.key.lambda == sel.lambda)
            .map(|r| &r.test_pos_by_step)
            .filter(|c| !c.is_empty())
            .collect();
        let t_len = curves.iter().map(|c| c.len()).min().unwrap_or(0);
        let pts = (0..t_len)
            .map(|t| (t as f64, curves.iter().map(|c| c[t]).collect()))
            .collect::<Vec<_>>();
        lines.push(method_line(m, label(m, sel), pts, &mut notes));
    }
    if !rep.dead_reckoning_test_by_step.is_empty() {
        let pts = rep
            .dead_reckoning_test_by_step
            .iter()
            .enumerate()
            .map(|(t, &v)| (t as f64, vec![v]))
            .collect();
        lines.push(Line {
            style: MazeMethod::ALL.len(),
            label: "dead reckoning (true start)".into(),
            segments: segments(pts).0,
        });
    }
    let fig = Figure {
        title: format!(
            "Fig. 2c: test position RMSE per step ({} labelled)",
            fmt_ratio(rmax)
        ),
        x_label: "time step",
        y_label: "test position RMSE over trajectories (maze units)",
        x_log: false,
        x_percent: false,
        markers: false,
        lines,
        hlines: vec![],
        band_note: band_note(seeds, "Lines"),
        notes: notes.clone(),
    };
    notes_all.extend(notes.into_iter().map(|n| format!("Fig. 2c: {n}")));
    paths.extend(draw_both(&fig, out, "fig2c")?);
    Ok((paths, notes_all))
}

fn cell(v: &[f64]) -> String {
    match stat(v) {
        Some(s) if s.skipped == 0 => fmt_mean_std(&s),
        Some(s) => format!("{} ({}/{} finite)", fmt_mean_std(&s), s.n, s.n + s.skipped),
        None => "no finite values".into(),
    }
}

/// (header, rows) of the test table: position or heading RMSE per method and ratio.
fn table(rep: &MazeReport, heading: bool) -> (Vec<String>, Vec<Vec<String>>) {
    let rs = ratios(rep);
    let mut header = vec!["method".to_string()];
    header.extend(rs.iter().map(|&r| fmt_ratio(r)));
    let rows = methods(rep)
        .into_iter()
        .map(|m| {
            let mut row = vec![m.name().to_string()];
            for &r in &rs {
                row.push(match selected(rep, m, r) {
                    None => "—".into(),
                    Some(s) => {
                        let v = if heading {
                            &s.test_heading_rmse
                        } else {
                            &s.test_pos_rmse
                        };
                        if m.uses_lambda() {
                            format!("{} (λ={})", cell(v), fmt_lambda(s.lambda))
                        } else {
                            cell(v)
                        }
                    }
                });
            }
            row
        })
        .collect();
    (header, rows)
}

/// (header, rows) of the test position RMSE over all steps, over steps t >= T / 2 and at the
/// last step, and the heading at the last step, per method at the largest ratio, with dead
/// reckoning's.
fn steps_table(rep: &MazeReport) -> (Vec<String>, Vec<Vec<String>>) {
    let rmax = ratios(rep).last().copied().unwrap_or(f64::NAN);
    let header = [
        "method",
        "position, all steps",
        "position, steps T/2..",
        "position, last step",
        "heading, last step (rad)",
    ]
    .map(String::from)
    .to_vec();
    let mut rows: Vec<Vec<String>> = methods(rep)
        .into_iter()
        .filter_map(|m| {
            let s = selected(rep, m, rmax)?;
            Some(vec![
                label(m, s),
                cell(&s.test_pos_rmse),
                cell(&s.test_pos_rmse_late),
                cell(&s.test_pos_rmse_last),
                cell(&s.test_heading_rmse_last),
            ])
        })
        .collect();
    let d = &rep.dead_reckoning_test;
    rows.push(vec![
        "dead reckoning".into(),
        format!("{:.1}", d.pos_rmse),
        format!("{:.1}", d.pos_rmse_late),
        format!("{:.1}", d.pos_rmse_last),
        format!("{:.3}", d.heading_rmse_last),
    ]);
    (header, rows)
}

fn references(rep: &MazeReport) -> Vec<String> {
    let un: Vec<f64> = rep.untrained_test.iter().map(|u| u.1.pos_rmse).collect();
    let unh: Vec<f64> = rep
        .untrained_test
        .iter()
        .map(|u| u.1.heading_rmse)
        .collect();
    vec![
        format!(
            "Untrained filter (each seed's initialisation), test: position {}, heading {} rad",
            cell(&un),
            cell(&unh)
        ),
        format!(
            "Dead reckoning (true start pose, noisy odometry), test: position {:.1}, heading {:.3} rad",
            rep.dead_reckoning_test.pos_rmse, rep.dead_reckoning_test.heading_rmse
        ),
    ]
}

fn md_table(s: &mut String, (header, rows): (Vec<String>, Vec<Vec<String>>)) {
    let _ = writeln!(s, "| {} |", header.join(" | "));
    let _ = writeln!(s, "|{}", "---|".repeat(header.len()));
    for r in rows {
        let _ = writeln!(s, "| {} |", r.join(" | "));
    }
    let _ = writeln!(s);
}

fn summary_md(rep: &MazeReport, notes: &[String]) -> String {
    let c = &rep.config;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Experiment 2 (maze localisation): test RMSE by labelled ratio\n"
    );
    let _ = writeln!(
        s,
        "Backend `{}`, version {}, {} runs, {} seeds, wall time {:.1} s. Maze {}, {:?} train/val/test \
         trajectories of {} steps, {} particles ({} at test), {} epochs, batch {}, Adam lr {}, AE \
         weight {}, dropout {}, log-likelihood scale {}; {}.\n",
        rep.backend,
        rep.version,
        rep.runs.len(),
        n_seeds(rep),
        rep.wall_seconds,
        c.data.as_ref().map_or(c.maze.clone(), |p| p.display().to_string()),
        c.split,
        c.steps,
        c.particles,
        c.test_particles.unwrap_or(c.particles),
        c.epochs,
        c.batch,
        c.lr,
        c.ae_weight,
        c.dropout,
        c.loglik_scale,
        c.recipe.describe()
    );
    let _ = writeln!(
        s,
        "Cells: mean ± sample std over seeds at the λ chosen per (method, ratio) by the mean best \
         validation position RMSE over seeds.\n"
    );
    let _ = writeln!(s, "## Test position RMSE (maze units)\n");
    md_table(&mut s, table(rep, false));
    let _ = writeln!(s, "## Test heading RMSE (radians)\n");
    md_table(&mut s, table(rep, true));
    let rmax = ratios(rep).last().copied().unwrap_or(f64::NAN);
    let _ = writeln!(
        s,
        "## Over the steps at {} labelled (test, {} particles)\n",
        fmt_ratio(rmax),
        c.test_particles.unwrap_or(c.particles)
    );
    md_table(&mut s, steps_table(rep));
    let _ = writeln!(s, "## Reference lines\n");
    for l in references(rep) {
        let _ = writeln!(s, "- {l}");
    }
    let _ = writeln!(s);
    let sel: Vec<&MazeSelected> = rep
        .selected
        .iter()
        .filter(|x| x.method.uses_lambda() && x.val_by_lambda.len() > 1)
        .collect();
    if !sel.is_empty() {
        let _ = writeln!(s, "## Validation position RMSE per λ (chosen in bold)\n");
        let _ = writeln!(s, "| method | ratio | by λ |\n|---|---|---|");
        for x in sel {
            let v: Vec<String> = x
                .val_by_lambda
                .iter()
                .map(|&(l, v)| {
                    let t = format!("λ={}: {v:.1}", fmt_lambda(l));
                    if l == x.lambda {
                        format!("**{t}**")
                    } else {
                        t
                    }
                })
                .collect();
            let _ = writeln!(
                s,
                "| {} | {} | {} |",
                x.method.name(),
                fmt_ratio(x.ratio),
                v.join(", ")
            );
        }
        let _ = writeln!(s);
    }
    for n in notes {
        let _ = writeln!(s, "- {n}");
    }
    let _ = writeln!(
        s,
        "\nFigures: [fig2a.png](fig2a.png) ([svg](fig2a.svg)), [fig2b.png](fig2b.png) ([svg](fig2b.svg)), [fig2c.png](fig2c.png) ([svg](fig2c.svg)).\n"
    );
    s
}

fn curves_csv(rep: &MazeReport) -> String {
    let mut s = String::from(
        "method,ratio,lambda,seed,epoch,val_pos_rmse,val_heading_rmse,train_loss,seconds\n",
    );
    for r in &rep.runs {
        let k = &r.key;
        for p in &r.curve {
            let _ = writeln!(
                s,
                "{},{},{},{},{},{},{},{},{}",
                k.method.name(),
                k.ratio,
                k.lambda,
                k.seed,
                p.epoch,
                p.val.pos_rmse,
                p.val.heading_rmse,
                p.train_loss,
                p.seconds
            );
        }
    }
    s
}

/// Write `results.json`, `curves.csv`, `summary.md`, `fig2a`, `fig2b` and `fig2c` (SVG and PNG) into
/// `out_dir`; returns the paths written.
pub fn write_report(rep: &MazeReport, out_dir: &Path) -> Result<Vec<PathBuf>, String> {
    std::fs::create_dir_all(out_dir).map_err(|e| format!("creating {}: {e}", out_dir.display()))?;
    let mut written = Vec::new();
    let p = out_dir.join("results.json");
    write_file(
        &p,
        &serde_json::to_string_pretty(rep).map_err(|e| format!("serialising the report: {e}"))?,
    )?;
    written.push(p);
    let p = out_dir.join("curves.csv");
    write_file(&p, &curves_csv(rep))?;
    written.push(p);
    let (paths, notes) = figures(rep, out_dir)?;
    written.extend(paths);
    let p = out_dir.join("summary.md");
    write_file(&p, &summary_md(rep, &notes))?;
    written.push(p);
    Ok(written)
}

/// The test tables for the terminal.
pub fn terminal_table(rep: &MazeReport) -> String {
    let mut s = String::new();
    for (title, heading) in [
        ("test position RMSE (maze units)", false),
        ("test heading RMSE (rad)", true),
    ] {
        let (header, rows) = table(rep, heading);
        let widths: Vec<usize> = (0..header.len())
            .map(|c| {
                std::iter::once(&header)
                    .chain(rows.iter())
                    .map(|r| r[c].chars().count())
                    .max()
                    .unwrap_or(0)
            })
            .collect();
        let fmt_row = |r: &[String]| {
            r.iter()
                .zip(&widths)
                .map(|(c, &w)| format!("{c}{}", " ".repeat(w - c.chars().count())))
                .collect::<Vec<_>>()
                .join("  ")
        };
        let _ = writeln!(s, "{title}, {} seeds", n_seeds(rep));
        let _ = writeln!(s, "{}", fmt_row(&header));
        for r in &rows {
            let _ = writeln!(s, "{}", fmt_row(r));
        }
        let _ = writeln!(s);
    }
    for l in references(rep) {
        let _ = writeln!(s, "{l}");
    }
    s
}
