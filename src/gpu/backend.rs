//! `GpuBackend`: the filter stages as WGSL kernels, batched over trajectories x particles, f32 on
//! the device and f64 only at the `Backend` interface. The tape matches the CPU backend's
//! (particles [T+1][B][N][d], log W, log W~, ancestors, flags, log Zhat, estimates), held as one
//! buffer per step so no binding grows with T. Stage calls only record dispatches; the forward
//! is submitted when its results are read (`read_forward`), the backward when the gradient is.
//!
//! Run axis (`setup_runs`): R runs of one model shape side by side, trajectories run-major
//! (trajectory b is run b / B_r's). The parameter buffer holds [R][NP] (kernels read run r's at
//! r * NP), the prior buffer [R][2d], and a run table [R][4] each run's Philox key and PL
//! coefficient; every draw uses the run's key and its own trajectory index, so a run draws the
//! noise it draws alone. Backward chunks never straddle runs (run r owns chunks
//! [r * ncr, (r + 1) * ncr), partitioned as alone) and `reduce_grads` sums each run's chunks in
//! order into grads [R][NP]. One run is the plain `setup`.
//!
//! This file holds `GpuBackend`, its setup (`setup_impl`: header, chunking, kernels, tape,
//! uploads) and its `Backend` impl, the stage calls. The rest of the GPU driver is split by
//! concern: the WGSL header in `header`, memory and work planning in `plan`, the tape's
//! buffers in `tape`, recording and submitting dispatches in `dispatch`. Their public items
//! are re-exported here.
use super::context::{GpuContext, Kernel};
use super::dispatch::{groups, Params, Profiler, SLOT, SLOTS};
use super::header::{model_header, shape_header, ShapeConsts, NF_IMPL};
use super::plan::{chunk_cap, gpu_bytes, run_chunks, trajectory_workgroup, SG_CHUNK_ALIGN};
use super::tape::{ShapeKey, Tape};
use super::{GpuError, GpuOptions};
use crate::filter::{
    Backend, FilterConfig, FilterError, ForwardOut, Prior, Problem, Result, Run, Runs,
};
use crate::model::Model;
use std::sync::Arc;

pub use super::header::grad_layout;
pub use super::plan::{
    gpu_buffer_bytes, gpu_buffer_bytes_at, gpu_forward_bytes, propose_ppt, resample_bwd_block,
    trajectory_loop_bound, REDUCE_BLOCK, SOFTWARE_CHUNK_LEN, SOFTWARE_LOOP_LIMIT,
};
pub use super::tape::Field;

/// Storage buffers of propose_resample_bwd (GL adapters may allow as few as 16 per stage).
const FUSED_BWD_STORAGE: u32 = 15;

/// The compiled stage kernels of one shape (`ShapeKey`).
pub(super) struct Kernels {
    /// The model's init_particles and propose_weigh (a custom model's are its own,
    /// gpu::maze_tape).
    init: Option<Arc<Kernel>>,
    resample: Arc<Kernel>,
    propose: Option<Arc<Kernel>>,
    normalise: Arc<Kernel>,
    normalise_bwd: Arc<Kernel>,
    /// Compiled on first use (`lazy_kernel`): a forward alone never needs them. The known
    /// model's one-kernel propose_weigh_bwd (where not fused).
    propose_bwd: std::sync::OnceLock<Arc<Kernel>>,
    /// The NF-DPF's propose_weigh_bwd in two halves (propose_weigh_bwd_dens.wgsl,
    /// propose_weigh_bwd_draw.wgsl): llvmpipe on Mesa 25 took 74-81 s to compile the one
    /// kernel at d = 10, and takes about 36 s and 17 s over the halves.
    propose_bwd_dens: std::sync::OnceLock<Arc<Kernel>>,
    propose_bwd_draw: std::sync::OnceLock<Arc<Kernel>>,
    resample_bwd_sum: Arc<Kernel>,
    resample_bwd: Arc<Kernel>,
    resample_bwd_tail: Arc<Kernel>,
    /// propose_weigh_bwd, resample_bwd_sum and resample_bwd in one (models without parameters,
    /// unless GpuOptions::separate_backward).
    fused_bwd: Option<Arc<Kernel>>,
    /// Compiled on first use, as propose_bwd.
    loss_pl: std::sync::OnceLock<Arc<Kernel>>,
    reduce_blocks: Arc<Kernel>,
    reduce: Arc<Kernel>,
}

/// What `setup` establishes: the shape, its chunking, the run keys, the tape and the kernels.
pub(super) struct State {
    pub(super) shape: ShapeKey,
    pub(super) d: usize,
    /// Gradient slots per chunk and run (grad_layout's len); parameter p's is gslot[p].
    np: usize,
    gslot: Vec<usize>,
    nchunks: usize,
    chunk: usize,
    /// Trajectories per run.
    pub(super) br: usize,
    /// Filter keys of the runs (loss_pl rewrites the run table with its coefficients).
    pub(super) seeds: Vec<u64>,
    pub(super) cfg: FilterConfig,
    pub(super) base: Params,
    pub(super) tape: Tape,
    k: Kernels,
    /// With the fused backward: the step whose propose_weigh_bwd waits for its resample_bwd.
    pending_bwd: Option<usize>,
}

/// Raw Philox words and Box-Muller normals of one address.
pub type ProbeOut = ([u32; 4], [f32; 4]);

