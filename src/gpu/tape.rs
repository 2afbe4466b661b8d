//! The tape: the device buffers of a pass (`Tape`: particles, log W, log W~ and ancestors per
//! step, the per-trajectory outputs, the backward's adjoints and gradient slices, the problem's
//! buffers), the shape they are allocated for (`ShapeKey`), and `Field`, the name of a buffer
//! for tests and tools. Their allocation is `alloc` (`GpuBackend::alloc`).

/// A tape or scratch buffer, for tests and tools that inspect or inject stage inputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Field {
    /// Particles of step t, [B][N][d].
    X(usize),
    /// Normalised log-weights of step t, [B][N].
    Lw(usize),
    /// Resampled log-weights of step t >= 1, [B][N].
    Lwt(usize),
    /// Ancestors of step t >= 1, [B][N].
    Anc(usize),
    /// propose_weigh's partial sums for normalise, [B][ceil(N / ppt)][d + 2] (ppt: particles
    /// per propose thread, `propose_ppt`).
    Npart,
    /// Resampling flags [T][B].
    Flags,
    /// log Zhat [T][B].
    Logz,
    /// Estimates [T][B][d].
    Xhat,
    /// Backward: dL/dx_t, dL/dlog W_t, dL/du, dL/dparent per particle.
    Dx,
    Dlw,
    Du,
    Gpar,
    /// Backward inputs [T][B][d] and [T][B].
    Dxhat,
    Dlogz,
}

pub(super) struct Tape {
    pub(super) x: Vec<wgpu::Buffer>,
    pub(super) lw: Vec<wgpu::Buffer>,
    pub(super) lwt: Vec<wgpu::Buffer>,
    pub(super) anc: Vec<wgpu::Buffer>,
    /// propose_weigh's per-thread partials of normalise's sums (Field::Npart).
    pub(super) npart: wgpu::Buffer,
    /// resample_bwd: per trajectory the sum of dL/dlog W~; per block of children its partial
    /// ranges (floats) and their flags and tail ancestor (u32), see lib/resample_bwd_io.wgsl.
    pub(super) rbsum: wgpu::Buffer,
    pub(super) rbblk: wgpu::Buffer,
    pub(super) rbidx: wgpu::Buffer,
    pub(super) flags: wgpu::Buffer,
    pub(super) logz: wgpu::Buffer,
    pub(super) xhat: wgpu::Buffer,
    pub(super) cdf: wgpu::Buffer,
    pub(super) dxhat: wgpu::Buffer,
    pub(super) dlogz: wgpu::Buffer,
    /// Per trajectory of the current backward step: dL/dxhat (d), dL/dlog Zhat, and
    /// s = sum_i dL/dlog W_i + xhat . dL/dxhat (normalise_bwd writes it, propose_weigh_bwd reads it).
    pub(super) ncoef: wgpu::Buffer,
    pub(super) dx: wgpu::Buffer,
    pub(super) dx_prev: wgpu::Buffer,
    pub(super) dlw: wgpu::Buffer,
    pub(super) dlw_prev: wgpu::Buffer,
    pub(super) du: wgpu::Buffer,
    pub(super) gpar: wgpu::Buffer,
    pub(super) gacc: wgpu::Buffer,
    /// Per run, block of REDUCE_BLOCK chunks and parameter: the block's gradient sum.
    pub(super) gpart: wgpu::Buffer,
    pub(super) grads: wgpu::Buffer,
    pub(super) lin: wgpu::Buffer,
    pub(super) pbuf: wgpu::Buffer,
    pub(super) obs: wgpu::Buffer,
    pub(super) prior: wgpu::Buffer,
    /// Per run: key0, key1, PL coefficient (f32 bits), unused.
    pub(super) runs: wgpu::Buffer,
    /// One u32: bits set by kernels that llvmpipe's loop limit cut short (check_loop_limit).
    pub(super) lcheck: wgpu::Buffer,
}

impl Tape {
    // The buffers of step s (>= 1 for log W~ and ancestors) in the slots the tape keeps.
    pub(super) fn xs(&self, s: usize) -> &wgpu::Buffer {
        &self.x[s % self.x.len()]
    }
    pub(super) fn lws(&self, s: usize) -> &wgpu::Buffer {
        &self.lw[s % self.lw.len()]
    }
    pub(super) fn lwts(&self, s: usize) -> &wgpu::Buffer {
        &self.lwt[(s - 1) % self.lwt.len()]
    }
    pub(super) fn ancs(&self, s: usize) -> &wgpu::Buffer {
        &self.anc[(s - 1) % self.anc.len()]
    }
}

#[derive(Clone, PartialEq)]
pub(super) struct ShapeKey {
    /// Runs side by side; b is their total trajectory count.
    pub(super) r: usize,
    pub(super) b: usize,
    pub(super) n: usize,
    pub(super) t: usize,
    pub(super) header: String,
    pub(super) model_impl: &'static str,
    /// Particles per propose_weigh thread (`propose_ppt`).
    pub(super) ppt: usize,
    /// Children per resample_bwd block (`resample_bwd_block`).
    pub(super) rbp: usize,
    /// Every step kept for a backward pass; else (a forward-only pass) two steps of particles
    /// and log W, one of ancestors and log W~ (step s in slot s mod the count), and no
    /// backward buffers.
    pub(super) taped: bool,
}
