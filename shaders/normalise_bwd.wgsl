// Backward of normalise, per trajectory (one workgroup each). On entry dx and dlw hold the
// adjoints of x_t and log W_t from later steps; adds the estimate's part to dx and writes
// du = dL/du (= dL/dlog r = dL/dlog W~).
#include "model_header"
#include "lib/common.wgsl"
#include "lib/reduce.wgsl"

@group(0) @binding(1) var<storage, read_write> lw: array<f32>;
@group(0) @binding(2) var<storage, read_write> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> dxhat: array<f32>;
@group(0) @binding(4) var<storage, read_write> dlogz: array<f32>;
@group(0) @binding(5) var<storage, read_write> dx: array<f32>;
@group(0) @binding(6) var<storage, read_write> dlw: array<f32>;
@group(0) @binding(7) var<storage, read_write> du: array<f32>;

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
    let tb = (P.t - 1u) * P.b + b;
    // unrolled (see the preprocessor): constant indices keep g in registers
    var g: array<f32, D>;
#unroll k D
    g[{k}] = dxhat[tb * D + {k}u];
#end
    var sl = 0.0;
    for (var i = lo; i < hi; i++) {
        let w = exp(lw[base + i]);
        var dot = 0.0;
        let e = (base + i) * D;
#unroll k D
        dx[e + {k}u] = dx[e + {k}u] + w * g[{k}];
        dot += x[e + {k}u] * g[{k}];
#end
        let dl = dlw[base + i] + w * dot;
        du[base + i] = dl;
        sl += dl;
    }
    let s = wg_sum(li, sl);
    let dz = dlogz[tb];
    for (var i = lo; i < hi; i++) {
        let w = exp(lw[base + i]);
        du[base + i] = du[base + i] - w * s + w * dz;
    }
}
