//! The CPU backend: the CPU twins of the stages, multithreaded with rayon, generic over the
//! scalar (f32 for runs, f64 for gradient checks).
pub mod init_particles;
pub mod loss_pl;
pub mod normalise;
pub mod propose_weigh;
pub mod resample;

use crate::filter::{Backend, FilterConfig, FilterError, ForwardOut, Prior, Problem, Result, Runs};
use crate::model::{CustomRef, CustomStage, Model};
use crate::real::Real;
use crate::rng::Rng;
use propose_weigh::Dims;

/// One step of the tape: particles [B][N][d], log W [B][N], and for t >= 1 ancestors [B][N].
/// log W~ is not kept: the backward recomputes it from log W_{t-1}, the flags and the ancestors.
#[derive(Default)]
struct Slot<F> {
    x: Vec<F>,
    lw: Vec<F>,
    anc: Vec<u32>,
}

impl<F> Slot<F> {
    fn bytes(&self) -> usize {
        (self.x.len() + self.lw.len()) * std::mem::size_of::<F>() + self.anc.len() * 4
    }
}

/// Peak number of tape slots the checkpointing scheme (outer interval `k`, inner `k2`; 1: none)
/// holds over one forward pass, the backward pass and (`pl_block` set) the PL pass over T steps,
/// by replaying the backend's keep/drop rules.
pub fn peak_slots(t_len: usize, k: usize, k2: usize, pl_block: Option<usize>) -> usize {
    struct Sim {
        present: Vec<bool>,
        now: usize,
        peak: usize,
    }
    impl Sim {
        fn add(&mut self, u: usize) {
            if !self.present[u] {
                self.present[u] = true;
                self.now += 1;
                self.peak = self.peak.max(self.now);
            }
        }
        fn drop(&mut self, u: usize) {
            if self.present[u] {
                self.present[u] = false;
                self.now -= 1;
            }
        }
        fn materialise(&mut self, target: usize, k2: usize) {
            if self.present[target] {
                return;
            }
            let s = (0..target).rev().find(|&s| self.present[s]).unwrap();
            let keep_every = segment_keep_every(target - s, k2);
            for u in s + 1..=target {
                self.add(u);
                if u - 1 > s && !(u - 1).is_multiple_of(keep_every) {
                    self.drop(u - 1);
                }
            }
        }
    }
    let outer = |u: usize| u.is_multiple_of(k.max(1)) || u == t_len;
    let mut sim = Sim {
        present: vec![false; t_len + 1],
        now: 0,
        peak: 0,
    };
    sim.add(0);
    for u in 1..=t_len {
        sim.add(u);
        if u > 1 && !outer(u - 1) {
            sim.drop(u - 1);
        }
    }
    for t in (1..=t_len).rev() {
        sim.materialise(t - 1, k2);
        sim.materialise(t, k2);
        if !outer(t) {
            sim.drop(t);
        }
    }
    if let Some(block) = pl_block {
        let block = block.max(1);
        for k0 in 0..t_len.div_ceil(block) {
            let (lo, hi) = (k0 * block, ((k0 + 1) * block).min(t_len));
            for u in lo..=hi {
                sim.materialise(u, k2);
            }
            for u in 0..=hi {
                if !outer(u) {
                    sim.drop(u);
                }
            }
        }
    }
    sim.peak
}

/// While recomputing a gap of `gap` steps below a needed step: keep every `k2`-th step when the
/// gap is longer than k2 (second level), else keep them all.
fn segment_keep_every(gap: usize, k2: usize) -> usize {
    if k2 > 1 && gap > k2 {
        k2
    } else {
        1
    }
}

pub struct CpuBackend<F: Real> {
    model: Option<Model>,
    p: Vec<F>,
    obs: Vec<F>,
    b: usize,
    t_len: usize,
    n: usize,
    d: usize,
    m: usize,
    /// Width of the estimate (`Model::est_dim`).
    fd: usize,
    /// A custom model's stage for the current pass (`model::custom`), its features scratch
    /// [B][N][fd] and its RNG step offset.
    custom: Option<Box<dyn CustomStage<F>>>,
    feat: Vec<F>,
    dfeat: Vec<F>,
    step_off: usize,
    /// Whether the custom stage's deferred backward has run for this pass.
    finished: bool,
    cfg: FilterConfig,
    prior: Option<Prior>,
    rng: Rng,
    /// Runs side by side (`setup_runs`; 1 after `setup`), B = runs x B_r, and each run's RNG.
    runs: usize,
    rngs: Vec<Rng>,
    /// Whether `setup_runs` is offered (`with_run_axis`).
    run_axis: bool,
    /// Keep every k-th step in the forward (0: every step); the backward recomputes the others
    /// from the kept step and the RNG.
    checkpoint_every: usize,
    /// Choose the checkpoint intervals so the tape and the backward buffers stay within this
    /// many bytes when set.
    memory_budget: Option<usize>,
    /// Index of this pass's first trajectory in the whole problem (RNG addresses).
    traj0: usize,
    /// Added to every pass's trajectory offset (`set_traj_base`).
    traj_base: usize,
    /// At most this many trajectories per pass (the driver groups the rest).
    max_traj: usize,
    /// Whether the next setups keep the tape for a backward pass (`Backend::set_keep_tape`),
    /// and whether the current run does: without it each step's slot is dropped (to the
    /// spares) once the next step is computed, so a forward holds two slots.
    keep_tape: bool,
    /// `Backend::set_grad_window` (0: the whole chain).
    grad_window: usize,
    /// Run the stages on the calling thread, in whatever rayon pool it is in, rather than
    /// handing each stage to the shared pool (`inline_stages`).
    inline: bool,
    taped: bool,
    /// The outer and inner checkpoint intervals in force for the current run (1: none).
    k: usize,
    k2: usize,
    /// log W~ of the step being computed (scratch, [B][N]).
    lwt: Vec<F>,
    /// Tape, one slot per step 0..=T; `None` where dropped by checkpointing.
    slots: Vec<Option<Slot<F>>>,
    /// Dropped slots of the current shape, reused by the next allocations: fresh memory costs
    /// a page fault per 4 KB at first write (about 750k faults in a N = 1e4, B = 32 bench run
    /// before this), and a slot's every element is written before it is read.
    spare: Vec<Slot<F>>,
    /// Resampling flags [T][B], log Zhat [T][B] and estimates [T][B][d] are always kept.
    flag: Vec<u32>,
    logr: Vec<F>,
    logz: Vec<F>,
    xhat: Vec<F>,
    tape_now: usize,
    tape_peak: usize,
    /// Another run's resampling flags [T][B] and ancestors (per step [B][N]) to follow, and how
    /// many of this backend's own choices differed from them (ancestors, flags).
    replay: Option<(Vec<u32>, Vec<Vec<u32>>)>,
    replay_diff: (usize, usize),
    // backward state
    dxhat: Vec<F>,
    dlogz: Vec<F>,
    dx: Vec<F>,
    dx_prev: Vec<F>,
    dlw: Vec<F>,
    dlw_prev: Vec<F>,
    du: Vec<F>,
    gpar: Vec<F>,
    grad: Vec<F>,
}

