// Stage normalise: per trajectory (one workgroup each) u = log W~ + log r, log Zhat =
// max-shifted logsumexp of u, log W = u - log Zhat, xhat = sum W x (computed as
// sum exp(u - m) x / sum exp(u - m), m = max u). A non-finite log Zhat
// writes NaN weights and estimate (the driver reports the step and trajectory).
#include "model_header"
#include "lib/common.wgsl"
#include "lib/reduce.wgsl"

// The D + 1 sums of each thread (the normaliser first), reduced together.
var<workgroup> red_v: array<f32, RWG * (D + 1u)>;

@group(0) @binding(1) var<storage, read_write> lwt: array<f32>;
@group(0) @binding(2) var<storage, read_write> logr: array<f32>;
@group(0) @binding(3) var<storage, read_write> x: array<f32>;
@group(0) @binding(4) var<storage, read_write> lw: array<f32>;
@group(0) @binding(5) var<storage, read_write> logz: array<f32>;
@group(0) @binding(6) var<storage, read_write> xhat: array<f32>;

@compute @workgroup_size(RWG)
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
    // one pass for the normaliser and the unnormalised estimate sum exp(u - m) x, then one
    // reduction of all D + 1 sums (one exp per particle, not one per sum)
    var se = 0.0;
    // unrolled (see the preprocessor): constant indices keep acc in registers
    var acc: array<f32, D>;
    if m > -FLT_MAX {
        for (var i = lo; i < hi; i++) {
            let e = exp(lw[base + i] - m);
            se += e;
            let o = (base + i) * D;
#unroll k D
            acc[{k}] += e * x[o + {k}u];
#end
        }
    }
    let o = li * (D + 1u);
    red_v[o] = se;
#unroll k D
    red_v[o + {k+1}u] = acc[{k}];
#end
    workgroupBarrier();
    for (var st = RWG / 2u; st > 0u; st = st >> 1u) {
        if li < st {
            let p = li * (D + 1u);
            let q = (li + st) * (D + 1u);
#unroll k D
            red_v[p + {k}u] += red_v[q + {k}u];
#end
            red_v[p + D] += red_v[q + D];
        }
        workgroupBarrier();
    }
    let s = workgroupUniformLoad(&red_v[0]);
    var lz = m + log(s);
    if m <= -FLT_MAX {
        lz = f32_neg_inf();
    }
    let tb = (P.t - 1u) * P.b + b;
    let ok = is_finite(lz);
    if li == 0u {
        logz[tb] = lz;
#unroll k D
        xhat[tb * D + {k}u] = select(f32_nan(), red_v[{k+1}u] / s, ok);
#end
    }
    for (var i = lo; i < hi; i++) {
        if ok {
            lw[base + i] = lw[base + i] - lz;
        } else {
            lw[base + i] = f32_nan();
        }
    }
}
