//! A custom model's pass on the GPU path with the tape on the device (`GpuBackend` given a
//! `Model::Custom` whose stage has a device form, `CustomStage::device_inputs`: the maze DPF).
//!
//! The generic stages run as for the built-in models, on the tape's buffers: resample,
//! normalise (the estimate's features (x, y, cos, sin) as its D = 4), normalise_bwd and
//! resample_bwd. The model's own kernels take the proposal and the weights:
//! maze_tape_propose.wgsl (motion, state encoder, cosine log-likelihood; x_t and u into the
//! tape, normalise's partials), maze_tape_du.wgsl (dL/dlog r per particle, kept per step), and
//! after the sweep maze_propose_weigh_bwd.wgsl over every step (the state encoder's gradient
//! and dL/do). What is per image or per labelled step stays with the model's stage on the host:
//! the start particles, the observation encodings (uploaded at setup, [T][B][enc]), the mixture
//! NLL's per-particle terms on labelled steps (the step's particles, log W and dL/dlog r read
//! back, dL/dlog r written again), the PL (the tape read back once), the auto-encoder and the
//! observation encoder's backward (dL/do read back once).
//!
//! The CPU twin is the same model on the CPU backend (`CpuBackend` with the model's host
//! stages); tests/gpu/maze.rs compares the two passes' losses and gradients.
use super::backend::GpuBackend;
use super::custom::{CustomPass, MazeBufs};
use super::dispatch::{groups, Params};
use super::maze::{maze_plan, param_blocks, run_bindings};
use super::plan::gpart_len;
use super::GpuError;
use crate::filter::{FilterError, Result, Run};
use crate::model::device::MazeLayout;
use crate::model::{CustomRef, CustomStage, Model};
use crate::rng::Rng;
use std::sync::Arc;

/// The header of the generic stages for a custom model: its estimate's features are their D.
pub(super) fn custom_header(fd: usize) -> String {
    format!(
        "const D: u32 = {fd}u;\nconst M: u32 = 1u;\nconst MAXV: u32 = {fd}u;\nconst DB: u32 = {}u;\n\
         const NP: u32 = 0u;\nconst HAS_PARAMS: bool = false;\nalias V = array<f32, MAXV>;\n",
        fd.div_ceil(4)
    )
}

fn input(e: impl std::fmt::Display) -> FilterError {
    FilterError::Input(e.to_string())
}

fn backend(e: impl std::fmt::Display) -> FilterError {
    FilterError::Backend(e.to_string())
}

impl GpuBackend {
    /// The stage of a custom model's pass of R runs (`runs`, B_r = `br` trajectories each):
    /// the model's own for one run, its run-axis stage for several.
    fn custom_stage(
        c: &CustomRef,
        runs: &[Run],
        model: &Model,
    ) -> Result<Box<dyn CustomStage<f32>>> {
        if runs.len() == 1 && runs[0].model.is_none() {
            return Ok(c.stage::<f32>());
        }
        let refs = runs
            .iter()
            .map(|r| match r.model.unwrap_or(model) {
                Model::Custom(m) => Ok(m.clone()),
                m => Err(input(format!(
                    "a run's own model is {}, not the batch's custom model",
                    m.name()
                ))),
            })
            .collect::<Result<Vec<_>>>()?;
        c.stage_runs::<f32>(&refs).map_err(input)
    }

