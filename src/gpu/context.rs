//! Adapter choice, device, pipeline cache and buffer helpers.
use super::{GpuError, GpuOptions};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

/// A compute pipeline with its explicit bind-group layout (binding 0 uniform, then storage).
pub struct Kernel {
    pub name: String,
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
    pub n_storage: u32,
    /// A short hash of the expanded source: tells distinct texts of one stage apart.
    pub hash: u32,
    /// Lines of the expanded source.
    pub lines: usize,
    /// Seconds its pipeline creation took.
    pub create_s: f64,
    /// Set by the first dispatch (which `GpuContext::time_first_dispatches` times).
    pub dispatched: AtomicBool,
}

/// One kernel's first dispatch, timed on its own: on llvmpipe that is where the kernel is
/// compiled to machine code (pipeline creation only translates it), so this is its compile cost
/// plus one run.
#[derive(Clone, Debug)]
pub struct FirstDispatch {
    pub stage: String,
    pub hash: u32,
    pub lines: usize,
    /// Seconds from pipeline creation's start to its end.
    pub create_s: f64,
    /// Seconds of the first dispatch alone (submitted and waited for).
    pub first_s: f64,
}

pub struct GpuContext {
    pub adapter: wgpu::Adapter,
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    pub features: wgpu::Features,
    kernels: Mutex<HashMap<String, Arc<Kernel>>>,
    /// Time each kernel's first dispatch on its own (SDPF_GPU_TRACE, `sdpf bench --compile`).
    time_first: AtomicBool,
    /// `GpuTuning::trace`: print kernel creations and first dispatches.
    trace: bool,
    /// `GpuTuning::dump`: write each expanded kernel source into this folder.
    dump: Option<String>,
    /// The first dispatches timed so far.
    first_log: Mutex<Vec<FirstDispatch>>,
}

fn parse_backends(s: &str) -> wgpu::Backends {
    wgpu::Backends::from_comma_list(s)
}

fn backend_order(opts: &GpuOptions) -> Vec<wgpu::Backends> {
    let explicit = opts
        .backend
        .clone()
        .or_else(|| opts.tuning.wgpu_backend.clone())
        .filter(|s| !s.trim().is_empty());
    match explicit {
        Some(s) => vec![parse_backends(&s)],
        None => vec![wgpu::Backends::VULKAN, wgpu::Backends::GL],
    }
}

fn instance(backends: wgpu::Backends) -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = backends;
    wgpu::Instance::new(desc)
}

fn all_adapters(opts: &GpuOptions) -> Vec<(wgpu::Backends, Vec<wgpu::Adapter>)> {
    if opts.tuning.no_adapter {
        return vec![];
    }
    backend_order(opts)
        .into_iter()
        .map(|b| (b, pollster::block_on(instance(b).enumerate_adapters(b))))
        .collect()
}

fn device_rank(t: wgpu::DeviceType) -> u32 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    }
}

fn choose(opts: &GpuOptions) -> Result<wgpu::Adapter, GpuError> {
    if opts.tuning.no_adapter {
        return Err(GpuError::NoAdapter(
            "SDPF_NO_ADAPTER=1 is set (simulating a machine without any adapter); use the CPU \
             backend (--backend cpu)"
                .into(),
        ));
    }
    let mut seen = Vec::new();
    for (b, adapters) in all_adapters(opts) {
        let mut cands: Vec<wgpu::Adapter> = adapters
            .into_iter()
            .filter(|a| {
                let name = a.get_info().name;
                seen.push(format!("{name} ({:?})", a.get_info().backend));
                opts.adapter
                    .as_ref()
                    .is_none_or(|want| name.to_lowercase().contains(&want.to_lowercase()))
            })
            .collect();
        // within a backend prefer real GPUs over software rasterisers
        cands.sort_by_key(|a| device_rank(a.get_info().device_type));
        if let Some(a) = cands.into_iter().next() {
            return Ok(a);
        }
        let _ = b;
    }
    let tried: Vec<String> = backend_order(opts)
        .iter()
        .map(|b| format!("{b:?}"))
        .collect();
    Err(GpuError::NoAdapter(format!(
        "none found for backends [{}]{}{}; install a Vulkan driver (e.g. mesa-vulkan-drivers for \
         lavapipe) or use the CPU backend (--backend cpu)",
        tried.join(", "),
        opts.adapter
            .as_ref()
            .map(|a| format!(" matching adapter name \"{a}\""))
            .unwrap_or_default(),
        if seen.is_empty() {
            String::new()
        } else {
            format!(" (adapters present: {})", seen.join(", "))
        }
    )))
}

