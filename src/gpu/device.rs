//! `Context`: the logical device, its queue, allocator, pipeline cache and recorder.

use super::instance::{self, MessageSink};
use super::memory::MemoryState;
use super::pipeline::{PipelineCache, Prefetch};
use super::profile::Profiler;
use super::record::Recorder;
use super::GpuError;
use ash::vk;
use std::sync::{Arc, Mutex};

/// One physical device as the loader reports it.
#[derive(Clone, Debug)]
pub struct DeviceInfo {
    pub index: usize,
    pub name: String,
    pub kind: &'static str,
    pub(crate) rank: u32,
    pub vendor_id: u32,
    pub device_id: u32,
    pub driver_version: u32,
    pub api_version: String,
}

/// Device facts probed once at creation; call sites read these, never the driver.
#[derive(Clone, Debug)]
pub struct Caps {
    pub subgroup_size: u32,
    pub max_shared_memory: u32,
    pub max_workgroup_invocations: u32,
    pub max_storage_buffer_range: u32,
    pub max_allocation_size: u64,
    pub max_push_constants: u32,
    pub shader_float16: bool,
    pub storage_16bit: bool,
    pub atomic_float_add: bool,
    /// 64-bit integer atomics on storage buffers (the deterministic fixed-point scatter).
    pub int64_atomics: bool,
    pub cooperative_matrix: bool,
    pub unified_memory: bool,
    pub timestamp_period_ns: f32,
    pub timestamps: bool,
    /// (size in bytes, device-local) per memory heap.
    pub heaps: Vec<(u64, bool)>,
    pub driver: String,
    /// Driver quirk: the total loop iterations one invocation may run before the driver stops
    /// every loop without an error (llvmpipe: 65,535, Mesa `LP_MAX_TGSI_LOOP_ITERATIONS`);
    /// `None` where there is no such cap. Kernels with long per-invocation loops check it.
    pub max_loop_iterations: Option<u32>,
    /// Uniform-buffer windows a kernel may bind ([`UNIFORM_SLOTS`] through
    /// VK_KHR_push_descriptor; 0 where the extension is missing). On llvmpipe a uniform-buffer
    /// load is a scalar load + broadcast (subgroup-uniform offset) or a hardware gather, where
    /// a buffer-reference load is a loop over the lanes.
    pub uniform_slots: u32,
    /// Bytes one window may span (`maxUniformBufferRange`, at most 64 KiB is assumed by kernels).
    pub max_uniform_range: u32,
    /// `minUniformBufferOffsetAlignment`: a window's start must be a multiple of it.
    pub uniform_align: u64,
    /// `maxTexelBufferElements`: the most RGBA32F texels a whole-buffer texel view
    /// (`TEXEL_SLOTS` of binding 1, present wherever `uniform_slots` > 0) may hold.
    pub max_texels: u64,
}

/// Uniform-buffer bindings in set 0 (binding 0, an array), pushed per dispatch
/// (`WINDOW_SLOTS` in glsl/include/codes.glsl; lavapipe allows 15 per stage).
pub const UNIFORM_SLOTS: u32 = super::codes::WINDOW_SLOTS;
/// f32 values of one uniform window as the kernels declare it (`WINDOW_FLOATS`).
pub const WINDOW_FLOATS: usize = super::codes::WINDOW_FLOATS as usize;
/// Bytes of one uniform window.
pub const WINDOW_BYTES: u64 = WINDOW_FLOATS as u64 * 4;

