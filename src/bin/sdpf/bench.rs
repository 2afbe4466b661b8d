//! `sdpf bench`: the throughput tables and the kernel compile times, printed and written.
use crate::args::{all, BenchArgs, BenchModelArg};
use sdpf::backend::BackendChoice;
use sdpf::data::estimates::ensure_parent;
use std::path::PathBuf;

/// `<out's stem>_<what>.json` beside `out`: the bench's other tables.
fn beside(out: &std::path::Path, what: &str) -> PathBuf {
    out.with_file_name(format!(
        "{}_{what}.json",
        out.file_stem().and_then(|s| s.to_str()).unwrap_or("bench")
    ))
}

fn compile(a: &BenchArgs) -> Result<(), String> {
    // before the first GPU call: Mesa reads it when the device is created. A cold cache is
    // what a new user's machine and every fresh CI machine compile with.
    std::env::set_var("MESA_SHADER_CACHE_DISABLE", "true");
    let rows = sdpf::bench::kernel_compiles(
        a.adapter.clone(),
        a.dim,
        a.hardware_shapes,
        a.compile_only.as_deref(),
        &mut |r| {
            eprintln!(
                "{}: {} ({} lines) created in {:.2} s, first dispatch {:.2} s",
                r.model, r.stage, r.lines, r.create_s, r.first_dispatch_s
            )
        },
    )?;
    println!(
        "{}",
        sdpf::gpu::adapter_summary_for(&sdpf::gpu::GpuOptions {
            adapter: a.adapter.clone(),
            ..Default::default()
        })
        .map_err(|e| e.to_string())?
    );
    print!("{}", sdpf::bench::compile_table(&rows));
    ensure_parent(&a.out)?;
    let p = beside(&a.out, "compile");
    let json = serde_json::json!({"dim": a.dim, "hardware_shapes": a.hardware_shapes,
        "rows": rows, "version": env!("CARGO_PKG_VERSION")});
    std::fs::write(&p, serde_json::to_string_pretty(&json).unwrap())
        .map_err(|e| format!("{}: {e}", p.display()))?;
    println!("wrote {}", p.display());
    Ok(())
}

pub fn run(a: &BenchArgs) -> Result<(), String> {
    if a.compile {
        return compile(a);
    }
    if a.particles.contains(&0) || a.batches.contains(&0) || a.steps == 0 || a.dim == 0 {
        return Err("--particles, --batches, --steps and --dim must all be at least 1".into());
    }
    let cfg = sdpf::bench::BenchConfig {
        backends: all(&a.backends),
        models: all(&a.models),
        particles: a.particles.clone(),
        batches: a.batches.clone(),
        d: a.dim,
        t: a.steps,
        repeats: a.repeats,
        memory_budget: (a.memory_gb * 1e9) as u64,
        checkpoint_every: a.checkpoint_every,
        profile: a.profile,
        max_particle_steps: a.max_particle_steps as u64,
        sample_trajectories: a.sample_trajectories,
    };
    ensure_parent(&a.out)?;
    // the JSON is rewritten after every configuration, so a long run that is stopped keeps
    // what it measured ("complete": false until the end)
    let write = |rows: &[sdpf::bench::BenchRow], complete: bool| {
        let json = serde_json::json!({"config": cfg, "rows": rows, "complete": complete,
            "version": env!("CARGO_PKG_VERSION")});
        std::fs::write(&a.out, serde_json::to_string_pretty(&json).unwrap())
            .map_err(|e| format!("{}: {e}", a.out.display()))
    };
    let mut done: Vec<sdpf::bench::BenchRow> = vec![];
    let mut write_err = None;
    let rows = sdpf::bench::run(&cfg, a.adapter.clone(), &mut |r| {
        done.push(r.clone());
        if let Err(e) = write(&done, false) {
            write_err.get_or_insert(e);
        }
        eprintln!(
            "{} {:?} N={} B={}: {}",
            r.backend,
            r.model,
            r.n,
            r.b,
            match (&r.skipped, r.forward_steps_per_s, r.fwd_bwd_steps_per_s) {
                (Some(w), _, _) => format!("skipped ({w})"),
                (_, Some(f), Some(fb)) => format!("forward {f:.3e}/s, forward+backward {fb:.3e}/s"),
                _ => String::new(),
            }
        );
        if !r.stages.is_empty() {
            let total: f64 = r.stages.iter().map(|s| s.1).sum();
            let parts: Vec<String> = r
                .stages
                .iter()
                .map(|(s, sec, c)| format!("{s} {:.1} ms ({c})", sec * 1e3))
                .collect();
            eprintln!(
                "    device time of forward+backward {:.1} ms: {}",
                total * 1e3,
                parts.join(", ")
            );
        }
    })?;
    if let Some(e) = write_err {
        return Err(e);
    }
    if !rows.is_empty() {
        println!("{}", sdpf::bench::table(&rows));
        print!("{}", sdpf::bench::arithmetic(&rows));
        write(&rows, true)?;
    }
    if a.models.contains(&BenchModelArg::Maze) {
        // one row per path asked for (auto: the GPU path where there is an adapter)
        let mut paths: Vec<BackendChoice> = vec![];
        for &b in &a.backends {
            let path = BackendChoice::from(b).or_any_adapter();
            if !paths.contains(&path) {
                paths.push(path);
            }
        }
        let mut maze_rows = vec![];
        for path in paths {
            let m = sdpf::maze::bench::run(a.maze_trajectories, a.steps, a.maze_particles, path)?;
            println!("{}", sdpf::maze::bench::summary(&m));
            if !m.parts.is_empty() {
                print!("{}", sdpf::maze::bench::parts_table(&m));
            }
            maze_rows.push(m);
        }
        let p = beside(&a.out, "maze");
        std::fs::write(&p, serde_json::to_string_pretty(&maze_rows).unwrap())
            .map_err(|e| format!("{}: {e}", p.display()))?;
        println!("wrote {}", p.display());
    }
    if !rows.is_empty() {
        println!("wrote {}", a.out.display());
    }
    Ok(())
}