fn describe(info: &wgpu::AdapterInfo) -> String {
    format!(
        "{} ({:?}, {:?}, driver {} {})",
        info.name, info.backend, info.device_type, info.driver, info.driver_info
    )
}

/// One line naming the adapter the GPU path would use, or why there is none.
pub fn adapter_summary() -> Result<String, GpuError> {
    adapter_summary_for(&GpuOptions::default())
}

pub fn adapter_summary_for(opts: &GpuOptions) -> Result<String, GpuError> {
    choose(opts).map(|a| describe(&a.get_info()))
}

/// Adapters found, the one chosen, its limits and features (for `sdpf info`).
pub fn info() -> String {
    info_for(&GpuOptions::default())
}

pub fn info_for(opts: &GpuOptions) -> String {
    let mut s = String::new();
    if opts.tuning.no_adapter {
        s.push_str("SDPF_NO_ADAPTER=1: adapters are hidden\n");
    }
    for (b, adapters) in all_adapters(opts) {
        s.push_str(&format!("backend {b:?}: {} adapter(s)\n", adapters.len()));
        for a in &adapters {
            s.push_str(&format!("  {}\n", describe(&a.get_info())));
        }
    }
    match choose(opts) {
        Ok(a) => {
            let l = a.limits();
            s.push_str(&format!("chosen: {}\n", describe(&a.get_info())));
            s.push_str(&format!(
                "limits: storage buffers/stage {}, max storage binding {} B, max buffer {} B, \
                 workgroup {}x{}x{} (<= {} invocations), workgroups/dim {}, workgroup memory {} B, \
                 uniform offset alignment {}\n",
                l.max_storage_buffers_per_shader_stage,
                l.max_storage_buffer_binding_size,
                l.max_buffer_size,
                l.max_compute_workgroup_size_x,
                l.max_compute_workgroup_size_y,
                l.max_compute_workgroup_size_z,
                l.max_compute_invocations_per_workgroup,
                l.max_compute_workgroups_per_dimension,
                l.max_compute_workgroup_storage_size,
                l.min_uniform_buffer_offset_alignment
            ));
            s.push_str(&format!("features: {:?}\n", a.features()));
        }
        Err(e) => s.push_str(&format!("chosen: none ({e})\n")),
    }
    s
}

type ContextKey = (
    Option<String>,
    Option<String>,
    Option<std::thread::ThreadId>,
);
static CONTEXTS: OnceLock<Mutex<HashMap<ContextKey, Arc<GpuContext>>>> = OnceLock::new();
static DEVICE_PER_THREAD: AtomicBool = AtomicBool::new(false);

/// Kernels (by source hash) whose first dispatch is under way on some device.
static COMPILING: OnceLock<(Mutex<std::collections::HashSet<u32>>, std::sync::Condvar)> =
    OnceLock::new();

/// The turn to run a kernel's first dispatch while devices are per thread (`CompileTurn::take`).
pub(super) struct CompileTurn(u32);

impl CompileTurn {
    /// Waits while another device runs the first dispatch of the same kernel text: llvmpipe
    /// compiles there, and once it has, Mesa's disk cache gives this device the machine code
    /// instead of a second compile of the same kernel on the other core.
    pub(super) fn take(hash: u32) -> CompileTurn {
        let (m, cv) = COMPILING.get_or_init(Default::default);
        let mut busy = m.lock().unwrap();
        while busy.contains(&hash) {
            busy = cv.wait(busy).unwrap();
        }
        busy.insert(hash);
        CompileTurn(hash)
    }
}

impl Drop for CompileTurn {
    fn drop(&mut self) {
        let (m, cv) = COMPILING.get_or_init(Default::default);
        m.lock().unwrap().remove(&self.0);
        cv.notify_all();
    }
}