pub struct GpuBackend {
    pub(super) ctx: Arc<GpuContext>,
    pub(super) opts: GpuOptions,
    pub(super) st: Option<State>,
    /// A custom model's stage and device buffers (gpu::maze_tape).
    pub(super) custom: Option<super::custom::CustomPass>,
    pub(super) enc: Option<wgpu::CommandEncoder>,
    pub(super) ring: Vec<u8>,
    pub(super) slots_used: usize,
    pub(super) ubuf: wgpu::Buffer,
    pub(super) prof: Option<Profiler>,
    /// Index of this pass's first trajectory in the whole problem (RNG addresses).
    pub(super) traj0: usize,
    /// `Backend::set_traj_base`: added to every pass's trajectory numbering.
    pub(super) traj_base: usize,
    /// Whether the next setups keep the tape (`Backend::set_keep_tape`).
    pub(super) keep_tape: bool,
    /// `Backend::set_grad_window` (0: the whole chain).
    grad_window: usize,
}

impl GpuBackend {
    /// A backend on the adapter the options choose (Vulkan first, then GL).
    pub fn new(opts: &GpuOptions) -> std::result::Result<GpuBackend, GpuError> {
        let ctx = GpuContext::get(opts)?;
        let ubuf = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("params"),
            size: (SLOT * SLOTS) as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let prof = (opts.profile && ctx.has_timestamps()).then(|| Profiler::new(&ctx));
        Ok(GpuBackend {
            ctx,
            opts: opts.clone(),
            st: None,
            custom: None,
            enc: None,
            ring: vec![0u8; SLOT * SLOTS],
            slots_used: 0,
            ubuf,
            prof,
            traj0: 0,
            traj_base: 0,
            keep_tape: true,
            grad_window: 0,
        })
    }

    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    /// propose_weigh_bwd or loss_pl of the current shape, compiled on first use.
    fn lazy_kernel(&self, stage: &'static str) -> Result<Arc<Kernel>> {
        let st = self.st()?;
        let (cell, n_storage) = match stage {
            "propose_weigh_bwd" => (&st.k.propose_bwd, 14),
            "propose_weigh_bwd_dens" => (&st.k.propose_bwd_dens, 14),
            "propose_weigh_bwd_draw" => (&st.k.propose_bwd_draw, 14),
            "loss_pl" => (&st.k.loss_pl, 10),
            _ => unreachable!("no lazy kernel {stage}"),
        };
        if let Some(k) = cell.get() {
            return Ok(k.clone());
        }
        let k = self
            .ctx
            .kernel(stage, &st.shape.header, st.shape.model_impl, n_storage)?;
        Ok(cell.get_or_init(|| k).clone())
    }

    pub(super) fn st(&self) -> Result<&State> {
        self.st
            .as_ref()
            .ok_or_else(|| FilterError::Backend("GPU backend: setup() first".into()))
    }

    /// The backward of propose_weigh and resample at step t in one kernel, then resample_bwd's
    /// tail (models without parameters; propose_weigh_bwd(t) only marked the step).
    fn propose_resample_bwd(&mut self, t: usize) -> Result<()> {
        let st = self
            .st
            .as_mut()
            .ok_or_else(|| FilterError::Backend("resample_bwd before setup".into()))?;
        if st.pending_bwd.take() != Some(t) {
            return Err(FilterError::Backend(format!(
                "resample_bwd({t}) without propose_weigh_bwd({t}) just before it (the fused \
                 backward runs both in resample_bwd)"
            )));
        }
        let st = self.st()?;
        let tp = &st.tape;
        let kf = st.k.fused_bwd.clone().expect("fused backward kernel");
        let bufs = [
            tp.obs.clone(),
            tp.x[t - 1].clone(),
            tp.anc[t - 1].clone(),
            tp.x[t].clone(),
            tp.dx.clone(),
            tp.lw[t].clone(),
            tp.dlw.clone(),
            tp.ncoef.clone(),
            tp.lw[t - 1].clone(),
            tp.lwt[t - 1].clone(),
            tp.flags.clone(),
            tp.dx_prev.clone(),
            tp.dlw_prev.clone(),
            tp.rbblk.clone(),
            tp.rbidx.clone(),
        ];
        let blocks = st.shape.b * st.shape.n.div_ceil(st.shape.rbp);
        let p = self.params(t);
        self.dispatch(
            &kf,
            "propose_resample_bwd",
            p,
            &bufs.each_ref(),
            groups(blocks),
        )?;
        self.resample_bwd_finish(t)
    }

    /// The last kernel of the resample backward at step t (the ranges that run past their
    /// block), after resample_bwd or propose_resample_bwd; then dL/dx_{t-1} and dL/dlog W_{t-1}
    /// become the current adjoints.
    fn resample_bwd_finish(&mut self, t: usize) -> Result<()> {
        let st = self.st()?;
        let tp = &st.tape;
        let kt = st.k.resample_bwd_tail.clone();
        let bufs = [
            tp.lw[t - 1].clone(),
            tp.flags.clone(),
            tp.dx_prev.clone(),
            tp.dlw_prev.clone(),
            tp.rbblk.clone(),
            tp.rbidx.clone(),
        ];
        let blocks = st.shape.b * st.shape.n.div_ceil(st.shape.rbp);
        let p = self.params(t);
        self.dispatch(
            &kt,
            "resample_bwd_tail",
            p,
            &bufs.each_ref(),
            groups(blocks),
        )?;
        let tp = &mut self.st.as_mut().unwrap().tape;
        std::mem::swap(&mut tp.dx, &mut tp.dx_prev);
        std::mem::swap(&mut tp.dlw, &mut tp.dlw_prev);
        // truncated backpropagation through time (`Backend::set_grad_window`), as on the CPU
        if self.grad_window > 0 && (t - 1).is_multiple_of(self.grad_window) {
            let dx = tp.dx.clone();
            self.clear(&dx, 0, None);
        }
        Ok(())
    }