    /// `setup_impl` for a custom model: the model's stage sets the pass up on the host, the
    /// generic stages' tape is allocated with the features as D, and the model's device inputs
    /// (each run's parameter block, every step's odometry and observation encodings) uploaded.
    pub(super) fn setup_custom(
        &mut self,
        c: &CustomRef,
        model: &Model,
        br: usize,
        t_len: usize,
        cfg: &crate::filter::FilterConfig,
        runs: &[Run],
    ) -> Result<()> {
        // the last pass's stage first: its buffers go back to the model's pool for this one
        let keep_bufs = self.custom.take().map(|c| c.bufs);
        let nr = runs.len();
        let b = nr * br;
        let fd = c.0.feat_dim();
        if fd != 4 || c.0.d() != 3 {
            return Err(input(format!(
                "the GPU path runs custom models of 3-wide states with 4 features (the maze \
                 DPF's pose and (x, y, cos, sin)); {} has {} and {fd}",
                c.0.name(),
                c.0.d()
            )));
        }
        let mut stage = Self::custom_stage(c, runs, model)?;
        let np = c.0.layout().len;
        let p: Vec<f32> = runs
            .iter()
            .flat_map(|r| r.params.iter().map(|&v| v as f32))
            .collect();
        let obs: Vec<f32> = runs.iter().flat_map(|r| r.obs.iter().copied()).collect();
        let pass = crate::model::Pass {
            b0: self.traj0,
            b,
            runs: nr,
            t_len,
            n: cfg.n,
            taped: self.keep_tape,
            on_device: true,
        };
        stage.setup(&p, &obs, pass).map_err(input)?;
        let di = stage
            .device_inputs()
            .map_err(|e| input(format!("{}: {e}", c.0.name())))?;
        let lay = di.layout;
        lay.check().map_err(input)?;
        let (nse, enc) = (lay.nse(), lay.enc);
        let want = |what: &str, got: usize, want: usize| {
            if got == want {
                Ok(())
            } else {
                Err(input(format!(
                    "{}'s device inputs: {what} holds {got} values, expected {want}",
                    c.0.name()
                )))
            }
        };
        want("the parameter slices", di.slices.len(), nr)?;
        want("the normalisations", di.norms.len(), nr)?;
        want("the log-likelihood scales", di.loglik_scale.len(), nr)?;
        want("the odometry", di.act.len(), t_len * b * 3)?;
        want("the observation encodings", di.oenc.len(), t_len * b * enc)?;
        // the generic stages' tape, with the features as the particles' width
        self.setup_generic_custom(&custom_header(fd), fd, nr, br, t_len, cfg, runs, c)?;
        let n = cfg.n;
        let reuse = keep_bufs.filter(|m| {
            (m.lay, m.r, m.br, m.n, m.t, m.taped) == (lay, nr, br, n, t_len, self.keep_tape)
        });
        let bufs = match reuse {
            Some(m) => m,
            None => Arc::new(self.maze_bufs(&lay, nr, br, n, t_len)?),
        };
        let slices: Vec<&[f32]> = di.slices.iter().map(|v| &v[..]).collect();
        let stride = bufs.sp_stride as usize / 4;
        let v = param_blocks(&slices, &di.norms, &di.loglik_scale, nse, stride)
            .map_err(|e| input(format!("{}'s device inputs: {e}", c.0.name())))?;
        self.write_raw(&bufs.sp, bytemuck::cast_slice(&v))?;
        self.write_raw(&bufs.act, bytemuck::cast_slice(&di.act))?;
        self.write_raw(&bufs.oenc, bytemuck::cast_slice(&di.oenc))?;
        self.custom = Some(CustomPass {
            stage,
            bufs,
            np,
            grads: None,
        });
        Ok(())
    }

    /// The maze kernels' buffers for R runs of B_r trajectories of N particles and T steps.
    fn maze_bufs(
        &mut self,
        lay: &MazeLayout,
        r: usize,
        br: usize,
        n: usize,
        t: usize,
    ) -> std::result::Result<MazeBufs, GpuError> {
        let (ncr, chunk, sp_stride) = maze_plan(self, lay, r, br, n)?;
        let ctx = self.ctx.clone();
        let (nse, enc) = (lay.nse(), lay.enc);
        let nchunks = r * br * ncr;
        let b = r * br;
        let taped = self.keep_tape;
        let f = |n: usize| 4 * n.max(1) as u64;
        // the backward's buffers: one word in a forward-only pass
        let bw = |n: usize| if taped { f(n) } else { 4 };
        let rows = t * b;
        let gp = gpart_len(nchunks, r, nse).max(gpart_len(t * nchunks, rows, enc));
        let header = lay.header();
        Ok(MazeBufs {
            lay: *lay,
            r,
            br,
            n,
            t,
            taped,
            ncr,
            chunk,
            sp: ctx.params_buffer(r as u64 * sp_stride)?,
            sp_stride,
            oenc: ctx.storage("maze oenc", f(t * b * enc))?,
            act: ctx.storage("maze act", f(t * b * 3))?,
            logr: ctx.storage("maze log r", bw(t * b * n))?,
            du_all: ctx.storage("maze dL/dlog r", bw(t * b * n))?,
            glogr: ctx.storage("maze glogr", bw(t * b * n))?,
            gacc: ctx.storage("maze gacc", bw(nchunks * nse))?,
            goacc: ctx.storage("maze goacc", bw(t * nchunks * enc))?,
            gpart: ctx.storage("maze gpart", bw(gp))?,
            grads: ctx.storage("maze grads", bw((r * nse).max(rows * enc)))?,
            unused: [
                ctx.storage("maze cos (unused)", 16)?,
                ctx.storage("maze senc (unused)", 16)?,
            ],
            kprop: ctx.kernel("maze_tape_propose", &header, "", 13)?,
            kdu: ctx.kernel("maze_tape_du", "", "", 6)?,
            kbwd: Default::default(),
        })
    }

