//! The sweep engine shared by the experiments: an experiment is a configuration that lists
//! its runs and trains them (`Experiment`); `run` does the rest. It keeps every finished run in
//! the store (`OUT/runs/ID.json`, `experiment::store`) at once, skips the runs already there
//! (resume), trains one slice of the runs (`--shard K/N`) or none (`--report-only`), reports
//! progress, groups consecutive unfinished runs side by side (`--batch-runs`) or spreads them
//! over worker threads, and hands the finished runs back for the experiment's report. The
//! choice of lambda on validation is `select_lambda`.
use super::store::RunStore;
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// One of `n` disjoint slices of a sweep's runs (1-based `k`): run i of the experiment's
/// `runs` belongs to slice i mod n + 1, so every slice gets a share of each axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub k: usize,
    pub n: usize,
}

impl Shard {
    /// "K/N" with 1 <= K <= N.
    pub fn parse(s: &str) -> Result<Shard, String> {
        let bad = || format!("--shard: expected K/N with 1 <= K <= N (e.g. 3/8), got {s:?}");
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let (k, n): (usize, usize) = (
            k.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if k == 0 || k > n {
            return Err(bad());
        }
        Ok(Shard { k, n })
    }

    pub fn owns(&self, run_index: usize) -> bool {
        run_index % self.n == self.k - 1
    }

    /// The runs of `shard` (all of them for `None`), in their order.
    pub fn select<K>(shard: Option<Shard>, runs: Vec<K>) -> Vec<K> {
        runs.into_iter()
            .enumerate()
            .filter(|(i, _)| shard.is_none_or(|s| s.owns(*i)))
            .map(|(_, k)| k)
            .collect()
    }
}

/// How a sweep runs: runs side by side, runs at once, which slice of the runs, or no
/// training at all.
#[derive(Clone, Copy, Debug)]
pub struct SweepOptions {
    /// Up to this many consecutive unfinished runs that `Experiment::together` admits, trained
    /// side by side (`Experiment::train_group`).
    pub batch_runs: usize,
    /// With `batch_runs` 1 and an experiment that allows it (`Experiment::workers_allowed`):
    /// train this many runs at once, each on a trainer of its own in its own thread
    /// (`Experiment::worker`). A run's result does not depend on it.
    pub workers: usize,
    /// Train only this slice's runs (the others are not touched).
    pub shard: Option<Shard>,
    /// Train nothing: report over the finished runs present in the folder.
    pub report_only: bool,
}

impl SweepOptions {
    /// `batch_runs` side by side, one worker, every run, training.
    pub fn batched(batch_runs: usize) -> SweepOptions {
        SweepOptions {
            batch_runs,
            workers: 1,
            shard: None,
            report_only: false,
        }
    }
}

/// Progress of a sweep: (runs done, runs total, the run just finished or reused, reused).
pub type Progress<'a, R> = dyn FnMut(usize, usize, &R, bool) + 'a;

/// What one worker thread calls to train one run on its own trainer.
pub type TrainAlone<'a, K, R> = dyn FnMut(&K) -> Result<R, String> + 'a;

/// A worker thread's loop over the runs it takes, given its `TrainAlone`.
pub type WorkerLoop<'a, K, R> = dyn FnMut(&mut TrainAlone<K, R>) + Send + 'a;

/// An experiment: a configuration that lists its runs, trains them and reports on them.
pub trait Experiment: Sync {
    /// One run of the sweep (method, ratio, lambda, seed and the like).
    type Key: Clone + PartialEq + Send + Sync;
    /// A finished run as the store keeps it.
    type Run: Serialize + DeserializeOwned + Send;
    /// What trains runs on the sweep's own thread (a backend).
    type Trainer;

    /// Every run of the sweep, in a fixed order (the order of the report and of `--shard`).
    fn runs(&self) -> Vec<Self::Key>;
    /// A file-name-safe id of a run, unique within the sweep.
    fn id(&self, key: &Self::Key) -> String;
    /// The key a finished run was trained under.
    fn key_of<'a>(&self, run: &'a Self::Run) -> &'a Self::Key;
    /// The settings a run's result depends on besides its key: a stored run with another
    /// fingerprint is trained again.
    fn fingerprint(&self) -> serde_json::Value;
    /// The sweep's trainer (made once, where the sweep trains).
    fn trainer(&self) -> Result<Self::Trainer, String>;
    /// What the trainer is, for the report (the backend's name).
    fn trainer_name(&self, trainer: &Self::Trainer) -> String;
    /// Work before the first run over the runs of this sweep (of its slice): data, reference
    /// lines.
    fn prepare(&mut self, _keys: &[Self::Key]) -> Result<(), String> {
        Ok(())
    }
    /// Whether run `b` may train side by side in the group that run `a` starts.
    fn together(&self, _a: &Self::Key, _b: &Self::Key) -> bool {
        true
    }
    /// Train a group of runs side by side: one result per key, in order; an error of the
    /// whole group loses none of the runs stored before.
    fn train_group(
        &self,
        trainer: &mut Self::Trainer,
        keys: &[Self::Key],
    ) -> Result<Vec<Result<Self::Run, String>>, String>;
    /// Whether runs may train on worker threads of their own (`SweepOptions::workers`).
    fn workers_allowed(&self) -> bool {
        false
    }
    /// One worker thread: make its trainer and call `work` with the training of one run on
    /// it (an error making the trainer is returned).
    fn worker(&self, work: &mut WorkerLoop<Self::Key, Self::Run>) -> Result<(), String> {
        let _ = work;
        Err("this experiment trains no runs on worker threads".into())
    }
}