    /// An error when a kernel found llvmpipe's loop limit had cut it short (its results would
    /// be wrong); the flag is cleared. Only software adapters have the limit, so a hardware
    /// GPU skips the readback.
    pub(super) fn check_loop_limit(&mut self) -> Result<()> {
        if !self.adapter_is_software() {
            return Ok(());
        }
        let buf = self.st()?.tape.lcheck.clone();
        let raw = self.read_raw("loop check", &buf, 0, 4)?;
        let bits = u32::from_le_bytes([raw[0], raw[1], raw[2], raw[3]]);
        if bits == 0 {
            return Ok(());
        }
        self.write_raw(&buf, &[0u8; 4])?;
        let stages: Vec<&str> = [
            (1, "propose_weigh"),
            (2, "propose_weigh_bwd"),
            (4, "loss_pl"),
        ]
        .iter()
        .filter(|(b, _)| bits & b != 0)
        .map(|(_, s)| *s)
        .collect();
        Err(FilterError::Backend(format!(
            "{}: the adapter ended the loops of {} early (llvmpipe stops a kernel's loops after \
             {SOFTWARE_LOOP_LIMIT} iterations in all, and this model's flows need more per \
             thread), so the results would be wrong; use narrower flows, a hardware GPU or \
             --backend cpu",
            self.ctx.info.name,
            stages.join(", ")
        )))
    }

    /// The gradient reductions (reduce_grads_blocks, reduce_grads) of the current shape.
    pub(super) fn reduce_kernels(&self) -> Result<(Arc<Kernel>, Arc<Kernel>)> {
        let st = self.st()?;
        Ok((st.k.reduce_blocks.clone(), st.k.reduce.clone()))
    }

    /// Most particles per backward chunk (`plan::chunk_cap`).
    fn chunk_cap(&self) -> usize {
        chunk_cap(
            self.opts.max_chunk_len.or(self.opts.tuning.max_chunk_len),
            self.adapter_is_software(),
        )
    }

    /// Whether the adapter runs on the CPU (lavapipe, llvmpipe).
    pub fn adapter_is_software(&self) -> bool {
        self.ctx.info.device_type == wgpu::DeviceType::Cpu
    }

    /// The chunked-backward partition: (chunks, particles per chunk).
    pub fn chunks(&self) -> Option<(usize, usize)> {
        self.st.as_ref().map(|s| (s.nchunks, s.chunk))
    }

    /// Philox raw words and Box-Muller normals on the device for addresses
    /// (stream, block, step, traj, particle), to compare with `crate::rng`.
    pub fn philox_probe(
        &mut self,
        seed: u64,
        addrs: &[[u32; 5]],
    ) -> std::result::Result<Vec<ProbeOut>, GpuError> {
        self.philox_probe_with(seed, addrs, self.ctx.has_int64())
    }

    /// Whether the device runs Philox with u64 products (else 16-bit halves).
    pub fn has_int64(&self) -> bool {
        self.ctx.has_int64()
    }

    /// `philox_probe` with the wide multiply chosen: u64 (`int64`, needs `has_int64`) or
    /// 16-bit halves, so both versions are tested where the adapter has both.
    pub fn philox_probe_with(
        &mut self,
        seed: u64,
        addrs: &[[u32; 5]],
        int64: bool,
    ) -> std::result::Result<Vec<ProbeOut>, GpuError> {
        let k = self.ctx.kernel_with("philox_test", "", "", 2, int64)?;
        let flat: Vec<u32> = addrs.iter().flatten().cloned().collect();
        let a = self.ctx.storage("addr", 4 * flat.len() as u64)?;
        let out = self.ctx.storage("out", 32 * addrs.len() as u64)?;
        self.write_raw(&a, bytemuck::cast_slice(&flat))?;
        let p = Params {
            key0: seed as u32,
            key1: (seed >> 32) as u32,
            count: addrs.len() as u32,
            ..Default::default()
        };
        self.dispatch(&k, "philox_test", p, &[&a, &out], groups(addrs.len()))?;
        let raw = self.read_raw("philox", &out, 0, 32 * addrs.len() as u64)?;
        let w: &[u32] = bytemuck::cast_slice(&raw);
        Ok(w.chunks(8)
            .map(|c| {
                (
                    [c[0], c[1], c[2], c[3]],
                    [
                        f32::from_bits(c[4]),
                        f32::from_bits(c[5]),
                        f32::from_bits(c[6]),
                        f32::from_bits(c[7]),
                    ],
                )
            })
            .collect())
    }

