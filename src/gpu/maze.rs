//! The maze model's per-particle stage on the GPU path (`MazeGpu`): propose_weigh (the odometry
//! motion model with the bootstrap proposal's noise, the state features, the state encoder and
//! the cosine log-likelihood, shaders/maze_propose_weigh.wgsl) and its backward from dL/dlog r
//! (the state encoder's parameter gradient and dL/do, shaders/maze_propose_weigh_bwd.wgsl).
//!
//! The observation encoder and decoder stay on the CPU (per-image work): the caller uploads
//! each step's observation encodings [B][ENC] and reads back dL/do for the encoder's backward.
//! The CPU twin is the maze code itself (`maze::dpf::propose_particle`, `MazeNorm::features`,
//! `MazeNet::encode_states`, `model::cosine_loglik` and their backwards); tests/gpu/maze.rs
//! compares them stage by stage. The draws are the CPU path's: Philox stream 2 at (step,
//! trajectory + traj0, particle), the first three normals of block 0.
//!
//! Run axis (`setup_runs`): R runs of one shape in shared buffers, trajectories run-major
//! (trajectory b is run b / B's), as `GpuBackend::setup_runs` lays out Experiment 1: the
//! parameter buffer holds R blocks (each run's state encoder and normalisation, `sp_stride`
//! bytes apart), the run table [R][4] each run's Philox key and first trajectory, so a run
//! draws the noise it draws alone; its backward chunks are partitioned as alone and
//! `reduce_grads` sums each run's in the same order, so each run's outputs and gradient are bit
//! for bit what it gets alone. Each stage is one dispatch per run, recorded together, with the
//! run's block bound as a uniform (P.run0 says which run): llvmpipe reads a uniform at constant
//! offsets once for all lanes, and two 44 KB blocks do not fit one uniform binding, while the
//! same reads from storage indexed by run made the backward's compile 4x longer (278 s against
//! 69 s on Mesa 25.0.7, `sdpf bench --compile`). One text per stage for any run count.
//! `maze::group` drives the run axis for runs trained side by side.
//!
//! Dispatches go through a `GpuBackend` without a model (its uniform ring, encoder and
//! read-backs); the gradient slices are reduced by reduce_grads_blocks and reduce_grads.
use super::backend::GpuBackend;
use super::context::Kernel;
use super::dispatch::{groups, Params};
use super::plan::{chunk_cap, gpart_len, traj_chunks};
use super::{GpuError, GpuOptions};
use crate::maze::model::{MazeNet, MazeNorm, ENC};
use crate::real::Real;
use std::sync::Arc;

/// Floats of the state encoder's parameters (one gradient slice), as lib/maze.wgsl's MZ_NSE.
pub const NSE: usize = 11056;
/// Floats of one run's parameter block: the state encoder's parameters, then the normalisation.
const NSP: usize = NSE + 4;
/// Offsets in floats of se.fc{0..3}.{w,b} in a slice, as lib/maze.wgsl's MZ_* (in vec4s there).
const SE_OFFSETS: [(&str, usize); 8] = [
    ("se.fc0.w", 0),
    ("se.fc0.b", 64),
    ("se.fc1.w", 80),
    ("se.fc1.b", 592),
    ("se.fc2.w", 624),
    ("se.fc2.b", 2672),
    ("se.fc3.w", 2736),
    ("se.fc3.b", 10928),
];

/// Where the state encoder's parameters start in the model's vector; an error unless its
/// layout is the one the kernels are written for (contiguous, in SE_OFFSETS' order).
pub fn se_offset(net: &MazeNet) -> Result<usize, GpuError> {
    let first = net
        .layout
        .get("se.fc0.w")
        .ok_or_else(|| GpuError::Usage("the maze model has no se.fc0.w".into()))?
        .offset;
    let mut end = 0;
    for (name, off) in SE_OFFSETS {
        let e = net.layout.get(name).ok_or_else(|| {
            GpuError::Usage(format!(
                "the maze model has no {name} (lib/maze.wgsl needs it)"
            ))
        })?;
        if e.offset != first + off {
            return Err(GpuError::Usage(format!(
                "{name} is {} floats after se.fc0.w in the maze model, and lib/maze.wgsl \
                 expects {off}",
                e.offset as i64 - first as i64
            )));
        }
        end = off + e.len();
    }
    if end != NSE {
        return Err(GpuError::Usage(format!(
            "the state encoder has {end} parameters, and lib/maze.wgsl expects {NSE}"
        )));
    }
    Ok(first)
}

