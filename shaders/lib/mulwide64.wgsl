// The 64-bit product of two u32 as (low, high), from one u64 multiply (needs SHADER_INT64):
// llvmpipe turns it into one widening SIMD multiply where the 16-bit-halves version takes four.
fn mulwide(a: u32, b: u32) -> vec2<u32> {
    let p = u64(a) * u64(b);
    return vec2<u32>(u32(p & 0xfffffffflu), u32(p >> 32u));
}
