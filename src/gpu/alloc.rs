//! Allocating the tape on `GpuBackend`: the buffers of a pass for a `ShapeKey` (`alloc`, one
//! buffer per step, or two step slots in a forward-only pass), first touch and garbage fill,
//! and access to them by `Field`.
use super::backend::GpuBackend;
use super::plan::{gpart_len, npart_len};
use super::tape::{Field, ShapeKey, Tape};
use super::GpuError;

impl GpuBackend {
    #[allow(clippy::too_many_arguments)]
    pub(super) fn alloc(
        &self,
        shape: &ShapeKey,
        d: usize,
        m: usize,
        np: usize,
        nchunks: usize,
        pbuf_len: usize,
        prior_len: usize,
    ) -> std::result::Result<Tape, GpuError> {
        let nruns = shape.r as u64;
        let c = &self.ctx;
        let (b, n, t) = (shape.b, shape.n, shape.t);
        let bn = (b * n) as u64;
        let f = 4u64;
        // a forward-only pass: two steps of particles and log W, one of the rest (Tape::xs)
        let (steps, rs) = if shape.taped { (t + 1, t) } else { (2, 1) };
        let x = (0..steps)
            .map(|s| c.storage(&format!("x[{s}]"), bn * d as u64 * f))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let lw = (0..steps)
            .map(|s| c.storage(&format!("lw[{s}]"), bn * f))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let lwt = (1..=rs)
            .map(|s| c.storage(&format!("lwt[{s}]"), bn * f))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let anc = (1..=rs)
            .map(|s| c.storage(&format!("anc[{s}]"), bn * f))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let tb = (t * b) as u64;
        // the backward's buffers: one word each in a forward-only pass (never bound)
        let bw = |len: u64| if shape.taped { len } else { f };
        Ok(Tape {
            x,
            lw,
            lwt,
            anc,
            npart: c.storage("npart", npart_len(b, n, d, shape.ppt) as u64 * f)?,
            rbsum: c.storage("rbsum", bw(b as u64 * f))?,
            rbblk: c.storage(
                "rbblk",
                bw((b * n.div_ceil(shape.rbp) * (2 * d + 2)) as u64 * f),
            )?,
            rbidx: c.storage("rbidx", bw((b * n.div_ceil(shape.rbp) * 3) as u64 * f))?,
            flags: c.storage("flags", tb * f)?,
            logz: c.storage("logz", tb * f)?,
            xhat: c.storage("xhat", tb * d as u64 * f)?,
            cdf: c.storage("cdf", bn * f)?,
            dxhat: c.storage("dxhat", bw(tb * d as u64 * f))?,
            dlogz: c.storage("dlogz", bw(tb * f))?,
            ncoef: c.storage("ncoef", bw(b as u64 * (d as u64 + 2) * f))?,
            dx: c.storage("dx", bw(bn * d as u64 * f))?,
            dx_prev: c.storage("dx_prev", bw(bn * d as u64 * f))?,
            dlw: c.storage("dlw", bw(bn * f))?,
            dlw_prev: c.storage("dlw_prev", bw(bn * f))?,
            du: c.storage("du", bw(bn * f))?,
            gpar: c.storage("gpar", bw(bn * d as u64 * f))?,
            // read as vec4 by the stages that add into it (lib/gacc.wgsl)
            gacc: c.storage(
                "gacc",
                bw(((nchunks * np) as u64 + bn).next_multiple_of(4) * f),
            )?,
            gpart: c.storage(
                "gpart",
                bw(gpart_len(nchunks, nruns as usize, np) as u64 * f),
            )?,
            grads: c.storage("grads", (nruns * np as u64).max(1) * f)?,
            lin: c.storage("lin", bw(2 * bn * f))?,
            pbuf: c.params_buffer(pbuf_len as u64 * f)?,
            obs: c.storage("obs", (b * t * m) as u64 * f)?,
            prior: c.storage("prior", prior_len as u64 * f)?,
            runs: c.storage("runs", 4 * nruns * f)?,
            lcheck: c.storage("lcheck", f)?,
        })
    }

    /// Every tape buffer, with the garbage pattern `fill_garbage` gives it.
    fn tape_buffers(&self) -> Vec<(wgpu::Buffer, u32)> {
        let st = self.st.as_ref().unwrap();
        let tp = &st.tape;
        let nan = 0x7FC0_DEADu32;
        let beef = 0xDEAD_BEEFu32;
        let mut list: Vec<(wgpu::Buffer, u32)> = Vec::new();
        for bufs in [&tp.x, &tp.lw, &tp.lwt] {
            list.extend(bufs.iter().map(|b| (b.clone(), nan)));
        }
        list.extend(tp.anc.iter().map(|b| (b.clone(), beef)));
        for b in [
            &tp.npart,
            &tp.rbsum,
            &tp.rbblk,
            &tp.logz,
            &tp.xhat,
            &tp.cdf,
            &tp.dxhat,
            &tp.dlogz,
            &tp.dx,
            &tp.dx_prev,
            &tp.dlw,
            &tp.dlw_prev,
            &tp.du,
            &tp.gpar,
            &tp.gacc,
            &tp.gpart,
            &tp.grads,
        ] {
            list.push((b.clone(), nan));
        }
        list.push((tp.flags.clone(), beef));
        list.push((tp.rbidx.clone(), beef));
        list.push((tp.lin.clone(), beef));
        list
    }

