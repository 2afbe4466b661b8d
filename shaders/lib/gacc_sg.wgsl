// The propose_weigh backward's parameter-gradient updates on a GPU with subgroups: every
// update is summed over the subgroup's threads (subgroupAdd) and added once, by the thread with
// the subgroup's lowest chunk, into that chunk's slice of `gacc` (laid out as lib/gacc.wgsl's).
// A slice is then written by one subgroup, a 32nd (NVIDIA) of the per-thread slices' traffic,
// and the other chunks' slices stay zero for the fixed-order reduction. Every thread of a
// subgroup must reach every update: lib/propose_bwd.wgsl runs a fixed trip count with the
// particles not a thread's switched off (updates of zeros), and the host pads each run's
// chunks to whole workgroups (plan::SG_CHUNK_ALIGN), so no subgroup spans two runs.
var<private> GBASE: u32;
var<private> GWRITE: bool;

fn gacc_setup(c: u32) -> bool {
    let cw = subgroupMin(c);
    GBASE = cw * P.np;
    GWRITE = c == cw;
    return cw < P.nchunks;
}

fn gadd(i: u32, v: f32) {
    let s = subgroupAdd(v);
    if GWRITE {
        let k = GBASE + i;
        gacc[k >> 2u][k & 3u] += s;
    }
}

fn gadd4(q: u32, v: vec4<f32>) {
    let s = subgroupAdd(v);
    if GWRITE {
        gacc[(GBASE >> 2u) + q] += s;
    }
}
