// Stage normalise: per trajectory (one workgroup each) u = log W~ + log r, log Zhat =
// max-shifted logsumexp of u, log W = u - log Zhat, xhat = sum W x. A non-finite log Zhat
// writes NaN weights and estimate (the driver reports the step and trajectory).
#include "model_header"
#include "lib/common.wgsl"
#include "lib/reduce.wgsl"

@group(0) @binding(1) var<storage, read_write> lwt: array<f32>;
@group(0) @binding(2) var<storage, read_write> logr: array<f32>;
@group(0) @binding(3) var<storage, read_write> x: array<f32>;
@group(0) @binding(4) var<storage, read_write> lw: array<f32>;
@group(0) @binding(5) var<storage, read_write> logz: array<f32>;
@group(0) @binding(6) var<storage, read_write> xhat: array<f32>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let b = flat_wg(wid, nwg);
    if b >= P.b {
        return;
    }
    let n = P.n;
    let base = b * n;
    let per = (n + RWG - 1u) / RWG;
    let lo = min(li * per, n);
    let hi = min(lo + per, n);
    var mx = -FLT_MAX;
    for (var i = lo; i < hi; i++) {
        let u = lwt[base + i] + logr[base + i];
        lw[base + i] = u;
        mx = max(mx, u);
    }
    let m = wg_max(li, mx);
    var se = 0.0;
    for (var i = lo; i < hi; i++) {
        se += exp(lw[base + i] - m);
    }
    let s = wg_sum(li, se);
    var lz = m + log(s);
    if m <= -FLT_MAX {
        lz = f32_neg_inf();
    }
    let tb = (P.t - 1u) * P.b + b;
    if li == 0u {
        logz[tb] = lz;
    }
    let ok = is_finite(lz);
    // unrolled (see the preprocessor): constant indices keep acc in registers
    var acc: array<f32, D>;
    for (var i = lo; i < hi; i++) {
        if !ok {
            lw[base + i] = f32_nan();
            continue;
        }
        let l = lw[base + i] - lz;
        lw[base + i] = l;
        let w = exp(l);
        let e = (base + i) * D;
#unroll k D
        acc[{k}] += w * x[e + {k}u];
#end
    }
#unroll k D
    let v{k} = wg_sum(li, acc[{k}]);
    if li == 0u {
        xhat[tb * D + {k}u] = select(f32_nan(), v{k}, ok);
    }
#end
}