    /// Allocate (or reuse) the tape for `runs.len()` runs of `br` trajectories each and upload
    /// their parameters ([R][NP]; the known model's constants once), observations, priors
    /// ([R][2d]) and keys. One run is the plain `setup`.
    fn setup_impl(
        &mut self,
        model: &Model,
        br: usize,
        t_len: usize,
        cfg: &FilterConfig,
        runs: &[Run],
    ) -> Result<()> {
        if let Model::Custom(c) = model {
            return self.setup_custom(c, model, br, t_len, cfg, runs);
        }
        self.custom = None;
        let (d, m) = (model.d(), model.m());
        let nr = runs.len();
        let b = nr * br;
        // the GPU's gradient slots (padded weight rows), computed once for the header, the
        // generated backward and the read-back
        let gl = grad_layout(model);
        let (model_h, model_impl, mut pvals, gen) = model_header(model, runs[0].params, &gl);
        let rwg = trajectory_workgroup(
            &self.ctx.info,
            self.opts.trajectory_workgroup,
            self.opts.tuning.trajectory_workgroup,
            cfg.n,
            cfg.alpha,
        )?;
        // from here on `np` counts the GPU's gradient slots per chunk, which the parameters
        // map into when the gradient is read back
        let np = gl.len;
        let software = self.adapter_is_software() && !self.opts.hardware_shapes;
        // SDPF_GPU_PPT overrides (tuning)
        let ppt = self
            .opts
            .tuning
            .propose_ppt
            .unwrap_or_else(|| propose_ppt(software, np));
        let rbp = resample_bwd_block(software, cfg.n);
        if np > 0 {
            for run in &runs[1..] {
                pvals.extend(run.params.iter().map(|&v| v as f32));
            }
        }
        // the parameters as a uniform where they fit one binding (lib/params); SDPF_GPU_PAR_STORAGE
        // keeps them in storage (A/B)
        let par_words = pvals.len();
        let par_uniform = np > 0
            && (par_words.div_ceil(4) * 16) as u64
                <= self.ctx.limits.max_uniform_buffer_binding_size
            && !self.opts.tuning.params_in_storage;
        // One run's uniform holds exactly its parameters. Several runs' uniform is declared at
        // 64 KiB (or the binding limit) whatever their count, so the kernels' text, and with it
        // the driver's compile, is one for every run count that fits.
        let npv_exact = par_words.div_ceil(4).max(1);
        let npv = if nr > 1 && par_uniform {
            let cap = self.ctx.limits.max_uniform_buffer_binding_size.min(65536) / 16;
            npv_exact.max(cap as usize)
        } else {
            npv_exact
        };
        // the backward's gradient updates summed over subgroups (lib/gacc_sg.wgsl): by
        // default on hardware GPUs that have them
        let sg_grads = np > 0
            && match self.opts.subgroup_grads {
                Some(true) if !self.ctx.has_subgroups() => {
                    return Err(FilterError::Backend(format!(
                        "subgroup gradient sums were asked for, but {} has no subgroup operations",
                        self.ctx.summary()
                    )))
                }
                Some(on) => on,
                // SDPF_GPU_SG_GRADS=0/1 overrides the default (A/B timing)
                None => match self.opts.tuning.subgroup_grads {
                    Some(on) => on && self.ctx.has_subgroups(),
                    None => !self.adapter_is_software() && self.ctx.has_subgroups(),
                },
            };
        let consts = ShapeConsts {
            rwg,
            ppt,
            rbp,
            par_uniform,
            npv,
            one_run: nr == 1,
            sg_grads,
        };
        let header = shape_header(model_h, &gen, &consts);
        let shape = ShapeKey {
            r: nr,
            b,
            n: cfg.n,
            t: t_len,
            header: header.clone(),
            model_impl,
            ppt,
            rbp,
            taped: self.keep_tape,
        };
        let lim = self
            .ctx
            .limits
            .max_storage_buffer_binding_size
            .min(self.ctx.limits.max_buffer_size);
        let (ncr, chunk) = run_chunks(
            br * cfg.n,
            nr,
            np,
            self.chunk_cap(),
            self.opts.max_chunks,
            lim,
        );
        let ncr = if sg_grads {
            ncr.next_multiple_of(SG_CHUNK_ALIGN)
        } else {
            ncr
        };
        let nchunks = nr * ncr;
        let mut prior_kind = None;
        let mut prior_vals: Vec<f32> = Vec::with_capacity(nr * 2 * d);
        for (r, run) in runs.iter().enumerate() {
            let (kind, vals): (u32, Vec<f32>) = match &run.prior {
                Prior::Gaussian { mean, std } => (
                    0,
                    mean.iter().chain(std.iter()).map(|&v| v as f32).collect(),
                ),
                Prior::Uniform { lo, hi } => (
                    1,
                    lo.iter()
                        .map(|&v| v as f32)
                        .chain(lo.iter().zip(hi).map(|(l, h)| (h - l) as f32))
                        .collect(),
                ),
            };
            if *prior_kind.get_or_insert(kind) != kind {
                return Err(FilterError::Input(format!(
                    "run {r}: its prior is of another kind than run 0's (the run axis needs one kind)"
                )));
            }
            prior_vals.extend(vals);
        }
        // a forward-only pass runs on a kept tape of its shape (no reallocation between the
        // validation and training passes of one shape)
        let reuse = self.st.as_ref().is_some_and(|s| {
            s.shape == shape
                || (!shape.taped
                    && s.shape
                        == ShapeKey {
                            taped: true,
                            ..shape.clone()
                        })
        });
        if !reuse {
            self.st = None;
            let k = |name: &str, ns: u32| self.ctx.kernel(name, &header, model_impl, ns);
            let kernels = Kernels {
                init: Some(k("init_particles", 4)?),
                propose: Some(k("propose_weigh", 10)?),
                fused_bwd: if np == 0
                    && !self.opts.separate_backward
                    && self.ctx.limits.max_storage_buffers_per_shader_stage >= FUSED_BWD_STORAGE
                {
                    Some(k("propose_resample_bwd", FUSED_BWD_STORAGE)?)
                } else {
                    None
                },
                ..self.stage_kernels(&header, model_impl)?
            };
            // a uniform binding is as long as its declared array (NPV vec4s)
            let pbuf_len = if par_uniform { npv * 4 } else { pvals.len() };
            let tape = self.alloc(&shape, d, m, np, nchunks, pbuf_len, prior_vals.len())?;
            self.st = Some(State {
                shape: shape.clone(),
                d,
                np,
                gslot: gl.slot,
                nchunks,
                chunk,
                br,
                seeds: vec![],
                cfg: cfg.clone(),
                base: Params::default(),
                tape,
                k: kernels,
                pending_bwd: None,
            });
            self.touch_tape()?;
        }
        let base = self.pass_params(cfg, b, br, d, m, t_len, nchunks);
        let st = self.st.as_mut().unwrap();
        st.cfg = cfg.clone();
        st.seeds = runs.iter().map(|r| r.seed).collect();
        st.base = Params {
            chunk: chunk as u32,
            np: np as u32,
            prior_kind: prior_kind.unwrap_or(0),
            ncr: ncr as u32,
            ..base
        };
        let (pb, prb) = (st.tape.pbuf.clone(), st.tape.prior.clone());
        let ob = st.tape.obs.clone();
        if self.opts.fill_garbage {
            self.fill_garbage()?;
        }
        self.write_raw(&pb, bytemuck::cast_slice(&pvals))?;
        let obs: Vec<f32> = runs.iter().flat_map(|r| r.obs.iter().copied()).collect();
        self.write_raw(&ob, bytemuck::cast_slice(&obs))?;
        self.write_raw(&prb, bytemuck::cast_slice(&prior_vals))?;
        let lc = self.st.as_ref().unwrap().tape.lcheck.clone();
        self.write_raw(&lc, &[0u8; 4])?;
        self.write_run_table(&vec![0.0; nr])?;
        Ok(())
    }

