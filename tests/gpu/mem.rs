//! Resident memory over many GPU-path passes: training alternates forward+backward passes with
//! validation forwards of another shape, and Mesa 22.3.6's lavapipe grew by about 40 MB per
//! pass doing so (161 / 591 / 986 MB at passes 0 / 10 / 20, examples/gpu_mem.rs) while Mesa 25
//! stays flat. After the first passes (kernels compiled, buffers and pools at their sizes),
//! further passes must not keep growing it.
use crate::gpu_common;

use sdpf::data::linear::{simulate, LinearSpec};
use sdpf::filter::{forward, loss_and_grad, FilterConfig, LossSpec, Prior, Problem};
use sdpf::model::{KnownLinear, Model, Proposal};

fn rss_mb() -> f64 {
    sdpf::bench::read_status("VmRSS:").unwrap_or(0) as f64 / 1048576.0
}

/// Growth allowed over the last 20 of 25 passes. Mesa 22.3.6 grew about 800 MB over as many;
/// Mesa 25.0.7 grew under 10 MB.
const GROWTH_MB: f64 = 48.0;

#[test]
fn gpu_resident_memory_stays_flat_over_many_passes() {
    // alone in a child process: the other tests' allocations would move this one's RSS
    const ME: &str = "mem::gpu_resident_memory_stays_flat_over_many_passes";
    if !crate::alone(ME) {
        return crate::run_alone(ME, &[]);
    }
    let Some(mut gpu) = gpu_common::backend() else {
        return;
    };
    let info = &gpu.context().info;
    if info.driver_info.contains("Mesa 22.") {
        eprintln!(
            "SKIPPED: {} grows resident memory with every pass (a Mesa 22 leak, gone in Mesa \
             25; .ci/install-lavapipe installs Mesa 25 from bookworm-backports)",
            info.driver_info
        );
        return;
    }
    if !std::path::Path::new("/proc/self/status").exists() {
        eprintln!("SKIPPED: no /proc/self/status to read resident memory from");
        return;
    }
    let d = 2;
    let model = Model::Known(KnownLinear::paper(d, Proposal::Bootstrap));
    let data = simulate(&LinearSpec {
        d,
        t: 100,
        trajectories: 30,
        seed: 0,
    });
    let spec = LossSpec {
        w_elbo: 1.0,
        ..Default::default()
    };
    let mut at5 = 0.0;
    for i in 0..25 {
        // every fifth pass a validation-like forward of another shape
        let b = if i % 5 == 4 { 10 } else { 30 };
        let p = Problem {
            model: &model,
            params: &[],
            obs: &data.observations[..b * 100 * d],
            b,
            t: 100,
            cfg: FilterConfig {
                n: 16,
                seed: i as u64,
                ..Default::default()
            },
            prior: Prior::standard_normal(d),
        };
        if b == 10 {
            forward(&mut gpu, &p).unwrap();
        } else {
            loss_and_grad(&mut gpu, &p, &spec).unwrap();
        }
        if i == 4 {
            at5 = rss_mb();
        }
    }
    let end = rss_mb();
    eprintln!("RSS after 5 passes {at5:.0} MB, after 25 {end:.0} MB");
    assert!(
        end - at5 < GROWTH_MB,
        "resident memory grew {:.0} MB over 20 passes ({at5:.0} -> {end:.0} MB), bound {GROWTH_MB} MB",
        end - at5
    );
}
