// Philox4x32-10, bit-identical to src/rng.rs. The 32x32 -> 64 products come from "lib/mulwide":
// one u64 multiply where the adapter has SHADER_INT64 (lib/mulwide64.wgsl), 16-bit halves
// elsewhere (lib/mulwide16.wgsl); the host picks one (gpu/shaders.rs).
#include "lib/common.wgsl"
#include "lib/mulwide"

const PHILOX_M0: u32 = 0xD2511F53u;
const PHILOX_M1: u32 = 0xCD9E8D57u;
const PHILOX_W0: u32 = 0x9E3779B9u;
const PHILOX_W1: u32 = 0xBB67AE85u;

fn philox4x32_10(ctr: vec4<u32>, key: vec2<u32>) -> vec4<u32> {
    var c = ctr;
    var k = key;
    for (var r = 0u; r < 10u; r++) {
        if r > 0u {
            k = k + vec2<u32>(PHILOX_W0, PHILOX_W1);
        }
        let p0 = mulwide(PHILOX_M0, c.x);
        let p1 = mulwide(PHILOX_M1, c.z);
        c = vec4<u32>(p1.y ^ c.y ^ k.x, p1.x, p0.y ^ c.w ^ k.y, p0.x);
    }
    return c;
}

// Exactly representable in f32 (24 significant bits), so both paths get the same value.
fn u32_to_unit(x: u32) -> f32 {
    return (f32(x >> 9u) + 0.5) * (1.0 / 8388608.0);
}

// The key of the current run: each kernel sets it (per thread) before drawing.
var<private> RNG_KEY: vec2<u32>;

// `traj` is the trajectory within this pass (and run); P.traj0 offsets it to its index in the
// whole problem when the driver runs the trajectories in groups (the same noise either way).
fn rng_raw(stream: u32, block: u32, step: u32, traj: u32, particle: u32) -> vec4<u32> {
    return philox4x32_10(vec4<u32>((block << 4u) | stream, step, traj + P.traj0, particle), RNG_KEY);
}

fn rng_uniform4(stream: u32, block: u32, step: u32, traj: u32, particle: u32) -> vec4<f32> {
    let r = rng_raw(stream, block, step, traj, particle);
    return vec4<f32>(u32_to_unit(r.x), u32_to_unit(r.y), u32_to_unit(r.z), u32_to_unit(r.w));
}

fn box_muller(u: vec4<f32>) -> vec4<f32> {
    let two_pi = 6.2831855;
    let r0 = sqrt(-2.0 * log(u.x));
    let r1 = sqrt(-2.0 * log(u.z));
    let a0 = two_pi * u.y;
    let a1 = two_pi * u.w;
    return vec4<f32>(r0 * cos(a0), r0 * sin(a0), r1 * cos(a1), r1 * sin(a1));
}

fn rng_normal4(stream: u32, block: u32, step: u32, traj: u32, particle: u32) -> vec4<f32> {
    return box_muller(rng_uniform4(stream, block, step, traj, particle));
}
