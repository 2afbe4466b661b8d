use sdpf::rng::{philox4x32_10, Rng, STREAM_PROPOSAL};

fn hex(s: &str) -> u32 {
    u32::from_str_radix(s, 16).unwrap()
}

#[test]
fn philox_known_answers() {
    let text = include_str!("../data/philox4x32_10_kat.txt");
    let mut n = 0;
    for line in text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
    {
        let f: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(f[0], "philox4x32");
        assert_eq!(f[1], "10");
        let ctr = [hex(f[2]), hex(f[3]), hex(f[4]), hex(f[5])];
        let key = [hex(f[6]), hex(f[7])];
        let want = [hex(f[8]), hex(f[9]), hex(f[10]), hex(f[11])];
        assert_eq!(philox4x32_10(ctr, key), want, "{line}");
        n += 1;
    }
    assert_eq!(n, 3);
}

#[test]
fn normals_have_unit_moments() {
    let rng = Rng::new(42);
    let mut z = [0f32; 10];
    let (mut s1, mut s2, mut n) = (0.0f64, 0.0f64, 0usize);
    for p in 0..20_000u32 {
        rng.normals(STREAM_PROPOSAL, 3, 1, p, &mut z);
        for &v in &z {
            s1 += v as f64;
            s2 += (v as f64).powi(2);
            n += 1;
        }
    }
    let mean = s1 / n as f64;
    let var = s2 / n as f64 - mean * mean;
    // sampling error: sd(mean) = 1/sqrt(n) ~ 0.0022, sd(var) ~ sqrt(2/n) ~ 0.0032; 5 sigma
    assert!(mean.abs() < 0.011, "mean {mean}");
    assert!((var - 1.0).abs() < 0.016, "var {var}");
}

#[test]
fn addresses_are_independent() {
    let rng = Rng::new(1);
    let a = rng.raw(0, 0, 1, 2, 3);
    assert_ne!(a, rng.raw(1, 0, 1, 2, 3));
    assert_ne!(a, rng.raw(0, 1, 1, 2, 3));
    assert_ne!(a, rng.raw(0, 0, 2, 2, 3));
    assert_ne!(a, rng.raw(0, 0, 1, 3, 3));
    assert_ne!(a, rng.raw(0, 0, 1, 2, 4));
    assert_eq!(a, Rng::new(1).raw(0, 0, 1, 2, 3));
}
