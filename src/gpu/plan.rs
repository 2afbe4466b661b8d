//! Memory and work planning of a pass: the workgroup of the per-trajectory stages and
//! llvmpipe's loop limit (`trajectory_workgroup`, `trajectory_loop_bound`), the chunking of the
//! backward's parameter gradients (`chunk_cap`, `run_chunks`, `grad_chunks`) and their
//! block-wise reduction (`REDUCE_BLOCK`, `gpart_len`), the kernel shapes (`propose_ppt`,
//! `resample_bwd_block`), and the device memory of a pass (`gpu_buffer_bytes`,
//! `gpu_forward_bytes`), from which the driver sizes trajectory groups.
use super::GpuError;

/// Target thread count of the chunked backward kernels: each owns a gradient slice of
/// n_params floats, so this bounds that scratch memory.
const MAX_CHUNKS: usize = 1024;
/// Upper bound on particles per chunk on a hardware GPU (software adapters: SOFTWARE_CHUNK_LEN,
/// since llvmpipe's loop limit counts all of a chunk's loop iterations).
const MAX_CHUNK_LEN: usize = 16;
/// Longest chunk a pass grows to when its gradient slices would not fit one binding with
/// shorter ones (the NF-DPF at N = 1e6 on lavapipe: 154 particles per chunk within 128 MB;
/// Mesa 25 runs it, and on Mesa 22, whose loop limit allows 127 at d = 10, the kernels'
/// loop-limit check reports the chunk as too long).
const GROW_CHUNK_LEN: usize = 1024;

/// Threads per workgroup of the per-trajectory stages (normalise, resample and their backwards;
/// a power of two). Hardware GPUs want many threads per workgroup. A software adapter runs a
/// whole workgroup on one core as SIMD-8 groups that switch at every barrier, so there a small
/// workgroup does the same work with fewer switches, as long as each thread's loops stay under
/// llvmpipe's loop limit (SOFTWARE_LOOP_LIMIT). GpuOptions or `SDPF_GPU_RWG` (`env`) override (tuning,
/// tests); values that are not a power of two up to 256 are ignored.
pub(super) fn trajectory_workgroup(
    info: &wgpu::AdapterInfo,
    opt: Option<u32>,
    env: Option<u32>,
    n: usize,
    alpha: f64,
) -> std::result::Result<u32, GpuError> {
    let valid = |v: &u32| v.is_power_of_two() && *v <= 256;
    let forced = opt.filter(valid).or(env.filter(valid));
    if info.device_type != wgpu::DeviceType::Cpu {
        return Ok(forced.unwrap_or(256));
    }
    let fits = |r: u32| trajectory_loop_bound(n, r as usize, alpha) <= SOFTWARE_LOOP_LIMIT;
    let choice = match forced {
        Some(r) => Some(r).filter(|&r| fits(r)),
        None => {
            // at most SOFTWARE_PER particles per thread: each thread sums its block of the CDF
            // in sequence, so longer blocks drift further from the exact CDF
            let lo = (n.div_ceil(SOFTWARE_PER).next_power_of_two() as u32).max(SOFTWARE_RWG);
            (lo.min(256).trailing_zeros()..=8)
                .map(|k| 1u32 << k)
                .find(|&r| fits(r))
        }
    };
    choice.ok_or_else(|| {
        GpuError::Usage(format!(
            "N = {n} particles per trajectory (alpha = {alpha}) is more than the software \
             adapter {} can filter: llvmpipe stops a kernel's loops after {SOFTWARE_LOOP_LIMIT} \
             iterations in all, and a per-trajectory stage would need up to {} per thread{}; \
             use fewer particles, alpha < 1, a hardware GPU or --backend cpu",
            info.name,
            trajectory_loop_bound(n, forced.unwrap_or(256) as usize, alpha),
            forced.map_or(String::new(), |r| format!(" at a workgroup of {r}"))
        ))
    })
}

