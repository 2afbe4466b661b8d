//! Times the maze model's per-particle stage (gpu::maze::MazeGpu) on the default adapter: R
//! runs of B trajectories x N particles on the run axis (`setup_runs`: a dispatch per run, one
//! submission and one read-back for all) against R one-run stages each with its own
//! submission and read-backs, forward (propose_weigh and the read-back of x_t, log r) and
//! backward (propose_weigh_bwd, dL/do and the gradient read-back), best of REPS after a
//! warm-up.
//!
//!   WGPU_BACKEND=vulkan cargo run --release --example maze_stage_time -- R B N REPS
use sdpf::gpu::maze::{MazeGpu, MazeStep};
use sdpf::gpu::GpuOptions;
use sdpf::maze::filter_model::{pos_norm, SeSlice};
use sdpf::maze::model::{MazeNet, MazeNorm, ENC, IMG};
use std::time::Instant;

/// (forward, backward) seconds of one step of `r` runs on `g` (set up for them).
fn step(g: &mut MazeGpu, r: usize, b: usize, n: usize) -> (f64, f64) {
    let x: Vec<f32> = (0..r * b * n * 3).map(|i| (i % 97) as f32 * 3.0).collect();
    let anc: Vec<u32> = (0..r * b * n).map(|i| (i % n) as u32).collect();
    let act = vec![10.0f32; r * b * 3];
    let oenc: Vec<f32> = (0..r * b * ENC).map(|i| (i % 13) as f32 * 0.1).collect();
    let gl = vec![0.01f32; r * b * n];
    let seeds: Vec<u64> = (0..r as u64).collect();
    let t0 = Instant::now();
    let inp = MazeStep {
        x_prev: &x,
        anc: &anc,
        act: &act,
        oenc: &oenc,
    };
    g.propose_weigh_runs(1, &seeds, &vec![0; r], &inp, false)
        .unwrap();
    g.read_x_logr().unwrap();
    let tf = t0.elapsed().as_secs_f64();
    let t0 = Instant::now();
    g.begin_backward().unwrap();
    g.propose_weigh_bwd(&gl).unwrap();
    g.read_go().unwrap();
    g.read_grads_runs().unwrap();
    (tf, t0.elapsed().as_secs_f64())
}

fn main() {
    let a: Vec<usize> = std::env::args()
        .skip(1)
        .map(|v| v.parse().expect("R B N REPS: integers"))
        .collect();
    let [r, b, n, reps] = a[..] else {
        panic!("usage: maze_stage_time R B N REPS");
    };
    let net = MazeNet::new();
    let p: Vec<f64> = net.init_params(3).iter().map(|&v| v as f64).collect();
    let norm = MazeNorm {
        pix_mean: vec![0.0; IMG],
        chan_std: [1.0; 3],
        pos_mean: [480.0, 310.0],
        pos_scale: 260.0,
        step_len: 30.0,
    };
    let mut multi = MazeGpu::new(&GpuOptions::default()).unwrap();
    let mut single = MazeGpu::new(&GpuOptions::default()).unwrap();
    eprintln!("adapter: {}", multi.adapter());
    let se = SeSlice::of(&net).unwrap();
    let sp = se.params(&p).unwrap();
    multi.setup_runs(&se.layout, r, b, n).unwrap();
    multi
        .set_params_runs(&vec![sp; r], &vec![pos_norm(&norm); r])
        .unwrap();
    single.setup(&se.layout, b, n).unwrap();
    single.set_params(sp, pos_norm(&norm)).unwrap();
    let best = |f: &mut dyn FnMut() -> (f64, f64)| {
        f();
        (0..reps.max(1))
            .map(|_| f())
            .fold((f64::MAX, f64::MAX), |a, v| (a.0.min(v.0), a.1.min(v.1)))
    };
    let (mf, mb) = best(&mut || step(&mut multi, r, b, n));
    let (sf, sb) = best(&mut || {
        let mut s = (0.0, 0.0);
        for _ in 0..r {
            let v = step(&mut single, 1, b, n);
            s = (s.0 + v.0, s.1 + v.1);
        }
        s
    });
    println!("R={r} B={b} N={n}: the {r}-run stage fwd {mf:.3} s bwd {mb:.3} s; {r} one-run stages fwd {sf:.3} s bwd {sb:.3} s");
}