    fn custom(&self) -> Result<&CustomPass> {
        self.custom
            .as_ref()
            .ok_or_else(|| backend("GPU backend: no custom model set up"))
    }

    fn custom_mut(&mut self) -> Result<&mut CustomPass> {
        self.custom
            .as_mut()
            .ok_or_else(|| backend("GPU backend: no custom model set up"))
    }

    /// Step 0 of a custom model: its stage's start particles, log W = -log N.
    pub(super) fn custom_init(&mut self) -> Result<()> {
        let st = self.st()?;
        let (b, n) = (st.shape.b, st.shape.n);
        let off = self.traj_base + self.traj0;
        let rngs: Vec<Rng> = st
            .seeds
            .iter()
            .map(|&s| Rng::new(s).with_traj_offset(off))
            .collect();
        let (x0, lw0) = (st.tape.xs(0).clone(), st.tape.lws(0).clone());
        let cp = self.custom()?;
        let mut x = vec![0f32; b * n * 3];
        for bi in 0..b {
            for i in 0..n {
                let r = (bi * n + i) * 3;
                cp.stage.init(&rngs, bi, i, &mut x[r..r + 3]);
            }
        }
        self.write_raw(&x0, bytemuck::cast_slice(&x))?;
        let lw = vec![-(n as f32).ln(); b * n];
        self.write_raw(&lw0, bytemuck::cast_slice(&lw))?;
        Ok(())
    }

    /// Step t's proposal and weights of a custom model (one dispatch per run).
    pub(super) fn custom_propose(&mut self, t: usize) -> Result<()> {
        let st = self.st()?;
        let tp = &st.tape;
        let m = self.custom()?.bufs.clone();
        let bufs = [
            m.sp.clone(),
            m.oenc.clone(),
            tp.xs(t - 1).clone(),
            tp.ancs(t).clone(),
            m.act.clone(),
            tp.xs(t).clone(),
            tp.lws(t).clone(),
            tp.lwts(t).clone(),
            tp.npart.clone(),
            m.logr.clone(),
            tp.runs.clone(),
            // the stage-by-stage tests' outputs, never written here
            m.unused[0].clone(),
            m.unused[1].clone(),
        ];
        let p = Params {
            want: m.taped as u32,
            ..self.params(t)
        };
        for r in 0..m.r {
            let bound = run_bindings(&bufs, r, m.sp_stride, m.lay.nsp());
            let p = Params {
                run0: r as u32,
                ..p
            };
            self.dispatch_bound(&m.kprop, "maze_tape_propose", p, &bound, groups(m.br * m.n))?;
        }
        Ok(())
    }