/// llvmpipe (lavapipe, and GL on llvmpipe) ends every loop of a kernel, without an error, once
/// the kernel's loops have run this many iterations in all per SIMD group (gallivm's
/// LP_MAX_TGSI_LOOP_ITERATIONS, shared by all loops of a shader). Found when 8-thread
/// workgroups at N = 131075 left ancestors unwritten.
pub const SOFTWARE_LOOP_LIMIT: usize = 65535;

/// An upper bound of one thread's loop iterations in a per-trajectory stage at N particles and
/// `rwg` threads: six passes over its block (resample), the ancestors its walk or its childless
/// gaps cross (each ancestor holds CDF mass >= (1 - alpha) / N, so at most per / (1 - alpha) + 1;
/// with alpha = 1 up to all N), the reductions, a binary search.
pub fn trajectory_loop_bound(n: usize, rwg: usize, alpha: f64) -> usize {
    let per = n.div_ceil(rwg.max(1));
    let cross = if alpha < 1.0 {
        ((per as f64 / (1.0 - alpha)).ceil() as usize + 1).min(n)
    } else {
        n
    };
    6 * per + cross + 2 * rwg + 64
}

/// The software adapter's smallest per-trajectory workgroup: one SIMD-8 group on lavapipe
/// (measured against 32, 64 and 256 in BENCHMARKS.md; correct for any power of two). Larger N
/// takes the smallest power of two that keeps at most SOFTWARE_PER particles per thread and the
/// loops under SOFTWARE_LOOP_LIMIT.
const SOFTWARE_RWG: u32 = 8;

/// Particles per thread above which the software adapter takes a wider workgroup (512: what 256
/// threads give at N = 2^17, where the CDF's rounding was measured against the exact one).
const SOFTWARE_PER: usize = 512;

/// Particles per backward chunk on a software adapter for a model with parameters: 16, as on a
/// hardware GPU. Mesa 22's llvmpipe ends a kernel's loops after SOFTWARE_LOOP_LIMIT iterations
/// in all per thread; the generated NF flows (gpu/nfgen.rs) loop over each coupling's hidden
/// units, 512 iterations per particle at d = 10, width 32, so chunks of up to 127 particles fit
/// there. Mesa 25's llvmpipe has no such limit (tests/gpu/filter.rs runs 1024-particle chunks);
/// longer chunks measured within the noise of 16 on lavapipe (BENCHMARKS.md). Kernels still
/// check the limit (lib/common.wgsl, loop_budget_spent) and report a chunk cut short.
pub const SOFTWARE_CHUNK_LEN: usize = 16;

/// Chunks of the backward's parameter-gradient partials (count, particles each), at most
/// `cap` particles each.
fn grad_chunks(bn: usize, np: usize, cap: usize) -> (usize, usize) {
    grad_chunks_max(bn, np, cap, None)
}

/// As `grad_chunks`, with GpuOptions::max_chunks (else `SDPF_GPU_MAX_CHUNKS`, else MAX_CHUNKS).
fn grad_chunks_max(bn: usize, np: usize, cap: usize, max: Option<usize>) -> (usize, usize) {
    if np == 0 {
        return (bn, 1);
    }
    let max_chunks = max
        .or(super::GpuTuning::env().max_chunks)
        .unwrap_or(MAX_CHUNKS)
        .max(1);
    let c = bn.div_ceil(bn.min(max_chunks)).min(cap.max(1));
    (bn.div_ceil(c), c)
}

/// Most particles per backward chunk (GpuOptions::max_chunk_len, else SDPF_GPU_CHUNK_LEN: the
/// caller passes their first, else SOFTWARE_CHUNK_LEN on a software adapter, MAX_CHUNK_LEN on a hardware GPU).
pub(super) fn chunk_cap(max_chunk_len: Option<usize>, software: bool) -> usize {
    max_chunk_len.unwrap_or(if software {
        SOFTWARE_CHUNK_LEN
    } else {
        MAX_CHUNK_LEN
    })
}

