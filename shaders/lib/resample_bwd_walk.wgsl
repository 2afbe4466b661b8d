// The block walk shared by the resample backward's main kernels (resample_bwd,
// propose_resample_bwd): one thread per block of RBP consecutive children (see
// resample_bwd.wgsl). The includer declares the lw_prev, anc, lwt, flags, dx_prev, dlw_prev,
// rbblk and rbidx bindings, includes the particle-vector accessors and lib/resample_bwd_io.wgsl,
// and defines
//   fn block_begin(b: u32) -> f32          the trajectory's sum of dL/du (called once per block)
//   fn child_grad(g: u32, a: u32) -> ChildGrad  child g's dL/du and dL/dparent (a: its ancestor)

struct ChildGrad {
    du: f32,
    gp: array<f32, D>,
}

const NONE: u32 = 0xffffffffu;

// Ancestors z0 .. z1 - 1 have no children.
fn ancestors_zero(base: u32, z0: u32, z1: u32) {
    var zero: array<f32, D>;
    for (var z = z0; z < z1; z++) {
        px_store_dx_prev(base + z, zero);
        dlw_prev[base + z] = 0.0;
    }
}

// Sums and g of a partial range at offset `at` of block record `r`.
fn part_save(r: u32, at: u32, acc: array<f32, D>, g: f32) {
    let o = r * RB_STRIDE + at;
#unroll k D
    rbblk[o + {k}u] = acc[{k}];
#end
    rbblk[o + D] = g;
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let n = P.n;
    let nb = (n + RBP - 1u) / RBP;
    let gid = flat_wg(wid, nwg) * 64u + li;
    if gid >= P.b * nb {
        return;
    }
    let b = gid / nb;
    let blk = gid % nb;
    let base = b * n;
    let lo = blk * RBP;
    let hi = min(lo + RBP, n);
    let sum_dl = block_begin(b);
    if flags[(P.t - 1u) * P.b + b] == 0u {
        for (var i = lo; i < hi; i++) {
            let c = child_grad(base + i, anc[base + i]);
            px_store_dx_prev(base + i, c.gp);
            dlw_prev[base + i] = c.du;
        }
        return;
    }
    // unrolled (see the preprocessor): constant indices keep acc in registers
    var acc: array<f32, D>;
    var g = 0.0;
    var cur = NONE;
    var owned = false;
    var head_cont = false;
    var tail_open = false;
    var prev = NONE;
    if lo > 0u {
        prev = anc[base + lo - 1u];
    }
    for (var i = lo; i < hi; i++) {
        let a = anc[base + i];
        if a != cur {
            if i > lo {
                // the range [.., i) ends inside the block
                if owned {
                    ancestor_write(base, n, cur, acc, g);
                } else {
                    part_save(gid, 0u, acc, g);
                }
            }
            owned = !(i == lo && a == prev);
            if owned {
                // the childless ancestors between the previous range and this one
                var last = prev;
                if i > lo {
                    last = cur;
                }
                ancestors_zero(base, last + 1u, a);
            }
            cur = a;
#unroll k D
            acc[{k}] = 0.0;
#end
            g = 0.0;
        }
        let c = child_grad(base + i, a);
#unroll k D
        acc[{k}] += c.gp[{k}];
#end
        g += c.du - exp(lwt[base + i]) * sum_dl;
    }
    let cont = hi < n && anc[base + hi] == cur;
    if owned {
        if cont {
            tail_open = true;
            part_save(gid, D + 1u, acc, g);
            rbidx[3u * gid + 2u] = cur;
        } else {
            ancestor_write(base, n, cur, acc, g);
        }
    } else {
        part_save(gid, 0u, acc, g);
        head_cont = cont;
    }
    if hi == n {
        ancestors_zero(base, cur + 1u, n);
    }
    rbidx[3u * gid] = select(0u, 1u, head_cont);
    rbidx[3u * gid + 1u] = select(0u, 1u, tail_open);
}