impl<F: Real> Default for CpuBackend<F> {
    fn default() -> Self {
        Self::new()
    }
}

/// The first non-finite entry of a [B][N][w] buffer as a numerical-failure error.
fn check_finite<F: Real>(buf: &[F], n: usize, w: usize, step: usize, what: &str) -> Result<()> {
    match buf.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(FilterError::Numerical {
            step,
            traj: i / (n * w),
            what: format!(
                "{what} of particle {} is {:?} in the backward pass",
                (i / w) % n,
                buf[i]
            ),
        }),
    }
}

/// `len` copies of `val` in memory written now (`vec!` of zeros maps untouched pages, which
/// fault at first write).
fn touched<T: Copy>(len: usize, val: T) -> Vec<T> {
    let mut v = Vec::new();
    refill(&mut v, len, val);
    v
}

/// `v` as `len` copies of `val`, in its own memory where it has the capacity.
fn refill<T: Copy>(v: &mut Vec<T>, len: usize, val: T) {
    v.clear();
    v.resize(len, val);
}

impl<F: Real> CpuBackend<F> {
    pub fn new() -> Self {
        CpuBackend {
            model: None,
            p: vec![],
            obs: vec![],
            b: 0,
            t_len: 0,
            n: 0,
            d: 0,
            m: 0,
            fd: 0,
            custom: None,
            runs: 1,
            rngs: vec![],
            run_axis: false,
            feat: vec![],
            dfeat: vec![],
            step_off: 0,
            finished: false,
            cfg: FilterConfig::default(),
            prior: None,
            rng: Rng::new(0),
            checkpoint_every: 0,
            memory_budget: None,
            traj0: 0,
            traj_base: 0,
            max_traj: usize::MAX,
            keep_tape: true,
            grad_window: 0,
            inline: false,
            taped: true,
            k: 1,
            k2: 1,
            lwt: vec![],
            slots: vec![],
            spare: vec![],
            flag: vec![],
            logr: vec![],
            logz: vec![],
            xhat: vec![],
            tape_now: 0,
            tape_peak: 0,
            replay: None,
            replay_diff: (0, 0),
            dxhat: vec![],
            dlogz: vec![],
            dx: vec![],
            dx_prev: vec![],
            dlw: vec![],
            dlw_prev: vec![],
            du: vec![],
            gpar: vec![],
            grad: vec![],
        }
    }

    /// Run every stage on the calling thread and the rayon pool it is in, not on the shared
    /// flush-to-zero pool. For a caller that runs one small problem per thread inside its own
    /// flush-to-zero pool (the sweep's workers, `fpmode::worker_pool`): at N = 32 x 8
    /// trajectories the per-stage hand-off to the shared pool and back, some 600 per training
    /// iteration, cost more than the stages' own parallelism gained. The arithmetic and its
    /// order are the same (the stages split work into fixed chunks, whatever the thread count).
    pub fn inline_stages(mut self) -> Self {
        self.inline = true;
        self
    }

    /// The stage `f` on the calling thread (`inline_stages`) or on the shared pool.
    fn on_pool<R: Send>(&mut self, f: impl FnOnce(&mut Self) -> R + Send) -> R {
        if self.inline {
            f(self)
        } else {
            fp_pool().install(|| f(self))
        }
    }

    /// Offer a run axis (`Backend::setup_runs`) for custom models: R runs' trajectories in one
    /// pass, each run drawing its own filter seed's noise as alone, and one custom stage for
    /// all of them (`maze::dpf::run_blocks` on the CPU path). Runs of
    /// a built-in model are then an error: the batched drivers ask `has_run_axis` first.
    pub fn with_run_axis(mut self) -> Self {
        self.run_axis = true;
        self
    }

