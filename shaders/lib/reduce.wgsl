// Workgroup reductions and scan for the per-trajectory stages (one workgroup per trajectory,
// several elements per thread first). Results are broadcast with workgroupUniformLoad so
// callers may branch on them in uniform control flow. No subgroup size is assumed.
// RWG, the workgroup size (a power of two), comes from the model header: the host picks it for
// the adapter (gpu/plan.rs, trajectory_workgroup).

var<workgroup> red_a: array<f32, RWG>;
var<workgroup> red_b: array<f32, RWG>;
var<workgroup> red_out: vec2<f32>;
var<workgroup> red_flag: u32;

fn wg_sum2(li: u32, a: f32, b: f32) -> vec2<f32> {
    red_a[li] = a;
    red_b[li] = b;
    workgroupBarrier();
    for (var s = RWG / 2u; s > 0u; s = s >> 1u) {
        if li < s {
            red_a[li] = red_a[li] + red_a[li + s];
            red_b[li] = red_b[li] + red_b[li + s];
        }
        workgroupBarrier();
    }
    if li == 0u {
        red_out = vec2<f32>(red_a[0], red_b[0]);
    }
    return workgroupUniformLoad(&red_out);
}

fn wg_sum(li: u32, a: f32) -> f32 {
    return wg_sum2(li, a, 0.0).x;
}

fn wg_max(li: u32, a: f32) -> f32 {
    red_a[li] = a;
    workgroupBarrier();
    for (var s = RWG / 2u; s > 0u; s = s >> 1u) {
        if li < s {
            red_a[li] = max(red_a[li], red_a[li + s]);
        }
        workgroupBarrier();
    }
    if li == 0u {
        red_out = vec2<f32>(red_a[0], 0.0);
    }
    return workgroupUniformLoad(&red_out).x;
}

// Exclusive prefix sum over the threads of the workgroup (Hillis-Steele).
fn wg_scan_excl(li: u32, v: f32) -> f32 {
    red_a[li] = v;
    workgroupBarrier();
    for (var off = 1u; off < RWG; off = off << 1u) {
        var add = 0.0;
        if li >= off {
            add = red_a[li - off];
        }
        workgroupBarrier();
        red_a[li] = red_a[li] + add;
        workgroupBarrier();
    }
    var r = 0.0;
    if li > 0u {
        r = red_a[li - 1u];
    }
    workgroupBarrier();
    return r;
}

// A value one thread read from storage, made uniform for the whole workgroup.
fn wg_bcast_u32(li: u32, v: u32) -> u32 {
    if li == 0u {
        red_flag = v;
    }
    return workgroupUniformLoad(&red_flag);
}
