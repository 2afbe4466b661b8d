// Stage normalise: per trajectory (one workgroup each) log Zhat = logsumexp of u (the
// max-shifted sums came from propose_weigh as one partial (m, sum exp(u - m),
// sum exp(u - m) x) per propose thread), log W = u - log Zhat in place, xhat = sum W x.
// A non-finite log Zhat writes NaN weights and estimate (the driver reports the step and
// trajectory).
#include "model_header"
#include "lib/common.wgsl"
#include "lib/reduce.wgsl"

// The D + 1 sums of each thread (the normaliser first), reduced together.
var<workgroup> red_v: array<f32, RWG * (D + 1u)>;

@group(0) @binding(1) var<storage, read_write> npart: array<f32>;
@group(0) @binding(2) var<storage, read_write> lw: array<f32>;
@group(0) @binding(3) var<storage, read_write> logz: array<f32>;
@group(0) @binding(4) var<storage, read_write> xhat: array<f32>;

@compute @workgroup_size(RWG)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let b = flat_wg(wid, nwg);
    if b >= P.b {
        return;
    }
    let n = P.n;
    let base = b * n;
    let nch = (n + PPT - 1u) / PPT;
    let pbase = b * nch;
    // the thread's partials and particles interleaved (j = li, li + RWG, ...): neighbouring
    // threads read neighbouring elements, so llvmpipe loads a SIMD vector at once instead of
    // gathering from RWG places (the sums' order is free: a rounding difference)
    var mx = -FLT_MAX;
    for (var j = li; j < nch; j += RWG) {
        mx = max(mx, npart[(pbase + j) * (D + 2u)]);
    }
    let m = wg_max(li, mx);
    var se = 0.0;
    // unrolled (see the preprocessor): constant indices keep acc in registers
    var acc: array<f32, D>;
    if m > -FLT_MAX {
        for (var j = li; j < nch; j += RWG) {
            let o = (pbase + j) * (D + 2u);
            let e = exp(npart[o] - m);
            se += e * npart[o + 1u];
#unroll k D
            acc[{k}] += e * npart[o + {k+2}u];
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
    for (var i = li; i < n; i += RWG) {
        if ok {
            lw[base + i] = lw[base + i] - lz;
        } else {
            lw[base + i] = f32_nan();
        }
    }
}