    /// Gradient checkpointing: keep every k-th step (0 or 1: keep all).
    pub fn with_checkpoint_every(mut self, k: usize) -> Self {
        self.checkpoint_every = k;
        self
    }

    /// Run at most `b` trajectories per pass: the driver runs larger problems in groups, with
    /// the same noise and results.
    pub fn with_max_trajectories(mut self, b: usize) -> Self {
        self.max_traj = b.max(1);
        self
    }

    /// Choose the checkpoint intervals so the tape plus the backward buffers stay within `bytes`
    /// where they can (see `plan_memory`).
    pub fn with_memory_budget(mut self, bytes: usize) -> Self {
        self.memory_budget = Some(bytes);
        self
    }

    /// Follow another run's lineage: its resampling flags [T][B] and ancestors (`anc[t - 1]` is
    /// step t's [B][N]). Comparing two backends on the same lineage separates arithmetic
    /// differences from the divergence a single floating-point tie in resampling causes.
    pub fn with_replayed_resampling(mut self, flags: Vec<u32>, anc: Vec<Vec<u32>>) -> Self {
        self.replay = Some((flags, anc));
        self
    }

    /// Under replay: how many ancestors and flags this backend would have chosen differently.
    pub fn replay_differences(&self) -> (usize, usize) {
        self.replay_diff
    }

    /// The checkpoint interval of the last run (1: every step kept).
    pub fn checkpoint_interval(&self) -> usize {
        self.k
    }

    /// The inner (second-level) checkpoint interval of the last run (1: single level).
    pub fn inner_checkpoint_interval(&self) -> usize {
        self.k2
    }

    fn model(&self) -> &Model {
        self.model.as_ref().expect("setup() first")
    }
    fn bn(&self) -> usize {
        self.b * self.n
    }
    fn dims(&self) -> Dims {
        Dims {
            n: self.n,
            d: self.d,
            m: self.m,
            t_len: self.t_len,
        }
    }
    /// Bytes the tape holds now, and the most it held since setup.
    pub fn tape_bytes(&self) -> usize {
        self.tape_now
    }
    pub fn peak_tape_bytes(&self) -> usize {
        self.tape_peak
    }
    fn slot(&self, t: usize) -> &Slot<F> {
        self.slots[t]
            .as_ref()
            .unwrap_or_else(|| panic!("step {t} of the tape is not materialised"))
    }
    /// Particles of step t ([B][N][d]).
    pub fn particles(&self, t: usize) -> &[F] {
        &self.slot(t).x
    }
    /// Ancestors of step t >= 1 ([B][N]).
    pub fn ancestors(&self, t: usize) -> &[u32] {
        &self.slot(t).anc
    }
    /// Normalised log-weights of step t ([B][N]).
    pub fn log_weights(&self, t: usize) -> &[F] {
        &self.slot(t).lw
    }
    /// Replace the parameters while keeping the tape (the PL check holds particles fixed).
    pub fn set_params(&mut self, p: &[f64]) {
        self.p = p.iter().map(|&v| F::c(v)).collect();
    }

    fn is_checkpoint(&self, t: usize) -> bool {
        t.is_multiple_of(self.k) || t == self.t_len
    }

    fn alloc_slot(&mut self, t: usize) {
        if self.slots[t].is_none() {
            let (bn, d) = (self.bn(), self.d);
            let z = F::zero();
            let slot = match self.spare.pop() {
                Some(mut s) => {
                    // step 0 keeps no ancestors
                    if t == 0 {
                        s.anc = vec![];
                    } else if s.anc.is_empty() {
                        s.anc = vec![0; bn];
                    }
                    s
                }
                None => Slot {
                    x: vec![z; bn * d],
                    lw: vec![z; bn],
                    anc: if t > 0 { vec![0; bn] } else { vec![] },
                },
            };
            self.tape_now += slot.bytes();
            self.tape_peak = self.tape_peak.max(self.tape_now);
            self.slots[t] = Some(slot);
        }
    }

    fn drop_slot(&mut self, t: usize) {
        if let Some(s) = self.slots[t].take() {
            self.tape_now -= s.bytes();
            self.spare.push(s);
        }
    }

    fn stage_resample(&mut self, t: usize) {
        self.alloc_slot(t);
        let (prev, cur) = self.slots.split_at_mut(t);
        let prev = prev[t - 1].as_ref().expect("previous step present");
        let cur = cur[0].as_mut().unwrap();
        // a model that weighs its first observation at the start particles resamples only
        // after it (`CustomModel::step_offset`)
        let kappa = if t <= self.step_off {
            0.0
        } else {
            self.cfg.kappa
        };
        // each run with its own key, its trajectories numbered as alone
        let (br, n) = (self.b / self.runs, self.n);
        for (r, rng) in self.rngs.iter().enumerate() {
            let (lo, hi) = (r * br * n, (r + 1) * br * n);
            let f0 = (t - 1) * self.b + r * br;
            resample::run(
                rng,
                t - self.step_off,
                n,
                kappa,
                self.cfg.alpha,
                &prev.lw[lo..hi],
                &mut cur.anc[lo..hi],
                &mut self.lwt[lo..hi],
                &mut self.flag[f0..f0 + br],
            );
        }
        if let Some((rf, ra)) = &self.replay {
            let flags = &mut self.flag[(t - 1) * self.b..t * self.b];
            let (rf, ra) = (&rf[(t - 1) * self.b..t * self.b], &ra[t - 1]);
            self.replay_diff.0 += cur.anc.iter().zip(ra).filter(|(a, b)| a != b).count();
            self.replay_diff.1 += flags.iter().zip(rf).filter(|(a, b)| a != b).count();
            flags.copy_from_slice(rf);
            cur.anc.copy_from_slice(ra);
            resample::apply(
                self.n,
                self.cfg.alpha,
                &prev.lw,
                flags,
                &cur.anc,
                &mut self.lwt,
            );
        }
    }