    /// Bytes of the device buffers the current pass allocated (tape, scratch, backward and
    /// problem buffers; 0 before setup).
    pub fn allocated_bytes(&self) -> u64 {
        let Some(st) = self.st.as_ref() else {
            return 0;
        };
        let tp = &st.tape;
        let rest = [
            &tp.ncoef, &tp.pbuf, &tp.obs, &tp.prior, &tp.runs, &tp.lcheck,
        ];
        self.tape_buffers()
            .iter()
            .map(|(b, _)| b.size())
            .sum::<u64>()
            + rest.iter().map(|b| b.size()).sum::<u64>()
    }

    /// Write every tape buffer once and wait, when the tape is allocated: the device's first
    /// touch of its memory (wgpu's lazy zeroing, and on a software adapter the page faults of
    /// gigabytes of fresh host memory) then belongs to the allocation, not to the first pass.
    pub(super) fn touch_tape(&mut self) -> std::result::Result<(), GpuError> {
        for (b, _) in self.tape_buffers() {
            self.clear(&b, 0, None);
        }
        self.flush()?;
        self.ctx
            .device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| GpuError::Usage(format!("touching the tape: {e}")))?;
        Ok(())
    }

    pub(super) fn fill_garbage(&mut self) -> std::result::Result<(), GpuError> {
        let list = self.tape_buffers();
        self.fill_buffers(&list)
    }

    /// Fill each buffer with its 32-bit pattern (after what was recorded before).
    pub(super) fn fill_buffers(
        &mut self,
        list: &[(wgpu::Buffer, u32)],
    ) -> std::result::Result<(), GpuError> {
        self.flush()?;
        for (b, pat) in list {
            let words = (b.size() / 4) as usize;
            let chunk = words.min(1 << 22);
            let data = vec![*pat; chunk];
            let mut off = 0usize;
            while off < words {
                let len = chunk.min(words - off);
                self.ctx.queue.write_buffer(
                    b,
                    (off * 4) as u64,
                    bytemuck::cast_slice(&data[..len]),
                );
                off += len;
            }
        }
        Ok(())
    }

    fn field(&self, f: Field) -> std::result::Result<(&wgpu::Buffer, usize), GpuError> {
        let st = self
            .st
            .as_ref()
            .ok_or_else(|| GpuError::Usage("setup() first".into()))?;
        let (b, n, t, d) = (st.shape.b, st.shape.n, st.shape.t, st.d);
        let bn = b * n;
        let tp = &st.tape;
        let taped = st.shape.taped;
        let bad = |what: &str, s: usize| {
            GpuError::Usage(if taped {
                format!("no {what} for step {s}")
            } else {
                format!("no {what} for step {s}: a forward-only pass keeps no tape (filter::forward_taped keeps it)")
            })
        };
        fn kept(v: &[wgpu::Buffer], i: usize, taped: bool) -> Option<&wgpu::Buffer> {
            v.get(i).filter(|_| taped)
        }
        Ok(match f {
            Field::X(s) => (
                kept(&tp.x, s, taped).ok_or_else(|| bad("particles", s))?,
                bn * d,
            ),
            Field::Lw(s) => (kept(&tp.lw, s, taped).ok_or_else(|| bad("log W", s))?, bn),
            Field::Lwt(s) => (
                kept(&tp.lwt, s.wrapping_sub(1), taped).ok_or_else(|| bad("log W~", s))?,
                bn,
            ),
            Field::Anc(s) => (
                kept(&tp.anc, s.wrapping_sub(1), taped).ok_or_else(|| bad("ancestors", s))?,
                bn,
            ),
            Field::Npart => (&tp.npart, npart_len(b, n, d, st.shape.ppt)),
            Field::Flags => (&tp.flags, t * b),
            Field::Logz => (&tp.logz, t * b),
            Field::Xhat => (&tp.xhat, t * b * d),
            Field::Dx => (&tp.dx, bn * d),
            Field::Dlw => (&tp.dlw, bn),
            Field::Du => (&tp.du, bn),
            Field::Gpar => (&tp.gpar, bn * d),
            Field::Dxhat => (&tp.dxhat, t * b * d),
            Field::Dlogz => (&tp.dlogz, t * b),
        })
    }

    /// Overwrite a tape buffer (tests inject random stage inputs this way).
    pub fn write_f32(&mut self, f: Field, data: &[f32]) -> std::result::Result<(), GpuError> {
        self.write_field(f, data)
    }

    pub fn write_u32(&mut self, f: Field, data: &[u32]) -> std::result::Result<(), GpuError> {
        self.write_field(f, data)
    }

    pub fn read_f32(&mut self, f: Field) -> std::result::Result<Vec<f32>, GpuError> {
        self.read_field(f)
    }

    pub fn read_u32(&mut self, f: Field) -> std::result::Result<Vec<u32>, GpuError> {
        self.read_field(f)
    }

    /// A tape buffer of 4-byte values, overwritten with `data` (its length checked).
    fn write_field<T: bytemuck::Pod>(
        &mut self,
        f: Field,
        data: &[T],
    ) -> std::result::Result<(), GpuError> {
        let (buf, len) = self.field(f)?;
        if data.len() != len {
            return Err(GpuError::Usage(format!(
                "{f:?} holds {len} values, got {}",
                data.len()
            )));
        }
        let buf = buf.clone();
        self.write_raw(&buf, bytemuck::cast_slice(data))
    }

    /// A tape buffer of 4-byte values, read back.
    fn read_field<T: bytemuck::Pod>(&mut self, f: Field) -> std::result::Result<Vec<T>, GpuError> {
        let (buf, len) = self.field(f)?;
        let buf = buf.clone();
        let raw = self.read_raw(&format!("{f:?}"), &buf, 0, 4 * len as u64)?;
        Ok(bytemuck::cast_slice(&raw).to_vec())
    }
}