    /// The kernels of the stages that know no model (resampling, normalisation, their
    /// backward, the gradient reductions) for `header`; the model's own (init, propose, the
    /// fused backward) are left to the caller, and the lazily compiled ones empty.
    fn stage_kernels(&self, header: &str, model_impl: &'static str) -> Result<Kernels> {
        let k = |name: &str, ns: u32| self.ctx.kernel(name, header, model_impl, ns);
        Ok(Kernels {
            init: None,
            resample: k("resample", 6)?,
            propose: None,
            normalise: k("normalise", 4)?,
            normalise_bwd: k("normalise_bwd", 5)?,
            propose_bwd: Default::default(),
            propose_bwd_dens: Default::default(),
            propose_bwd_draw: Default::default(),
            resample_bwd_sum: k("resample_bwd_sum", 2)?,
            resample_bwd: k("resample_bwd", 11)?,
            resample_bwd_tail: k("resample_bwd_tail", 6)?,
            fused_bwd: None,
            loss_pl: Default::default(),
            reduce_blocks: k("reduce_grads_blocks", 2)?,
            reduce: k("reduce_grads", 2)?,
        })
    }

    /// The dispatch parameters every stage of a pass starts from: its shape (B trajectories,
    /// B_r per run, widths d and m, T steps), the filter settings and the pass's trajectory
    /// numbering.
    #[allow(clippy::too_many_arguments)]
    fn pass_params(
        &self,
        cfg: &FilterConfig,
        b: usize,
        br: usize,
        d: usize,
        m: usize,
        t_len: usize,
        nchunks: usize,
    ) -> Params {
        Params {
            b: b as u32,
            n: cfg.n as u32,
            d: d as u32,
            m: m as u32,
            t: 0,
            t_len: t_len as u32,
            key0: cfg.seed as u32,
            key1: (cfg.seed >> 32) as u32,
            nchunks: nchunks as u32,
            always: (cfg.kappa >= 1.0) as u32,
            kappa_n: (cfg.kappa * cfg.n as f64) as f32,
            alpha: cfg.alpha as f32,
            log_inv_n: -(cfg.n as f32).ln(),
            br: br as u32,
            traj0: (self.traj_base + self.traj0) as u32,
            probe: 2,
            ..Default::default()
        }
    }

    /// The generic stages' part of a custom model's setup (`setup_custom`): the tape with the
    /// estimate's `fd` features as D (propose's partials one per particle), the kernels of the
    /// stages that know no model, the run table and the dispatch parameters.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn setup_generic_custom(
        &mut self,
        model_h: &str,
        fd: usize,
        nr: usize,
        br: usize,
        t_len: usize,
        cfg: &FilterConfig,
        runs: &[Run],
        c: &crate::model::CustomRef,
    ) -> Result<()> {
        let b = nr * br;
        let rwg = trajectory_workgroup(
            &self.ctx.info,
            self.opts.trajectory_workgroup,
            self.opts.tuning.trajectory_workgroup,
            cfg.n,
            cfg.alpha,
        )?;
        let software = self.adapter_is_software() && !self.opts.hardware_shapes;
        let rbp = resample_bwd_block(software, cfg.n);
        let consts = ShapeConsts {
            rwg,
            ppt: 1,
            rbp,
            par_uniform: false,
            npv: 1,
            one_run: nr == 1,
            sg_grads: false,
        };
        let header = shape_header(model_h.to_string(), "", &consts);
        let shape = ShapeKey {
            r: nr,
            b,
            n: cfg.n,
            t: t_len,
            header: header.clone(),
            model_impl: "",
            ppt: 1,
            rbp,
            taped: self.keep_tape,
        };
        let reuse = self.st.as_ref().is_some_and(|s| s.shape == shape);
        if !reuse {
            self.st = None;
            let kernels = self.stage_kernels(&header, "")?;
            let tape = self.alloc(&shape, fd, 1, 0, nr, 1, 1)?;
            self.st = Some(State {
                shape: shape.clone(),
                d: fd,
                np: 0,
                gslot: vec![],
                nchunks: nr,
                chunk: 0,
                br,
                seeds: vec![],
                cfg: cfg.clone(),
                base: Params::default(),
                tape,
                k: kernels,
                pending_bwd: None,
            });
            self.touch_tape()?;
        }
        let base = Params {
            step_off: c.0.step_offset() as u32,
            ..self.pass_params(cfg, b, br, fd, 1, t_len, nr)
        };
        let st = self.st.as_mut().unwrap();
        st.cfg = cfg.clone();
        st.br = br;
        st.seeds = runs.iter().map(|r| r.seed).collect();
        st.base = base;
        if self.opts.fill_garbage {
            self.fill_garbage()?;
        }
        let lc = self.st.as_ref().unwrap().tape.lcheck.clone();
        self.write_raw(&lc, &[0u8; 4])?;
        self.write_run_table(&vec![0.0; nr])?;
        Ok(())
    }

    /// The run table: each run's filter key and its PL coefficient.
    fn write_run_table(&mut self, coefs: &[f64]) -> std::result::Result<(), GpuError> {
        let st = self.st.as_ref().unwrap();
        let tab: Vec<u32> = st
            .seeds
            .iter()
            .zip(coefs)
            .flat_map(|(&s, &c)| [s as u32, (s >> 32) as u32, (c as f32).to_bits(), 0])
            .collect();
        let buf = st.tape.runs.clone();
        self.write_raw(&buf, bytemuck::cast_slice(&tab))
    }
}