/// The bindings of run r's dispatch: its parameter block (binding 1), then the other buffers
/// whole.
fn run_bindings(bufs: &[wgpu::Buffer], r: usize, stride: u64) -> Vec<wgpu::BufferBinding<'_>> {
    let mut v: Vec<wgpu::BufferBinding> =
        bufs.iter().map(|b| b.as_entire_buffer_binding()).collect();
    v[0] = wgpu::BufferBinding {
        buffer: &bufs[0],
        offset: r as u64 * stride,
        size: wgpu::BufferSize::new(4 * NSP as u64),
    };
    v
}

struct Bufs {
    /// Runs, trajectories per run, particles per trajectory.
    r: usize,
    b: usize,
    n: usize,
    /// Chunks per trajectory and particles per chunk of the backward.
    ncr: usize,
    chunk: usize,
    /// R parameter blocks of NSP floats, `sp_stride` bytes apart (the uniform offset alignment).
    sp: wgpu::Buffer,
    sp_stride: u64,
    oenc: wgpu::Buffer,
    x_prev: wgpu::Buffer,
    anc: wgpu::Buffer,
    act: wgpu::Buffer,
    x: wgpu::Buffer,
    logr: wgpu::Buffer,
    cos: wgpu::Buffer,
    senc: wgpu::Buffer,
    glogr: wgpu::Buffer,
    gacc: wgpu::Buffer,
    goacc: wgpu::Buffer,
    gpart: wgpu::Buffer,
    grads: wgpu::Buffer,
    lcheck: wgpu::Buffer,
    runs: wgpu::Buffer,
}

/// Inputs of one step of `MazeGpu::propose_weigh`, runs one after the other (R = 1 for
/// `setup`): trajectory rows are [R x B], run-major.
pub struct MazeStep<'a> {
    /// x_{t-1} [R x B][N][3] (t >= 1), or x_0 itself (t = 0).
    pub x_prev: &'a [f32],
    /// Ancestors [R x B][N] (t >= 1; ignored at t = 0), indices within the trajectory.
    pub anc: &'a [u32],
    /// The step's odometry [R x B][3].
    pub act: &'a [f32],
    /// The step's observation encodings [R x B][ENC].
    pub oenc: &'a [f32],
}

/// The maze stage's kernels and buffers for one shape (R runs of B trajectories of N
/// particles).
pub struct MazeGpu {
    be: GpuBackend,
    opts: GpuOptions,
    /// The forward, compiled by setup.
    fwd: Option<Arc<Kernel>>,
    /// Compiled on first use: a forward alone never needs it.
    bwd: Option<Arc<Kernel>>,
    reduce_blocks: Arc<Kernel>,
    reduce: Arc<Kernel>,
    bufs: Option<Bufs>,
}

impl std::fmt::Debug for MazeGpu {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MazeGpu")
            .field("adapter", &self.adapter())
            .field("chunks", &self.chunks())
            .finish()
    }
}

fn finite(what: &str, v: &[f32]) -> Result<(), GpuError> {
    match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(GpuError::Usage(format!(
            "maze stage: {what}[{i}] is {}, not a finite number",
            v[i]
        ))),
    }
}

fn need_len(what: &str, got: usize, want: usize) -> Result<(), GpuError> {
    if got == want {
        Ok(())
    } else {
        Err(GpuError::Usage(format!(
            "maze stage: {what} holds {got} values, expected {want}"
        )))
    }
}

impl MazeGpu {
    /// The stage on the adapter the options choose; `opts.fill_garbage` fills every output and
    /// scratch buffer with NaNs when it is allocated (the parity tests).
    pub fn new(opts: &GpuOptions) -> Result<MazeGpu, GpuError> {
        let be = GpuBackend::new(opts)?;
        let ctx = &be.ctx;
        let reduce_blocks = ctx.kernel("reduce_grads_blocks", "", "", 2)?;
        let reduce = ctx.kernel("reduce_grads", "", "", 2)?;
        Ok(MazeGpu {
            be,
            opts: opts.clone(),
            fwd: None,
            bwd: None,
            reduce_blocks,
            reduce,
            bufs: None,
        })
    }