/// How to create a `Context`.
#[derive(Clone, Debug, Default)]
pub struct ContextOptions {
    /// Device index or name substring; falls back to `DIMER_DEVICE`, then to the best device.
    pub device: Option<String>,
    /// Enable VK_LAYER_KHRONOS_validation; also turned on by `DIMER_VALIDATE=1`.
    pub validate: bool,
    /// Per-kernel timestamps; also turned on by `DIMER_PROFILE=1`.
    pub profile: bool,
    /// Large-matrix GEMM tile `[sg_rows, sg_cols, tm, tn]` (for tuning with benches/gemm.rs);
    /// falls back to `DIMER_GEMM_TILE=sg_rows,sg_cols,tm,tn`, read once here.
    pub gemm_tile: Option<[u32; 4]>,
    /// Use the compare-and-swap float atomics even where the device has native ones (to test
    /// that path); also turned on by `DIMER_CAS_ATOMICS=1`.
    pub cas_atomics: bool,
    /// Scratch budget in bytes of one chunk of a chunked backward pass (the fused heads');
    /// default 128 MiB.
    pub scratch_bytes: Option<usize>,
    /// Cap on the device memory dimer allocates, in bytes (below the heap's size: sharing a
    /// GPU, or tests of the out-of-memory paths); falls back to `DIMER_MEMORY_BUDGET`.
    pub memory_budget: Option<u64>,
    /// On CPU devices, take the window GEMM (glsl/gemm_window.comp) even where the texel GEMM
    /// (glsl/gemm_texel.comp) applies (to test that path, and for A/B timings); also turned
    /// on by `DIMER_NO_TEXEL_GEMM=1`.
    pub window_gemm: bool,
    /// On CPU devices, take attention's windowed forward (`attention_fwd_w`) even where the
    /// texel forward (`attention_fwd_t`) applies; also turned on by `DIMER_NO_TEXEL_ATTENTION=1`.
    pub window_attention: bool,
    /// On CPU devices, run the heads' subgroup forward (`triplane_mlp_sgw`) even where the texel
    /// forward (`triplane_mlp_t`) applies; also turned on by `DIMER_NO_TEXEL_HEADS=1`.
    pub window_heads: bool,
}

/// Environment knobs and tuning overrides, resolved once at context creation.
#[derive(Clone, Debug, Default)]
pub struct Tuning {
    pub gemm_tile: Option<[u32; 4]>,
    /// `ContextOptions::window_gemm`.
    pub window_gemm: bool,
    /// `ContextOptions::window_attention`.
    pub window_attention: bool,
    /// `ContextOptions::window_heads`.
    pub window_heads: bool,
    pub cas_atomics: bool,
    pub scratch_bytes: usize,
}

pub(crate) struct Shared {
    pub entry: ash::Entry,
    pub instance: ash::Instance,
    pub debug: Option<(ash::ext::debug_utils::Instance, vk::DebugUtilsMessengerEXT)>,
    pub physical: vk::PhysicalDevice,
    pub device: ash::Device,
    pub queue: vk::Queue,
    pub queue_family: u32,
    pub info: DeviceInfo,
    pub caps: Caps,
    pub memory: Arc<MemoryState>,
    pub pipelines: Arc<PipelineCache>,
    /// The plan helper `Context::prefetch_plan` started, if any.
    pub prefetch: Mutex<Option<Prefetch>>,
    pub push_descriptor: Option<ash::khr::push_descriptor::Device>,
    pub recorder: Mutex<Recorder>,
    pub profiler: Option<Mutex<Profiler>>,
    pub messages: Box<MessageSink>,
    pub tuning: Tuning,
}

/// A Vulkan device ready for dimer's kernels. Cheap to clone (an `Arc`); `Send + Sync`.
#[derive(Clone)]
pub struct Context {
    pub(crate) shared: Arc<Shared>,
}

/// `sg_rows,sg_cols,tm,tn`, four positive integers.
fn parse_tile(s: Option<String>) -> Option<[u32; 4]> {
    let v: Vec<u32> = s?.split(',').map(|x| x.trim().parse().ok()).collect::<Option<_>>()?;
    let t: [u32; 4] = v.try_into().ok()?;
    t.iter().all(|&x| x > 0).then_some(t)
}

fn env_flag(name: &str) -> bool {
    std::env::var(name).map(|v| !v.is_empty() && v != "0").unwrap_or(false)
}

