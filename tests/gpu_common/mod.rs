//! Shared by the tests/gpu_*.rs suites: the backend (or a loud skip), random inputs, errors.
#![allow(dead_code)]
use sdpf::gpu::{GpuBackend, GpuError, GpuOptions};

/// A GPU backend whose buffers start as garbage. Without an adapter: None after saying so, or a
/// failure when CI=true (a CI run must not pass silently without its GPU tests).
pub fn backend_with(opts: GpuOptions) -> Option<GpuBackend> {
    per_thread_devices();
    or_skip(GpuBackend::new(&opts))
}

/// Each test thread on a device of its own: lavapipe compiles one kernel at a time per device,
/// and the suite's time is nearly all kernel compiles, so two test threads sharing a device
/// would compile on one core.
pub fn per_thread_devices() {
    sdpf::gpu::GpuContext::set_device_per_thread(true);
}

/// What a GPU constructor gave, or None after saying why the tests skip (a failure when
/// CI=true, or for any error other than a missing adapter).
pub fn or_skip<T>(made: Result<T, GpuError>) -> Option<T> {
    match made {
        Ok(b) => Some(b),
        Err(e @ GpuError::NoAdapter(_)) => {
            if std::env::var("CI").is_ok_and(|v| v == "true") {
                panic!("CI=true but the GPU tests cannot run: {e}");
            }
            eprintln!("SKIPPED (no GPU adapter): {e}");
            None
        }
        Err(e) => panic!("GPU backend: {e}"),
    }
}

/// Whether `gpu` has subgroup operations (what GpuOptions::subgroup_grads needs); says the test
/// skips when not.
pub fn has_subgroups_or_skip(gpu: &GpuBackend) -> bool {
    let has = gpu.context().has_subgroups();
    if !has {
        eprintln!(
            "SKIPPED: {} has no subgroup operations",
            gpu.context().summary()
        );
    }
    has
}

pub fn backend() -> Option<GpuBackend> {
    backend_with(GpuOptions {
        fill_garbage: true,
        ..Default::default()
    })
}

/// |a - b| where equal values (the same infinity included) differ by 0 and a NaN or an
/// infinity on one side only by infinity: `f64::max` would skip a NaN difference, and a stage
/// that left a garbage NaN behind would pass.
fn diff(x: f32, y: f32) -> f64 {
    if x == y || (x.is_nan() && y.is_nan()) {
        0.0
    } else if !x.is_finite() || !y.is_finite() {
        f64::INFINITY
    } else {
        (x as f64 - y as f64).abs()
    }
}

/// max |a - b| / max(max |b|, floor): relative to the scale of the reference (finite values).
pub fn max_rel(a: &[f32], b: &[f32], floor: f64) -> f64 {
    assert_eq!(a.len(), b.len());
    let scale = b
        .iter()
        .filter(|v| v.is_finite())
        .map(|v| (*v as f64).abs())
        .fold(floor, f64::max);
    a.iter()
        .zip(b)
        .map(|(x, y)| diff(*x, *y))
        .fold(0.0, f64::max)
        / scale
}

/// Elementwise max |a - b| / max(|b|, floor).
pub fn max_rel_elem(a: &[f32], b: &[f32], floor: f64) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            let e = diff(*x, *y);
            if e == 0.0 {
                0.0
            } else {
                e / (*y as f64).abs().max(floor)
            }
        })
        .fold(0.0, f64::max)
}

pub fn rel_norm(a: &[f64], b: &[f64]) -> f64 {
    let num: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt();
    let den: f64 = b.iter().map(|y| y * y).sum::<f64>().sqrt();
    num / den.max(1e-300)
}