    pub fn adapter(&self) -> String {
        self.be.ctx.summary()
    }

    /// The backward's partition: (chunks per trajectory, particles per chunk).
    pub fn chunks(&self) -> Option<(usize, usize)> {
        self.bufs.as_ref().map(|s| (s.ncr, s.chunk))
    }

    /// Buffers for B trajectories of N particles (kept when the shape is unchanged): one run.
    pub fn setup(&mut self, b: usize, n: usize) -> Result<(), GpuError> {
        self.setup_runs(1, b, n)
    }

    /// Buffers for R runs of B trajectories of N particles each (kept when the shape is
    /// unchanged). Each run's backward chunks are partitioned as alone, so the runs' gradient
    /// slices together must fit one binding.
    pub fn setup_runs(&mut self, r: usize, b: usize, n: usize) -> Result<(), GpuError> {
        if r == 0 || b == 0 || n == 0 {
            return Err(GpuError::Usage(format!(
                "maze stage: needs at least one run, one trajectory and one particle, got \
                 R = {r}, B = {b}, N = {n}"
            )));
        }
        if self
            .bufs
            .as_ref()
            .is_some_and(|s| s.r == r && s.b == b && s.n == n)
        {
            return Ok(());
        }
        self.bufs = None;
        let ctx = self.be.ctx.clone();
        if self.fwd.is_none() {
            self.fwd = Some(ctx.kernel("maze_propose_weigh", "", "", 10)?);
        }
        let lim = ctx
            .limits
            .max_storage_buffer_binding_size
            .min(ctx.limits.max_buffer_size);
        let software = self.be.adapter_is_software() && !self.opts.hardware_shapes;
        let cap = chunk_cap(
            self.opts.max_chunk_len.or(self.opts.tuning.max_chunk_len),
            software,
        );
        let (ncr, chunk) = traj_chunks(b, n, NSE, cap, self.opts.max_chunks, lim);
        let nchunks = r * b * ncr;
        let need = 4 * (nchunks * NSE) as u64;
        if need > lim {
            return Err(GpuError::Usage(format!(
                "maze stage: {r} runs' gradient slices ({nchunks} chunks of {NSE} floats, {need} \
                 bytes) exceed the adapter's {lim}-byte binding; use fewer runs side by side"
            )));
        }
        let bn = r * b * n;
        let rb = r * b;
        let f = |n: usize| 4 * n as u64;
        let gp = gpart_len(nchunks, r, NSE).max(gpart_len(nchunks, rb, ENC));
        let align = u64::from(ctx.limits.min_uniform_buffer_offset_alignment).max(16);
        let sp_stride = f(NSP).div_ceil(align) * align;
        let s = Bufs {
            r,
            b,
            n,
            ncr,
            chunk,
            sp: ctx.params_buffer(r as u64 * sp_stride)?,
            sp_stride,
            oenc: ctx.storage("maze oenc", f(rb * ENC))?,
            x_prev: ctx.storage("maze x_prev", f(bn * 3))?,
            anc: ctx.storage("maze anc", f(bn))?,
            act: ctx.storage("maze act", f(rb * 3))?,
            x: ctx.storage("maze x", f(bn * 3))?,
            logr: ctx.storage("maze logr", f(bn))?,
            cos: ctx.storage("maze cos", f(bn))?,
            senc: ctx.storage("maze senc", f(bn * ENC))?,
            glogr: ctx.storage("maze glogr", f(bn))?,
            gacc: ctx.storage("maze gacc", f(nchunks * NSE))?,
            goacc: ctx.storage("maze goacc", f(nchunks * ENC))?,
            gpart: ctx.storage("maze gpart", f(gp))?,
            grads: ctx.storage("maze grads", f((r * NSE).max(rb * ENC)))?,
            lcheck: ctx.storage("maze lcheck", 4)?,
            runs: ctx.storage("maze runs", f(4 * r))?,
        };
        if self.opts.fill_garbage {
            let nan = 0x7FC0_DEADu32;
            let list: Vec<(wgpu::Buffer, u32)> = [
                &s.x, &s.logr, &s.cos, &s.senc, &s.gacc, &s.goacc, &s.gpart, &s.grads,
            ]
            .iter()
            .map(|b| ((*b).clone(), nan))
            .chain([(s.anc.clone(), 0xDEAD_BEEF), (s.runs.clone(), 0xDEAD_BEEF)])
            .collect();
            self.be.fill_buffers(&list)?;
        }
        self.be.write_raw(&s.lcheck, &[0u8; 4])?;
        self.bufs = Some(s);
        Ok(())
    }

