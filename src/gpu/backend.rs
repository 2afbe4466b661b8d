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
use super::context::{GpuContext, Kernel};
use super::{GpuError, GpuOptions};
use crate::filter::{
    Backend, FilterConfig, FilterError, ForwardOut, Prior, Problem, Result, Run, Runs,
};
use crate::model::{Model, Proposal};
use crate::real::HALF_LOG_2PI;
use std::collections::HashMap;
use std::sync::Arc;

/// Per-dispatch parameters; mirrors `struct Params` in shaders/lib/common.wgsl.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    b: u32,
    n: u32,
    d: u32,
    m: u32,
    t: u32,
    t_len: u32,
    key0: u32,
    key1: u32,
    nchunks: u32,
    chunk: u32,
    np: u32,
    always: u32,
    s0: u32,
    te: u32,
    lin: u32,
    want: u32,
    kappa_n: f32,
    alpha: f32,
    log_inv_n: f32,
    coef: f32,
    prior_kind: u32,
    count: u32,
    /// Trajectories per run (the run axis; = b for one run).
    br: u32,
    /// Backward chunks per run.
    ncr: u32,
    /// Index of this pass's first trajectory in the whole problem (trajectory groups).
    traj0: u32,
    /// 2: the iteration count of loop_budget_spent (lib/common.wgsl).
    probe: u32,
    pad2: u32,
    pad3: u32,
}

/// Uniform slots are 256 bytes apart (the largest offset alignment wgpu allows an adapter).
const SLOT: usize = 256;
const SLOTS: usize = 2048;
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
const WG: usize = 64;
/// Storage buffers of propose_resample_bwd (GL adapters may allow as few as 16 per stage).
const FUSED_BWD_STORAGE: u32 = 15;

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

struct Tape {
    x: Vec<wgpu::Buffer>,
    lw: Vec<wgpu::Buffer>,
    lwt: Vec<wgpu::Buffer>,
    anc: Vec<wgpu::Buffer>,
    /// propose_weigh's per-thread partials of normalise's sums (Field::Npart).
    npart: wgpu::Buffer,
    /// resample_bwd: per trajectory the sum of dL/dlog W~; per block of children its partial
    /// ranges (floats) and their flags and tail ancestor (u32), see lib/resample_bwd_io.wgsl.
    rbsum: wgpu::Buffer,
    rbblk: wgpu::Buffer,
    rbidx: wgpu::Buffer,
    flags: wgpu::Buffer,
    logz: wgpu::Buffer,
    xhat: wgpu::Buffer,
    cdf: wgpu::Buffer,
    dxhat: wgpu::Buffer,
    dlogz: wgpu::Buffer,
    /// Per trajectory of the current backward step: dL/dxhat (d), dL/dlog Zhat, and
    /// s = sum_i dL/dlog W_i + xhat . dL/dxhat (normalise_bwd writes it, propose_weigh_bwd reads it).
    ncoef: wgpu::Buffer,
    dx: wgpu::Buffer,
    dx_prev: wgpu::Buffer,
    dlw: wgpu::Buffer,
    dlw_prev: wgpu::Buffer,
    du: wgpu::Buffer,
    gpar: wgpu::Buffer,
    gacc: wgpu::Buffer,
    /// Per run, block of REDUCE_BLOCK chunks and parameter: the block's gradient sum.
    gpart: wgpu::Buffer,
    grads: wgpu::Buffer,
    lin: wgpu::Buffer,
    pbuf: wgpu::Buffer,
    obs: wgpu::Buffer,
    prior: wgpu::Buffer,
    /// Per run: key0, key1, PL coefficient (f32 bits), unused.
    runs: wgpu::Buffer,
    /// One u32: bits set by kernels that llvmpipe's loop limit cut short (check_loop_limit).
    lcheck: wgpu::Buffer,
}