/// Whether `GpuContext::set_device_per_thread(true)` was called.
pub(super) fn device_per_thread() -> bool {
    DEVICE_PER_THREAD.load(Ordering::Relaxed)
}

impl GpuContext {
    /// From now on each thread gets a device of its own (`get`). Lavapipe compiles a kernel
    /// to machine code at its first dispatch, one kernel at a time per device, so threads that
    /// share a device wait for each other's compiles; the test suites run their threads on
    /// devices of their own so that two compiles use two cores. Every backend keeps to the
    /// context it was made with, so this changes no result.
    pub fn set_device_per_thread(on: bool) {
        DEVICE_PER_THREAD.store(on, Ordering::Relaxed);
    }

    /// The process-wide context for these adapter options (created once: device creation and
    /// pipeline compilation are slow on software drivers), or this thread's after
    /// `set_device_per_thread(true)`.
    pub fn get(opts: &GpuOptions) -> Result<Arc<GpuContext>, GpuError> {
        if opts.tuning.no_adapter {
            return Err(choose(opts).err().unwrap());
        }
        let key = (
            opts.backend
                .clone()
                .or_else(|| opts.tuning.wgpu_backend.clone()),
            opts.adapter.clone(),
            DEVICE_PER_THREAD
                .load(Ordering::Relaxed)
                .then(|| std::thread::current().id()),
        );
        let map = CONTEXTS.get_or_init(Default::default);
        let mut map = map.lock().unwrap();
        if let Some(c) = map.get(&key) {
            return Ok(c.clone());
        }
        let c = Arc::new(Self::create(opts)?);
        map.insert(key, c.clone());
        Ok(c)
    }

    fn create(opts: &GpuOptions) -> Result<GpuContext, GpuError> {
        // Software adapters (lavapipe, llvmpipe) run kernels on threads they spawn here, which
        // inherit this thread's floating-point mode: with flush-to-zero and denormals-are-zero
        // their SIMD code treats denormals as 0, as hardware GPUs do, instead of taking a
        // ~100-cycle assist per operation (a kernel over tiny adjoints ran 20x slower). This
        // thread's own mode is restored when the guard drops.
        let _fp = crate::fpmode::FlushDenormals::new();
        let adapter = choose(opts)?;
        let info = adapter.get_info();
        // the adapter's own limits: the defaults allow only 8 storage buffers per stage
        let limits = adapter.limits();
        // SHADER_INT64 only for Philox's wide multiply (one u64 product instead of four 16-bit
        // ones); SDPF_GPU_INT64=0 leaves it off, to time or test the fallback.
        // SUBGROUP for the NF-DPF backward's subgroup sums (lib/gacc_sg.wgsl)
        let mut want = wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::SUBGROUP;
        if opts.tuning.int64 {
            want |= wgpu::Features::SHADER_INT64;
        }
        let features = adapter.features() & want;
        let desc = wgpu::DeviceDescriptor {
            label: Some("sdpf"),
            required_features: features,
            required_limits: limits.clone(),
            ..Default::default()
        };
        let (device, queue) =
            pollster::block_on(adapter.request_device(&desc)).map_err(|e| GpuError::Device {
                adapter: describe(&info),
                msg: e.to_string(),
            })?;
        Ok(GpuContext {
            adapter,
            device,
            queue,
            info,
            limits,
            features,
            kernels: Mutex::new(HashMap::new()),
            time_first: AtomicBool::new(opts.tuning.trace),
            trace: opts.tuning.trace,
            dump: opts.tuning.dump.clone(),
            first_log: Mutex::new(Vec::new()),
        })
    }

    /// Whether each kernel's first dispatch is submitted and timed on its own.
    pub fn time_first_dispatches(&self) -> bool {
        self.time_first.load(Ordering::Relaxed)
    }

    pub fn set_time_first_dispatches(&self, on: bool) {
        self.time_first.store(on, Ordering::Relaxed);
    }

    /// Records a first dispatch timed by the caller; printed under SDPF_GPU_TRACE.
    pub fn log_first_dispatch(&self, k: &Kernel, first_s: f64) {
        if self.trace {
            eprintln!(
                "[sdpf gpu] first dispatch of {} #{:08x} ({} lines) in {first_s:.2}s [{}]",
                k.name,
                k.hash,
                k.lines,
                std::thread::current().name().unwrap_or("?")
            );
        }
        self.first_log.lock().unwrap().push(FirstDispatch {
            stage: k.name.clone(),
            hash: k.hash,
            lines: k.lines,
            create_s: k.create_s,
            first_s,
        });
    }