    fn stage_propose(&mut self, t: usize) -> Result<()> {
        let dims = self.dims();
        let (prev, cur) = self.slots.split_at_mut(t);
        let prev = prev[t - 1].as_ref().expect("previous step present");
        let cur = cur[0].as_mut().expect("resample(t) first");
        if let Some(st) = self.custom.as_mut() {
            return st
                .propose_weigh(&self.rngs, t, &prev.x, &cur.anc, &mut cur.x, &mut self.logr)
                .map_err(|e| FilterError::Backend(format!("step {t}: {e}")));
        }
        propose_weigh::run(
            self.model.as_ref().unwrap(),
            &self.p,
            &self.rng,
            t,
            dims,
            &self.obs,
            &prev.x,
            &cur.anc,
            &mut cur.x,
            &mut self.logr,
        );
        Ok(())
    }

    fn stage_normalise(&mut self, t: usize) {
        let (b, fd) = (self.b, self.fd);
        let cur = self.slots[t].as_mut().expect("resample(t) first");
        // the estimate is the weighted mean of the particles, or of a custom model's features
        let f = match self.custom.as_ref() {
            Some(st) => {
                st.features(t, &cur.x, &mut self.feat);
                &self.feat[..]
            }
            None => &cur.x[..],
        };
        normalise::run(
            self.n,
            fd,
            &self.lwt,
            &self.logr,
            f,
            &mut cur.lw,
            &mut self.logz[(t - 1) * b..t * b],
            &mut self.xhat[(t - 1) * b * fd..t * b * fd],
        );
    }

    /// A recomputed step: a custom model's proposal may still fail there (a device error).
    fn step_forward(&mut self, t: usize) -> Result<()> {
        self.stage_resample(t);
        self.stage_propose(t)?;
        self.stage_normalise(t);
        Ok(())
    }

    /// Make step t present, recomputing from the nearest kept step below it (the same stages
    /// and RNG addresses give the same numbers). Short gaps keep every recomputed step; gaps
    /// longer than the inner interval keep only its multiples (second-level checkpoints), which
    /// later calls refine.
    fn materialise(&mut self, t: usize) -> Result<()> {
        if self.slots[t].is_some() {
            return Ok(());
        }
        let mut s = t;
        while self.slots[s].is_none() {
            s -= 1;
        }
        let keep_every = segment_keep_every(t - s, self.k2);
        for u in s + 1..=t {
            self.step_forward(u)?;
            if u - 1 > s && !(u - 1).is_multiple_of(keep_every) {
                self.drop_slot(u - 1);
            }
        }
        Ok(())
    }
}

/// Per step of the tape: particles, log W and ancestors (empty where checkpointing dropped
/// the step).
type TapeViews<'a, F> = (Vec<&'a [F]>, Vec<&'a [F]>, Vec<&'a [u32]>);

fn tape_views<F>(slots: &[Option<Slot<F>>]) -> TapeViews<'_, F> {
    let x = slots
        .iter()
        .map(|s| s.as_ref().map_or(&[][..], |s| &s.x[..]));
    let lw = slots
        .iter()
        .map(|s| s.as_ref().map_or(&[][..], |s| &s.lw[..]));
    let anc = slots
        .iter()
        .map(|s| s.as_ref().map_or(&[][..], |s| &s.anc[..]));
    (x.collect(), lw.collect(), anc.collect())
}

/// The CPU path's thread pool: rayon's default size, threads flushing denormals (crate::fpmode).
/// The stages run inside it, so the caller's own floating-point mode is left alone.
fn fp_pool() -> &'static rayon::ThreadPool {
    static POOL: std::sync::OnceLock<rayon::ThreadPool> = std::sync::OnceLock::new();
    POOL.get_or_init(|| crate::fpmode::flushing_pool(0, "sdpf-cpu"))
}

impl<F: Real> CpuBackend<F> {
    // The Backend stages, run on the flush-to-zero pool (fp_pool).
    fn init_particles_impl(&mut self) -> Result<()> {
        self.alloc_slot(0);
        let (n, d) = (self.n, self.d);
        let slot = self.slots[0].as_mut().unwrap();
        if let Some(st) = self.custom.as_ref() {
            for (k, x) in slot.x.chunks_mut(d).enumerate() {
                st.init(&self.rngs, k / n, k % n, x);
            }
            let v = -F::c(n as f64).ln();
            slot.lw.iter_mut().for_each(|w| *w = v);
            return Ok(());
        }
        init_particles::run(
            self.prior.as_ref().unwrap(),
            &self.rng,
            n,
            d,
            &mut slot.x,
            &mut slot.lw,
        );
        Ok(())
    }

    fn resample_impl(&mut self, t: usize) -> Result<()> {
        self.stage_resample(t);
        Ok(())
    }

    fn propose_weigh_impl(&mut self, t: usize) -> Result<()> {
        self.stage_propose(t)
    }

