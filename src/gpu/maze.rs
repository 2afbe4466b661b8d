//! The maze model's kernels one step at a time (`MazeGpu`), for their stage-by-stage tests
//! against the CPU twin and `sdpf bench`'s maze stage rows: propose_weigh (the odometry motion
//! model with the bootstrap proposal's noise, the state features, the state encoder and the
//! cosine log-likelihood, shaders/maze_tape_propose.wgsl on one step's buffers, with the
//! cosines and state encodings written for the tests) and its backward from dL/dlog r (the
//! state encoder's parameter gradient and dL/do, shaders/maze_propose_weigh_bwd.wgsl). They are
//! the kernels the filter's passes run on `GpuBackend` with the tape on the device
//! (gpu::maze_tape).
//!
//! The kernels know the model only as plain data: a `MazeLayout` (the state encoder's layer
//! widths and the encodings' width), the state encoder's parameter slice and each run's
//! `PosNorm`. `MazeLayout::header` generates the kernels' widths and offsets as a WGSL header
//! (the "model_header" include of lib/maze.wgsl), so the kernels are compiled for the layout
//! `setup` is given.
//!
//! The caller uploads each step's observation encodings [B][enc] and reads back dL/do. The CPU
//! twin is the maze code itself (src/maze/filter_model.rs `propose_particle`, model.rs
//! `MazeNorm::features`, `MazeNet::encode_states`, `cosine_loglik` and their backwards);
//! tests/gpu/maze.rs compares them stage by stage. The draws are the CPU path's: Philox
//! stream 2 at (step, trajectory + traj0, particle), the first three normals of block 0.
//!
//! Run axis (`setup_runs`): R runs of one shape in shared buffers, trajectories run-major
//! (trajectory b is run b / B's): the parameter buffer holds R blocks (each run's state
//! encoder and normalisation, `sp_stride` bytes apart), the run table [R][4] each run's Philox
//! key and first trajectory, so a run draws the noise it draws alone; its backward chunks are
//! partitioned as alone and `reduce_grads` sums each run's in the same order, so each run's
//! outputs and gradient are bit for bit what it gets alone. Each stage is one dispatch per
//! run, recorded together, with the run's block bound as a uniform (P.run0 says which run):
//! llvmpipe reads a uniform at constant offsets once for all lanes, and two 44 KB blocks do not
//! fit one uniform binding, while the same reads from storage indexed by run made the
//! backward's compile 4x longer (278 s against 69 s on Mesa 25.0.7, `sdpf bench --compile`).
//!
//! Dispatches go through a `GpuBackend` without a model (its uniform ring, encoder and
//! read-backs); the gradient slices are reduced by reduce_grads_blocks and reduce_grads.
use super::backend::GpuBackend;
use super::context::Kernel;
use super::dispatch::{groups, Params};
use super::plan::{chunk_cap, gpart_len, traj_chunks};
use super::{GpuError, GpuOptions};
use crate::real::Real;
use std::sync::Arc;

pub use crate::model::device::{MazeLayout, PosNorm, LAYERS};

/// Inputs of one step of the stage, runs one after the other (R = 1 for a one-run stage):
/// trajectory rows are [R x B], run-major.
pub struct MazeStep<'a> {
    /// x_{t-1} [R x B][N][3] (t >= 1), or x_0 itself (t = 0).
    pub x_prev: &'a [f32],
    /// Ancestors [R x B][N] (t >= 1; ignored at t = 0), indices within the trajectory.
    pub anc: &'a [u32],
    /// The step's odometry [R x B][3].
    pub act: &'a [f32],
    /// The step's observation encodings [R x B][enc].
    pub oenc: &'a [f32],
}

impl MazeLayout {
    /// The kernels' constants (the "model_header" include of lib/maze.wgsl), in vec4s unless
    /// the name says floats: MZ_ENC (floats) and MZ_ENC4, MZ_O{k} each layer's outputs,
    /// MZ_W{k} / MZ_B{k} its weights' and bias's offsets, MZ_NSE the slice's floats, MZ_NORM
    /// the normalisation's offset and MZ_NSP4 a run's block.
    pub fn header(&self) -> String {
        let mut h = String::new();
        let mut c = |name: &str, v: usize| h.push_str(&format!("const {name}: u32 = {v}u;\n"));
        c("MZ_ENC", self.enc);
        c("MZ_ENC4", self.enc / 4);
        for (k, (w, b)) in self.offsets().into_iter().enumerate() {
            c(&format!("MZ_O{k}"), self.widths[k + 1] / 4);
            c(&format!("MZ_W{k}"), w / 4);
            c(&format!("MZ_B{k}"), b / 4);
        }
        c("MZ_NSE", self.nse());
        c("MZ_NORM", self.nse() / 4);
        c("MZ_NSP4", self.nsp() / 4);
        h
    }
}