    /// Step t's dL/dlog r of a custom model (kept per step), with the model's per-particle terms
    /// where it has some at this step (`CustomStage::host_bwd_at`).
    pub(super) fn custom_propose_bwd(&mut self, t: usize) -> Result<()> {
        let st = self.st()?;
        let tp = &st.tape;
        let m = self.custom()?.bufs.clone();
        let (xt, lwt) = (tp.xs(t).clone(), tp.lws(t).clone());
        let bufs = [
            tp.dlw.clone(),
            lwt.clone(),
            xt.clone(),
            tp.ncoef.clone(),
            tp.du.clone(),
            m.du_all.clone(),
        ];
        let bn = st.shape.b * st.shape.n;
        let p = self.params(t);
        self.dispatch(&m.kdu, "maze_tape_du", p, &bufs.each_ref(), groups(bn))?;
        if !self.custom()?.stage.host_bwd_at(t) {
            return Ok(());
        }
        let du = bufs[4].clone();
        self.flush()?;
        let mut parts = self.ctx.read_parts(
            "a labelled step's particles, log W and dL/dlog r",
            &[
                (&xt, 0, 12 * bn as u64),
                (&lwt, 0, 4 * bn as u64),
                (&du, 0, 4 * bn as u64),
            ],
        )?;
        let g = parts.pop().unwrap();
        let l = parts.pop().unwrap();
        let x = parts.pop().unwrap();
        let mut g: Vec<f32> = bytemuck::cast_slice(&g).to_vec();
        let (x, l): (&[f32], &[f32]) = (bytemuck::cast_slice(&x), bytemuck::cast_slice(&l));
        self.custom_mut()?
            .stage
            .propose_weigh_bwd(t, x, l, &mut g)
            .map_err(|e| backend(format!("step {t}: {e}")))?;
        self.write_raw(&du, bytemuck::cast_slice(&g))?;
        self.ctx.queue.write_buffer(
            &m.du_all,
            4 * ((t - 1) * bn) as u64,
            bytemuck::cast_slice(&g),
        );
        Ok(())
    }

    /// Each run's PL of a custom model, by its stage from the tape read back.
    pub(super) fn custom_loss_pl(&mut self, coefs: &[f64]) -> Result<Vec<f64>> {
        let st = self.st()?;
        crate::filter::need_tape(st.shape.taped, "the PL loss")?;
        let (t_len, bn, block) = (st.shape.t, st.shape.b * st.shape.n, st.cfg.pl_block);
        let tp = &st.tape;
        let m = self.custom()?.bufs.clone();
        let (bx, bl) = (12 * bn as u64, 4 * bn as u64);
        let mut parts: Vec<(wgpu::Buffer, u64)> = vec![];
        for s in 0..=t_len {
            parts.push((tp.xs(s).clone(), bx));
            parts.push((tp.lws(s).clone(), bl));
            if s > 0 {
                parts.push((tp.ancs(s).clone(), bl));
            }
        }
        parts.push((m.logr.clone(), t_len as u64 * bl));
        self.flush()?;
        let refs: Vec<(&wgpu::Buffer, u64, u64)> = parts.iter().map(|(b, l)| (b, 0, *l)).collect();
        let raw = self.ctx.read_parts("the tape for the PL", &refs)?;
        let (mut xs, mut lws, mut ancs) = (vec![], vec![], vec![&[][..]]);
        let mut it = raw.iter();
        for s in 0..=t_len {
            xs.push(bytemuck::cast_slice::<u8, f32>(it.next().unwrap()));
            lws.push(bytemuck::cast_slice::<u8, f32>(it.next().unwrap()));
            if s > 0 {
                ancs.push(bytemuck::cast_slice::<u8, u32>(it.next().unwrap()));
            }
        }
        let logr: &[f32] = bytemuck::cast_slice(it.next().unwrap());
        let stage = &mut self.custom.as_mut().unwrap().stage;
        stage.set_logr(logr).map_err(backend)?;
        stage
            .loss_pl(coefs, block, &xs, &lws, &ancs)
            .map_err(backend)
    }