    /// Runs of the current shape (1 after `setup`).
    pub fn runs(&self) -> Option<usize> {
        self.bufs.as_ref().map(|s| s.r)
    }

    fn bufs(&self) -> Result<&Bufs, GpuError> {
        self.bufs
            .as_ref()
            .ok_or_else(|| GpuError::Usage("maze stage: setup() first".into()))
    }

    /// Upload the state encoder's parameters (from the model's whole vector `p`) and the
    /// feature normalisation of a one-run shape.
    pub fn set_params<F: Real>(
        &mut self,
        net: &MazeNet,
        p: &[F],
        norm: &MazeNorm,
    ) -> Result<(), GpuError> {
        self.set_params_runs(net, &[p], &[norm])
    }

    /// Upload each run's state-encoder parameters (from its whole vector `ps[r]`) and feature
    /// normalisation `norms[r]` into the run's block.
    pub fn set_params_runs<F: Real>(
        &mut self,
        net: &MazeNet,
        ps: &[&[F]],
        norms: &[&MazeNorm],
    ) -> Result<(), GpuError> {
        let nr = self.bufs()?.r;
        need_len("the parameter vectors (one per run)", ps.len(), nr)?;
        need_len("the normalisations (one per run)", norms.len(), nr)?;
        let off = se_offset(net)?;
        let stride = self.bufs()?.sp_stride as usize / 4;
        let mut v: Vec<f32> = Vec::with_capacity(nr * stride);
        for (r, (p, norm)) in ps.iter().zip(norms).enumerate() {
            v.resize(r * stride, 0.0);
            need_len(
                &format!("run {r}'s parameter vector"),
                p.len(),
                net.n_params(),
            )?;
            let v0 = v.len();
            v.extend(p[off..off + NSE].iter().map(|x| x.to64() as f32));
            v.extend([norm.pos_mean[0], norm.pos_mean[1], norm.pos_scale, 0.0]);
            finite(
                &format!("run {r}'s state encoder parameters and normalisation"),
                &v[v0..],
            )?;
            if norm.pos_scale <= 0.0 {
                return Err(GpuError::Usage(format!(
                    "maze stage: run {r}'s position scale must be positive, got {}",
                    norm.pos_scale
                )));
            }
        }
        let sp = self.bufs()?.sp.clone();
        self.be.write_raw(&sp, bytemuck::cast_slice(&v))
    }

    /// Record step t's propose_weigh of a one-run shape: x_t, log r and the cosines (and the
    /// state encodings when `keep_enc`) from `inp`, with the filter's `seed` and the block's
    /// first trajectory `traj0` in the whole problem (the CPU path's `Rng::with_traj_offset`).
    pub fn propose_weigh(
        &mut self,
        t: usize,
        seed: u64,
        traj0: usize,
        inp: &MazeStep,
        keep_enc: bool,
    ) -> Result<(), GpuError> {
        self.propose_weigh_runs(t, &[seed], &[traj0], inp, keep_enc)
    }