/// The finished runs of a sweep (of its slice), in the order of `Experiment::runs`.
pub struct Swept<R> {
    pub runs: Vec<R>,
    /// Runs of the sweep (of the slice).
    pub total: usize,
    /// Runs not finished (a report over a folder with runs missing).
    pub missing: usize,
    /// Runs found finished in the store.
    pub reused: usize,
    /// What trained the runs, for the report: the trainer's name (`Experiment::trainer_name`),
    /// or "none (report only)".
    pub backend: String,
}

/// Run (or resume) the sweep of `exp` in `out`: each finished run is stored at once, so a
/// rerun trains only the runs still missing; a shard trains its slice of the runs into
/// `out`'s layout; `report_only` trains nothing and returns the finished runs present, so
/// shards run anywhere merge into one report.
pub fn run<E: Experiment>(
    exp: &mut E,
    out: &Path,
    opts: SweepOptions,
    progress: &mut Progress<E::Run>,
) -> Result<Swept<E::Run>, String> {
    let batch_runs = opts.batch_runs;
    if batch_runs == 0 {
        return Err("--batch-runs must be at least 1, got 0".into());
    }
    if opts.report_only && !out.join("runs").is_dir() {
        return Err(format!(
            "--report-only: {} holds no runs/ folder (nothing to report)",
            out.display()
        ));
    }
    let store = RunStore::new(out, exp.fingerprint())?;
    let keys = Shard::select(opts.shard, exp.runs());
    let total = keys.len();
    let mut trainer = if opts.report_only {
        None
    } else {
        Some(exp.trainer()?)
    };
    let trainer_name = trainer.as_ref().map(|t| exp.trainer_name(t));
    exp.prepare(&keys)?;
    let exp = &*exp;
    let mut results: Vec<Option<E::Run>> = (0..total).map(|_| None).collect();
    let mut done = 0;
    let mut pending: Vec<usize> = Vec::new();
    for (i, key) in keys.iter().enumerate() {
        let id = exp.id(key);
        if let Some(r) = store.load::<E::Run>(&id).filter(|r| exp.key_of(r) == key) {
            done += 1;
            progress(done, total, &r, true);
            results[i] = Some(r);
        } else if !opts.report_only {
            pending.push(i);
        }
    }
    let reused = done;
    if opts.report_only && done == 0 {
        return Err(format!(
            "--report-only: none of the sweep's {total} runs is finished in {} (same flags as \
             the sweep that wrote them?)",
            out.display()
        ));
    }
    // saved before any error is reported, so a rerun resumes after it
    let mut keep = |i: usize, r: E::Run, results: &mut Vec<Option<E::Run>>| {
        store.save(&exp.id(&keys[i]), &r)?;
        done += 1;
        progress(done, total, &r, false);
        results[i] = Some(r);
        Ok::<(), String>(())
    };
    if opts.workers > 1 && batch_runs == 1 && pending.len() > 1 && exp.workers_allowed() {
        let next = AtomicUsize::new(0);
        let stop = AtomicBool::new(false);
        let (tx, rx) = std::sync::mpsc::channel::<(usize, Result<E::Run, String>)>();
        let mut first_err: Option<String> = None;
        std::thread::scope(|sc| {
            for _ in 0..opts.workers.min(pending.len()) {
                let tx = tx.clone();
                let (next, stop, pending, keys) = (&next, &stop, &pending, &keys);
                sc.spawn(move || {
                    let made = exp.worker(&mut |train_alone| {
                        while !stop.load(Ordering::Relaxed) {
                            let j = next.fetch_add(1, Ordering::Relaxed);
                            let Some(&i) = pending.get(j) else { break };
                            if tx.send((i, train_alone(&keys[i]))).is_err() {
                                break;
                            }
                        }
                    });
                    if let Err(e) = made {
                        let _ = tx.send((usize::MAX, Err(e)));
                    }
                });
            }
            drop(tx);
            for (i, r) in rx {
                match r.and_then(|r| keep(i, r, &mut results)) {
                    Ok(()) => {}
                    Err(e) => {
                        stop.store(true, Ordering::Relaxed);
                        first_err.get_or_insert(e);
                    }
                }
            }
        });
        if let Some(e) = first_err {
            return Err(e);
        }
        pending = vec![];
    }
    // consecutive unfinished runs that may train together, up to batch_runs at a time
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for i in pending {
        match groups.last_mut() {
            Some(g) if g.len() < batch_runs && exp.together(&keys[g[0]], &keys[i]) => g.push(i),
            _ => groups.push(vec![i]),
        }
    }
    for group in groups {
        let gkeys: Vec<E::Key> = group.iter().map(|&i| keys[i].clone()).collect();
        let trainer = trainer
            .as_mut()
            .expect("a trainer whenever runs are pending");
        let mut first_err = None;
        for (&i, r) in group.iter().zip(exp.train_group(trainer, &gkeys)?) {
            match r {
                Ok(r) => keep(i, r, &mut results)?,
                Err(e) => {
                    first_err.get_or_insert(e);
                }
            }
        }
        if let Some(e) = first_err {
            return Err(e);
        }
    }
    let missing = results.iter().filter(|r| r.is_none()).count();
    Ok(Swept {
        runs: results.into_iter().flatten().collect(),
        total,
        missing,
        reused,
        backend: trainer_name.unwrap_or_else(|| "none (report only)".to_string()),
    })
}