    fn normalise_impl(&mut self, t: usize) -> Result<()> {
        self.stage_normalise(t);
        if !self.taped || (t > 1 && !self.is_checkpoint(t - 1)) {
            self.drop_slot(t - 1);
        }
        Ok(())
    }

    fn normalise_bwd_impl(&mut self, t: usize) -> Result<()> {
        self.materialise(t - 1)?;
        self.materialise(t)?;
        // a custom model's estimate is over its features, and its particles carry no gradient
        // (bootstrap): dL/dfeatures goes to scratch
        let (b, fd, custom) = (self.b, self.fd, self.custom.is_some());
        let slot = self.slots[t].as_ref().unwrap();
        if let Some(st) = self.custom.as_ref() {
            st.features(t, &slot.x, &mut self.feat);
        }
        let (f, df) = if custom {
            (&self.feat[..], &mut self.dfeat)
        } else {
            (&slot.x[..], &mut self.dx)
        };
        normalise::bwd(
            self.n,
            fd,
            &slot.lw,
            f,
            &self.dxhat[(t - 1) * b * fd..t * b * fd],
            &self.dlogz[(t - 1) * b..t * b],
            df,
            &self.dlw,
            &mut self.du,
        );
        check_finite(&self.du, self.n, 1, t, "dL/dlog-weight")?;
        check_finite(&self.dx, self.n, self.d, t, "dL/dx")
    }

    fn propose_weigh_bwd_impl(&mut self, t: usize) -> Result<()> {
        self.materialise(t)?;
        if let Some(st) = self.custom.as_mut() {
            let cur = self.slots[t].as_ref().unwrap();
            return st
                .propose_weigh_bwd(t, &cur.x, &cur.lw, &mut self.du)
                .map_err(|e| FilterError::Backend(format!("step {t}: {e}")));
        }
        let dims = self.dims();
        let prev = self.slots[t - 1].as_ref().unwrap();
        let cur = self.slots[t].as_ref().unwrap();
        let model = self.model.as_ref().unwrap();
        let g = propose_weigh::bwd(
            model,
            &self.p,
            &self.rng,
            t,
            dims,
            &self.obs,
            &prev.x,
            &cur.anc,
            &cur.x,
            &cur.lw,
            &self.dx,
            &self.du,
            &mut self.gpar,
        );
        check_finite(&self.gpar, self.n, self.d, t, "dL/dparent")?;
        if let Some(i) = g.iter().position(|v| !v.is_finite()) {
            return Err(FilterError::Numerical {
                step: t,
                traj: 0,
                what: format!(
                    "parameter gradient {} is {:?} in the backward pass",
                    self.model().layout().name_of(i),
                    g[i]
                ),
            });
        }
        for (a, v) in self.grad.iter_mut().zip(g) {
            *a += v;
        }
        Ok(())
    }

    fn resample_bwd_impl(&mut self, t: usize) -> Result<()> {
        let prev = self.slots[t - 1].as_ref().unwrap();
        let cur = self.slots[t].as_ref().unwrap();
        let flags = &self.flag[(t - 1) * self.b..t * self.b];
        resample::apply(
            self.n,
            self.cfg.alpha,
            &prev.lw,
            flags,
            &cur.anc,
            &mut self.lwt,
        );
        resample::bwd(
            self.n,
            self.d,
            self.cfg.alpha,
            &prev.lw,
            &cur.anc,
            &self.lwt,
            &self.flag[(t - 1) * self.b..t * self.b],
            &self.du,
            &self.gpar,
            &mut self.dx_prev,
            &mut self.dlw_prev,
        );
        std::mem::swap(&mut self.dx, &mut self.dx_prev);
        std::mem::swap(&mut self.dlw, &mut self.dlw_prev);
        // truncated backpropagation through time (`Backend::set_grad_window`)
        if self.grad_window > 0 && (t - 1).is_multiple_of(self.grad_window) {
            self.dx.iter_mut().for_each(|v| *v = F::zero());
        }
        if !self.is_checkpoint(t) {
            self.drop_slot(t);
        }
        Ok(())
    }

    fn loss_pl_impl(&mut self, coefs: &[f64]) -> Result<Vec<f64>> {
        let (t_len, block) = (self.t_len, self.cfg.pl_block);
        if coefs.len() != self.runs {
            return Err(FilterError::Input(format!(
                "{} PL coefficients for {} runs",
                coefs.len(),
                self.runs
            )));
        }
        if self.custom.is_some() {
            // the whole tape at once: the model walks its own blocks
            for t in 0..=t_len {
                self.materialise(t)?;
            }
            let (xs, lws, ancs) = tape_views(&self.slots);
            let st = self.custom.as_mut().unwrap();
            return st
                .loss_pl(coefs, block, &xs, &lws, &ancs)
                .map_err(FilterError::Backend);
        }
        let coef = coefs[0];
        let nb = loss_pl::n_blocks(t_len, block);
        // one segment of blocks at a time, so checkpointed tapes recompute only what they drop
        // one block at a time in every mode, so the summation order (and the result) does not
        // depend on the checkpoint interval
        let per_seg = 1;
        let mut total = 0.0;
        let mut k0 = 0;
        while k0 < nb {
            let k1 = (k0 + per_seg).min(nb);
            let (lo, hi) = (k0 * block, (k1 * block).min(t_len));
            for t in lo..=hi {
                self.materialise(t)?;
            }
            let (xs, lws, ancs) = tape_views(&self.slots);
            let inp = loss_pl::PlInputs {
                model: self.model.as_ref().unwrap(),
                p: &self.p,
                b: self.b,
                n: self.n,
                d: self.d,
                m: self.m,
                t_len,
                block,
                obs: &self.obs,
                x: &xs,
                lw: &lws,
                anc: &ancs,
                blocks: k0..k1,
            };
            let mut grad = std::mem::take(&mut self.grad);
            if grad.is_empty() {
                grad = vec![F::zero(); self.model().n_params()];
            }
            total += loss_pl::run(&inp, coef, &mut grad);
            self.grad = grad;
            // recomputation may have filled steps below `lo` too
            for t in 0..=hi {
                if !self.is_checkpoint(t) {
                    self.drop_slot(t);
                }
            }
            k0 = k1;
        }
        Ok(vec![total])
    }
}