impl Context {
    /// The default device (`DIMER_DEVICE`, `DIMER_VALIDATE`, `DIMER_PROFILE` honoured).
    pub fn new() -> Result<Self, GpuError> {
        Self::with_options(ContextOptions::default())
    }

    pub fn with_options(opts: ContextOptions) -> Result<Self, GpuError> {
        let validate = opts.validate || env_flag("DIMER_VALIDATE");
        let profile = opts.profile || env_flag("DIMER_PROFILE");
        let query = opts.device.clone().or_else(|| std::env::var("DIMER_DEVICE").ok());
        let messages: Box<MessageSink> = Box::new(Mutex::new(Vec::new()));
        let b = instance::create_instance(validate, &*messages as *const MessageSink)?;
        let (physical, info) = instance::choose(&b.instance, query.as_deref())?;
        let inst = &b.instance;

        // SAFETY: queries on a physical device of this instance.
        let (props, mem_props, families, exts) = unsafe {
            (
                inst.get_physical_device_properties(physical),
                inst.get_physical_device_memory_properties(physical),
                inst.get_physical_device_queue_family_properties(physical),
                inst.enumerate_device_extension_properties(physical)
                    .map_err(|r| GpuError::vk("vkEnumerateDeviceExtensionProperties", r))?,
            )
        };
        let has_ext = |name: &std::ffi::CStr| exts.iter().any(|e| e.extension_name_as_c_str().ok() == Some(name));
        if props.api_version < vk::API_VERSION_1_2 {
            return Err(GpuError::MissingFeature { device: info.name.clone(), feature: "Vulkan 1.2" });
        }
        let queue_family = families
            .iter()
            .position(|f| f.queue_flags.contains(vk::QueueFlags::COMPUTE))
            .ok_or(GpuError::MissingFeature { device: info.name.clone(), feature: "a compute queue" })?
            as u32;
        let timestamps = families[queue_family as usize].timestamp_valid_bits > 0;

        let mut f11 = vk::PhysicalDeviceVulkan11Features::default();
        let mut f12 = vk::PhysicalDeviceVulkan12Features::default();
        let mut fatomic = vk::PhysicalDeviceShaderAtomicFloatFeaturesEXT::default();
        let has_atomic_ext = has_ext(ash::ext::shader_atomic_float::NAME);
        let mut f2 = vk::PhysicalDeviceFeatures2::default().push_next(&mut f11).push_next(&mut f12);
        if has_atomic_ext {
            f2 = f2.push_next(&mut fatomic);
        }
        // SAFETY: the chain holds valid structs that live across the call.
        unsafe { inst.get_physical_device_features2(physical, &mut f2) };
        let base = f2.features;
        if f12.buffer_device_address == vk::FALSE {
            return Err(GpuError::MissingFeature { device: info.name.clone(), feature: "bufferDeviceAddress" });
        }
        if base.shader_int64 == vk::FALSE {
            return Err(GpuError::MissingFeature { device: info.name.clone(), feature: "shaderInt64" });
        }
        let shader_float16 = f12.shader_float16 == vk::TRUE && !env_flag("DIMER_DISABLE_F16");
        let storage_16bit = f11.storage_buffer16_bit_access == vk::TRUE && shader_float16;
        let atomic_float_add = has_atomic_ext && fatomic.shader_buffer_float32_atomic_add == vk::TRUE;
        let int64_atomics = f12.shader_buffer_int64_atomics == vk::TRUE;

        let mut sub = vk::PhysicalDeviceSubgroupProperties::default();
        let mut p11 = vk::PhysicalDeviceVulkan11Properties::default();
        let mut ppush = vk::PhysicalDevicePushDescriptorPropertiesKHR::default();
        let has_push = has_ext(ash::khr::push_descriptor::NAME);
        let mut p2 = vk::PhysicalDeviceProperties2::default().push_next(&mut sub).push_next(&mut p11);
        if has_push {
            p2 = p2.push_next(&mut ppush);
        }
        // SAFETY: as above.
        unsafe { inst.get_physical_device_properties2(physical, &mut p2) };
        let limits = props.limits;
        let heaps: Vec<(u64, bool)> = mem_props.memory_heaps[..mem_props.memory_heap_count as usize]
            .iter()
            .map(|h| (h.size, h.flags.contains(vk::MemoryHeapFlags::DEVICE_LOCAL)))
            .collect();
        let types = &mem_props.memory_types[..mem_props.memory_type_count as usize];
        let unified_memory = types.iter().all(|t| {
            !t.property_flags.contains(vk::MemoryPropertyFlags::DEVICE_LOCAL)
                || t.property_flags
                    .contains(vk::MemoryPropertyFlags::HOST_VISIBLE | vk::MemoryPropertyFlags::HOST_COHERENT)
        });
        let mut driver_props = vk::PhysicalDeviceDriverProperties::default();
        let mut p2b = vk::PhysicalDeviceProperties2::default().push_next(&mut driver_props);
        // SAFETY: as above.
        unsafe { inst.get_physical_device_properties2(physical, &mut p2b) };
        let driver = format!(
            "{} {}",
            driver_props.driver_name_as_c_str().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default(),
            driver_props.driver_info_as_c_str().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()
        );
        let caps = Caps {
            subgroup_size: sub.subgroup_size,
            max_shared_memory: limits.max_compute_shared_memory_size,
            max_workgroup_invocations: limits.max_compute_work_group_invocations,
            max_storage_buffer_range: limits.max_storage_buffer_range,
            max_allocation_size: p11.max_memory_allocation_size,
            max_push_constants: limits.max_push_constants_size,
            shader_float16,
            storage_16bit,
            atomic_float_add,
            int64_atomics,
            cooperative_matrix: has_ext(ash::khr::cooperative_matrix::NAME),
            unified_memory,
            timestamp_period_ns: limits.timestamp_period,
            timestamps,
            heaps,
            max_loop_iterations: (driver_props.driver_id == vk::DriverId::MESA_LLVMPIPE).then_some(65535),
            driver: driver.trim().to_string(),
            uniform_slots: if has_push
                && ppush.max_push_descriptors >= UNIFORM_SLOTS + super::codes::TEXEL_SLOTS
                && limits.max_per_stage_descriptor_uniform_buffers >= UNIFORM_SLOTS
                && limits.max_uniform_buffer_range as u64 >= WINDOW_BYTES
                && !env_flag("DIMER_DISABLE_UNIFORM")
            {
                UNIFORM_SLOTS
            } else {
                0
            },
            max_uniform_range: limits.max_uniform_buffer_range,
            max_texels: limits.max_texel_buffer_elements as u64,
            uniform_align: limits.min_uniform_buffer_offset_alignment.max(4),
        };
        if caps.max_push_constants < 128 {
            return Err(GpuError::MissingFeature { device: info.name.clone(), feature: "128 bytes of push constants" });
        }

        let prio = [1.0f32];
        let qinfo = [vk::DeviceQueueCreateInfo::default().queue_family_index(queue_family).queue_priorities(&prio)];
        let mut e11 = vk::PhysicalDeviceVulkan11Features::default().storage_buffer16_bit_access(storage_16bit);
        let mut e12 = vk::PhysicalDeviceVulkan12Features::default()
            .buffer_device_address(true)
            .shader_float16(shader_float16)
            .shader_buffer_int64_atomics(int64_atomics)
            .scalar_block_layout(f12.scalar_block_layout == vk::TRUE);
        if f12.scalar_block_layout == vk::FALSE {
            return Err(GpuError::MissingFeature { device: info.name.clone(), feature: "scalarBlockLayout" });
        }
        let mut eatomic =
            vk::PhysicalDeviceShaderAtomicFloatFeaturesEXT::default().shader_buffer_float32_atomic_add(true);
        let base_enable = vk::PhysicalDeviceFeatures::default().shader_int64(true);
        let mut dev_exts = vec![];
        if atomic_float_add {
            dev_exts.push(ash::ext::shader_atomic_float::NAME.as_ptr());
        }
        if caps.uniform_slots > 0 {
            dev_exts.push(ash::khr::push_descriptor::NAME.as_ptr());
        }
        let mut dinfo = vk::DeviceCreateInfo::default()
            .queue_create_infos(&qinfo)
            .enabled_features(&base_enable)
            .enabled_extension_names(&dev_exts)
            .push_next(&mut e11)
            .push_next(&mut e12);
        if atomic_float_add {
            dinfo = dinfo.push_next(&mut eatomic);
        }
        // SAFETY: every pointer in `dinfo` lives until the call returns.
        let device =
            unsafe { inst.create_device(physical, &dinfo, None) }.map_err(|r| GpuError::vk("vkCreateDevice", r))?;
        // SAFETY: family and index were requested above.
        let queue = unsafe { device.get_device_queue(queue_family, 0) };

        let names = b.debug.as_ref().map(|_| ash::ext::debug_utils::Device::new(inst, &device));
        let cap = opts.memory_budget.or_else(|| std::env::var("DIMER_MEMORY_BUDGET").ok().and_then(|v| v.parse().ok()));
        let mut memory = MemoryState::new(inst, &device, physical, &caps, cap)?;
        Arc::get_mut(&mut memory).expect("fresh").names = names.clone();
        let pipelines = PipelineCache::new(&device, &info, caps.uniform_slots, names)?;
        let push_descriptor = (caps.uniform_slots > 0).then(|| ash::khr::push_descriptor::Device::new(inst, &device));
        let recorder = Recorder::new(&device, queue_family, profile && timestamps)?;
        let profiler = (profile && timestamps).then(|| Mutex::new(Profiler::default()));
        let shared = Shared {
            entry: b.entry,
            instance: b.instance,
            debug: b.debug,
            physical,
            device,
            queue,
            queue_family,
            info,
            caps,
            memory,
            pipelines: Arc::new(pipelines),
            prefetch: Mutex::new(None),
            push_descriptor,
            recorder: Mutex::new(recorder),
            profiler,
            messages,
            tuning: Tuning {
                gemm_tile: opts.gemm_tile.or_else(|| parse_tile(std::env::var("DIMER_GEMM_TILE").ok())),
                window_gemm: opts.window_gemm || env_flag("DIMER_NO_TEXEL_GEMM"),
                window_attention: opts.window_attention || env_flag("DIMER_NO_TEXEL_ATTENTION"),
                window_heads: opts.window_heads || env_flag("DIMER_NO_TEXEL_HEADS"),
                cas_atomics: opts.cas_atomics || env_flag("DIMER_CAS_ATOMICS"),
                scratch_bytes: opts.scratch_bytes.unwrap_or(128 << 20),
            },
        };
        Ok(Context { shared: Arc::new(shared) })
    }

