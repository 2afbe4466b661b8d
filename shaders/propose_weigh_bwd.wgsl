// Backward of propose_weigh in one kernel, after normalise's per-particle backward (which
// needs x_t and dL/dx_t too, so it is done here: normalise_bwd.wgsl), for models whose backward
// needs only the stored x_t, the parent and (if at all) the proposal noise: the known model
// where it does not run fused with resample_bwd (propose_resample_bwd.wgsl). The NF-DPF runs
// its backward as two kernels (propose_weigh_bwd_dens.wgsl, propose_weigh_bwd_draw.wgsl).
// Writes dL/du and dL/dparent per particle and adds the parameter gradient into the thread's
// slice of gacc (lib/propose_bwd.wgsl).
#include "lib/propose_bwd.wgsl"

// One particle's backward (g: its index in the pass, r: its run; the model has no parameters,
// so a particle that is not the thread's does nothing).
fn particle_bwd(g: u32, r: u32, on: bool) {
    if !on {
        return;
    }
    let b = g / P.n;
    let i = g % P.n;
    let pr = bwd_prologue(g, b);
    du[g] = pr.dug;
    if pr.skip {
        var zero: V;
        px_store_gpar(g, zero);
        return;
    }
    let parent = load_parent(b * P.n + anc[g]);
    let y = load_obs(b);
    var eps: V;
    if MODEL_BWD_USES_NOISE {
        eps = proposal_noise(b - r * P.br, i);
    }
    let gp = model_propose_weigh_bwd_x(parent, y, eps, pr.xc, pr.gx, pr.dug, GBASE);
    px_store_gpar(g, gp);
}
