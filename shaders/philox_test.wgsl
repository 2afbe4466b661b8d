// Test kernel: Philox raw words and Box-Muller normals for a list of addresses
// (stream, block, step, traj, particle), for the bit-for-bit comparison with src/rng.rs.
#include "lib/philox.wgsl"

@group(0) @binding(1) var<storage, read_write> addr: array<u32>;
@group(0) @binding(2) var<storage, read_write> out: array<u32>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let a = flat_wg(wid, nwg) * 64u + li;
    if a >= P.count {
        return;
    }
    RNG_KEY = vec2<u32>(P.key0, P.key1);
    let r = rng_raw(addr[a * 5u], addr[a * 5u + 1u], addr[a * 5u + 2u], addr[a * 5u + 3u], addr[a * 5u + 4u]);
    let z = rng_normal4(addr[a * 5u], addr[a * 5u + 1u], addr[a * 5u + 2u], addr[a * 5u + 3u], addr[a * 5u + 4u]);
    for (var k = 0u; k < 4u; k++) {
        out[a * 8u + k] = r[k];
        out[a * 8u + 4u + k] = bitcast<u32>(z[k]);
    }
}