impl<F: Real> CpuBackend<F> {
    /// A pass of `pr` (B = R x B_r for R runs, `rngs` one per run) with the custom stage `st`
    /// for a custom model.
    fn setup_pass(
        &mut self,
        pr: &Problem,
        rngs: Vec<Rng>,
        custom: Option<Box<dyn CustomStage<F>>>,
    ) -> Result<()> {
        self.model = Some(pr.model.clone());
        self.p = pr.params.iter().map(|&v| F::c(v)).collect();
        self.obs.clear();
        if !matches!(pr.model, Model::Custom(_)) {
            // a custom model's stage takes the problem's observations as they are
            self.obs.extend(pr.obs.iter().map(|&v| F::f(v)));
        }
        self.b = pr.b;
        self.t_len = pr.t;
        self.n = pr.cfg.n;
        self.d = pr.model.d();
        self.m = pr.model.m();
        self.fd = pr.model.est_dim();
        self.cfg = pr.cfg.clone();
        self.prior = Some(pr.prior.clone());
        self.rng = rngs[0];
        self.runs = rngs.len();
        self.rngs = rngs;
        let t = self.t_len;
        self.bn()
            .checked_mul(self.d + 2)
            .and_then(|v| v.checked_mul(t + 1))
            .ok_or_else(|| FilterError::Input("problem too large".into()))?;
        self.k = self.checkpoint_every.max(1);
        self.k2 = 1;
        if self.k > 1 && pr.cfg.pl_block > 0 && !self.k.is_multiple_of(pr.cfg.pl_block) {
            // PL blocks must not straddle recomputed segments
            self.k = self.k.div_ceil(pr.cfg.pl_block) * pr.cfg.pl_block;
        }
        if let Some(budget) = self.memory_budget {
            let plan = plan_memory(
                self.bn(),
                self.d,
                t,
                pr.cfg.pl_block,
                std::mem::size_of::<F>(),
                budget,
            );
            if plan.k > self.k {
                (self.k, self.k2) = (plan.k, plan.k2);
            }
        }
        let bn = self.bn();
        refill(&mut self.lwt, bn, F::zero());
        // the last run's slots, where they have this run's shape (see `spare`)
        let d = self.d;
        let old: Vec<Slot<F>> = self.slots.drain(..).flatten().collect();
        self.spare.extend(old);
        self.spare
            .retain(|s| s.x.len() == bn * d && s.lw.len() == bn);
        // no more than this run holds at its peak (with a PL pass: `keep`), so checkpointing's
        // budget holds for the spares; up to the forward+backward peak (`fill`) allocated and
        // written now, as the GPU path allocates its tape in setup, so that a pass starts on
        // memory already mapped. (Filling to `keep` measured 7.63 GB at N = 1e6, B = 8 without
        // PL, against 6.22 GB.)
        self.taped = self.keep_tape;
        // a forward-only run cycles two slots; it keeps the spares a taped run left (no
        // reallocation when one follows), within that run's budget
        let (fill, keep) = if !self.taped {
            (2, self.spare.len().max(2))
        } else if self.k > 1 {
            (
                peak_slots(t, self.k, self.k2, None),
                peak_slots(t, self.k, self.k2, Some(self.cfg.pl_block)),
            )
        } else {
            (t + 1, t + 1)
        };
        self.spare.truncate(keep);
        while self.spare.len() < fill {
            self.spare.push(Slot {
                x: touched(bn * d, F::zero()),
                lw: touched(bn, F::zero()),
                anc: touched(bn, 0),
            });
        }
        self.slots = (0..=t).map(|_| None).collect();
        self.tape_now = 0;
        self.tape_peak = 0;
        self.flag = vec![0; t * self.b];
        refill(&mut self.logr, bn, F::zero());
        self.logz = vec![F::zero(); t * self.b];
        self.xhat = vec![F::zero(); t * self.b * self.fd];
        self.custom = None;
        self.step_off = 0;
        if let (Model::Custom(c), Some(mut st)) = (pr.model, custom) {
            let pass = crate::model::Pass {
                b0: self.traj0,
                b: self.b,
                runs: self.runs,
                t_len: t,
                n: self.n,
                taped: self.taped,
                on_device: false,
            };
            st.setup(&self.p, pr.obs, pass)
                .map_err(FilterError::Input)?;
            self.custom = Some(st);
            self.step_off = c.0.step_offset();
            refill(&mut self.feat, bn * self.fd, F::zero());
        }
        Ok(())
    }
}

