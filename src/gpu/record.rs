//! Recording and submitting work on `GpuBackend`: one dispatch of a kernel with its bind group
//! (`GpuBackend::dispatch`), buffer clears, queue writes and read-backs, submission (`flush`),
//! and the per-stage timestamp profile.
use super::backend::GpuBackend;
use super::context::Kernel;
use super::dispatch::{Params, SLOT, SLOTS};
use super::GpuError;

impl GpuBackend {
    /// Whether per-stage timing is active (asked for and supported by the adapter).
    pub fn profiling(&self) -> bool {
        self.prof.is_some()
    }

    /// Accumulated device seconds per stage (from timestamp queries), sorted by stage name.
    pub fn profile(&self) -> Vec<(String, f64, usize)> {
        let mut v: Vec<(String, f64, usize)> = self
            .prof
            .iter()
            .flat_map(|p| p.totals.iter().map(|(k, (s, c))| (k.to_string(), *s, *c)))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    pub fn reset_profile(&mut self) {
        if let Some(p) = &mut self.prof {
            p.totals.clear();
        }
    }

    /// The encoder recording the pending work, or a new one.
    fn take_encoder(&mut self) -> wgpu::CommandEncoder {
        self.enc.take().unwrap_or_else(|| {
            self.ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None })
        })
    }

    /// Submit everything recorded so far.
    pub(super) fn flush(&mut self) -> std::result::Result<(), GpuError> {
        if self.enc.is_none() && self.slots_used == 0 {
            return Ok(());
        }
        let mut enc = self.take_encoder();
        if self.slots_used > 0 {
            self.ctx
                .queue
                .write_buffer(&self.ubuf, 0, &self.ring[..self.slots_used * SLOT]);
        }
        let n_ts = self.prof.as_ref().map_or(0, |p| p.pending.len() as u32);
        if let Some(p) = &self.prof {
            if n_ts > 0 {
                enc.resolve_query_set(&p.qs, 0..2 * n_ts, &p.resolve, 0);
            }
        }
        self.ctx.queue.submit([enc.finish()]);
        self.slots_used = 0;
        if n_ts > 0 {
            let raw = {
                let p = self.prof.as_ref().unwrap();
                self.ctx
                    .read("timestamps", &p.resolve, 0, 16 * n_ts as u64)?
            };
            let ts: &[u64] = bytemuck::cast_slice(&raw);
            let p = self.prof.as_mut().unwrap();
            for (i, stage) in p.pending.drain(..).enumerate() {
                let dt = ts[2 * i + 1].saturating_sub(ts[2 * i]) as f64 * p.period_ns * 1e-9;
                let e = p.totals.entry(stage).or_insert((0.0, 0));
                e.0 += dt;
                e.1 += 1;
            }
        }
        Ok(())
    }

    /// Record one dispatch of `k` over `n_groups` workgroups (tiled into 2D past the adapter's
    /// per-dimension limit) with `p` at binding 0 and `bufs` at bindings 1...
    pub(super) fn dispatch(
        &mut self,
        k: &Kernel,
        stage: &'static str,
        p: Params,
        bufs: &[&wgpu::Buffer],
        n_groups: u32,
    ) -> std::result::Result<(), GpuError> {
        let whole: Vec<wgpu::BufferBinding> =
            bufs.iter().map(|b| b.as_entire_buffer_binding()).collect();
        self.dispatch_bound(k, stage, p, &whole, n_groups)
    }

    /// `dispatch` with each binding after 0 a range of its buffer.
    pub(super) fn dispatch_bound(
        &mut self,
        k: &Kernel,
        stage: &'static str,
        p: Params,
        bufs: &[wgpu::BufferBinding],
        n_groups: u32,
    ) -> std::result::Result<(), GpuError> {
        if n_groups == 0 {
            return Ok(());
        }
        debug_assert_eq!(bufs.len() as u32, k.n_storage, "{}", k.name);
        // A kernel's first dispatch runs alone where it is timed, or where devices are per
        // thread (one compile of a text at a time): llvmpipe compiles the kernel there.
        let first = !k
            .dispatched
            .swap(true, std::sync::atomic::Ordering::Relaxed);
        let timed = first && self.ctx.time_first_dispatches();
        let turn = (first && super::context::device_per_thread())
            .then(|| super::context::CompileTurn::take(k.hash));
        let alone = timed || turn.is_some();
        if alone {
            self.flush()?;
            self.ctx.wait_idle()?;
        }
        let t0 = std::time::Instant::now();
        self.record_dispatch(k, stage, p, bufs, n_groups)?;
        if alone {
            self.flush()?;
            self.ctx.wait_idle()?;
        }
        if timed {
            self.ctx.log_first_dispatch(k, t0.elapsed().as_secs_f64());
        }
        drop(turn);
        Ok(())
    }

    fn record_dispatch(
        &mut self,
        k: &Kernel,
        stage: &'static str,
        p: Params,
        bufs: &[wgpu::BufferBinding],
        n_groups: u32,
    ) -> std::result::Result<(), GpuError> {
        let full = self
            .prof
            .as_ref()
            .is_some_and(|pr| pr.pending.len() as u32 >= pr.cap);
        if self.slots_used == SLOTS || full {
            self.flush()?;
        }
        let slot = self.slots_used;
        self.slots_used += 1;
        let bytes = bytemuck::bytes_of(&p);
        self.ring[slot * SLOT..slot * SLOT + bytes.len()].copy_from_slice(bytes);
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: &self.ubuf,
                offset: (slot * SLOT) as u64,
                size: wgpu::BufferSize::new(bytes.len() as u64),
            }),
        }];
        for (i, b) in bufs.iter().enumerate() {
            entries.push(wgpu::BindGroupEntry {
                binding: i as u32 + 1,
                resource: wgpu::BindingResource::Buffer(b.clone()),
            });
        }
        let bg = self
            .ctx
            .device
            .create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(stage),
                layout: &k.layout,
                entries: &entries,
            });
        let maxd = self.ctx.limits.max_compute_workgroups_per_dimension.max(1);
        let gx = n_groups.min(maxd);
        let gy = n_groups.div_ceil(gx);
        if gy > maxd {
            return Err(GpuError::Usage(format!(
                "stage {stage}: {n_groups} workgroups exceed {maxd} x {maxd}"
            )));
        }
        let mut enc = self.take_encoder();
        {
            let tw = self.prof.as_mut().map(|pr| {
                let i = pr.pending.len() as u32;
                pr.pending.push(stage);
                wgpu::ComputePassTimestampWrites {
                    query_set: &pr.qs,
                    beginning_of_pass_write_index: Some(2 * i),
                    end_of_pass_write_index: Some(2 * i + 1),
                }
            });
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(stage),
                timestamp_writes: tw,
            });
            pass.set_pipeline(&k.pipeline);
            pass.set_bind_group(0, &bg, &[]);
            pass.dispatch_workgroups(gx, gy, 1);
        }
        self.enc = Some(enc);
        Ok(())
    }

    pub(super) fn clear(&mut self, buf: &wgpu::Buffer, offset: u64, size: Option<u64>) {
        let mut enc = self.take_encoder();
        enc.clear_buffer(buf, offset, size);
        self.enc = Some(enc);
    }

    pub(super) fn write_raw(
        &mut self,
        buf: &wgpu::Buffer,
        data: &[u8],
    ) -> std::result::Result<(), GpuError> {
        // queue writes land before the next submission: submit what came before them first
        self.flush()?;
        if !data.is_empty() {
            self.ctx.queue.write_buffer(buf, 0, data);
        }
        Ok(())
    }

    pub(super) fn read_raw(
        &mut self,
        what: &str,
        buf: &wgpu::Buffer,
        offset: u64,
        bytes: u64,
    ) -> std::result::Result<Vec<u8>, GpuError> {
        self.flush()?;
        self.ctx.read(what, buf, offset, bytes)
    }

    pub(super) fn params(&self, t: usize) -> Params {
        let st = self.st.as_ref().unwrap();
        Params {
            t: t as u32,
            ..st.base
        }
    }
}