macro_rules! tape {
    ($s:expr) => {
        $s.st.as_ref().unwrap()
    };
}

impl Backend for GpuBackend {
    fn name(&self) -> String {
        format!("gpu ({})", self.ctx.summary())
    }

    fn setup(&mut self, p: &Problem) -> Result<()> {
        let run = Run {
            params: p.params,
            obs: p.obs,
            prior: p.prior.clone(),
            seed: p.cfg.seed,
            model: None,
        };
        self.setup_impl(p.model, p.b, p.t, &p.cfg, std::slice::from_ref(&run))
    }

    fn has_run_axis(&self) -> bool {
        true
    }

    fn setup_runs(&mut self, runs: &Runs) -> Result<()> {
        runs.validate()?;
        self.setup_impl(runs.model, runs.b, runs.t, &runs.cfg, &runs.runs)
    }

    fn init_particles(&mut self) -> Result<()> {
        if self.custom.is_some() {
            return self.custom_init();
        }
        let st = self.st()?;
        let k = st.k.init.clone().expect("a built-in model's init kernel");
        let bufs = [
            st.tape.prior.clone(),
            st.tape.xs(0).clone(),
            st.tape.lws(0).clone(),
            st.tape.runs.clone(),
        ];
        let n = st.shape.b * st.shape.n;
        let p = self.params(0);
        self.dispatch(&k, "init_particles", p, &bufs.each_ref(), groups(n))?;
        Ok(())
    }

    fn resample(&mut self, t: usize) -> Result<()> {
        let st = self.st()?;
        let step_off = st.base.step_off as usize;
        let k = st.k.resample.clone();
        let tp = &st.tape;
        let bufs = [
            tp.lws(t - 1).clone(),
            tp.ancs(t).clone(),
            tp.lwts(t).clone(),
            tp.flags.clone(),
            tp.cdf.clone(),
            tp.runs.clone(),
        ];
        let b = st.shape.b as u32;
        let mut p = self.params(t);
        if t <= step_off {
            // a model that weighs its first observation at the start particles resamples only
            // after it (`CustomModel::step_offset`), as on the CPU
            (p.always, p.kappa_n) = (0, 0.0);
        }
        self.dispatch(&k, "resample", p, &bufs.each_ref(), b)?;
        Ok(())
    }

    fn propose_weigh(&mut self, t: usize) -> Result<()> {
        if self.custom.is_some() {
            return self.custom_propose(t);
        }
        let st = self.st()?;
        let k =
            st.k.propose
                .clone()
                .expect("a built-in model's propose kernel");
        let tp = &st.tape;
        let bufs = [
            tp.pbuf.clone(),
            tp.obs.clone(),
            tp.xs(t - 1).clone(),
            tp.ancs(t).clone(),
            tp.xs(t).clone(),
            tp.lws(t).clone(),
            tp.runs.clone(),
            tp.lwts(t).clone(),
            tp.npart.clone(),
            tp.lcheck.clone(),
        ];
        let threads = st.shape.b * st.shape.n.div_ceil(st.shape.ppt);
        let p = self.params(t);
        self.dispatch(&k, "propose_weigh", p, &bufs.each_ref(), groups(threads))?;
        Ok(())
    }

    fn normalise(&mut self, t: usize) -> Result<()> {
        let st = self.st()?;
        let k = st.k.normalise.clone();
        let tp = &st.tape;
        let bufs = [
            tp.npart.clone(),
            tp.lws(t).clone(),
            tp.logz.clone(),
            tp.xhat.clone(),
        ];
        let b = st.shape.b as u32;
        let p = self.params(t);
        self.dispatch(&k, "normalise", p, &bufs.each_ref(), b)?;
        Ok(())
    }

    fn read_forward(&mut self) -> Result<ForwardOut> {
        self.check_loop_limit()?;
        let (b, t, d) = {
            let st = self.st()?;
            (st.shape.b, st.shape.t, st.d)
        };
        let logz_s = self.read_f32(Field::Logz)?;
        let xhat_s = self.read_f32(Field::Xhat)?;
        let flags = self.read_u32(Field::Flags)?;
        // the tape is step-major; the interface is trajectory-major
        let mut xhat = vec![0.0; b * t * d];
        let mut logz = vec![0.0; b * t];
        for s in 0..t {
            for bi in 0..b {
                logz[bi * t + s] = logz_s[s * b + bi] as f64;
                for k in 0..d {
                    xhat[(bi * t + s) * d + k] = xhat_s[(s * b + bi) * d + k] as f64;
                }
            }
        }
        Ok(ForwardOut {
            xhat,
            logz,
            resampled: flags.iter().filter(|&&f| f != 0).count(),
        })
    }

    fn read_particles(&mut self, t: usize) -> Result<(Vec<f64>, Vec<f64>)> {
        let st = self.st()?;
        if t == 0 || t > st.shape.t {
            return Err(FilterError::Input(format!(
                "particles of step {t}: the pass has steps 1..={}",
                st.shape.t
            )));
        }
        // a custom model's states are 3 wide in the tape's rows of its features' width
        let d = if self.custom.is_some() { 3 } else { st.d };
        let bn = st.shape.b * st.shape.n;
        let (xb, lb) = (st.tape.xs(t).clone(), st.tape.lws(t).clone());
        self.flush()?;
        let parts = self.ctx.read_parts(
            "particles and log W",
            &[(&xb, 0, 4 * (bn * d) as u64), (&lb, 0, 4 * bn as u64)],
        )?;
        let f = |r: &[u8]| -> Vec<f64> {
            bytemuck::cast_slice::<u8, f32>(r)
                .iter()
                .map(|&v| v as f64)
                .collect()
        };
        Ok((f(&parts[0]), f(&parts[1])))
    }