impl Tape {
    // The buffers of step s (>= 1 for log W~ and ancestors) in the slots the tape keeps.
    fn xs(&self, s: usize) -> &wgpu::Buffer {
        &self.x[s % self.x.len()]
    }
    fn lws(&self, s: usize) -> &wgpu::Buffer {
        &self.lw[s % self.lw.len()]
    }
    fn lwts(&self, s: usize) -> &wgpu::Buffer {
        &self.lwt[(s - 1) % self.lwt.len()]
    }
    fn ancs(&self, s: usize) -> &wgpu::Buffer {
        &self.anc[(s - 1) % self.anc.len()]
    }
}

struct Kernels {
    init: Arc<Kernel>,
    resample: Arc<Kernel>,
    propose: Arc<Kernel>,
    normalise: Arc<Kernel>,
    normalise_bwd: Arc<Kernel>,
    /// Compiled on first use (`lazy_kernel`): a forward alone never needs it, and llvmpipe
    /// takes half a minute over the NF-DPF's.
    propose_bwd: std::sync::OnceLock<Arc<Kernel>>,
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

#[derive(Clone, PartialEq)]
struct ShapeKey {
    /// Runs side by side; b is their total trajectory count.
    r: usize,
    b: usize,
    n: usize,
    t: usize,
    header: String,
    model_impl: &'static str,
    /// Particles per propose_weigh thread (`propose_ppt`).
    ppt: usize,
    /// Children per resample_bwd block (`resample_bwd_block`).
    rbp: usize,
    /// Every step kept for a backward pass; else (a forward-only pass) two steps of particles
    /// and log W, one of ancestors and log W~ (step s in slot s mod the count), and no
    /// backward buffers.
    taped: bool,
}

struct State {
    shape: ShapeKey,
    d: usize,
    /// Gradient slots per chunk and run (grad_layout's len); parameter p's is gslot[p].
    np: usize,
    gslot: Vec<usize>,
    nchunks: usize,
    chunk: usize,
    /// Trajectories per run.
    br: usize,
    /// Filter keys of the runs (loss_pl rewrites the run table with its coefficients).
    seeds: Vec<u64>,
    cfg: FilterConfig,
    base: Params,
    tape: Tape,
    k: Kernels,
    /// With the fused backward: the step whose propose_weigh_bwd waits for its resample_bwd.
    pending_bwd: Option<usize>,
}

struct Profiler {
    qs: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    cap: u32,
    pending: Vec<&'static str>,
    totals: HashMap<&'static str, (f64, usize)>,
    period_ns: f64,
}

/// Raw Philox words and Box-Muller normals of one address.
pub type ProbeOut = ([u32; 4], [f32; 4]);

pub struct GpuBackend {
    ctx: Arc<GpuContext>,
    opts: GpuOptions,
    st: Option<State>,
    enc: Option<wgpu::CommandEncoder>,
    ring: Vec<u8>,
    slots_used: usize,
    ubuf: wgpu::Buffer,
    prof: Option<Profiler>,
    /// Index of this pass's first trajectory in the whole problem (RNG addresses).
    traj0: usize,
    /// Whether the next setups keep the tape (`Backend::set_keep_tape`).
    keep_tape: bool,
}

/// The GPU's gradient slots for `model`'s parameters (nfgen::GradLayout; models without
/// flows keep the parameters' own order).
pub fn grad_layout(model: &Model) -> super::nfgen::GradLayout {
    match model {
        Model::Nf(nf) => super::nfgen::grad_layout(nf),
        _ => super::nfgen::GradLayout {
            slot: (0..model.n_params()).collect(),
            len: model.n_params(),
        },
    }
}

/// The generated model header (WGSL constants), the model implementation file, the f32
/// contents of the parameter/constant buffer, and the generated functions that go after
/// preprocess::GEN_MARK (nfgen; none for the known model, whose matrix helpers read no
/// parameters and so sit in the header itself).
/// `grad` is the model's gradient layout (`grad_layout`), which the NF header and backward
/// address.
fn model_header(
    model: &Model,
    params: &[f64],
    grad: &super::nfgen::GradLayout,
) -> (String, &'static str, Vec<f32>, String) {
    let (d, m) = (model.d(), model.m());
    let mut h = format!(
        "const D: u32 = {d}u;\nconst M: u32 = {m}u;\nconst MAXV: u32 = {}u;\nconst DB: u32 = {}u;\n",
        d.max(m),
        d.div_ceil(4)
    );
    match model {
        Model::Known(k) => {
            h.push_str("const NP: u32 = 0u;\nconst HAS_PARAMS: bool = false;\n");
            h.push_str("alias V = array<f32, MAXV>;\n");
            h.push_str(&format!(
                "const KNOWN_OPTIMAL: bool = {};\n",
                k.proposal == Proposal::Optimal
            ));
            let der: HashMap<&str, Vec<f64>> = k.derived().into_iter().collect();
            // everything the kernels need is folded into the WGSL (no parameter buffer): the
            // scalars as constants, the matrices as straight-line functions below; a storage
            // load costs a per-lane loop on software adapters
            for (name, v) in [
                ("RLD", der["r_logdet"][0]),
                ("QLD", der["q_logdet"][0]),
                ("SLD", der["s_logdet"][0]),
                ("DCONST", d as f64 * HALF_LOG_2PI),
                ("MCONST", m as f64 * HALF_LOG_2PI),
            ] {
                h.push_str(&format!("const KC_{name}: f32 = {:e}f;\n", v as f32));
            }
            for (name, mat, rows, cols) in [
                ("a", &k.a, d, d),
                ("lq", &der["lq"], d, d),
                ("b", &k.b, m, d),
                ("rprec", &der["r_prec"], m, m),
                ("qprec", &der["q_prec"], d, d),
                ("optl", &der["opt_l"], d, d),
                ("optk", &der["opt_k"], d, m),
                ("optm", &der["opt_m"], d, d),
                ("h", &der["h"], m, d),
                ("sprec", &der["s_prec"], m, m),
            ] {
                h.push_str(&known_matrix_fns(name, mat, rows, cols));
            }
            (h, "lib/known.wgsl", Vec::new(), String::new())
        }
        Model::Nf(nf) => {
            h.push_str(&super::nfgen::nf_header(nf, grad));
            (
                h,
                "lib/nf.wgsl",
                params.iter().map(|&v| v as f32).collect(),
                super::nfgen::nf_functions(nf, grad),
            )
        }
    }
}

/// WGSL for one known-model matrix as straight-line code: kn_NAME(v) = M v, kn_NAME_b(v, bias)
/// = bias + M v (the CPU's summation order), kn_NAME_t(v) = M^T v and, when square,
/// kn_NAME_quad(e) = e^T M e. Entries are f32 literals; exact zeros are left out.
fn known_matrix_fns(name: &str, mat: &[f64], rows: usize, cols: usize) -> String {
    let lit = |x: f64| format!("{:e}f", x as f32);
    let nz = |r: usize, c: usize| (mat[r * cols + c] as f32 != 0.0).then(|| lit(mat[r * cols + c]));
    let mut s = String::new();
    let body = |bias: bool| -> String {
        let mut b = String::from("    var o: V;\n");
        for r in 0..rows {
            let mut terms: Vec<String> = if bias {
                vec![format!("bias[{r}]")]
            } else {
                vec![]
            };
            terms.extend((0..cols).filter_map(|c| nz(r, c).map(|a| format!("{a} * v[{c}]"))));
            if terms.is_empty() {
                terms.push("0.0".into());
            }
            b.push_str(&format!("    o[{r}] = {};\n", terms.join(" + ")));
        }
        b + "    return o;\n"
    };
    s.push_str(&format!("fn kn_{name}(v: V) -> V {{\n{}}}\n", body(false)));
    s.push_str(&format!(
        "fn kn_{name}_b(v: V, bias: V) -> V {{\n{}}}\n",
        body(true)
    ));
    let mut t = String::from("    var o: V;\n");
    for c in 0..cols {
        let terms: Vec<String> = (0..rows)
            .filter_map(|r| nz(r, c).map(|a| format!("{a} * v[{r}]")))
            .collect();
        let e = if terms.is_empty() {
            "0.0".to_string()
        } else {
            terms.join(" + ")
        };
        t.push_str(&format!("    o[{c}] = {e};\n"));
    }
    s.push_str(&format!(
        "fn kn_{name}_t(v: V) -> V {{\n{t}    return o;\n}}\n"
    ));
    if rows == cols {
        let terms: Vec<String> = (0..rows)
            .flat_map(|i| (0..cols).map(move |j| (i, j)))
            .filter_map(|(i, j)| nz(i, j).map(|a| format!("e[{i}] * {a} * e[{j}]")))
            .collect();
        let e = if terms.is_empty() {
            "0.0".to_string()
        } else {
            terms.join(" + ")
        };
        s.push_str(&format!(
            "fn kn_{name}_quad(e: V) -> f32 {{\n    return {e};\n}}\n"
        ));
    }
    s
}

/// Threads per workgroup of the per-trajectory stages (normalise, resample and their backwards;
/// a power of two). Hardware GPUs want many threads per workgroup. A software adapter runs a
/// whole workgroup on one core as SIMD-8 groups that switch at every barrier, so there a small
/// workgroup does the same work with fewer switches, as long as each thread's loops stay under
/// llvmpipe's loop limit (SOFTWARE_LOOP_LIMIT). GpuOptions or `SDPF_GPU_RWG` override (tuning,
/// tests); values that are not a power of two up to 256 are ignored.
fn trajectory_workgroup(
    info: &wgpu::AdapterInfo,
    opt: Option<u32>,
    n: usize,
    alpha: f64,
) -> std::result::Result<u32, GpuError> {
    let valid = |v: &u32| v.is_power_of_two() && *v <= 256;
    let forced = opt.filter(valid).or_else(|| {
        std::env::var("SDPF_GPU_RWG")
            .ok()
            .and_then(|v| v.parse::<u32>().ok())
            .filter(valid)
    });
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
/// there. Mesa 25's llvmpipe has no such limit (tests/gpu_filter.rs runs 1024-particle chunks);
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
        .or_else(|| {
            std::env::var("SDPF_GPU_MAX_CHUNKS")
                .ok()
                .and_then(|v| v.parse::<usize>().ok())
        })
        .unwrap_or(MAX_CHUNKS)
        .max(1);
    let c = bn.div_ceil(bn.min(max_chunks)).min(cap.max(1));
    (bn.div_ceil(c), c)
}

/// Gradient chunk slices per block of reduce_grads_blocks (RGL in lib/common.wgsl): the f32
/// reduction adds about REDUCE_BLOCK + chunks / REDUCE_BLOCK terms in sequence, not every chunk.
pub const REDUCE_BLOCK: usize = 256;

/// Floats of the block sums of the gradient reduction: `nchunks` chunks over at most `nruns`
/// runs (each run's block count rounds up), `np` parameters each.
fn gpart_len(nchunks: usize, nruns: usize, np: usize) -> usize {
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
fn gpu_bytes(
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
fn npart_len(b: usize, n: usize, d: usize, ppt: usize) -> usize {
    b * n.div_ceil(ppt) * (d + 2)
}

fn groups(n: usize) -> u32 {
    n.div_ceil(WG) as u32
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
        let prof = (opts.profile && ctx.has_timestamps()).then(|| {
            let cap = 2048u32;
            Profiler {
                qs: ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some("stage timestamps"),
                    ty: wgpu::QueryType::Timestamp,
                    count: 2 * cap,
                }),
                resolve: ctx.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("timestamps"),
                    size: 16 * cap as u64,
                    usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                    mapped_at_creation: false,
                }),
                cap,
                pending: vec![],
                totals: HashMap::new(),
                period_ns: ctx.queue.get_timestamp_period() as f64,
            }
        });
        Ok(GpuBackend {
            ctx,
            opts: opts.clone(),
            st: None,
            enc: None,
            ring: vec![0u8; SLOT * SLOTS],
            slots_used: 0,
            ubuf,
            prof,
            traj0: 0,
            keep_tape: true,
        })
    }

    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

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

    /// propose_weigh_bwd or loss_pl of the current shape, compiled on first use.
    fn lazy_kernel(&self, stage: &'static str) -> Result<Arc<Kernel>> {
        let st = self.st()?;
        let (cell, n_storage) = match stage {
            "propose_weigh_bwd" => (&st.k.propose_bwd, 14),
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

    fn st(&self) -> Result<&State> {
        self.st
            .as_ref()
            .ok_or_else(|| FilterError::Backend("GPU backend: setup() first".into()))
    }

    /// Submit everything recorded so far.
    fn flush(&mut self) -> std::result::Result<(), GpuError> {
        if self.enc.is_none() && self.slots_used == 0 {
            return Ok(());
        }
        let mut enc = self.enc.take().unwrap_or_else(|| {
            self.ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None })
        });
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
        Ok(())
    }

    /// Record one dispatch of `k` over `n_groups` workgroups (tiled into 2D past the adapter's
    /// per-dimension limit) with `p` at binding 0 and `bufs` at bindings 1...
    fn dispatch(
        &mut self,
        k: &Kernel,
        stage: &'static str,
        p: Params,
        bufs: &[&wgpu::Buffer],
        n_groups: u32,
    ) -> std::result::Result<(), GpuError> {
        if n_groups == 0 {
            return Ok(());
        }
        debug_assert_eq!(bufs.len() as u32, k.n_storage, "{}", k.name);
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
                resource: b.as_entire_binding(),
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
        let mut enc = self.enc.take().unwrap_or_else(|| {
            self.ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None })
        });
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

    fn clear(&mut self, buf: &wgpu::Buffer, offset: u64, size: Option<u64>) {
        let mut enc = self.enc.take().unwrap_or_else(|| {
            self.ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None })
        });
        enc.clear_buffer(buf, offset, size);
        self.enc = Some(enc);
    }

    fn write_raw(&mut self, buf: &wgpu::Buffer, data: &[u8]) -> std::result::Result<(), GpuError> {
        // queue writes land before the next submission: submit what came before them first
        self.flush()?;
        if !data.is_empty() {
            self.ctx.queue.write_buffer(buf, 0, data);
        }
        Ok(())
    }

    fn read_raw(
        &mut self,
        what: &str,
        buf: &wgpu::Buffer,
        offset: u64,
        bytes: u64,
    ) -> std::result::Result<Vec<u8>, GpuError> {
        self.flush()?;
        self.ctx.read(what, buf, offset, bytes)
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

    /// An error when a kernel found llvmpipe's loop limit had cut it short (its results would
    /// be wrong); the flag is cleared. Only software adapters have the limit, so a hardware
    /// GPU skips the readback.
    fn check_loop_limit(&mut self) -> Result<()> {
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

    /// Most particles per backward chunk (GpuOptions::max_chunk_len, else SDPF_GPU_CHUNK_LEN,
    /// else SOFTWARE_CHUNK_LEN on a software adapter, MAX_CHUNK_LEN on a hardware GPU).
    fn chunk_cap(&self) -> usize {
        self.opts
            .max_chunk_len
            .or_else(|| {
                // tuning override
                std::env::var("SDPF_GPU_CHUNK_LEN")
                    .ok()
                    .and_then(|v| v.parse::<usize>().ok())
                    .filter(|&v| v >= 1)
            })
            .unwrap_or(if self.adapter_is_software() {
                SOFTWARE_CHUNK_LEN
            } else {
                MAX_CHUNK_LEN
            })
    }

    /// Whether the adapter runs on the CPU (lavapipe, llvmpipe).
    pub fn adapter_is_software(&self) -> bool {
        self.ctx.info.device_type == wgpu::DeviceType::Cpu
    }

    /// Overwrite a tape buffer (tests inject random stage inputs this way).
    pub fn write_f32(&mut self, f: Field, data: &[f32]) -> std::result::Result<(), GpuError> {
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

    pub fn write_u32(&mut self, f: Field, data: &[u32]) -> std::result::Result<(), GpuError> {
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

    pub fn read_f32(&mut self, f: Field) -> std::result::Result<Vec<f32>, GpuError> {
        let (buf, len) = self.field(f)?;
        let buf = buf.clone();
        let raw = self.read_raw(&format!("{f:?}"), &buf, 0, 4 * len as u64)?;
        Ok(bytemuck::cast_slice(&raw).to_vec())
    }

    pub fn read_u32(&mut self, f: Field) -> std::result::Result<Vec<u32>, GpuError> {
        let (buf, len) = self.field(f)?;
        let buf = buf.clone();
        let raw = self.read_raw(&format!("{f:?}"), &buf, 0, 4 * len as u64)?;
        Ok(bytemuck::cast_slice(&raw).to_vec())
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

    #[allow(clippy::too_many_arguments)]
    fn alloc(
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
    fn touch_tape(&mut self) -> std::result::Result<(), GpuError> {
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

    fn fill_garbage(&mut self) -> std::result::Result<(), GpuError> {
        let list = self.tape_buffers();
        self.flush()?;
        for (b, pat) in list {
            let words = (b.size() / 4) as usize;
            let chunk = words.min(1 << 22);
            let data = vec![pat; chunk];
            let mut off = 0usize;
            while off < words {
                let len = chunk.min(words - off);
                self.ctx.queue.write_buffer(
                    &b,
                    (off * 4) as u64,
                    bytemuck::cast_slice(&data[..len]),
                );
                off += len;
            }
        }
        Ok(())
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
        let (d, m) = (model.d(), model.m());
        let nr = runs.len();
        let b = nr * br;
        // the GPU's gradient slots (padded weight rows), computed once for the header, the
        // generated backward and the read-back
        let gl = grad_layout(model);
        let (mut header, model_impl, mut pvals, gen) = model_header(model, runs[0].params, &gl);
        header.push_str(&format!(
            "const RWG: u32 = {}u;\n",
            trajectory_workgroup(
                &self.ctx.info,
                self.opts.trajectory_workgroup,
                cfg.n,
                cfg.alpha
            )?
        ));
        // from here on `np` counts the GPU's gradient slots per chunk, which the parameters
        // map into when the gradient is read back
        let np = gl.len;
        let software = self.adapter_is_software() && !self.opts.hardware_shapes;
        // SDPF_GPU_PPT overrides (tuning)
        let ppt = std::env::var("SDPF_GPU_PPT")
            .ok()
            .and_then(|v| v.parse::<usize>().ok())
            .filter(|&v| v >= 1)
            .unwrap_or_else(|| propose_ppt(software, np));
        let rbp = resample_bwd_block(software, cfg.n);
        header.push_str(&format!(
            "const PPT: u32 = {ppt}u;\nconst RBP: u32 = {rbp}u;\n"
        ));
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
            && std::env::var_os("SDPF_GPU_PAR_STORAGE").is_none();
        header.push_str(&format!(
            "const PAR_UNIFORM: bool = {par_uniform};\nconst NPV: u32 = {}u;\nconst NRUNS: u32 = {nr}u;\n",
            par_words.div_ceil(4).max(1)
        ));
        if !gen.is_empty() {
            header.push_str(super::preprocess::GEN_MARK);
            header.push_str(&gen);
        }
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
        // chunks never straddle runs: each run is partitioned as it would be alone, so a run's
        // gradient sums the same slices in the same order side by side as alone
        let bn_r = br * cfg.n;
        let cap = self.chunk_cap();
        let max_chunks = self.opts.max_chunks;
        let (ncr, chunk) = if np == 0 {
            grad_chunks(bn_r, np, cap)
        } else {
            let mut c = grad_chunks_max(bn_r, np, cap, max_chunks).1;
            // many runs side by side: longer chunks (up to the cap) keep the gradient slices
            // [R x chunks][NP] within one binding; a run's gradient then sums its particles in
            // fewer, longer slices (the same sum up to f32 rounding)
            let lim = self
                .ctx
                .limits
                .max_storage_buffer_binding_size
                .min(self.ctx.limits.max_buffer_size);
            let bytes = |c: usize| 4 * (nr * bn_r.div_ceil(c) * np + nr * bn_r) as u64;
            // (past the cap too, up to GROW_CHUNK_LEN, when one pass must hold more particles
            // than the capped slices allow: the kernels check llvmpipe's loop limit)
            while c < cap.max(GROW_CHUNK_LEN) && bytes(c) > lim {
                c += 1;
            }
            (bn_r.div_ceil(c), c)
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
                init: k("init_particles", 4)?,
                resample: k("resample", 6)?,
                propose: k("propose_weigh", 10)?,
                normalise: k("normalise", 4)?,
                normalise_bwd: k("normalise_bwd", 5)?,
                propose_bwd: Default::default(),
                resample_bwd_sum: k("resample_bwd_sum", 2)?,
                resample_bwd: k("resample_bwd", 11)?,
                resample_bwd_tail: k("resample_bwd_tail", 6)?,
                fused_bwd: if np == 0
                    && !self.opts.separate_backward
                    && self.ctx.limits.max_storage_buffers_per_shader_stage >= FUSED_BWD_STORAGE
                {
                    Some(k("propose_resample_bwd", FUSED_BWD_STORAGE)?)
                } else {
                    None
                },
                loss_pl: Default::default(),
                reduce_blocks: k("reduce_grads_blocks", 2)?,
                reduce: k("reduce_grads", 2)?,
            };
            let tape = self.alloc(&shape, d, m, np, nchunks, pvals.len(), prior_vals.len())?;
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
        let st = self.st.as_mut().unwrap();
        st.cfg = cfg.clone();
        st.seeds = runs.iter().map(|r| r.seed).collect();
        st.base = Params {
            b: b as u32,
            n: cfg.n as u32,
            d: d as u32,
            m: m as u32,
            t: 0,
            t_len: t_len as u32,
            key0: cfg.seed as u32,
            key1: (cfg.seed >> 32) as u32,
            nchunks: nchunks as u32,
            chunk: chunk as u32,
            np: np as u32,
            always: (cfg.kappa >= 1.0) as u32,
            kappa_n: (cfg.kappa * cfg.n as f64) as f32,
            alpha: cfg.alpha as f32,
            log_inv_n: -(cfg.n as f32).ln(),
            prior_kind: prior_kind.unwrap_or(0),
            br: br as u32,
            ncr: ncr as u32,
            traj0: self.traj0 as u32,
            probe: 2,
            ..Default::default()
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

    fn params(&self, t: usize) -> Params {
        let st = self.st.as_ref().unwrap();
        Params {
            t: t as u32,
            ..st.base
        }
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
        let st = self.st()?;
        let k = st.k.init.clone();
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
        let p = self.params(t);
        self.dispatch(&k, "resample", p, &bufs.each_ref(), b)?;
        Ok(())
    }

    fn propose_weigh(&mut self, t: usize) -> Result<()> {
        let st = self.st()?;
        let k = st.k.propose.clone();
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
        if let Some(st) = self.st.as_mut().filter(|s| s.k.fused_bwd.is_some()) {
            // done inside resample_bwd(t), which comes next (propose_resample_bwd.wgsl)
            st.pending_bwd = Some(t);
            return Ok(());
        }
        let k = self.lazy_kernel("propose_weigh_bwd")?;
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
        self.dispatch(&k, "propose_weigh_bwd", p, &bufs.each_ref(), groups(nc))?;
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

    fn set_keep_tape(&mut self, keep: bool) {
        self.keep_tape = keep;
    }

    fn max_trajectories(&mut self, p: &Problem) -> usize {
        let limits = self.ctx.device.limits();
        let cap = self.chunk_cap();
        let (n, d, np) = (p.cfg.n, p.model.d(), grad_layout(p.model).len);
        let taped = self.keep_tape;
        let fits = |bg: usize| {
            let (bind, total) = gpu_bytes(bg, n, d, p.model.m(), p.t, np, cap, taped);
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