/// The bindings of run r's dispatch: its parameter block of `nsp` floats (binding 1), then the
/// other buffers whole.
pub(super) fn run_bindings(
    bufs: &[wgpu::Buffer],
    r: usize,
    stride: u64,
    nsp: usize,
) -> Vec<wgpu::BufferBinding<'_>> {
    let mut v: Vec<wgpu::BufferBinding> =
        bufs.iter().map(|b| b.as_entire_buffer_binding()).collect();
    v[0] = wgpu::BufferBinding {
        buffer: &bufs[0],
        offset: r as u64 * stride,
        size: wgpu::BufferSize::new(4 * nsp as u64),
    };
    v
}

struct Bufs {
    /// The state encoder's layout.
    lay: MazeLayout,
    /// Runs, trajectories per run, particles per trajectory.
    r: usize,
    b: usize,
    n: usize,
    /// Chunks per trajectory and particles per chunk of the backward.
    ncr: usize,
    chunk: usize,
    /// R parameter blocks of `lay.nsp()` floats, `sp_stride` bytes apart (the uniform offset
    /// alignment).
    sp: wgpu::Buffer,
    sp_stride: u64,
    oenc: wgpu::Buffer,
    x_prev: wgpu::Buffer,
    anc: wgpu::Buffer,
    act: wgpu::Buffer,
    x: wgpu::Buffer,
    logr: wgpu::Buffer,
    /// The tape kernel's log W (u), its log W~ (zeros) and normalise's partials.
    lw: wgpu::Buffer,
    lwt: wgpu::Buffer,
    npart: wgpu::Buffer,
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

/// The maze stage's kernels and buffers for one shape (a state encoder's layout, R runs of B
/// trajectories of N particles).
pub struct MazeGpu {
    be: GpuBackend,
    opts: GpuOptions,
    /// The layout `fwd` and `bwd` are compiled for.
    lay: Option<MazeLayout>,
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

/// The maze kernels' plan for R runs of B trajectories of N particles of a state encoder laid
/// out as `lay` on `be`'s adapter: the backward's chunks per trajectory and particles per chunk
/// (each run partitioned as alone), and the stride in bytes of the runs' parameter blocks (the
/// uniform offset alignment). An error where a run's block exceeds the uniform binding or the
/// runs' gradient slices together one storage binding.
pub(super) fn maze_plan(
    be: &GpuBackend,
    lay: &MazeLayout,
    r: usize,
    b: usize,
    n: usize,
) -> Result<(usize, usize, u64), GpuError> {
    let (ctx, opts) = (&be.ctx, &be.opts);
    let nse = lay.nse();
    // a run's block is bound as a uniform (lib/maze.wgsl)
    let ulim = ctx.limits.max_uniform_buffer_binding_size;
    if 4 * lay.nsp() as u64 > ulim {
        return Err(GpuError::Usage(format!(
            "maze stage: a run's {} parameters exceed the adapter's {ulim}-byte uniform binding",
            lay.nsp()
        )));
    }
    let lim = ctx
        .limits
        .max_storage_buffer_binding_size
        .min(ctx.limits.max_buffer_size);
    let software = be.adapter_is_software() && !opts.hardware_shapes;
    let cap = chunk_cap(opts.max_chunk_len.or(opts.tuning.max_chunk_len), software);
    let (ncr, chunk) = traj_chunks(b, n, nse, cap, opts.max_chunks, lim);
    let nchunks = r * b * ncr;
    let need = 4 * (nchunks * nse) as u64;
    if need > lim {
        return Err(GpuError::Usage(format!(
            "maze stage: {r} runs' gradient slices ({nchunks} chunks of {nse} floats, {need} \
             bytes) exceed the adapter's {lim}-byte binding; use fewer runs side by side"
        )));
    }
    let align = u64::from(ctx.limits.min_uniform_buffer_offset_alignment).max(16);
    Ok((ncr, chunk, (4 * lay.nsp() as u64).div_ceil(align) * align))
}

/// R runs' parameter blocks as the kernels bind them (`sp`, `stride` floats apart): each run's
/// state-encoder slice (`nse` floats), then (position mean x, y, position scale,
/// log-likelihood scale). An error names a run whose slice has another length, whose values
/// are not finite or whose position scale is not positive.
pub(super) fn param_blocks(
    slices: &[&[f32]],
    norms: &[PosNorm],
    scales: &[f32],
    nse: usize,
    stride: usize,
) -> Result<Vec<f32>, String> {
    let mut v: Vec<f32> = Vec::with_capacity(slices.len() * stride);
    for (r, ((se, norm), &k)) in slices.iter().zip(norms).zip(scales).enumerate() {
        v.resize(r * stride, 0.0);
        if se.len() != nse {
            return Err(format!(
                "run {r}'s parameter slice holds {} values, expected {nse}",
                se.len()
            ));
        }
        let v0 = v.len();
        v.extend(*se);
        v.extend([norm.mean[0], norm.mean[1], norm.scale, k]);
        if let Some(i) = v[v0..].iter().position(|x| !x.is_finite()) {
            return Err(format!(
                "run {r}'s state encoder parameters and normalisation[{i}] is {}, not a finite \
                 number",
                v[v0 + i]
            ));
        }
        if norm.scale <= 0.0 {
            return Err(format!(
                "run {r}'s position scale must be positive, got {}",
                norm.scale
            ));
        }
    }
    Ok(v)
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
            lay: None,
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

    /// Buffers for B trajectories of N particles of a state encoder laid out as `lay` (kept
    /// when the shape is unchanged): one run.
    pub fn setup(&mut self, lay: &MazeLayout, b: usize, n: usize) -> Result<(), GpuError> {
        self.setup_runs(lay, 1, b, n)
    }

    /// Buffers for R runs of B trajectories of N particles each of a state encoder laid out as
    /// `lay` (kept when the shape is unchanged; the kernels compiled again for another layout).
    /// Each run's backward chunks are partitioned as alone, so the runs' gradient slices
    /// together must fit one binding.
    pub fn setup_runs(
        &mut self,
        lay: &MazeLayout,
        r: usize,
        b: usize,
        n: usize,
    ) -> Result<(), GpuError> {
        if r == 0 || b == 0 || n == 0 {
            return Err(GpuError::Usage(format!(
                "maze stage: needs at least one run, one trajectory and one particle, got \
                 R = {r}, B = {b}, N = {n}"
            )));
        }
        lay.check().map_err(GpuError::Usage)?;
        if self
            .bufs
            .as_ref()
            .is_some_and(|s| s.lay == *lay && s.r == r && s.b == b && s.n == n)
        {
            return Ok(());
        }
        self.bufs = None;
        if self.lay != Some(*lay) {
            (self.fwd, self.bwd) = (None, None);
            self.lay = Some(*lay);
        }
        let (ncr, chunk, sp_stride) = maze_plan(&self.be, lay, r, b, n)?;
        let ctx = self.be.ctx.clone();
        let (nse, enc) = (lay.nse(), lay.enc);
        if self.fwd.is_none() {
            self.fwd = Some(ctx.kernel("maze_tape_propose", &lay.header(), "", 13)?);
        }
        let nchunks = r * b * ncr;
        let bn = r * b * n;
        let rb = r * b;
        let f = |n: usize| 4 * n as u64;
        let gp = gpart_len(nchunks, r, nse).max(gpart_len(nchunks, rb, enc));
        let s = Bufs {
            lay: *lay,
            r,
            b,
            n,
            ncr,
            chunk,
            sp: ctx.params_buffer(r as u64 * sp_stride)?,
            sp_stride,
            oenc: ctx.storage("maze oenc", f(rb * enc))?,
            x_prev: ctx.storage("maze x_prev", f(bn * 3))?,
            anc: ctx.storage("maze anc", f(bn))?,
            act: ctx.storage("maze act", f(rb * 3))?,
            x: ctx.storage("maze x", f(bn * 3))?,
            logr: ctx.storage("maze logr", f(bn))?,
            lw: ctx.storage("maze log W", f(bn))?,
            lwt: ctx.storage("maze log W~", f(bn))?,
            npart: ctx.storage("maze normalise partials", f(bn * 6))?,
            cos: ctx.storage("maze cos", f(bn))?,
            senc: ctx.storage("maze senc", f(bn * enc))?,
            glogr: ctx.storage("maze glogr", f(bn))?,
            gacc: ctx.storage("maze gacc", f(nchunks * nse))?,
            goacc: ctx.storage("maze goacc", f(nchunks * enc))?,
            gpart: ctx.storage("maze gpart", f(gp))?,
            grads: ctx.storage("maze grads", f((r * nse).max(rb * enc)))?,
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
        self.be.clear(&s.lwt, 0, None);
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

    /// Upload the state encoder's parameters `se` (the slice `MazeLayout` describes) and the
    /// feature normalisation of a one-run shape.
    pub fn set_params<F: Real>(&mut self, se: &[F], norm: PosNorm) -> Result<(), GpuError> {
        self.set_params_runs(&[se], &[norm])
    }

    /// Upload each run's state-encoder parameters `ses[r]` and feature normalisation
    /// `norms[r]` into the run's block.
    pub fn set_params_runs<F: Real>(
        &mut self,
        ses: &[&[F]],
        norms: &[PosNorm],
    ) -> Result<(), GpuError> {
        let s = self.bufs()?;
        let (nr, nse) = (s.r, s.lay.nse());
        need_len("the parameter slices (one per run)", ses.len(), nr)?;
        need_len("the normalisations (one per run)", norms.len(), nr)?;
        let stride = s.sp_stride as usize / 4;
        let ses32: Vec<Vec<f32>> = ses
            .iter()
            .map(|se| se.iter().map(|x| x.to64() as f32).collect())
            .collect();
        let slices: Vec<&[f32]> = ses32.iter().map(|v| &v[..]).collect();
        // the log-likelihood unscaled
        let v = param_blocks(&slices, norms, &vec![1.0; nr], nse, stride)
            .map_err(|e| GpuError::Usage(format!("maze stage: {e}")))?;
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
        need_len("the observation encodings", inp.oenc.len(), rb * s.lay.enc)?;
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
            tab.extend([seed as u32, (seed >> 32) as u32, 0, t0]);
        }
        let (stride, nsp) = (s.sp_stride, s.lay.nsp());
        // the tape's kernel (maze_tape_propose.wgsl) on one step's rows: P.b = 0 indexes the
        // per-step buffers by trajectory alone; log W~ is zero, so log W holds log r
        let bufs = [
            s.sp.clone(),
            s.oenc.clone(),
            s.x_prev.clone(),
            s.anc.clone(),
            s.act.clone(),
            s.x.clone(),
            s.lw.clone(),
            s.lwt.clone(),
            s.npart.clone(),
            s.logr.clone(),
            s.runs.clone(),
            s.cos.clone(),
            s.senc.clone(),
        ];
        self.be
            .write_raw(&bufs[1], bytemuck::cast_slice(inp.oenc))?;
        self.be
            .write_raw(&bufs[2], bytemuck::cast_slice(inp.x_prev))?;
        if t > 0 {
            self.be.write_raw(&bufs[3], bytemuck::cast_slice(inp.anc))?;
        } else {
            // step 0 keeps each particle: its own ancestor
            let own: Vec<u32> = (0..rb * n).map(|g| (g % n) as u32).collect();
            self.be.write_raw(&bufs[3], bytemuck::cast_slice(&own))?;
        }
        self.be.write_raw(&bufs[4], bytemuck::cast_slice(inp.act))?;
        self.be.write_raw(&bufs[10], bytemuck::cast_slice(&tab))?;
        // the keys and trajectory offsets are per run (the run table); P.traj0 stays 0
        let fwd = self.fwd.clone().expect("setup compiles the forward");
        let p = Params {
            n: n as u32,
            t: t as u32 + 1,
            br: b as u32,
            want: 1 | (keep_enc as u32) << 1,
            probe: 2,
            ..Default::default()
        };
        for r in 0..nr {
            let p = Params {
                run0: r as u32,
                ..p
            };
            let bound = run_bindings(&bufs, r, stride, nsp);
            self.be
                .dispatch_bound(&fwd, "maze_tape_propose", p, &bound, groups(b * n))?;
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

    /// The state encodings [R x B][N][enc] (written by a propose_weigh with `keep_enc`).
    pub fn read_enc(&mut self) -> Result<Vec<f32>, GpuError> {
        let s = self.bufs()?;
        let (buf, len) = (s.senc.clone(), s.r * s.b * s.n * s.lay.enc);
        self.read("maze state encodings", &buf, len)
    }

    /// Upload step t's particles x_t [R x B][N][3] and observation encodings [R x B][enc] for a
    /// backward of a step other than the last propose_weigh's (the host keeps the tape).
    pub fn load_step(&mut self, x: &[f32], oenc: &[f32]) -> Result<(), GpuError> {
        let s = self.bufs()?;
        need_len("x_t", x.len(), s.r * s.b * s.n * 3)?;
        need_len(
            "the observation encodings",
            oenc.len(),
            s.r * s.b * s.lay.enc,
        )?;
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
        let header = s.lay.header();
        let k = match &self.bwd {
            Some(k) => k.clone(),
            None => {
                let k = self
                    .be
                    .ctx
                    .kernel("maze_propose_weigh_bwd", &header, "", 7)?;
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
        let (nr, stride, nsp) = (s.r, s.sp_stride, s.lay.nsp());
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
            let bound = run_bindings(&bufs, r, stride, nsp);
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

    /// dL/do [R x B][enc] of the last propose_weigh_bwd (llvmpipe's loop limit is checked by
    /// `read_grads`, for the whole backward).
    pub fn read_go(&mut self) -> Result<Vec<f32>, GpuError> {
        let s = self.bufs()?;
        let (src, ncr, enc) = (s.goacc.clone(), s.ncr, s.lay.enc);
        self.reduce(&src, ncr, enc)
    }

    /// The state encoder's gradient (the parameter slice's) accumulated since
    /// `begin_backward` of a one-run shape.
    pub fn read_grads(&mut self) -> Result<Vec<f32>, GpuError> {
        let nr = self.bufs()?.r;
        if nr != 1 {
            return Err(GpuError::Usage(format!(
                "maze stage: read_grads reads one run's gradient and the stage holds {nr} runs; \
                 use read_grads_runs"
            )));
        }
        Ok(self.read_grads_runs()?.pop().unwrap())
    }

    /// Each run's state-encoder gradient (of its parameter slice) accumulated since
    /// `begin_backward`: its own chunks, summed in the order it sums them alone.
    pub fn read_grads_runs(&mut self) -> Result<Vec<Vec<f32>>, GpuError> {
        let s = self.bufs()?;
        let (src, per_run, nse) = (s.gacc.clone(), s.b * s.ncr, s.lay.nse());
        let g = self.reduce(&src, per_run, nse)?;
        self.check_loop_limit()?;
        Ok(g.chunks(nse).map(<[f32]>::to_vec).collect())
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

    /// The state encoder of the maze DPF (src/maze/dpf.rs checks its model against it).
    const REFERENCE: MazeLayout = MazeLayout {
        widths: [4, 16, 32, 64, 128],
        enc: 128,
    };

    /// The header's constant `name` (a u32).
    fn konst(header: &str, name: &str) -> usize {
        let pre = format!("const {name}: u32 = ");
        let line = header.lines().find_map(|l| l.strip_prefix(&pre));
        let line = line.unwrap_or_else(|| panic!("no {name} in the header"));
        line.trim_end_matches(';')
            .trim_end_matches('u')
            .parse()
            .unwrap()
    }

    /// The slice holds each layer's weights [out][in] then its bias, layer after layer.
    #[test]
    fn layout_offsets_are_contiguous_layers() {
        assert_eq!(
            REFERENCE.offsets(),
            [(0, 64), (80, 592), (624, 2672), (2736, 10928)]
        );
        assert_eq!(REFERENCE.nse(), 11056);
        let other = MazeLayout {
            widths: [4, 8, 12, 4, 20],
            enc: 20,
        };
        assert_eq!(
            other.offsets(),
            [(0, 32), (40, 136), (148, 196), (200, 280)]
        );
        assert_eq!(other.nse(), 300);
    }

    /// The generated header's offsets (in vec4s), widths and sizes are the description's.
    #[test]
    fn header_constants_are_the_layout() {
        for lay in [
            REFERENCE,
            MazeLayout {
                widths: [4, 8, 12, 4, 20],
                enc: 20,
            },
        ] {
            lay.check().unwrap();
            let h = lay.header();
            for (k, (w, b)) in lay.offsets().into_iter().enumerate() {
                assert_eq!(4 * konst(&h, &format!("MZ_W{k}")), w, "{lay:?} layer {k}");
                assert_eq!(4 * konst(&h, &format!("MZ_B{k}")), b, "{lay:?} layer {k}");
                assert_eq!(4 * konst(&h, &format!("MZ_O{k}")), lay.widths[k + 1]);
            }
            assert_eq!(konst(&h, "MZ_NSE"), lay.nse());
            assert_eq!(4 * konst(&h, "MZ_NORM"), lay.nse());
            assert_eq!(4 * konst(&h, "MZ_NSP4"), lay.nse() + 4);
            assert_eq!(konst(&h, "MZ_ENC"), lay.enc);
            assert_eq!(4 * konst(&h, "MZ_ENC4"), lay.enc);
        }
    }

    /// A layout the kernels cannot address is an error, not wrong numbers.
    #[test]
    fn layouts_the_kernels_cannot_run_are_errors() {
        let bad = [
            ([3, 16, 32, 64, 128], 128),
            ([4, 16, 32, 64, 128], 64),
            ([4, 18, 32, 64, 128], 128),
            ([4, 16, 0, 64, 128], 128),
        ];
        for (widths, enc) in bad {
            let lay = MazeLayout { widths, enc };
            assert!(lay.check().is_err(), "{lay:?}");
        }
    }
}