impl<F: Real> Backend for CpuBackend<F> {
    fn name(&self) -> String {
        let threads = if self.inline {
            rayon::current_num_threads()
        } else {
            fp_pool().current_num_threads()
        };
        let unit = if threads == 1 { "thread" } else { "threads" };
        format!("cpu ({threads} {unit}, {})", std::any::type_name::<F>())
    }

    fn setup(&mut self, pr: &Problem) -> Result<()> {
        // the last pass's stage first: its buffers go back to the model's pool for this one
        self.custom = None;
        let st = match pr.model {
            Model::Custom(c) => Some(c.stage::<F>()),
            _ => None,
        };
        let rng = Rng::new(pr.cfg.seed).with_traj_offset(self.traj_base + self.traj0);
        self.setup_pass(pr, vec![rng], st)
    }

    fn has_run_axis(&self) -> bool {
        self.run_axis
    }

    fn setup_runs(&mut self, runs: &Runs) -> Result<()> {
        if !self.run_axis {
            return Err(FilterError::Backend(format!(
                "{} has no run axis: train the runs one after another",
                self.name()
            )));
        }
        runs.validate()?;
        let Model::Custom(c) = runs.model else {
            return Err(FilterError::Input(format!(
                "the CPU path's run axis runs custom models, got {}; train the runs one after \
                 another",
                runs.model.name()
            )));
        };
        if self.replay.is_some() {
            return Err(FilterError::Input(
                "replayed resampling follows one run; set up the runs one at a time".into(),
            ));
        }
        let nr = runs.runs.len();
        let refs: Vec<CustomRef> = (0..nr)
            .map(|r| match runs.problem(r).model {
                Model::Custom(m) => m.clone(),
                _ => unreachable!("Runs::validate: a run's own model is custom"),
            })
            .collect();
        self.custom = None;
        let st = c.stage_runs::<F>(&refs).map_err(FilterError::Input)?;
        let params: Vec<f64> = runs.runs.iter().flat_map(|r| r.params.to_vec()).collect();
        let obs: Vec<f32> = runs.runs.iter().flat_map(|r| r.obs.to_vec()).collect();
        let off = self.traj_base + self.traj0;
        let rngs = runs
            .runs
            .iter()
            .map(|r| Rng::new(r.seed).with_traj_offset(off))
            .collect();
        let pr = Problem {
            model: runs.model,
            params: &params,
            obs: &obs,
            b: nr * runs.b,
            t: runs.t,
            cfg: runs.cfg.clone(),
            prior: runs.runs[0].prior.clone(),
        };
        self.setup_pass(&pr, rngs, Some(st))
    }

    fn init_particles(&mut self) -> Result<()> {
        self.on_pool(|s| s.init_particles_impl())
    }

    fn resample(&mut self, t: usize) -> Result<()> {
        self.on_pool(|s| s.resample_impl(t))
    }

    fn propose_weigh(&mut self, t: usize) -> Result<()> {
        self.on_pool(|s| s.propose_weigh_impl(t))
    }

    fn normalise(&mut self, t: usize) -> Result<()> {
        self.on_pool(|s| s.normalise_impl(t))
    }

    fn read_particles(&mut self, t: usize) -> Result<(Vec<f64>, Vec<f64>)> {
        let slot = self.slots.get(t).and_then(|s| s.as_ref()).ok_or_else(|| {
            crate::filter::FilterError::Input(format!("step {t} is not on the tape"))
        })?;
        Ok((
            slot.x.iter().map(|v| v.to64()).collect(),
            slot.lw.iter().map(|v| v.to64()).collect(),
        ))
    }

    fn read_forward(&mut self) -> Result<ForwardOut> {
        // tape is step-major; the interface is trajectory-major
        let (b, t, d) = (self.b, self.t_len, self.fd);
        let mut xhat = vec![0.0; b * t * d];
        let mut logz = vec![0.0; b * t];
        for s in 0..t {
            for bi in 0..b {
                logz[bi * t + s] = self.logz[s * b + bi].to64();
                for k in 0..d {
                    xhat[(bi * t + s) * d + k] = self.xhat[(s * b + bi) * d + k].to64();
                }
            }
        }
        Ok(ForwardOut {
            xhat,
            logz,
            resampled: self.flag.iter().filter(|&&f| f != 0).count(),
        })
    }

    fn begin_backward(&mut self, dxhat: &[f64], dlogz: &[f64]) -> Result<()> {
        crate::filter::need_tape(self.taped, "a backward pass")?;
        let (b, t, d, bn, fd) = (self.b, self.t_len, self.d, self.bn(), self.fd);
        self.dxhat = vec![F::zero(); t * b * fd];
        self.dlogz = vec![F::zero(); t * b];
        for s in 0..t {
            for bi in 0..b {
                self.dlogz[s * b + bi] = F::c(dlogz[bi * t + s]);
                for k in 0..fd {
                    self.dxhat[(s * b + bi) * fd + k] = F::c(dxhat[(bi * t + s) * fd + k]);
                }
            }
        }
        self.finished = false;
        if self.custom.is_some() {
            refill(&mut self.dfeat, bn * fd, F::zero());
        }
        // zeroed in place: the last pass's memory, without fresh pages (see `spare`)
        let z = F::zero();
        refill(&mut self.dx, bn * d, z);
        refill(&mut self.dx_prev, bn * d, z);
        refill(&mut self.gpar, bn * d, z);
        refill(&mut self.dlw, bn, z);
        refill(&mut self.dlw_prev, bn, z);
        refill(&mut self.du, bn, z);
        self.grad = vec![F::zero(); self.runs * self.model().n_params()];
        Ok(())
    }