    pub fn info(&self) -> &DeviceInfo {
        &self.shared.info
    }

    pub fn caps(&self) -> &Caps {
        &self.shared.caps
    }

    /// Tuning overrides resolved at creation (options, then environment).
    pub fn tuning(&self) -> &Tuning {
        &self.shared.tuning
    }

    /// Whether scatters that support it sum in 64-bit fixed point (integer atomics: the result
    /// does not depend on the order of the additions) rather than with float atomics.
    pub fn deterministic_scatter(&self) -> bool {
        self.shared.caps.int64_atomics && !self.shared.tuning.cas_atomics
    }

    /// Whether kernels with float atomics take the native variant (`atomicAdd(float)`) rather
    /// than the compare-and-swap one (include/atomics.glsl).
    pub fn native_float_atomics(&self) -> bool {
        self.shared.caps.atomic_float_add && !self.shared.tuning.cas_atomics
    }

    /// Validation messages (warnings and errors) received so far; empty without validation.
    pub fn validation_messages(&self) -> Vec<String> {
        self.shared.messages.lock().map(|v| v.clone()).unwrap_or_default()
    }

    pub fn validation_enabled(&self) -> bool {
        self.shared.debug.is_some()
    }

    /// Submits everything recorded and waits for it. Reading a tensor back does this itself.
    pub fn sync(&self) -> Result<(), GpuError> {
        self.shared.recorder.lock().unwrap().flush(&self.shared)
    }

