// Stage resample: per trajectory (one workgroup each) the ESS test and soft systematic
// resampling: q = alpha W + (1 - alpha) / N, the CDF of q / sum q built hierarchically (thread
// sums, workgroup scan, thread prefixes) and pinned to exactly 1 at the end, ancestors by binary
// search of the positions (i + u0) / N (so they come out sorted), log W~ = log W_a - log q_a
// renormalised. Without resampling a_i = i and W~ = W.
#include "model_header"
#include "lib/philox.wgsl"
#include "lib/reduce.wgsl"

@group(0) @binding(1) var<storage, read_write> lw_prev: array<f32>;
@group(0) @binding(2) var<storage, read_write> anc: array<u32>;
@group(0) @binding(3) var<storage, read_write> lwt: array<f32>;
@group(0) @binding(4) var<storage, read_write> flags: array<u32>;
@group(0) @binding(5) var<storage, read_write> cdf: array<f32>;
@group(0) @binding(6) var<storage, read_write> runs: array<u32>;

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
    let cq = (1.0 - P.alpha) / f32(n);
    // one exp per particle: W for the ESS and q, kept in `cdf` until the CDF replaces it
    var s2 = 0.0;
    var sq = 0.0;
    for (var i = lo; i < hi; i++) {
        let w = exp(lw_prev[base + i]);
        s2 += w * w;
        let q = P.alpha * w + cq;
        sq += q;
        cdf[base + i] = q;
    }
    let sums = wg_sum2(li, s2, sq);
    var do_rs = P.always != 0u;
    if !do_rs {
        do_rs = 1.0 / sums.x < P.kappa_n;
    }
    if li == 0u {
        flags[(P.t - 1u) * P.b + b] = select(0u, 1u, do_rs);
    }
    if !do_rs {
        for (var i = li; i < n; i += RWG) {
            anc[base + i] = i;
            lwt[base + i] = lw_prev[base + i];
        }
        return;
    }
    let total = sums.y;
    var c = wg_scan_excl(li, sq / total);
    for (var i = lo; i < hi; i++) {
        c += cdf[base + i] / total;
        // clamped so the CDF stays monotone up to the pinned 1
        cdf[base + i] = min(c, 1.0);
    }
    if hi == n && hi > lo {
        cdf[base + n - 1u] = 1.0;
    }
    storageBarrier();
    // the run's own key and trajectory index: the same draw as the run alone
    let r = run_of(b);
    RNG_KEY = vec2<u32>(runs[4u * r], runs[4u * r + 1u]);
    // (a custom model that numbers its steps from its first observation draws at t - 1)
    let u0 = rng_uniform4(STREAM_RESAMPLE, 0u, P.t - P.step_off, b - r * P.br, 0u).x;
    let nf = f32(n);
    // first j with cdf[j] > pos: a binary search for the thread's first position, then a walk
    // (the positions are sorted and the CDF is monotone, so both find the same j)
    var a = 0u;
    if lo < hi {
        let pos0 = (f32(lo) + u0) / nf;
        var z = n - 1u;
        while a < z {
            let mid = (a + z) / 2u;
            if cdf[base + mid] > pos0 {
                z = mid;
            } else {
                a = mid + 1u;
            }
        }
    }
    // exp(log W~) = W_a / q_a <= min(1 / alpha, N) cannot overflow, so the normaliser is the
    // plain sum of W_a / q_a (no max pass, no second exp). The sum is about N (the draws follow
    // q and sum W = 1); where it is tiny (drawn W_a flushed to 0: alpha near 0 after
    // degeneracy), or NaN, the max-shifted sum takes over.
    var mx = -FLT_MAX;
    var se = 0.0;
    for (var i = lo; i < hi; i++) {
        let pos = (f32(i) + u0) / nf;
        while a < n - 1u && cdf[base + a] <= pos {
            a++;
        }
        anc[base + i] = a;
        let lj = lw_prev[base + a];
        let wj = exp(lj);
        let qj = P.alpha * wj + cq;
        let r = lj - log(qj);
        lwt[base + i] = r;
        mx = max(mx, r);
        se += wj / qj;
    }
    let sd = wg_sum(li, se);
    var z = log(sd);
    if !(sd > 1e-6) {
        let m = wg_max(li, mx);
        var sm = 0.0;
        for (var i = lo; i < hi; i++) {
            sm += exp(lwt[base + i] - m);
        }
        z = m + log(wg_sum(li, sm));
    }
    // interleaved (neighbouring threads, neighbouring elements: one SIMD access on llvmpipe);
    // each thread's own lwt writes above are visible to it, the others' after this barrier
    storageBarrier();
    for (var i = li; i < n; i += RWG) {
        lwt[base + i] = lwt[base + i] - z;
    }
}
