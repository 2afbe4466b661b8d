//! Flush-to-zero (FTZ) and denormals-are-zero (DAZ) for the threads that run the filter.
//!
//! x86 cores take a microcode assist of ~100 cycles for each operation on a denormal float.
//! Particle filters make many: weights of 1e-35 times adjoints, products of tiny adjoints in the
//! backward. Hardware GPUs flush such values; with FTZ/DAZ the CPU path and the software GPU
//! adapters (whose worker threads inherit the mode of the thread that creates the device) do the
//! same. Measured: the lavapipe known-model backward kernel ran 20x slower on denormal adjoints,
//! the CPU path's forward+backward 1.5x slower. Only values below f32's smallest normal
//! (1.2e-38; f64: 2.2e-308) are affected, far below the resolution of any sum they enter.

/// Whether to flush: on unless `SDPF_DENORMALS=keep` (to compare, or for IEEE denormals).
fn wanted() -> bool {
    std::env::var("SDPF_DENORMALS").map_or(true, |v| v != "keep")
}

/// Sets FTZ and DAZ in this thread's MXCSR for its lifetime, then restores the old mode
/// (x86-64; elsewhere nothing).
pub struct FlushDenormals {
    #[cfg(target_arch = "x86_64")]
    old: u32,
}

impl FlushDenormals {
    #[allow(clippy::new_without_default)]
    pub fn new() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            let old = mxcsr();
            if wanted() {
                set_mxcsr(old | FTZ_DAZ);
            }
            FlushDenormals { old }
        }
        #[cfg(not(target_arch = "x86_64"))]
        FlushDenormals {}
    }
}

impl Drop for FlushDenormals {
    fn drop(&mut self) {
        #[cfg(target_arch = "x86_64")]
        set_mxcsr(self.old);
    }
}

/// Sets FTZ and DAZ for the rest of this thread's life (pool threads at start).
pub fn flush_denormals_in_this_thread() {
    #[cfg(target_arch = "x86_64")]
    if wanted() {
        set_mxcsr(mxcsr() | FTZ_DAZ);
    }
}

/// A rayon pool of `threads` threads (0: rayon's default) named `name-i` that flush denormals.
pub fn flushing_pool(threads: usize, name: &'static str) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(move |i| format!("{name}-{i}"))
        .start_handler(|_| flush_denormals_in_this_thread())
        .build()
        .expect("a rayon thread pool")
}

/// Whether this thread flushes denormals (tests).
pub fn flushes_denormals() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        mxcsr() & FTZ_DAZ == FTZ_DAZ
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// MXCSR bits: FTZ (15) and DAZ (6).
#[cfg(target_arch = "x86_64")]
const FTZ_DAZ: u32 = 0x8040;

#[cfg(target_arch = "x86_64")]
fn mxcsr() -> u32 {
    let mut v: u32 = 0;
    // SAFETY: stmxcsr stores the 32-bit control register into `v`.
    unsafe { std::arch::asm!("stmxcsr [{}]", in(reg) &mut v, options(nostack)) };
    v
}

#[cfg(target_arch = "x86_64")]
fn set_mxcsr(v: u32) {
    // SAFETY: ldmxcsr loads a control word read from the register with only mode bits changed;
    // no memory but `v` is touched.
    unsafe { std::arch::asm!("ldmxcsr [{}]", in(reg) &v, options(nostack, readonly)) };
}

#[cfg(test)]
mod tests {
    #[test]
    fn guard_sets_and_restores() {
        let before = super::flushes_denormals();
        {
            let _g = super::FlushDenormals::new();
            if cfg!(target_arch = "x86_64") {
                assert!(super::flushes_denormals());
                // a denormal operand reads as zero
                let tiny = std::hint::black_box(1e-40f32);
                assert_eq!(std::hint::black_box(tiny * 1.0), 0.0);
            }
        }
        assert_eq!(super::flushes_denormals(), before);
    }
}
