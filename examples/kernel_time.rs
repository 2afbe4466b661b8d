//! Times one stage kernel as sdpf expanded it, outside the filter, on synthetic buffers: the
//! loop for tuning a kernel on a software adapter, where whole-filter timings are noisy.
//!
//!   SDPF_GPU_DUMP=/tmp/k sdpf bench --backends gpu --models known --particles 1000 --batches 1 --steps 2
//!   cargo run --release --example kernel_time /tmp/k/propose_weigh_bwd.wgsl [more.wgsl ...]
//!
//! The kernels run at N = 1e4 (or N), B = 32, d = m = 10 (the uniform follows
//! shaders/lib/common.wgsl). Storage buffers are filled by name and type: u32 arrays with
//! sorted-ish ancestors, `flags` with 1, `lw*` with log-weights, `gacc` with zeros (NPG slots per
//! backward chunk of CHUNK particles, default 1), the rest with small positive floats times
//! SCALE (default 1; SCALE=1e-36 makes denormal adjoints); a uniform parameter array (the NF
//! model's, lib/params) gets 64 KiB of such floats. REPS dispatches per timing (default 10),
//! best of BEST (default 3). On llvmpipe the first dispatch includes part of the compile, so
//! "compiled in" undercounts it. For the NF-DPF's backward use a small N (e.g. N=1000
//! CHUNK=16): its gradient slices must fit one 128 MB binding.
//! NO_FTZ=1 creates the device without flush-to-zero (sdpf::fpmode) to see what it buys.
//! CHECKS=bounds,loops compiles with only the named run-time checks naga adds (bounds checks,
//! loop bounding; CHECKS=none: neither), to see what they cost.
use std::time::Instant;