    fn normalise_bwd(&mut self, t: usize) -> Result<()> {
        self.on_pool(|s| s.normalise_bwd_impl(t))
    }

    fn propose_weigh_bwd(&mut self, t: usize) -> Result<()> {
        self.on_pool(|s| s.propose_weigh_bwd_impl(t))
    }

    fn resample_bwd(&mut self, t: usize) -> Result<()> {
        self.on_pool(|s| s.resample_bwd_impl(t))
    }

    fn loss_pl(&mut self, coef: f64) -> Result<f64> {
        Ok(self.loss_pl_runs(&[coef])?[0])
    }

    fn loss_pl_runs(&mut self, coefs: &[f64]) -> Result<Vec<f64>> {
        crate::filter::need_tape(self.taped, "the PL loss")?;
        self.on_pool(|s| s.loss_pl_impl(coefs))
    }

    fn read_grads(&mut self) -> Result<Vec<f64>> {
        if let (Some(st), false) = (self.custom.as_mut(), self.finished) {
            st.finish(&mut self.grad).map_err(FilterError::Backend)?;
            self.finished = true;
        }
        Ok(self.grad.iter().map(|v| v.to64()).collect())
    }

    fn set_traj_offset(&mut self, traj0: usize) {
        self.traj0 = traj0;
    }

    fn set_traj_base(&mut self, k: usize) -> Result<()> {
        self.traj_base = k;
        Ok(())
    }

    fn model_losses_runs(&self) -> Vec<Vec<f64>> {
        self.custom.as_ref().map_or(vec![], |s| s.model_losses())
    }

    /// Within a memory budget: the largest group whose pass fits it (the forward alone: two
    /// slots and its scratch; with the tape: the checkpointing `plan_memory` finds), so that
    /// a problem too large for checkpointing alone runs in groups of trajectories.
    fn max_trajectories(&mut self, p: &Problem) -> usize {
        let Some(budget) = self.memory_budget else {
            return self.max_traj;
        };
        let (n, d, sb) = (p.cfg.n, p.model.d(), std::mem::size_of::<F>());
        let fits = |g: usize| {
            if self.keep_tape {
                plan_memory(g * n, d, p.t, p.cfg.pl_block, sb, budget).bytes <= budget
            } else {
                // two slots, log W~ and log r
                g * n * (2 * ((d + 1) * sb + 4) + 2 * sb) <= budget
            }
        };
        let most = self.max_traj.min(p.b.max(1));
        (1..=most).rev().find(|&g| fits(g)).unwrap_or(1)
    }

    fn set_keep_tape(&mut self, keep: bool) {
        self.keep_tape = keep;
    }

    fn set_grad_window(&mut self, k: usize) -> Result<()> {
        self.grad_window = k;
        Ok(())
    }
}

/// The checkpoint intervals (outer k, inner k2) with the smallest peak tape for T steps, given
/// room for `slots` slots: none when the whole tape fits, else one level (one extra forward),
/// else two levels (two extra forwards). k stays a multiple of the PL block; the PL pass is
/// counted. When nothing fits, the smallest peak.
pub fn choose_checkpointing(t_len: usize, pl_block: usize, slots: usize) -> (usize, usize) {
    if t_len < slots {
        return (1, 1);
    }
    let step = pl_block.max(1);
    let peak = |k, k2| peak_slots(t_len, k, k2, Some(step));
    let outer: Vec<usize> = (1..=t_len.div_ceil(step)).map(|i| i * step).collect();
    let one = outer
        .iter()
        .map(|&k| (peak(k, 1), k))
        .min()
        .unwrap_or((t_len + 1, 1));
    if one.0 <= slots {
        return (one.1, 1);
    }
    let mut best = (one.0, one.1, 1);
    for &k in &outer {
        for k2 in 2..k {
            let p = peak(k, k2);
            if p < best.0 {
                best = (p, k, k2);
            }
        }
    }
    (best.1, best.2)
}

/// A checkpointing plan and the bytes it needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MemoryPlan {
    pub k: usize,
    pub k2: usize,
    /// Peak tape slots and peak bytes (tape plus the backward's per-particle buffers).
    pub slots: usize,
    pub bytes: usize,
}

/// The checkpointing for `bn` = B x N particles of dimension d over T steps (scalar of
/// `scalar_bytes`) that fits `budget` bytes: the tape (slots of particles, log-weights and
/// ancestors) plus what the backward holds regardless (dL/dx twice, dL/dparent, three
/// per-particle adjoints, log r and log W~).
pub fn plan_memory(
    bn: usize,
    d: usize,
    t_len: usize,
    pl_block: usize,
    scalar_bytes: usize,
    budget: usize,
) -> MemoryPlan {
    let slot = bn * ((d + 1) * scalar_bytes + 4);
    let fixed = bn * (3 * d + 5) * scalar_bytes;
    let slots = budget.saturating_sub(fixed) / slot.max(1);
    let (k, k2) = choose_checkpointing(t_len, pl_block, slots);
    let peak = peak_slots(t_len, k, k2, Some(pl_block));
    MemoryPlan {
        k,
        k2,
        slots: peak,
        bytes: peak * slot + fixed,
    }
}