/// The backward chunks of one run of `bn_r` particles (chunks per run, particles per chunk) for
/// `nr` runs side by side with `np` gradient slots each, at most `cap` particles per chunk
/// (`chunk_cap`) and `max_chunks` (GpuOptions::max_chunks) per run, unless the gradient slices
/// would not fit `lim` bytes, one binding.
pub(super) fn run_chunks(
    bn_r: usize,
    nr: usize,
    np: usize,
    cap: usize,
    max_chunks: Option<usize>,
    lim: u64,
) -> (usize, usize) {
    // chunks never straddle runs: each run is partitioned as it would be alone, so a run's
    // gradient sums the same slices in the same order side by side as alone
    if np == 0 {
        grad_chunks(bn_r, np, cap)
    } else {
        let mut c = grad_chunks_max(bn_r, np, cap, max_chunks).1;
        // many runs side by side: longer chunks (up to the cap) keep the gradient slices
        // [R x chunks][NP] within one binding; a run's gradient then sums its particles in
        // fewer, longer slices (the same sum up to f32 rounding)
        let bytes = |c: usize| 4 * (nr * bn_r.div_ceil(c) * np + nr * bn_r) as u64;
        // (past the cap too, up to GROW_CHUNK_LEN, when one pass must hold more particles
        // than the capped slices allow: the kernels check llvmpipe's loop limit)
        while c < cap.max(GROW_CHUNK_LEN) && bytes(c) > lim {
            c += 1;
        }
        (bn_r.div_ceil(c), c)
    }
}

/// The maze backward's chunks (chunks per trajectory, particles per chunk): B x N particles in
/// about `max_chunks` (GpuOptions::max_chunks, else MAX_CHUNKS) chunks of at most `cap`
/// particles that never straddle trajectories (each chunk's dL/do belongs to one trajectory),
/// longer (up to GROW_CHUNK_LEN) where `np` slots per chunk would not fit `lim` bytes otherwise.
pub(super) fn traj_chunks(
    b: usize,
    n: usize,
    np: usize,
    cap: usize,
    max_chunks: Option<usize>,
    lim: u64,
) -> (usize, usize) {
    let target = max_chunks.unwrap_or(MAX_CHUNKS).max(1);
    let mut c = (b * n).div_ceil(target).clamp(1, cap.max(1)).min(n);
    let bytes = |c: usize| 4 * (b * n.div_ceil(c) * np) as u64;
    while c < n.min(cap.max(GROW_CHUNK_LEN)) && bytes(c) > lim {
        c += 1;
    }
    (n.div_ceil(c), c)
}

/// With the backward's updates summed over subgroups (lib/gacc_sg.wgsl) each run's chunks
/// are padded to a multiple of the backward's workgroup (64 threads, one chunk each), so that
/// no subgroup holds chunks of two runs; the padding chunks hold no particles.
pub const SG_CHUNK_ALIGN: usize = 64;

/// Gradient chunk slices per block of reduce_grads_blocks (RGL in lib/common.wgsl): the f32
/// reduction adds about REDUCE_BLOCK + chunks / REDUCE_BLOCK terms in sequence, not every chunk.
pub const REDUCE_BLOCK: usize = 256;

/// Floats of the block sums of the gradient reduction: `nchunks` chunks over at most `nruns`
/// runs (each run's block count rounds up), `np` parameters each.
pub(super) fn gpart_len(nchunks: usize, nruns: usize, np: usize) -> usize {
    ((nchunks.div_ceil(REDUCE_BLOCK) + nruns) * np).max(1)
}

/// The largest single buffer and the total device memory of a pass over `b` trajectories:
/// the tape (particles, log W, log W~, ancestors per step) and the backward's buffers, with a
/// hardware GPU's backward chunks.
pub fn gpu_buffer_bytes(b: usize, n: usize, d: usize, m: usize, t: usize, np: usize) -> (u64, u64) {
    gpu_buffer_bytes_at(b, n, d, m, t, np, MAX_CHUNK_LEN)
}

/// `gpu_buffer_bytes` with backward chunks of at most `chunk_cap` particles.
pub fn gpu_buffer_bytes_at(
    b: usize,
    n: usize,
    d: usize,
    m: usize,
    t: usize,
    np: usize,
    chunk_cap: usize,
) -> (u64, u64) {
    gpu_bytes(b, n, d, m, t, np, chunk_cap, true)
}