    /// The per-kernel table (kernel, calls, total ms, GFLOP/s) when profiling is on.
    /// The roof column reads the roofline `dimer info --bench` cached for this device.
    pub fn profile_report(&self) -> Option<String> {
        let _ = self.sync();
        let table = self.shared.profiler.as_ref()?.lock().unwrap().take_report(cached_peaks(&self.shared.info));
        Some(table + &self.pipeline_report())
    }

    /// One paragraph on pipeline creation (`vkCreateComputePipelines`: the whole compile on
    /// most drivers; on lavapipe the translation only, LLVM runs at a kernel's first dispatch):
    /// how many, the total, the recording threads' stall, the slowest five, and the plan.
    pub fn pipeline_report(&self) -> String {
        let (mut c, stalled) = self.pipeline_creations();
        let total: f64 = c.iter().map(|c| c.ms).sum();
        let plan = self.shared.prefetch.lock().unwrap().as_ref().map(|p| p.name.clone());
        let mut s = format!(
            "pipelines: {} created in {:.0} ms (recording waited {:.0} ms); plan {}\n",
            c.len(),
            total,
            stalled,
            plan.as_deref().unwrap_or("-")
        );
        c.sort_by(|a, b| b.ms.total_cmp(&a.ms));
        for k in c.iter().take(5) {
            s += &format!("  {:8.0} ms  {} {:?}\n", k.ms, k.variant, k.spec);
        }
        s
    }

