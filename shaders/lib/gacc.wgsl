// A backward stage's parameter-gradient updates into its chunk's own slice of
// `gacc: array<vec4<f32>>` (declared by the stage), laid out as nfgen::grad_layout says:
// GBASE = chunk x NPG slots, a multiple of 4. gadd: one slot; gadd4: the q-th four slots of
// the slice (a weight row's, 4-aligned), one storage update where a software adapter runs each
// as a loop over the SIMD lanes.
var<private> GBASE: u32;
fn gadd(i: u32, v: f32) {
    let k = GBASE + i;
    gacc[k >> 2u][k & 3u] += v;
}
fn gadd4(q: u32, v: vec4<f32>) {
    gacc[(GBASE >> 2u) + q] += v;
}