    /// `propose_weigh` for every run (a dispatch each): run r with filter seed `seeds[r]` and
    /// first trajectory `traj0s[r]`, its rows of `inp` (run-major) as it would be alone.
    pub fn propose_weigh_runs(
        &mut self,
        t: usize,
        seeds: &[u64],
        traj0s: &[usize],
        inp: &MazeStep,
        keep_enc: bool,
    ) -> Result<(), GpuError> {
        let s = self.bufs()?;
        let (nr, b, n) = (s.r, s.b, s.n);
        let rb = nr * b;
        need_len("the filter seeds (one per run)", seeds.len(), nr)?;
        need_len("the first trajectories (one per run)", traj0s.len(), nr)?;
        need_len("x_prev", inp.x_prev.len(), rb * n * 3)?;
        need_len("the actions", inp.act.len(), rb * 3)?;
        need_len("the observation encodings", inp.oenc.len(), rb * ENC)?;
        finite("x_prev", inp.x_prev)?;
        finite("the actions", inp.act)?;
        finite("the observation encodings", inp.oenc)?;
        if t > 0 {
            need_len("the ancestors", inp.anc.len(), rb * n)?;
            if let Some(i) = inp.anc.iter().position(|&a| a as usize >= n) {
                return Err(GpuError::Usage(format!(
                    "maze stage: ancestor {i} is {}, not below N = {n}",
                    inp.anc[i]
                )));
            }
        }
        let mut tab = Vec::with_capacity(4 * nr);
        for (r, (&seed, &traj0)) in seeds.iter().zip(traj0s).enumerate() {
            let t0 = u32::try_from(traj0)
                .ok()
                .filter(|&v| v.checked_add(b as u32).is_some())
                .ok_or_else(|| {
                    GpuError::Usage(format!(
                        "maze stage: run {r}'s first trajectory {traj0} leaves no room for its \
                         {b} trajectories in the 32-bit trajectory counter"
                    ))
                })?;
            tab.extend([seed as u32, (seed >> 32) as u32, t0, 0]);
        }
        let stride = s.sp_stride;
        let bufs = [
            s.sp.clone(),
            s.oenc.clone(),
            s.x_prev.clone(),
            s.anc.clone(),
            s.act.clone(),
            s.x.clone(),
            s.logr.clone(),
            s.cos.clone(),
            s.senc.clone(),
            s.runs.clone(),
        ];
        self.be
            .write_raw(&bufs[1], bytemuck::cast_slice(inp.oenc))?;
        self.be
            .write_raw(&bufs[2], bytemuck::cast_slice(inp.x_prev))?;
        if t > 0 {
            self.be.write_raw(&bufs[3], bytemuck::cast_slice(inp.anc))?;
        }
        self.be.write_raw(&bufs[4], bytemuck::cast_slice(inp.act))?;
        self.be.write_raw(&bufs[9], bytemuck::cast_slice(&tab))?;
        // the keys and trajectory offsets are per run (the run table); P.traj0 stays 0
        let fwd = self.fwd.clone().expect("setup compiles the forward");
        let p = Params {
            n: n as u32,
            t: t as u32,
            br: b as u32,
            want: keep_enc as u32,
            probe: 2,
            ..Default::default()
        };
        for r in 0..nr {
            let p = Params {
                run0: r as u32,
                ..p
            };
            let bound = run_bindings(&bufs, r, stride);
            self.be
                .dispatch_bound(&fwd, "maze_propose_weigh", p, &bound, groups(b * n))?;
        }
        Ok(())
    }

    fn read(&mut self, what: &str, buf: &wgpu::Buffer, len: usize) -> Result<Vec<f32>, GpuError> {
        let buf = buf.clone();
        let raw = self.be.read_raw(what, &buf, 0, 4 * len as u64)?;
        Ok(bytemuck::cast_slice(&raw).to_vec())
    }

    /// x_t [R x B][N][3] and log r [R x B][N] of the last propose_weigh, in one read-back.
    pub fn read_x_logr(&mut self) -> Result<(Vec<f32>, Vec<f32>), GpuError> {
        let s = self.bufs()?;
        let bn = (s.r * s.b * s.n) as u64;
        let (xb, lb) = (s.x.clone(), s.logr.clone());
        self.be.flush()?;
        let mut parts = self
            .be
            .ctx
            .read_parts("maze x and log r", &[(&xb, 0, 12 * bn), (&lb, 0, 4 * bn)])?;
        let l = parts.pop().unwrap();
        let x = parts.pop().unwrap();
        Ok((
            bytemuck::cast_slice(&x).to_vec(),
            bytemuck::cast_slice(&l).to_vec(),
        ))
    }

    /// x_t [R x B][N][3] of the last propose_weigh.
    pub fn read_x(&mut self) -> Result<Vec<f32>, GpuError> {
        let s = self.bufs()?;
        let (buf, len) = (s.x.clone(), s.r * s.b * s.n * 3);
        self.read("maze x", &buf, len)
    }

    /// log r [R x B][N].
    pub fn read_logr(&mut self) -> Result<Vec<f32>, GpuError> {
        let s = self.bufs()?;
        let (buf, len) = (s.logr.clone(), s.r * s.b * s.n);
        self.read("maze log r", &buf, len)
    }

    /// cos(e_o, e_s) [R x B][N].
    pub fn read_cos(&mut self) -> Result<Vec<f32>, GpuError> {
        let s = self.bufs()?;
        let (buf, len) = (s.cos.clone(), s.r * s.b * s.n);
        self.read("maze cos", &buf, len)
    }

