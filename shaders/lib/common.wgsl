// Shared by every stage: the per-dispatch parameters (binding 0), indexing and float helpers.
struct Params {
    b: u32, n: u32, d: u32, m: u32,
    t: u32, t_len: u32, key0: u32, key1: u32,
    nchunks: u32, chunk: u32, np: u32, always: u32,
    s0: u32, te: u32, lin: u32, want: u32,
    kappa_n: f32, alpha: f32, log_inv_n: f32, coef: f32,
    prior_kind: u32, count: u32, br: u32, ncr: u32,
    traj0: u32, probe: u32, run0: u32, step_off: u32,
}

@group(0) @binding(0) var<uniform> P: Params;

// The run axis: R independent runs side by side, trajectories run-major, P.br trajectories
// per run (P.br = P.b for one run). Run r's parameters start at r * NP in the parameter buffer;
// its filter key and PL coefficient are in runs[4r .. 4r + 3] (key0, key1, coef bits, unused).
fn run_of(b: u32) -> u32 {
    return b / P.br;
}

const STREAM_PRIOR: u32 = 0u;
const STREAM_RESAMPLE: u32 = 1u;
const STREAM_PROPOSAL: u32 = 2u;
const HALF_LOG_2PI: f32 = 0.9189385332046727;
const FLT_MAX: f32 = 3.40282347e38;
// Gradient slices per block of reduce_grads_blocks (gpu/plan.rs REDUCE_BLOCK).
const RGL: u32 = 256u;

// Dispatches past 65535 workgroups are tiled into 2D by the host.
fn flat_wg(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.y * nwg.x + wid.x;
}

// WGSL has no isnan/isinf: test the exponent bits.
fn is_finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

// NaN and -inf cannot be WGSL constants; build them from bits at run time.
fn f32_nan() -> f32 {
    var bits = 0x7fc00000u;
    return bitcast<f32>(bits);
}

fn f32_neg_inf() -> f32 {
    var bits = 0xff800000u;
    return bitcast<f32>(bits);
}

// tanh saturates to +-1 in f32 well before 15; clamping avoids exp overflow (inf/inf = NaN) in
// drivers that build tanh from exp.
fn tanh_safe(x: f32) -> f32 {
    return tanh(clamp(x, -15.0, 15.0));
}

// llvmpipe ends every loop of a kernel, silently, once the kernel's loops have run 65535
// iterations in all per SIMD group (gpu::SOFTWARE_LOOP_LIMIT). Run last, this loop of
// P.probe = 2 iterations (a run-time count, so it is not unrolled away) stops after one when
// that budget is spent; hardware GPUs always run both.
fn loop_budget_spent() -> bool {
    var k = 0u;
    for (var i = 0u; i < P.probe; i++) {
        k++;
    }
    return k < P.probe;
}