/// An experiment's report and how many of its runs it covers (fewer than all for a shard or
/// a report over a folder with runs missing).
pub struct SweepOutcome<R> {
    pub report: R,
    pub total: usize,
    pub missing: usize,
}

/// The lambda chosen for one group of runs (a method and ratio, and the like) and the runs
/// at it.
pub struct Choice<'a, G, R> {
    pub group: G,
    pub lambda: f64,
    /// The mean validation score over seeds, per lambda tried: (lambda, mean).
    pub val_by_lambda: Vec<(f64, f64)>,
    /// The runs at the chosen lambda, by seed.
    pub chosen: Vec<&'a R>,
}

/// Choose lambda per group of runs (`group`, in the order groups first appear) by the
/// smallest `mean` of the validation `score` over its runs; `lambda` and `seed` read a run's
/// key. Where no lambda has a mean, lambda 0 with no runs.
pub fn select_lambda<'a, R, G: PartialEq + Clone>(
    runs: &'a [R],
    group: impl Fn(&R) -> G,
    lambda: impl Fn(&R) -> f64,
    seed: impl Fn(&R) -> u64,
    score: impl Fn(&R) -> f64,
    mean: impl Fn(&[f64]) -> f64,
) -> Vec<Choice<'a, G, R>> {
    let mut groups: Vec<G> = Vec::new();
    for r in runs {
        let g = group(r);
        if !groups.contains(&g) {
            groups.push(g);
        }
    }
    groups
        .into_iter()
        .map(|g| {
            let in_group: Vec<&R> = runs.iter().filter(|r| group(r) == g).collect();
            let mut lambdas: Vec<f64> = Vec::new();
            for r in &in_group {
                if !lambdas.contains(&lambda(r)) {
                    lambdas.push(lambda(r));
                }
            }
            let val_by_lambda: Vec<(f64, f64)> = lambdas
                .iter()
                .map(|&l| {
                    let v: Vec<f64> = in_group
                        .iter()
                        .filter(|r| lambda(r) == l)
                        .map(|r| score(r))
                        .collect();
                    (l, mean(&v))
                })
                .collect();
            let chosen_lambda = val_by_lambda
                .iter()
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .map_or(0.0, |x| x.0);
            let mut chosen: Vec<&R> = in_group
                .into_iter()
                .filter(|r| lambda(r) == chosen_lambda)
                .collect();
            chosen.sort_by_key(|r| seed(r));
            Choice {
                group: g,
                lambda: chosen_lambda,
                val_by_lambda,
                chosen,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_split_the_runs_into_disjoint_slices() {
        let all: Vec<usize> = (0..7).collect();
        let parts: Vec<Vec<usize>> = (1..=3)
            .map(|k| Shard::select(Some(Shard { k, n: 3 }), all.clone()))
            .collect();
        assert_eq!(parts, vec![vec![0, 3, 6], vec![1, 4], vec![2, 5]]);
        assert_eq!(Shard::select(None, all.clone()), all);
        assert_eq!(Shard::parse("2/5"), Ok(Shard { k: 2, n: 5 }));
        for bad in ["0/3", "4/3", "3", "a/b"] {
            assert!(Shard::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn lambda_by_the_smallest_mean_validation_score_per_group() {
        // (group, lambda, seed, validation score)
        let runs = [
            (0, 1.0, 1, 3.0),
            (0, 1.0, 0, 1.0),
            (0, 0.1, 0, 1.0),
            (0, 0.1, 1, 2.0),
            (1, 0.0, 0, 5.0),
        ];
        let c = select_lambda(
            &runs,
            |r| r.0,
            |r| r.1,
            |r| r.2,
            |r| r.3,
            |v| v.iter().sum::<f64>() / v.len() as f64,
        );
        assert_eq!(c.len(), 2);
        assert_eq!((c[0].group, c[0].lambda), (0, 0.1));
        assert_eq!(c[0].val_by_lambda, vec![(1.0, 2.0), (0.1, 1.5)]);
        let seeds: Vec<u64> = c[0].chosen.iter().map(|r| r.2).collect();
        assert_eq!(seeds, vec![0, 1]);
        assert_eq!((c[1].group, c[1].lambda, c[1].chosen.len()), (1, 0.0, 1));
    }
}