/// `gpu_buffer_bytes` of a forward-only pass (`Backend::set_keep_tape(false)`): two steps,
/// no backward buffers.
pub fn gpu_forward_bytes(
    b: usize,
    n: usize,
    d: usize,
    m: usize,
    t: usize,
    np: usize,
) -> (u64, u64) {
    gpu_bytes(b, n, d, m, t, np, MAX_CHUNK_LEN, false)
}

#[allow(clippy::too_many_arguments)]
pub(super) fn gpu_bytes(
    b: usize,
    n: usize,
    d: usize,
    m: usize,
    t: usize,
    np: usize,
    chunk_cap: usize,
    taped: bool,
) -> (u64, u64) {
    let bn = (b * n) as u64;
    if !taped {
        let npart = npart_len(b, n, d, if np > 0 { 1 } else { 4 }) as u64 * 4;
        let largest = (bn * d as u64 * 4).max(npart);
        // x and log W of two steps, ancestors, log W~ and the CDF of one
        let steps = bn * (2 * d as u64 + 5) * 4;
        let fixed = npart + (b * t * (d + m + 3)) as u64 * 4 + (b * (d + 2)) as u64 * 4;
        return (largest, steps + fixed);
    }
    let (nchunks, _) = grad_chunks(b * n, np, chunk_cap);
    // (rounded to whole vec4s, as allocated)
    let gacc = ((nchunks * np) as u64 + bn).next_multiple_of(4) * 4;
    // a run's block count rounds up: at most one extra block per run (at most b runs)
    let gpart = gpart_len(nchunks, b, np) as u64 * 4;
    // the smallest ppt an adapter may take for this model (most partials)
    let npart = npart_len(b, n, d, if np > 0 { 1 } else { 4 }) as u64 * 4;
    let largest = (bn * d as u64 * 4).max(gacc).max(npart);
    let tape = (t as u64 + 1) * bn * (d as u64 + 3) * 4;
    let rb = (b * n.div_ceil(resample_bwd_block(false, n)) * (2 * d + 5) + b) as u64 * 4;
    let fixed = bn * (3 * d as u64 + 7) * 4
        + npart
        + rb
        + gacc
        + gpart
        + (b * t * (2 * d + m + 3)) as u64 * 4
        + (b * (d + 2)) as u64 * 4;
    (largest, tape + fixed)
}

/// Particles per propose_weigh thread. Each thread writes one partial of normalise's sums
/// (d + 2 floats) for its particles, so more particles per thread mean fewer partials to write
/// and read. The known model's body is unrolled over the thread's particles: on lavapipe
/// (N = 1e4, B = 32) 4 per thread took propose_weigh + normalise from 65 to 58 ns per particle
/// (2: 63; 8 and 16 made propose_weigh itself slower, 68 and 88 against 47). A model with
/// parameters takes 1 on a software adapter: the kernel repeats the model per particle, and the
/// NF-DPF's generated flows (gpu/nfgen.rs) are thousands of lines that llvmpipe compiles for
/// seconds each. Hardware GPUs take 4 (enough
/// threads at small N; interleaved particles keep neighbouring threads' accesses together).
pub fn propose_ppt(software: bool, np: usize) -> usize {
    match (software, np) {
        (true, 0) => 4,
        (true, _) => 1,
        (false, _) => 4,
    }
}

/// Children per block of the resample backward (one thread each): 16 on a hardware GPU (many
/// threads), 128 on a software adapter (fewer workgroups: 42 against 60 ns per particle at
/// 16, N = 1e4, B = 32 on lavapipe), or more where a trajectory would have over 4096 blocks,
/// which bounds the walk over following blocks that finishes a range (resample_bwd_tail).
pub fn resample_bwd_block(software: bool, n: usize) -> usize {
    n.div_ceil(4096).max(if software { 128 } else { 16 })
}

/// Floats of the normalise partials for `b` trajectories of `n` particles.
pub(super) fn npart_len(b: usize, n: usize, d: usize, ppt: usize) -> usize {
    b * n.div_ceil(ppt) * (d + 2)
}
