// The NF-DPF's backward of propose_weigh, second half (after propose_weigh_bwd_dens.wgsl, with
// the same chunk partition): from dL/du and the total dL/dx_t that the first half wrote, the
// backward through the proposal's draw x_t = F(T(mu(x_{t-1}) + sigma eps); y_t) and log q,
// recomputed from the parent and the noise. Adds its dL/dparent to the first half's in gpar
// (in the order the one-kernel backward summed them) and its parameter gradient to the same
// slice of gacc.
#include "lib/propose_bwd.wgsl"

fn particle_bwd(g: u32, r: u32, on: bool) {
    let b = g / P.n;
    let i = g % P.n;
    var dug = du[g];
    var gx = px_load_dx(g);
    // a skipped particle (or one not the thread's) runs on zeros, its terms exact zeros; a
    // skipped particle's gpar is the first half's zero
    let run = on && !skips(dug, gx, lw[g]);
    var parent = load_parent(b * P.n + anc[g]);
    var y = load_obs(b);
    var eps = proposal_noise(b - r * P.br, i);
    var gq = px_load_gpar(g);
    if !run {
        var zero: V;
        parent = zero;
        y = zero;
        eps = zero;
        gx = zero;
        gq = zero;
        dug = 0.0;
    }
    let gp = model_bwd_draw(parent, y, eps, gx, dug, gq);
    if run {
        px_store_gpar(g, gp);
    }
}
