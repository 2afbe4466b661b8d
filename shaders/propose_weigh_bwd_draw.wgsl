// The NF-DPF's backward of propose_weigh, second half (after propose_weigh_bwd_dens.wgsl, with
// the same chunk partition): from dL/du and the total dL/dx_t that the first half wrote, the
// backward through the proposal's draw x_t = F(T(mu(x_{t-1}) + sigma eps); y_t) and log q,
// recomputed from the parent and the noise. Adds its dL/dparent to the first half's in gpar
// (in the order the one-kernel backward summed them) and its parameter gradient to the same
// slice of gacc.
#include "lib/propose_bwd.wgsl"

fn particle_bwd(g: u32, r: u32) {
    let b = g / P.n;
    let i = g % P.n;
    let dug = du[g];
    let gx = px_load_dx(g);
    if skips(dug, gx, lw[g]) {
        // the first half stored gpar = 0
        return;
    }
    let parent = load_parent(b * P.n + anc[g]);
    let y = load_obs(b);
    let eps = proposal_noise(b - r * P.br, i);
    let gp = model_bwd_draw(parent, y, eps, gx, dug, px_load_gpar(g));
    px_store_gpar(g, gp);
}