    fn begin_backward(&mut self, dxhat: &[f64], dlogz: &[f64]) -> Result<()> {
        crate::filter::need_tape(self.st()?.shape.taped, "a backward pass")?;
        let (b, t, d) = {
            let st = self.st()?;
            (st.shape.b, st.shape.t, st.d)
        };
        let mut gx = vec![0f32; t * b * d];
        let mut gz = vec![0f32; t * b];
        for s in 0..t {
            for bi in 0..b {
                gz[s * b + bi] = dlogz[bi * t + s] as f32;
                for k in 0..d {
                    gx[(s * b + bi) * d + k] = dxhat[(bi * t + s) * d + k] as f32;
                }
            }
        }
        self.write_f32(Field::Dxhat, &gx)?;
        self.write_f32(Field::Dlogz, &gz)?;
        let tp = &tape!(self).tape;
        let (dx, dlw, gacc) = (tp.dx.clone(), tp.dlw.clone(), tp.gacc.clone());
        self.clear(&dx, 0, None);
        self.clear(&dlw, 0, None);
        self.clear(&gacc, 0, None);
        if self.custom.is_some() {
            self.custom_begin_backward()?;
        }
        Ok(())
    }

    fn normalise_bwd(&mut self, t: usize) -> Result<()> {
        let st = self.st()?;
        let k = st.k.normalise_bwd.clone();
        let tp = &st.tape;
        let bufs = [
            tp.dlw.clone(),
            tp.xhat.clone(),
            tp.dxhat.clone(),
            tp.dlogz.clone(),
            tp.ncoef.clone(),
        ];
        let b = st.shape.b as u32;
        let p = self.params(t);
        self.dispatch(&k, "normalise_bwd", p, &bufs.each_ref(), b)?;
        Ok(())
    }

    fn propose_weigh_bwd(&mut self, t: usize) -> Result<()> {
        if self.custom.is_some() {
            return self.custom_propose_bwd(t);
        }
        if let Some(st) = self.st.as_mut().filter(|s| s.k.fused_bwd.is_some()) {
            // done inside resample_bwd(t), which comes next (propose_resample_bwd.wgsl)
            st.pending_bwd = Some(t);
            return Ok(());
        }
        // the NF-DPF's in two halves with the same bindings and chunks, the known model's in one
        let split = self.st()?.shape.model_impl == NF_IMPL;
        let stages: &[&'static str] = if split {
            &["propose_weigh_bwd_dens", "propose_weigh_bwd_draw"]
        } else {
            &["propose_weigh_bwd"]
        };
        let ks = stages
            .iter()
            .map(|s| self.lazy_kernel(s))
            .collect::<Result<Vec<_>>>()?;
        let st = self.st()?;
        let tp = &st.tape;
        let bufs = [
            tp.pbuf.clone(),
            tp.obs.clone(),
            tp.x[t - 1].clone(),
            tp.anc[t - 1].clone(),
            tp.dx.clone(),
            tp.du.clone(),
            tp.gpar.clone(),
            tp.gacc.clone(),
            tp.lw[t].clone(),
            tp.runs.clone(),
            tp.x[t].clone(),
            tp.dlw.clone(),
            tp.ncoef.clone(),
            tp.lcheck.clone(),
        ];
        let nc = st.nchunks;
        let p = self.params(t);
        for (k, name) in ks.iter().zip(stages) {
            self.dispatch(k, name, p, &bufs.each_ref(), groups(nc))?;
        }
        Ok(())
    }

    fn resample_bwd(&mut self, t: usize) -> Result<()> {
        if self.st()?.k.fused_bwd.is_some() {
            return self.propose_resample_bwd(t);
        }
        let st = self.st()?;
        let tp = &st.tape;
        let (ks, km) = (st.k.resample_bwd_sum.clone(), st.k.resample_bwd.clone());
        let sum_bufs = [tp.du.clone(), tp.rbsum.clone()];
        let main_bufs = [
            tp.lw[t - 1].clone(),
            tp.anc[t - 1].clone(),
            tp.lwt[t - 1].clone(),
            tp.flags.clone(),
            tp.du.clone(),
            tp.gpar.clone(),
            tp.dx_prev.clone(),
            tp.dlw_prev.clone(),
            tp.rbsum.clone(),
            tp.rbblk.clone(),
            tp.rbidx.clone(),
        ];
        let b = st.shape.b;
        let blocks = b * st.shape.n.div_ceil(st.shape.rbp);
        let p = self.params(t);
        self.dispatch(&ks, "resample_bwd_sum", p, &sum_bufs.each_ref(), b as u32)?;
        self.dispatch(
            &km,
            "resample_bwd",
            p,
            &main_bufs.each_ref(),
            groups(blocks),
        )?;
        self.resample_bwd_finish(t)
    }

    fn loss_pl(&mut self, coef: f64) -> Result<f64> {
        Ok(self.loss_pl_runs(&[coef])?[0])
    }