    /// The state encodings [R x B][N][ENC] (written by a propose_weigh with `keep_enc`).
    pub fn read_enc(&mut self) -> Result<Vec<f32>, GpuError> {
        let s = self.bufs()?;
        let (buf, len) = (s.senc.clone(), s.r * s.b * s.n * ENC);
        self.read("maze state encodings", &buf, len)
    }

    /// Upload step t's particles x_t [R x B][N][3] and observation encodings [R x B][ENC] for a
    /// backward of a step other than the last propose_weigh's (the host keeps the tape).
    pub fn load_step(&mut self, x: &[f32], oenc: &[f32]) -> Result<(), GpuError> {
        let s = self.bufs()?;
        need_len("x_t", x.len(), s.r * s.b * s.n * 3)?;
        need_len("the observation encodings", oenc.len(), s.r * s.b * ENC)?;
        finite("x_t", x)?;
        finite("the observation encodings", oenc)?;
        let (xb, ob) = (s.x.clone(), s.oenc.clone());
        self.be.write_raw(&xb, bytemuck::cast_slice(x))?;
        self.be.write_raw(&ob, bytemuck::cast_slice(oenc))
    }

    /// Clear the parameter-gradient slices (they accumulate over propose_weigh_bwd calls).
    pub fn begin_backward(&mut self) -> Result<(), GpuError> {
        let gacc = self.bufs()?.gacc.clone();
        self.be.clear(&gacc, 0, None);
        Ok(())
    }

    /// Record the backward of the last propose_weigh's log r from `glogr` = dL/dlog r
    /// [R x B][N]: adds each run's state-encoder gradient into its slices and leaves this
    /// step's dL/do for `read_go`.
    pub fn propose_weigh_bwd(&mut self, glogr: &[f32]) -> Result<(), GpuError> {
        let s = self.bufs()?;
        need_len("dL/dlog r", glogr.len(), s.r * s.b * s.n)?;
        finite("dL/dlog r", glogr)?;
        let k = match &self.bwd {
            Some(k) => k.clone(),
            None => {
                let k = self.be.ctx.kernel("maze_propose_weigh_bwd", "", "", 7)?;
                self.bwd = Some(k.clone());
                k
            }
        };
        let s = self.bufs()?;
        let bufs = [
            s.sp.clone(),
            s.oenc.clone(),
            s.x.clone(),
            s.glogr.clone(),
            s.gacc.clone(),
            s.goacc.clone(),
            s.lcheck.clone(),
        ];
        let (nr, stride) = (s.r, s.sp_stride);
        let p = Params {
            n: s.n as u32,
            br: s.b as u32,
            chunk: s.chunk as u32,
            ncr: s.ncr as u32,
            probe: 2,
            ..Default::default()
        };
        let per_run = s.b * s.ncr;
        self.be.write_raw(&bufs[3], bytemuck::cast_slice(glogr))?;
        for r in 0..nr {
            let bound = run_bindings(&bufs, r, stride);
            let p = Params {
                run0: r as u32,
                ..p
            };
            self.be
                .dispatch_bound(&k, "maze_propose_weigh_bwd", p, &bound, groups(per_run))?;
        }
        Ok(())
    }

    /// Sum the chunk slices of `src` (`np` floats each, `ncr` consecutive chunks per output row)
    /// in chunk order into grads [nchunks / ncr][np] and read them.
    fn reduce(&mut self, src: &wgpu::Buffer, ncr: usize, np: usize) -> Result<Vec<f32>, GpuError> {
        let s = self.bufs()?;
        let nchunks = s.r * s.b * s.ncr;
        let rows = nchunks / ncr;
        let nblk = ncr.div_ceil(super::plan::REDUCE_BLOCK);
        let (gpart, grads) = (s.gpart.clone(), s.grads.clone());
        let p = Params {
            nchunks: nchunks as u32,
            ncr: ncr as u32,
            np: np as u32,
            ..Default::default()
        };
        let (kb, k) = (self.reduce_blocks.clone(), self.reduce.clone());
        self.be.dispatch(
            &kb,
            "reduce_grads_blocks",
            p,
            &[src, &gpart],
            groups(rows * nblk * np),
        )?;
        self.be
            .dispatch(&k, "reduce_grads", p, &[&gpart, &grads], groups(rows * np))?;
        self.read("maze gradient", &grads, rows * np)
    }

