// The propose_weigh backward's gradient slices one per thread (lib/gacc.wgsl's gadd, gadd4):
// thread c adds into chunk c's slice. What software adapters run, where a subgroup sum costs
// more than the per-lane updates it saves (BENCHMARKS.md, "NF-DPF").
#include "lib/gacc.wgsl"

fn gacc_setup(c: u32) -> bool {
    GBASE = c * P.np;
    return c < P.nchunks;
}
