// Backward of resample, main kernel: one thread per block of RBP consecutive children
// (lib/resample_bwd_io.wgsl), so a trajectory spreads over many workgroups. The systematic
// ancestors are sorted, so the children of ancestor j are one contiguous range. Each thread
// sums the ranges in its block in child order and writes the ancestors whose ranges end inside
// it; a range that began in an earlier block leaves its sums as the block's head, and a range
// that began here and runs on past the block leaves them as its tail, for resample_bwd_tail to
// finish (no atomics, deterministic, and a heavy ancestor's many children are spread over
// many threads). Gradients flow through W and q, not through the discrete choice.
#include "model_header"
#include "lib/common.wgsl"

@group(0) @binding(1) var<storage, read_write> lw_prev: array<f32>;
@group(0) @binding(2) var<storage, read_write> anc: array<u32>;
@group(0) @binding(3) var<storage, read_write> lwt: array<f32>;
@group(0) @binding(4) var<storage, read_write> flags: array<u32>;
@group(0) @binding(5) var<storage, read_write> du: array<f32>;
@group(0) @binding(6) var<storage, read_write> gpar: array<PX>;
@group(0) @binding(7) var<storage, read_write> dx_prev: array<PX>;
@group(0) @binding(8) var<storage, read_write> dlw_prev: array<f32>;
@group(0) @binding(9) var<storage, read_write> rbsum: array<f32>;
@group(0) @binding(10) var<storage, read_write> rbblk: array<f32>;
@group(0) @binding(11) var<storage, read_write> rbidx: array<u32>;

// dL/dparent and dL/dx_{t-1} as vec2 where D is even (generated for the header's D)
#include "lib/pvec_rbwd"
#include "lib/resample_bwd_io.wgsl"

fn block_begin(b: u32) -> f32 {
    return rbsum[b];
}

fn child_grad(g: u32, a: u32) -> ChildGrad {
    return ChildGrad(du[g], px_load_gpar(g));
}

#include "lib/resample_bwd_walk.wgsl"
