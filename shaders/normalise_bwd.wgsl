// Backward of normalise, per trajectory (one workgroup each): only what needs the whole
// trajectory. With u = log W~ + log r, log W = u - log Zhat and xhat = sum W x,
//   dL/du_i = dl_i - W_i s + W_i dL/dlog Zhat,  dl_i = dL/dlog W_i + W_i (x_i . dL/dxhat),
//   s = sum_i dl_i = sum_i dL/dlog W_i + xhat . dL/dxhat   (sum_i W_i x_i = xhat),
// so s needs one sum over the particles and no pass over x. This stage writes dL/dxhat,
// dL/dlog Zhat and s per trajectory (ncoef); propose_weigh_bwd, which reads x_t and dL/dx_t
// anyway, applies the per-particle part (dL/dx_i += W_i dL/dxhat, dL/du_i) before the model's
// backward: the separate pass over x, dx and du that this stage used to make is gone.
#include "model_header"
#include "lib/common.wgsl"
#include "lib/reduce.wgsl"

@group(0) @binding(1) var<storage, read_write> dlw: array<f32>;
@group(0) @binding(2) var<storage, read_write> xhat: array<f32>;
@group(0) @binding(3) var<storage, read_write> dxhat: array<f32>;
@group(0) @binding(4) var<storage, read_write> dlogz: array<f32>;
@group(0) @binding(5) var<storage, read_write> ncoef: array<f32>;

@compute @workgroup_size(RWG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let b = flat_wg(wid, nwg);
    if b >= P.b {
        return;
    }
    let n = P.n;
    let base = b * n;
    var sl = 0.0;
    // interleaved: neighbouring threads read neighbouring elements (one SIMD load on llvmpipe)
    for (var i = li; i < n; i += RWG) {
        sl += dlw[base + i];
    }
    let s = wg_sum(li, sl);
    if li == 0u {
        let tb = (P.t - 1u) * P.b + b;
        let o = b * (D + 2u);
        var dot = 0.0;
#unroll k D
        let g{k} = dxhat[tb * D + {k}u];
        dot += xhat[tb * D + {k}u] * g{k};
        ncoef[o + {k}u] = g{k};
#end
        ncoef[o + D] = dlogz[tb];
        ncoef[o + D + 1u] = s + dot;
    }
}