fn main() {
    let files: Vec<String> = std::env::args().skip(1).collect();
    if files.is_empty() {
        eprintln!("usage: kernel_time KERNEL.wgsl ... (dump them with SDPF_GPU_DUMP=dir)");
        std::process::exit(2);
    }
    let env = |k: &str| std::env::var(k).ok();
    let (b, d) = (32u32, 10u32);
    // particles per trajectory (N; a smaller one keeps the NF backward's gradient slices bindable)
    let n: u32 = env("N").and_then(|v| v.parse().ok()).unwrap_or(10_000);
    let bn = n * b;
    let reps: u32 = env("REPS").and_then(|v| v.parse().ok()).unwrap_or(10);
    // the best of BEST timed runs (short runs and a high BEST see past a busy shared machine)
    let best_of: u32 = env("BEST").and_then(|v| v.parse().ok()).unwrap_or(3);
    // particles per backward chunk (P.chunk; P.nchunks = ceil(B N / CHUNK))
    let chunk: u32 = env("CHUNK").and_then(|v| v.parse().ok()).unwrap_or(1);
    let scale: f32 = env("SCALE").and_then(|v| v.parse().ok()).unwrap_or(1.0);
    let (device, queue) = {
        let _fp = env("NO_FTZ")
            .is_none()
            .then(sdpf::fpmode::FlushDenormals::new);
        let inst = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle());
        let adapter = pollster::block_on(inst.request_adapter(&Default::default()))
            .expect("an adapter (lavapipe: apt-get install mesa-vulkan-drivers)");
        println!("{}", adapter.get_info().name);
        let limits = adapter.limits();
        // u64 for Philox's wide products, as sdpf asks for it (lib/mulwide64.wgsl)
        pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            required_limits: limits,
            required_features: adapter.features()
                & (wgpu::Features::SHADER_INT64 | wgpu::Features::SUBGROUP),
            ..Default::default()
        }))
        .expect("device")
    };
    let words = (bn * (d + 2)) as usize;
    let floats: Vec<u32> = (0..words)
        .map(|i| ((0.01 + (i % 97) as f32 * 0.003) * scale).to_bits())
        .collect();
    let logw: Vec<u32> = (0..words)
        .map(|i| (-9.21 - (i % 7) as f32 * 0.01).to_bits())
        .collect();
    let anc: Vec<u32> = (0..words as u32).map(|i| (i % n) / 2 * 2).collect();
    let ones: Vec<u32> = vec![1; words];
    let storage = |v: &[u32]| {
        let buf = device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: (v.len() * 4) as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        queue.write_buffer(&buf, 0, bytemuck::cast_slice(v));
        buf
    };
    // b n d m | t t_len key0 key1 | nchunks chunk np always | s0 te lin want |
    // kappa_n alpha log_inv_n coef | prior_kind count br ncr | traj0 pads
    let half = 0.5f32.to_bits();
    let mut params: [u32; 28] = [
        b,
        n,
        d,
        d,
        1,
        20,
        1,
        2,
        bn.div_ceil(chunk),
        chunk,
        0,
        1,
        0,
        0,
        0,
        0,
        half,
        half,
        (-(n as f32).ln()).to_bits(),
        0,
        0,
        0,
        b,
        bn,
        0,
        0,
        0,
        0,
    ];
    let ubuf = device.create_buffer(&wgpu::BufferDescriptor {
        label: None,
        size: std::mem::size_of_val(&params) as u64,
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    queue.write_buffer(&ubuf, 0, bytemuck::cast_slice(&params));
    let entry = |binding: u32, ty| wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty,
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    };
    for f in &files {
        let src = std::fs::read_to_string(f).unwrap_or_else(|e| panic!("{f}: {e}"));
        // P.np: each backward chunk owns NPG gradient slots (the padded layout, nfgen) of a
        // zeroed `gacc`
        let np = if src.contains("const NPG: u32 = ") {
            header_const(&src, "NPG")
        } else {
            0
        };
        params[10] = np;
        queue.write_buffer(&ubuf, 0, bytemuck::cast_slice(&params));
        let gacc_words =
            ((bn.div_ceil(chunk) as usize) * np as usize + bn as usize).next_multiple_of(4);
        // (buffer, is uniform) per binding after 0; a `var<uniform>` array there (the model's
        // parameters, where they fit a uniform binding) gets 64 KiB of small floats
        let bufs: Vec<(wgpu::Buffer, bool)> = src
            .lines()
            .filter(|l| {
                l.contains("var<storage")
                    || (l.contains("var<uniform>") && !l.contains("binding(0)"))
            })
            .map(|l| {
                if l.contains("var<uniform>") {
                    let buf = device.create_buffer(&wgpu::BufferDescriptor {
                        label: None,
                        size: 65536,
                        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                        mapped_at_creation: false,
                    });
                    queue.write_buffer(&buf, 0, bytemuck::cast_slice(&floats[..16384]));
                    return (buf, true);
                }
                let name = l
                    .split('>')
                    .nth(1)
                    .and_then(|r| r.split(':').next())
                    .unwrap_or("");
                let name = name.trim();
                if name == "gacc" {
                    return (storage(&vec![0u32; gacc_words]), false);
                }
                let buf = storage(if name == "flags" {
                    &ones
                } else if l.contains("array<u32>") {
                    &anc
                } else if name.starts_with("lw") {
                    &logw
                } else {
                    &floats
                });
                (buf, false)
            })
            .collect();
        let mut entries = vec![entry(0, wgpu::BufferBindingType::Uniform)];
        for (i, (_, uniform)) in bufs.iter().enumerate() {
            entries.push(entry(
                i as u32 + 1,
                if *uniform {
                    wgpu::BufferBindingType::Uniform
                } else {
                    wgpu::BufferBindingType::Storage { read_only: false }
                },
            ));
        }
        let bgl = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: None,
            entries: &entries,
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: None,
            bind_group_layouts: &[Some(&bgl)],
            immediate_size: 0,
        });
        let t_compile = Instant::now();
        let desc = wgpu::ShaderModuleDescriptor {
            label: None,
            source: wgpu::ShaderSource::Wgsl(src.as_str().into()),
        };
        // CHECKS=bounds,loops keeps only the named run-time checks naga adds (default: all)
        let module = match env("CHECKS") {
            None => device.create_shader_module(desc),
            Some(keep) => {
                let mut checks = wgpu::ShaderRuntimeChecks::checked();
                checks.bounds_checks = keep.contains("bounds");
                checks.force_loop_bounding = keep.contains("loops");
                // SAFETY: timing only; these kernels index within their buffers
                unsafe { device.create_shader_module_trusted(desc, checks) }
            }
        };
        let pipe = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: None,
            layout: Some(&pl),
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        });
        // most of llvmpipe's compile (seconds for long straight-line kernels); the first
        // dispatch below adds the rest, untimed
        eprintln!("compiled in {:.1} s", t_compile.elapsed().as_secs_f64());
        let mut be = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: ubuf.as_entire_binding(),
        }];
        for (i, (buf, _)) in bufs.iter().enumerate() {
            be.push(wgpu::BindGroupEntry {
                binding: i as u32 + 1,
                resource: buf.as_entire_binding(),
            });
        }
        let bg = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &bgl,
            entries: &be,
        });
        // a `// kernel_time: particles_per_thread=K flops_per_particle=F` line (the kernels
        // of examples/mlp_ceiling.rs) sets the dispatch and adds GFLOP/s to the report
        let tag = |key: &str| -> Option<u32> {
            let line = src.lines().find(|l| l.starts_with("// kernel_time:"))?;
            let prefix = format!("{key}=");
            line.split_whitespace()
                .find_map(|w| w.strip_prefix(prefix.as_str()))?
                .parse()
                .ok()
        };
        let flops = tag("flops_per_particle");
        // per-trajectory stages run one workgroup (of RWG threads) per trajectory, the rest 64
        // threads per group
        let groups = if let Some(g) = env("GROUPS").and_then(|v| v.parse::<u32>().ok()) {
            g
        } else if let Some(ppt) = tag("particles_per_thread") {
            bn.div_ceil(ppt).div_ceil(64)
        } else if src.contains("@workgroup_size(RWG)") {
            b
        } else if src.contains("var<storage, read_write> rbblk") {
            // resample_bwd(_tail): one thread per block of RBP children
            (b * (bn / b).div_ceil(header_const(&src, "RBP"))).div_ceil(64)
        } else if src.contains("var<storage, read_write> npart") {
            // propose_weigh: PPT particles per thread
            (b * (bn / b).div_ceil(header_const(&src, "PPT"))).div_ceil(64)
        } else if src.contains("var<storage, read_write> gacc") {
            // propose_weigh_bwd, loss_pl: one thread per chunk
            bn.div_ceil(chunk).div_ceil(64)
        } else {
            bn.div_ceil(64)
        };
        let run = |r: u32| {
            let mut enc = device.create_command_encoder(&Default::default());
            {
                let mut cp = enc.begin_compute_pass(&Default::default());
                cp.set_pipeline(&pipe);
                cp.set_bind_group(0, &bg, &[]);
                for _ in 0..r {
                    cp.dispatch_workgroups(groups, 1, 1);
                }
            }
            queue.submit([enc.finish()]);
            device.poll(wgpu::PollType::wait_indefinitely()).unwrap();
        };
        run(1);
        let mut best = f64::MAX;
        for _ in 0..best_of {
            let t = Instant::now();
            run(reps);
            best = best.min(t.elapsed().as_secs_f64());
        }
        let ns = best * 1e9 / (bn as f64 * reps as f64);
        let rate = flops.map_or(String::new(), |fl| {
            format!("  {:6.1} GFLOP/s", fl as f64 / ns)
        });
        println!(
            "{:40} {ns:8.2} ns per particle{rate}",
            f.rsplit('/').next().unwrap_or(f)
        );
    }
}

/// A `const NAME: u32 = Vu;` of the dumped header (1 if absent).
fn header_const(src: &str, name: &str) -> u32 {
    let prefix = format!("const {name}: u32 = ");
    src.lines()
        .find_map(|l| l.strip_prefix(prefix.as_str()))
        .and_then(|v| v.trim_end_matches(['u', ';']).parse::<u32>().ok())
        .unwrap_or(1)
}
