// The NF-DPF's backward of propose_weigh, first half: normalise's per-particle backward
// (lib/propose_bwd.wgsl), then the backward of the weight's density terms log p(y_t | x_t) and
// log p(x_t | x_{t-1}) from the stored x_t and parent (the measurement flow's and the dynamic
// flow's inverses, recomputed). Writes dL/du, the density terms' dL/dparent to gpar and the
// total dL/dx_t back to dx, where propose_weigh_bwd_draw.wgsl continues through the draw.
// Two kernels instead of one because llvmpipe on Mesa 25 took 74-81 s to compile the whole
// backward at d = 10 (BENCHMARKS.md, "Mesa 25"); the halves take well under a
// minute each, and the draw's half recomputes only the proposal's forward.
#include "lib/propose_bwd.wgsl"

fn particle_bwd(g: u32, r: u32, on: bool) {
    let b = g / P.n;
    let pr = bwd_prologue(g, b);
    // a skipped particle (or one not the thread's) runs on zeros: its terms are exact zeros;
    // its dL/dparent is zero and the draw's half skips it on the same test
    let run = on && !pr.skip;
    var parent = load_parent(b * P.n + anc[g]);
    var y = load_obs(b);
    var xc = pr.xc;
    var gx = pr.gx;
    var dug = pr.dug;
    if !run {
        var zero: V;
        parent = zero;
        y = zero;
        xc = zero;
        gx = zero;
        dug = 0.0;
    }
    let gp = model_bwd_dens(parent, y, xc, &gx, dug);
    if on {
        du[g] = pr.dug;
        if run {
            px_store_dx(g, gx);
            px_store_gpar(g, gp);
        } else {
            px_store_dx(g, pr.gx);
            var zero: V;
            px_store_gpar(g, zero);
        }
    }
}