    /// The gradient [R][P] of a custom model's last backward: the stage's host part from
    /// dL/dlog r of every step, the weights' backward on the device over every step, then the
    /// stage's rest from the state encoder's gradient and dL/do.
    pub(super) fn custom_read_grads(&mut self) -> Result<Vec<f64>> {
        if let Some(g) = &self.custom()?.grads {
            return Ok(g.clone());
        }
        let st = self.st()?;
        let (b, n, t_len) = (st.shape.b, st.shape.n, st.shape.t);
        let lcheck = st.tape.lcheck.clone();
        let tape_x: Vec<wgpu::Buffer> = (1..=t_len).map(|s| st.tape.xs(s).clone()).collect();
        let (m, np) = {
            let c = self.custom()?;
            (c.bufs.clone(), c.np)
        };
        let bn = b * n;
        let raw = self.read_raw("dL/dlog r", &m.du_all, 0, 4 * (t_len * bn) as u64)?;
        let du: &[f32] = bytemuck::cast_slice(&raw);
        let mut g = vec![0f32; m.r * np];
        let gl = self
            .custom_mut()?
            .stage
            .finish_device(du, &mut g)
            .map_err(backend)?;
        self.write_raw(&m.glogr, bytemuck::cast_slice(&gl))?;
        let k = match m.kbwd.get() {
            Some(k) => k.clone(),
            None => {
                let k = self
                    .ctx
                    .kernel("maze_propose_weigh_bwd", &m.lay.header(), "", 7)?;
                m.kbwd.get_or_init(|| k).clone()
            }
        };
        self.clear(&m.gacc, 0, None);
        let nchunks = m.r * m.br * m.ncr;
        let base = Params {
            b: b as u32,
            n: n as u32,
            br: m.br as u32,
            chunk: m.chunk as u32,
            ncr: m.ncr as u32,
            nchunks: nchunks as u32,
            probe: 2,
            ..Default::default()
        };
        for (s, x) in tape_x.iter().enumerate() {
            let bufs = [
                m.sp.clone(),
                m.oenc.clone(),
                x.clone(),
                m.glogr.clone(),
                m.gacc.clone(),
                m.goacc.clone(),
                lcheck.clone(),
            ];
            for r in 0..m.r {
                let bound = run_bindings(&bufs, r, m.sp_stride, m.lay.nsp());
                let p = Params {
                    run0: r as u32,
                    s0: s as u32,
                    ..base
                };
                self.dispatch_bound(
                    &k,
                    "maze_propose_weigh_bwd",
                    p,
                    &bound,
                    groups(m.br * m.ncr),
                )?;
            }
        }
        let (nse, enc) = (m.lay.nse(), m.lay.enc);
        let slices = self.maze_reduce(&m, &m.gacc, nchunks, m.br * m.ncr, nse)?;
        let go = self.maze_reduce(&m, &m.goacc, t_len * nchunks, m.ncr, enc)?;
        self.check_loop_limit()?;
        let slices: Vec<Vec<f32>> = slices.chunks(nse).map(<[f32]>::to_vec).collect();
        self.custom_mut()?
            .stage
            .finish_device_end(&slices, &go, &mut g)
            .map_err(backend)?;
        let g: Vec<f64> = g.iter().map(|&v| v as f64).collect();
        self.custom_mut()?.grads = Some(g.clone());
        Ok(g)
    }

    /// Sums `nchunks` chunk slices of `src` (`np` floats each, `ncr` consecutive chunks per
    /// output row) in chunk order and reads the rows [nchunks / ncr][np].
    fn maze_reduce(
        &mut self,
        m: &MazeBufs,
        src: &wgpu::Buffer,
        nchunks: usize,
        ncr: usize,
        np: usize,
    ) -> Result<Vec<f32>> {
        let rows = nchunks / ncr;
        let nblk = ncr.div_ceil(super::plan::REDUCE_BLOCK);
        let p = Params {
            nchunks: nchunks as u32,
            ncr: ncr as u32,
            np: np as u32,
            ..Default::default()
        };
        let (kb, k) = self.reduce_kernels()?;
        self.dispatch(
            &kb,
            "reduce_grads_blocks",
            p,
            &[src, &m.gpart],
            groups(rows * nblk * np),
        )?;
        self.dispatch(
            &k,
            "reduce_grads",
            p,
            &[&m.gpart, &m.grads],
            groups(rows * np),
        )?;
        let raw = self.read_raw("maze gradient", &m.grads, 0, 4 * (rows * np) as u64)?;
        Ok(bytemuck::cast_slice(&raw).to_vec())
    }

    /// A custom model's own loss terms per run of the last backward.
    pub(super) fn custom_model_losses(&self) -> Vec<Vec<f64>> {
        self.custom
            .as_ref()
            .map_or(vec![], |c| c.stage.model_losses())
    }

    /// Starts a custom model's backward: no parameter depends on the particles, so the
    /// parents' adjoints stay zero.
    pub(super) fn custom_begin_backward(&mut self) -> Result<()> {
        let gpar = self.st()?.tape.gpar.clone();
        self.clear(&gpar, 0, None);
        self.custom_mut()?.grads = None;
        Ok(())
    }
}