    /// Forgets the profile so far (after a warm-up, whose first dispatches include lavapipe's
    /// lazy shader compilation).
    pub fn profile_reset(&self) {
        let _ = self.sync();
        if let Some(p) = self.shared.profiler.as_ref() {
            p.lock().unwrap().clear();
        }
    }

    /// Persists the VkPipelineCache now (it is also saved when the last Context clone drops).
    pub fn save_pipeline_cache(&self) {
        self.shared.pipelines.save();
    }

    /// Starts compiling the kernels of plan `name` (a command and what selects its kernels,
    /// e.g. `reconstruct-small-rgb`) ahead of the command: a helper thread with a second context
    /// on this device compiles them from the plan's end (see `gpu::pipeline`). The plan is this
    /// machine's last run of it, else the one shipped for this device's signature, else empty.
    /// At exit the pipelines this process asked for become the plan's next version.
    /// `DIMER_NO_PREFETCH=1` turns it off; a second call is ignored.
    pub fn prefetch_plan(&self, name: &str) {
        let mut slot = self.shared.prefetch.lock().unwrap();
        if slot.is_some() || env_flag("DIMER_NO_PREFETCH") {
            return;
        }
        let sig = super::pipeline::signature(&self.shared.info, &self.shared.caps);
        let keys = super::pipeline::plan_keys(name, &sig);
        let opts = ContextOptions {
            device: Some(self.shared.info.index.to_string()),
            validate: self.shared.debug.is_some(),
            ..Default::default()
        };
        let open = move || Context::with_options(opts).ok();
        *slot = Some(Prefetch::start(name.to_string(), keys, self.shared.pipelines.clone(), open));
    }

