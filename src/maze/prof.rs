//! Where a maze training epoch spends its time: thread-seconds and floating-point operations per
//! layer and stage, summed over the worker threads, for `sdpf bench --models maze`.
//!
//! Off unless a bench turns it on; when off, a timed section costs one relaxed atomic load.
//! Each section is a whole layer over a whole block (thousands of rows), so the clock reads
//! are negligible beside the work they time.
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::Relaxed};
use std::time::Instant;

/// The timed sections.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// Observation encoder convolution k (0..3), forward / backward.
    Conv(usize, Dir),
    /// The observation encoder's dense layer 576 -> 128.
    EncFc(Dir),
    /// State encoder layer k (0..4).
    Se(usize, Dir),
    /// The state encoder's last layer fused with the cosine likelihood (`model::CosHead`).
    Head(Dir),
    /// The decoder's dense layer 128 -> 576.
    DecFc(Dir),
    /// Decoder transposed convolution k (0..3).
    Deconv(usize, Dir),
    /// Motion, state features, normalise, resampling and the losses over the weights; their
    /// backward through time.
    Filter(Dir),
    /// The Adam update.
    Adam,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dir {
    Fwd,
    Bwd,
}

const N: usize = 29;

impl Part {
    fn index(self) -> usize {
        let d = |d: Dir| (d == Dir::Bwd) as usize;
        match self {
            Part::Conv(k, x) => 2 * k + d(x),
            Part::EncFc(x) => 6 + d(x),
            Part::Se(k, x) => 8 + 2 * k + d(x),
            Part::Head(x) => 16 + d(x),
            Part::DecFc(x) => 18 + d(x),
            Part::Deconv(k, x) => 20 + 2 * k + d(x),
            Part::Filter(x) => 26 + d(x),
            Part::Adam => 28,
        }
    }

    fn all() -> Vec<Part> {
        let mut v = vec![];
        for x in [Dir::Fwd, Dir::Bwd] {
            v.extend((0..3).map(|k| Part::Conv(k, x)));
            v.push(Part::EncFc(x));
            v.extend((0..4).map(|k| Part::Se(k, x)));
            v.push(Part::Head(x));
            v.push(Part::DecFc(x));
            v.extend((0..3).map(|k| Part::Deconv(k, x)));
            v.push(Part::Filter(x));
        }
        v.push(Part::Adam);
        v
    }

    fn name(self) -> String {
        let d = |x: Dir| if x == Dir::Fwd { "fwd" } else { "bwd" };
        match self {
            Part::Conv(k, x) => format!("enc.conv{k} {}", d(x)),
            Part::EncFc(x) => format!("enc.fc {}", d(x)),
            Part::Se(k, x) => format!("se.fc{k} {}", d(x)),
            Part::DecFc(x) => format!("dec.fc {}", d(x)),
            Part::Deconv(k, x) => format!("dec.deconv{k} {}", d(x)),
            Part::Filter(x) => format!("filter {}", d(x)),
            Part::Adam => "adam".into(),
            Part::Head(x) => format!("se.fc3 + cosine, fused {}", d(x)),
        }
    }
}

static ON: AtomicBool = AtomicBool::new(false);
static NS: [AtomicU64; N] = [const { AtomicU64::new(0) }; N];
static FLOP: [AtomicU64; N] = [const { AtomicU64::new(0) }; N];

/// Zero the counters and start (`true`) or stop counting.
pub fn set(on: bool) {
    for (a, b) in NS.iter().zip(&FLOP) {
        a.store(0, Relaxed);
        b.store(0, Relaxed);
    }
    ON.store(on, Relaxed);
}

/// The start of a timed section (`None` when counting is off).
#[inline]
pub fn start() -> Option<Instant> {
    ON.load(Relaxed).then(Instant::now)
}

/// Count the time since `t0` and `flop` operations against `part`.
#[inline]
pub fn stop(part: Part, flop: u64, t0: Option<Instant>) {
    if let Some(t0) = t0 {
        let i = part.index();
        NS[i].fetch_add(t0.elapsed().as_nanos() as u64, Relaxed);
        FLOP[i].fetch_add(flop, Relaxed);
    }
}

/// Run `f` as a timed section.
#[inline]
pub fn timed<R>(part: Part, flop: u64, f: impl FnOnce() -> R) -> R {
    let t0 = start();
    let r = f();
    stop(part, flop, t0);
    r
}

/// One section's totals.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PartRow {
    pub part: String,
    /// Thread-seconds (summed over the threads that ran it).
    pub seconds: f64,
    /// Floating-point operations (a multiply-add counts 2; the products only, where named).
    pub gflop: f64,
    /// gflop / seconds: the rate of one thread.
    pub gflop_per_s: f64,
}

/// The sections counted since `set(true)`, in a fixed order, those that ran.
pub fn rows() -> Vec<PartRow> {
    Part::all()
        .into_iter()
        .filter_map(|p| {
            let i = p.index();
            let s = NS[i].load(Relaxed) as f64 * 1e-9;
            let g = FLOP[i].load(Relaxed) as f64 * 1e-9;
            (s > 0.0).then(|| PartRow {
                part: p.name(),
                seconds: s,
                gflop: g,
                gflop_per_s: if g > 0.0 { g / s } else { 0.0 },
            })
        })
        .collect()
}

/// Multiply-adds of a dense product rows x n_in x n_out, as operations.
pub fn mm(rows: usize, n_in: usize, n_out: usize) -> u64 {
    2 * (rows * n_in * n_out) as u64
}
