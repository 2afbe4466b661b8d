//! Philox4x32-10 in WGSL against src/rng.rs: raw words bit for bit, uniforms exactly, normals
//! within 1e-5 (sin/cos/log differ by ULPs between drivers).
use crate::gpu_common;
use sdpf::rng::{box_muller, philox4x32_10, u32_to_unit, Rng};

#[test]
fn gpu_philox_matches_cpu() {
    let Some(mut gpu) = gpu_common::backend() else {
        return;
    };
    // both wide multiplies where the adapter has u64 (lavapipe does; llvmpipe's GL does not)
    let mut variants = vec![false];
    if gpu.has_int64() {
        variants.push(true);
    }
    for int64 in variants {
        eprintln!("u64 products: {int64}");
        check_philox(&mut gpu, int64);
    }
}

fn check_philox(gpu: &mut sdpf::gpu::GpuBackend, int64: bool) {
    // the known-answer vectors of Random123 first (key = counter words 4..5 of each line)
    let kat: [([u32; 4], [u32; 2], [u32; 4]); 2] = [
        (
            [0; 4],
            [0; 2],
            [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8],
        ),
        (
            [0xffffffff; 4],
            [0xffffffff; 2],
            [0x408f276d, 0x41c83b0e, 0xa20bc7c6, 0x6d5451fd],
        ),
    ];
    for (ctr, key, want) in kat {
        assert_eq!(philox4x32_10(ctr, key), want);
        let seed = key[0] as u64 | (key[1] as u64) << 32;
        // address whose counter is `ctr`: stream | block << 4 = ctr[0]
        let got = gpu
            .philox_probe_with(
                seed,
                &[[ctr[0] & 15, ctr[0] >> 4, ctr[1], ctr[2], ctr[3]]],
                int64,
            )
            .unwrap();
        assert_eq!(got[0].0, want, "KAT on the device");
    }
    let mut addrs = Vec::new();
    for a in 0..4000u32 {
        let h = a.wrapping_mul(2654435761);
        addrs.push([a % 3, (a / 3) % 5, h % 1000, (h >> 10) % 64, h >> 7]);
    }
    for seed in [0u64, 42, 0xDEAD_BEEF_1234_5678] {
        let rng = Rng::new(seed);
        let got = gpu.philox_probe_with(seed, &addrs, int64).unwrap();
        let mut worst = 0f64;
        for (ad, (raw, z)) in addrs.iter().zip(&got) {
            let want = rng.raw(ad[0], ad[1], ad[2], ad[3], ad[4]);
            assert_eq!(*raw, want, "raw words at {ad:?}, seed {seed}");
            let u = want.map(u32_to_unit);
            assert_eq!(raw.map(u32_to_unit), u);
            let zc = box_muller(u);
            for k in 0..4 {
                worst = worst.max((z[k] as f64 - zc[k] as f64).abs());
            }
        }
        eprintln!("seed {seed}: normals max abs diff {worst:.2e}");
        assert!(worst < 1e-5, "normals differ by {worst}");
    }
}