    fn loss_pl_runs(&mut self, coefs: &[f64]) -> Result<Vec<f64>> {
        if self.custom.is_some() {
            return self.custom_loss_pl(coefs);
        }
        crate::filter::need_tape(self.st()?.shape.taped, "the PL loss")?;
        let k = self.lazy_kernel("loss_pl")?;
        let st = self.st()?;
        let (b, n, t_len, nr, br) = (st.shape.b, st.shape.n, st.shape.t, st.shape.r, st.br);
        if coefs.len() != nr {
            return Err(FilterError::Input(format!(
                "{} PL coefficients for {nr} runs",
                coefs.len()
            )));
        }
        let block = st.cfg.pl_block;
        let score_off = (st.nchunks * st.np * 4) as u64;
        let bn = b * n;
        let want = coefs.iter().any(|&c| c != 0.0) && st.np > 0;
        // each run's L_PL is averaged over its own trajectories
        let scale = -1.0 / (br * t_len) as f64;
        let nc = st.nchunks;
        let gacc = st.tape.gacc.clone();
        let scaled: Vec<f64> = coefs.iter().map(|&c| c * scale).collect();
        self.write_run_table(&scaled)?;
        self.clear(&gacc, score_off, Some(4 * bn as u64));
        let nblocks = t_len.div_ceil(block);
        for kb in 0..nblocks {
            let s0 = kb * block + 1;
            let te = ((kb + 1) * block).min(t_len);
            let mut lin = 0u32;
            for s in (s0..=te).rev() {
                let tp = &tape!(self).tape;
                let bufs = [
                    tp.pbuf.clone(),
                    tp.obs.clone(),
                    tp.x[s].clone(),
                    tp.x[s - 1].clone(),
                    tp.anc[s - 1].clone(),
                    tp.lw[te].clone(),
                    tp.lin.clone(),
                    tp.gacc.clone(),
                    tp.runs.clone(),
                    tp.lcheck.clone(),
                ];
                let p = Params {
                    s0: s0 as u32,
                    te: te as u32,
                    lin,
                    want: want as u32,
                    ..self.params(s)
                };
                self.dispatch(&k, "loss_pl", p, &bufs.each_ref(), groups(nc))?;
                lin = 1 - lin;
            }
        }
        let raw = self.read_raw("PL scores", &gacc, score_off, 4 * bn as u64)?;
        self.check_loop_limit()?;
        let sc: &[f32] = bytemuck::cast_slice(&raw);
        // log mu(x_start) is a constant of the state box and is left out (as on the CPU)
        Ok(sc
            .chunks(br * n)
            .map(|run| scale * run.iter().map(|&v| v as f64).sum::<f64>())
            .collect())
    }

    fn set_traj_offset(&mut self, traj0: usize) {
        self.traj0 = traj0;
    }

    fn set_traj_base(&mut self, k: usize) -> Result<()> {
        self.traj_base = k;
        Ok(())
    }

    fn model_losses_runs(&self) -> Vec<Vec<f64>> {
        self.custom_model_losses()
    }

    fn set_keep_tape(&mut self, keep: bool) {
        self.keep_tape = keep;
    }

    fn set_grad_window(&mut self, k: usize) -> Result<()> {
        self.grad_window = k;
        Ok(())
    }

    fn max_trajectories(&mut self, p: &Problem) -> usize {
        let limits = self.ctx.device.limits();
        let cap = self.chunk_cap();
        // a custom model's tape holds its features' width, its parameters' gradient is the
        // model's own (the maze's state encoder slices, of the tape's order of size), and its
        // observations stay on the host but for a few values per step (gpu::maze_tape)
        let (n, d, m, np) = match p.model {
            Model::Custom(c) => (p.cfg.n, c.0.feat_dim(), 4, 0),
            _ => (p.cfg.n, p.model.d(), p.model.m(), grad_layout(p.model).len),
        };
        let taped = self.keep_tape;
        let fits = |bg: usize| {
            let (bind, total) = gpu_bytes(bg, n, d, m, p.t, np, cap, taped);
            bind <= limits.max_storage_buffer_binding_size
                && bind <= limits.max_buffer_size
                && self.opts.memory_budget.is_none_or(|m| total <= m as u64)
        };
        // the largest group that fits (at least one trajectory: a single one that does not
        // fit fails at allocation with the buffer named)
        (1..=p.b).rev().find(|&bg| fits(bg)).unwrap_or(1)
    }

    fn stage_times(&mut self) -> Vec<(String, f64, usize)> {
        self.profile()
    }

    fn reset_stage_times(&mut self) {
        self.reset_profile();
    }

    fn read_grads(&mut self) -> Result<Vec<f64>> {
        if self.custom.is_some() {
            return self.custom_read_grads();
        }
        let st = self.st()?;
        let np = st.np;
        if np == 0 {
            // nothing to reduce, but the recorded backward must still run (and finish) here,
            // not inside the next call: read back one adjoint to wait for it
            let dx = st.tape.dx.clone();
            self.read_raw("dL/dx", &dx, 0, 4)?;
            self.check_loop_limit()?;
            return Ok(vec![]);
        }
        let len = st.shape.r * np;
        let nblk = (st.nchunks / st.shape.r).div_ceil(REDUCE_BLOCK);
        let (kb, k) = (st.k.reduce_blocks.clone(), st.k.reduce.clone());
        let blocks = [st.tape.gacc.clone(), st.tape.gpart.clone()];
        let fin = [st.tape.gpart.clone(), st.tape.grads.clone()];
        let p = self.params(0);
        self.dispatch(
            &kb,
            "reduce_grads_blocks",
            p,
            &blocks.each_ref(),
            groups(len * nblk),
        )?;
        self.dispatch(&k, "reduce_grads", p, &fin.each_ref(), groups(len))?;
        let raw = self.read_raw("gradient", &fin[1], 0, 4 * len as u64)?;
        self.check_loop_limit()?;
        let g: &[f32] = bytemuck::cast_slice(&raw);
        // each run's slots back to the parameters' order (the padding holds zeros)
        let slot = &self.st()?.gslot;
        Ok(g.chunks(np)
            .flat_map(|gr| slot.iter().map(|&k| gr[k] as f64))
            .collect())
    }
}