    /// The first dispatches timed so far (`time_first_dispatches`), in order.
    pub fn first_dispatches(&self) -> Vec<FirstDispatch> {
        self.first_log.lock().unwrap().clone()
    }

    /// Waits until the queue is idle.
    pub fn wait_idle(&self) -> Result<(), GpuError> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|e| GpuError::Readback {
                what: "queue".into(),
                msg: e.to_string(),
            })
    }

    pub fn summary(&self) -> String {
        describe(&self.info)
    }

    /// Whether kernels may use u64 (the device was created with SHADER_INT64).
    pub fn has_int64(&self) -> bool {
        self.features.contains(wgpu::Features::SHADER_INT64)
    }

    /// Whether kernels may use subgroup operations (the device was created with SUBGROUP).
    pub fn has_subgroups(&self) -> bool {
        self.features.contains(wgpu::Features::SUBGROUP)
    }

    pub fn has_timestamps(&self) -> bool {
        self.features.contains(wgpu::Features::TIMESTAMP_QUERY)
    }

    /// The pipeline of a stage for a model header (cached by the expanded source).
    pub fn kernel(
        &self,
        stage: &str,
        header: &str,
        model_impl: &str,
        n_storage: u32,
    ) -> Result<Arc<Kernel>, GpuError> {
        self.kernel_with(stage, header, model_impl, n_storage, self.has_int64())
    }

    /// As `kernel`, with Philox's wide multiply chosen by the caller (`int64` needs
    /// `has_int64`): the RNG test runs both versions on one adapter.
    pub fn kernel_with(
        &self,
        stage: &str,
        header: &str,
        model_impl: &str,
        n_storage: u32,
        int64: bool,
    ) -> Result<Arc<Kernel>, GpuError> {
        let stage_err = |msg: String| GpuError::Stage {
            stage: stage.to_string(),
            adapter: self.summary(),
            msg,
        };
        if int64 && !self.has_int64() {
            return Err(stage_err(
                "u64 arithmetic asked for, and the device has no SHADER_INT64".into(),
            ));
        }
        let src = super::shaders::expand(stage, header, model_impl, int64).map_err(stage_err)?;
        if let Some(dir) = &self.dump {
            // the expanded source, for reading and profiling a kernel outside sdpf
            let _ = std::fs::write(format!("{dir}/{stage}.wgsl"), &src);
        }
        // bindings after 0 are storage buffers unless the source declares them uniform (the
        // parameters, lib/params)
        let uniform: Vec<u32> = src
            .lines()
            .filter(|l| l.contains("var<uniform>"))
            .filter_map(|l| l.split("@binding(").nth(1)?.split(')').next()?.parse().ok())
            .collect();
        let key = format!("{stage}\n{src}");
        if let Some(k) = self.kernels.lock().unwrap().get(&key) {
            return Ok(k.clone());
        }
        let lim = self.limits.max_storage_buffers_per_shader_stage;
        if n_storage > lim {
            return Err(stage_err(format!(
                "it binds {n_storage} storage buffers and the adapter allows {lim} per shader stage"
            )));
        }
        let t0 = std::time::Instant::now();
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = self
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(stage),
                source: wgpu::ShaderSource::Wgsl(src.into()),
            });
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        }];
        for i in 0..n_storage {
            entries.push(wgpu::BindGroupLayoutEntry {
                binding: i + 1,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: if uniform.contains(&(i + 1)) {
                        wgpu::BufferBindingType::Uniform
                    } else {
                        wgpu::BufferBindingType::Storage { read_only: false }
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            });
        }
        let layout = self
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some(stage),
                entries: &entries,
            });
        let pl = self
            .device
            .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(stage),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            });
        let pipeline = self
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(stage),
                layout: Some(&pl),
                module: &module,
                entry_point: Some("main"),
                compilation_options: Default::default(),
                cache: None,
            });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(stage_err(e.to_string()));
        }
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        key.hash(&mut h);
        let hash = h.finish() as u32;
        let create_s = t0.elapsed().as_secs_f64();
        let lines = key.lines().count();
        if self.trace {
            // the thread's name is the test's under libtest
            eprintln!(
                "[sdpf gpu] created {stage} #{hash:08x} ({} lines) in {create_s:.2}s [{}]",
                lines,
                std::thread::current().name().unwrap_or("?")
            );
        }
        let k = Arc::new(Kernel {
            name: stage.to_string(),
            pipeline,
            layout,
            n_storage,
            hash,
            lines,
            create_s,
            dispatched: AtomicBool::new(false),
        });
        self.kernels.lock().unwrap().insert(key, k.clone());
        Ok(k)
    }

    /// The parameter buffer: a storage buffer that can also be bound as a uniform (lib/params).
    pub fn params_buffer(&self, bytes: u64) -> Result<wgpu::Buffer, GpuError> {
        self.storage_with("pbuf", bytes, wgpu::BufferUsages::UNIFORM)
    }

    pub fn storage(&self, label: &str, bytes: u64) -> Result<wgpu::Buffer, GpuError> {
        self.storage_with(label, bytes, wgpu::BufferUsages::empty())
    }

    /// A storage buffer (also copyable both ways, and `extra`) of `bytes` rounded up to 16.
    fn storage_with(
        &self,
        label: &str,
        bytes: u64,
        extra: wgpu::BufferUsages,
    ) -> Result<wgpu::Buffer, GpuError> {
        let size = bytes.max(16).div_ceil(16) * 16;
        if size > self.limits.max_storage_buffer_binding_size || size > self.limits.max_buffer_size
        {
            return Err(GpuError::Usage(format!(
                "buffer {label} needs {size} bytes; the adapter binds at most {} (max buffer {}); \
                 use fewer particles or trajectories",
                self.limits.max_storage_buffer_binding_size, self.limits.max_buffer_size
            )));
        }
        Ok(self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST
                | extra,
            mapped_at_creation: false,
        }))
    }

    /// Copy `bytes` of `buf` from `offset` back to the host (waits for the queue).
    pub fn read(
        &self,
        what: &str,
        buf: &wgpu::Buffer,
        offset: u64,
        bytes: u64,
    ) -> Result<Vec<u8>, GpuError> {
        Ok(self
            .read_parts(what, &[(buf, offset, bytes)])?
            .pop()
            .unwrap_or_default())
    }

    /// `read` of several (buffer, offset, bytes) ranges with one submission and one wait (a
    /// software adapter's wait costs about as much as a small kernel).
    pub fn read_parts(
        &self,
        what: &str,
        parts: &[(&wgpu::Buffer, u64, u64)],
    ) -> Result<Vec<Vec<u8>>, GpuError> {
        let sizes: Vec<u64> = parts.iter().map(|p| p.2.div_ceil(4) * 4).collect();
        let size: u64 = sizes.iter().sum();
        if size == 0 {
            return Ok(parts.iter().map(|_| vec![]).collect());
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        let mut at = 0;
        for (&(buf, offset, _), &sz) in parts.iter().zip(&sizes) {
            if sz > 0 {
                enc.copy_buffer_to_buffer(buf, offset, &staging, at, sz);
            }
            at += sz;
        }
        self.queue.submit([enc.finish()]);
        let (tx, rx) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, .., move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| GpuError::Readback {
                what: what.into(),
                msg: e.to_string(),
            })?;
        rx.recv()
            .map_err(|e| GpuError::Readback {
                what: what.into(),
                msg: e.to_string(),
            })?
            .map_err(|e| GpuError::Readback {
                what: what.into(),
                msg: e.to_string(),
            })?;
        let view = staging
            .get_mapped_range(..)
            .map_err(|e| GpuError::Readback {
                what: what.into(),
                msg: format!("{e:?}"),
            })?;
        let mut out = Vec::with_capacity(parts.len());
        let mut at = 0usize;
        for (p, &sz) in parts.iter().zip(&sizes) {
            out.push(view[at..at + p.2 as usize].to_vec());
            at += sz as usize;
        }
        drop(view);
        staging.unmap();
        Ok(out)
    }
}
