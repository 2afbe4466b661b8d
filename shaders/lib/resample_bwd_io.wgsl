// Shared by the resample backward kernels (resample_bwd, resample_bwd_tail). The includer
// declares the lw_prev, dx_prev, dlw_prev, rbblk and rbidx bindings, and includes the
// particle-vector accessors (px_store_dx_prev).
//
// Each trajectory's children are cut into blocks of RBP (header) consecutive children, one
// thread each. A block's record in rbblk (stride RB_STRIDE floats):
//   [0, D)          head sums: the block's leading range when it began in an earlier block
//   D               head g
//   [D + 1, 2D + 1) tail sums: the block's last range when it began here and runs on
//   2D + 1          tail g
// and in rbidx (3 u32; kept apart so no index passes through a float register, where
// flush-to-zero could take a small one for a denormal):
//   0  the head range continues past the block's end
//   1  the tail is open
//   2  the tail's ancestor
const RB_STRIDE: u32 = 2u * D + 2u;

// Ancestor j's adjoints from its children's sums.
fn ancestor_write(base: u32, n: u32, j: u32, acc: array<f32, D>, g: f32) {
    px_store_dx_prev(base + j, acc);
    let l = lw_prev[base + j];
    let q = P.alpha * exp(l) + (1.0 - P.alpha) / f32(n);
    dlw_prev[base + j] = g * (1.0 - P.alpha * exp(l) / q);
}