    /// Compiles the pipelines of plan `name` (see `prefetch_plan`) without running anything:
    /// each gets a dispatch of zero work groups, submitted and waited for one by one, which is
    /// where lavapipe JIT-compiles a kernel (and stores it in Mesa's shader cache). Returns each
    /// pipeline's variant, specialization and milliseconds, in plan order.
    pub fn compile_plan(&self, name: &str) -> Result<Vec<PipelineTime>, GpuError> {
        let sig = super::pipeline::signature(&self.shared.info, &self.shared.caps);
        let keys = super::pipeline::plan_keys(name, &sig);
        let dummy = self.alloc(super::WINDOW_BYTES, "compile_plan dummy")?;
        let mut out = Vec::with_capacity(keys.len());
        for (shader, spec) in keys {
            let t = std::time::Instant::now();
            self.dispatch_empty(shader, &spec, &dummy)?;
            self.sync()?;
            out.push(PipelineTime { variant: shader.name(), spec, ms: t.elapsed().as_secs_f64() * 1e3 });
        }
        Ok(out)
    }

    /// Pipelines created so far — (variant, specialization, ms) — and the milliseconds
    /// recording threads spent creating or waiting for them.
    pub fn pipeline_creations(&self) -> (Vec<PipelineTime>, f64) {
        let (c, stalled) = self.shared.pipelines.creations();
        (c.into_iter().map(|c| PipelineTime { variant: c.key.0.name(), spec: c.key.1, ms: c.ms }).collect(), stalled)
    }
}

/// How long one pipeline took (to create, or to compile in `Context::compile_plan`).
#[derive(Clone, Debug)]
pub struct PipelineTime {
    /// The shader variant (`//! variant` name).
    pub variant: &'static str,
    /// Its specialization constants.
    pub spec: Vec<u32>,
    pub ms: f64,
}

/// Writes plan `name` (the pipelines this process asked for, in order) for the next run;
/// failures are not fatal, and a process that created no pipeline leaves the plan as it was.
fn save_plan(name: &str, info: &DeviceInfo, caps: &Caps, keys: &[super::pipeline::Key]) {
    let sig = super::pipeline::signature(info, caps);
    let Some(path) = super::pipeline::learned_path(name, &sig) else { return };
    if keys.is_empty() {
        return;
    }
    if let Some(dir) = path.parent() {
        let _ = std::fs::create_dir_all(dir);
    }
    let _ = crate::io::write_file(&path, super::pipeline::format_plan(name, &sig, keys).as_bytes());
}

/// The peaks of the roofline `dimer info --bench` cached for this device, if any.
fn cached_peaks(info: &DeviceInfo) -> Option<super::profile::Peaks> {
    crate::roofline::Roofline::cached(&info.name)
        .map(|r| super::profile::Peaks { gflops: r.peak_gflops(), gbps: r.peak_gbps() })
}

impl Drop for Shared {
    fn drop(&mut self) {
        // The plan helper first (its context compiles through this device's driver until joined).
        if let Some(mut p) = self.prefetch.get_mut().unwrap().take() {
            p.finish();
            save_plan(&p.name, &self.info, &self.caps, &self.pipelines.demanded());
        }
        // Finish outstanding work so buffers kept alive by the recorder can go.
        if let Ok(mut r) = self.recorder.lock() {
            let _ = r.flush_raw(&self.device, self.queue, self.profiler.as_ref());
        }
        if let Some(p) = &self.profiler {
            if let Ok(p) = p.lock() {
                if p.unreported() {
                    eprintln!("{}", p.report(cached_peaks(&self.info)));
                }
            }
        }
        // SAFETY: the device is idle after this call; children are destroyed before the device,
        // and the device before the instance.
        unsafe {
            let _ = self.device.device_wait_idle();
            self.recorder.get_mut().unwrap().destroy(&self.device);
            self.pipelines.save();
            self.pipelines.destroy();
            self.memory.destroy();
            self.device.destroy_device(None);
            if let Some((du, m)) = self.debug.take() {
                du.destroy_debug_utils_messenger(m, None);
            }
            self.instance.destroy_instance(None);
        }
        let _ = &self.entry;
        let _ = self.physical;
        let _ = self.queue_family;
    }
}