    /// dL/do [R x B][ENC] of the last propose_weigh_bwd (llvmpipe's loop limit is checked by
    /// `read_grads`, for the whole backward).
    pub fn read_go(&mut self) -> Result<Vec<f32>, GpuError> {
        let s = self.bufs()?;
        let (src, ncr) = (s.goacc.clone(), s.ncr);
        self.reduce(&src, ncr, ENC)
    }

    /// The state encoder's gradient accumulated since `begin_backward` of a one-run shape, as
    /// a vector over all of the model's parameters (zero outside the state encoder).
    pub fn read_grads(&mut self, net: &MazeNet) -> Result<Vec<f64>, GpuError> {
        let nr = self.bufs()?.r;
        if nr != 1 {
            return Err(GpuError::Usage(format!(
                "maze stage: read_grads reads one run's gradient and the stage holds {nr} runs; \
                 use read_grads_runs"
            )));
        }
        Ok(self.read_grads_runs(net)?.pop().unwrap())
    }

    /// Each run's state-encoder gradient accumulated since `begin_backward` (its own chunks,
    /// summed in the order it sums them alone), as vectors over all of the model's parameters.
    pub fn read_grads_runs(&mut self, net: &MazeNet) -> Result<Vec<Vec<f64>>, GpuError> {
        let s = self.bufs()?;
        let (src, per_run) = (s.gacc.clone(), s.b * s.ncr);
        let g = self.reduce(&src, per_run, NSE)?;
        self.check_loop_limit()?;
        let off = se_offset(net)?;
        Ok(g.chunks(NSE)
            .map(|gr| {
                let mut out = vec![0.0; net.n_params()];
                for (o, &v) in out[off..off + NSE].iter_mut().zip(gr) {
                    *o = v as f64;
                }
                out
            })
            .collect())
    }

    /// An error when llvmpipe's loop limit cut the backward short (its results would be wrong).
    fn check_loop_limit(&mut self) -> Result<(), GpuError> {
        let buf = self.bufs()?.lcheck.clone();
        let raw = self.be.read_raw("maze loop check", &buf, 0, 4)?;
        if raw.iter().all(|&v| v == 0) {
            return Ok(());
        }
        self.be.write_raw(&buf, &[0u8; 4])?;
        Err(GpuError::Usage(format!(
            "{}: the adapter ended maze_propose_weigh_bwd's loops early (llvmpipe stops a \
             kernel's loops after {} iterations in all), so the gradient would be wrong; use \
             shorter backward chunks (GpuOptions::max_chunk_len), a hardware GPU or the CPU path",
            self.be.ctx.info.name,
            super::SOFTWARE_LOOP_LIMIT
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// lib/maze.wgsl's offsets (in vec4s) and sizes are the model's layout and this file's.
    #[test]
    fn kernel_constants_match_the_model_layout() {
        let net = MazeNet::new();
        let off = se_offset(&net).unwrap();
        assert_eq!(off, net.layout.get("se.fc0.w").unwrap().offset);
        let src = super::super::shaders::source("lib/maze.wgsl").unwrap();
        let konst = |name: &str| -> usize {
            let pre = format!("const {name}: u32 = ");
            let line = src.lines().find_map(|l| l.strip_prefix(&pre)).unwrap();
            line.trim_end_matches(';')
                .trim_end_matches('u')
                .parse()
                .unwrap()
        };
        let names = [
            "MZ_W0", "MZ_B0", "MZ_W1", "MZ_B1", "MZ_W2", "MZ_B2", "MZ_W3", "MZ_B3",
        ];
        for ((entry, floats), name) in SE_OFFSETS.iter().zip(names) {
            assert_eq!(4 * konst(name), *floats, "{entry} / {name}");
        }
        assert_eq!(konst("MZ_NSE"), NSE);
        assert_eq!(4 * konst("MZ_NORM"), NSE);
        assert_eq!(konst("MZ_ENC"), ENC);
        assert_eq!(4 * konst("MZ_NSP4"), NSP);
        // a layout the kernels were not written for is an error, not wrong numbers
        let mut other = net.clone();
        other.layout.entries.retain(|e| e.name != "se.fc2.b");
        assert!(se_offset(&other).is_err());
    }
}
