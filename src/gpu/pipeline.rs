//! Compute pipelines, created lazily per (shader, specialization constants) and cached; the
//! driver's VkPipelineCache is persisted in the user cache directory.
//!
//! **Plans**: on lavapipe, creating a pipeline only translates its SPIR-V; LLVM compiles the
//! kernel at its first dispatch, on the queue's one thread, so a first run compiles its ~20
//! kernels one after the other (most of its time). A command names a plan
//! (`Context::prefetch_plan`): the pipelines its last run on this machine used, in first-use
//! order (`plans/NAME-SIGNATURE.txt` in the cache folder, rewritten at exit), or on a machine's
//! first run the plan shipped in `assets/pipelines/` when the device's signature matches. A
//! helper thread opens a second context on the same device and compiles the plan from its
//! end (zero-work-group dispatches, `Context::compile_plan`) while the command runs from its
//! start; what the helper compiled is in Mesa's shader cache by the time the command reaches
//! it. The helper stops where the command has already been. A plan only moves compilation
//! earlier: a wrong or stale one costs background time, never a different result.

use super::device::{Caps, DeviceInfo};
use super::{GpuError, Shader};
use ash::vk;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Instant;

/// Size of the one push-constant range every kernel shares.
pub const PUSH_BYTES: u32 = 128;

/// A pipeline's identity: the shader variant and its specialization constants.
pub(crate) type Key = (Shader, Vec<u32>);

enum Claim {
    Ready(vk::Pipeline, bool),
    Mine(vk::ShaderModule),
}

enum Slot {
    /// A thread is creating it; others wait on `PipelineCache::built`.
    Building,
    Ready(vk::Pipeline),
}

/// How one pipeline came to be: for the profile's creation table.
#[derive(Clone, Debug)]
pub(crate) struct Creation {
    pub key: Key,
    pub ms: f64,
}

#[derive(Default)]
struct State {
    modules: HashMap<Shader, vk::ShaderModule>,
    pipelines: HashMap<Key, Slot>,
    /// Keys in the order kernels first asked for them (what the next run's plan lists).
    demanded: Vec<Key>,
    created: Vec<Creation>,
    /// The recording thread's time spent waiting for, or creating, pipelines.
    stalled_ms: f64,
}

pub(crate) struct PipelineCache {
    device: ash::Device,
    pub layout: vk::PipelineLayout,
    /// Set 0: `UNIFORM_SLOTS` uniform buffers (push descriptors); null without them.
    set_layout: vk::DescriptorSetLayout,
    cache: vk::PipelineCache,
    state: Mutex<State>,
    built: Condvar,
    path: Option<PathBuf>,
    /// Debug names for pipelines (with validation): the variant and its specialization.
    names: Option<ash::ext::debug_utils::Device>,
}

fn cache_path(info: &DeviceInfo) -> Option<PathBuf> {
    Some(crate::io::cache_dir()?.join(format!(
        "pipelines-{:04x}-{:04x}-{:08x}-{}.bin",
        info.vendor_id,
        info.device_id,
        info.driver_version,
        env!("CARGO_PKG_VERSION")
    )))
}

impl PipelineCache {
    pub(crate) fn new(
        device: &ash::Device,
        info: &DeviceInfo,
        uniform_slots: u32,
        names: Option<ash::ext::debug_utils::Device>,
    ) -> Result<Self, GpuError> {
        let ranges =
            [vk::PushConstantRange::default().stage_flags(vk::ShaderStageFlags::COMPUTE).offset(0).size(PUSH_BYTES)];
        let mut set_layout = vk::DescriptorSetLayout::null();
        if uniform_slots > 0 {
            let bindings = [
                vk::DescriptorSetLayoutBinding::default()
                    .binding(0)
                    .descriptor_type(vk::DescriptorType::UNIFORM_BUFFER)
                    .descriptor_count(uniform_slots)
                    .stage_flags(vk::ShaderStageFlags::COMPUTE),
                vk::DescriptorSetLayoutBinding::default()
                    .binding(1)
                    .descriptor_type(vk::DescriptorType::UNIFORM_TEXEL_BUFFER)
                    .descriptor_count(super::codes::TEXEL_SLOTS)
                    .stage_flags(vk::ShaderStageFlags::COMPUTE),
            ];
            let sinfo = vk::DescriptorSetLayoutCreateInfo::default()
                .flags(vk::DescriptorSetLayoutCreateFlags::PUSH_DESCRIPTOR_KHR)
                .bindings(&bindings);
            // SAFETY: valid create info; destroyed in `destroy`.
            set_layout = unsafe { device.create_descriptor_set_layout(&sinfo, None) }
                .map_err(|r| GpuError::vk("vkCreateDescriptorSetLayout", r))?;
        }
        let sets = [set_layout];
        let sets: &[vk::DescriptorSetLayout] = if uniform_slots > 0 { &sets } else { &[] };
        let linfo = vk::PipelineLayoutCreateInfo::default().push_constant_ranges(&ranges).set_layouts(sets);
        // SAFETY: valid create info; destroyed in `destroy`.
        let layout = unsafe { device.create_pipeline_layout(&linfo, None) }
            .map_err(|r| GpuError::vk("vkCreatePipelineLayout", r))?;
        let path = cache_path(info);
        let initial = path.as_ref().and_then(|p| std::fs::read(p).ok()).unwrap_or_default();
        // A stale or corrupt file is ignored by the driver's header check; if creation still
        // fails, start empty. The cache is internally synchronized (no EXTERNALLY_SYNCHRONIZED
        // flag), so plan workers create pipelines through it concurrently.
        let mk = |data: &[u8]| {
            // SAFETY: `data` lives across the call.
            unsafe { device.create_pipeline_cache(&vk::PipelineCacheCreateInfo::default().initial_data(data), None) }
        };
        let cache = match mk(&initial) {
            Ok(c) => c,
            Err(_) => mk(&[]).map_err(|r| GpuError::vk("vkCreatePipelineCache", r))?,
        };
        Ok(PipelineCache {
            device: device.clone(),
            layout,
            set_layout,
            cache,
            state: Mutex::new(State::default()),
            built: Condvar::new(),
            path,
            names,
        })
    }

    /// The pipeline for `shader` with `spec`, created now unless it exists; waits if another
    /// thread is creating it. Records the key as demanded (the next run's plan).
    pub(crate) fn get(&self, shader: Shader, spec: &[u32]) -> Result<vk::Pipeline, GpuError> {
        let t = Instant::now();
        let key = (shader, spec.to_vec());
        let r = match self.claim(&key)? {
            Claim::Ready(p, false) => return Ok(p),
            Claim::Ready(p, true) => Ok(p),
            Claim::Mine(module) => self.create(key, module),
        };
        self.state.lock().unwrap().stalled_ms += t.elapsed().as_secs_f64() * 1e3;
        r
    }

    /// Records `key` as demanded, then: the pipeline if it exists (`true`: after waiting for
    /// another thread to finish it), else the claim to create it (its slot marked `Building`,
    /// the shader module ready). One lock when the pipeline exists, the common case.
    fn claim(&self, key: &Key) -> Result<Claim, GpuError> {
        let mut st = self.state.lock().unwrap();
        if !st.demanded.contains(key) {
            st.demanded.push(key.clone());
        }
        let mut waited = false;
        loop {
            match st.pipelines.get(key) {
                Some(Slot::Ready(p)) => return Ok(Claim::Ready(*p, waited)),
                Some(Slot::Building) => {
                    waited = true;
                    st = self.built.wait(st).unwrap();
                }
                None => break,
            }
        }
        let module = match st.modules.get(&key.0) {
            Some(&m) => m,
            None => {
                let words = ash::util::read_spv(&mut std::io::Cursor::new(key.0.spirv()))
                    .expect("build.rs embeds valid SPIR-V");
                // SAFETY: `words` is SPIR-V produced by shaderc at build time.
                let m = unsafe {
                    self.device.create_shader_module(&vk::ShaderModuleCreateInfo::default().code(&words), None)
                }
                .map_err(|r| GpuError::vk("vkCreateShaderModule", r))?;
                st.modules.insert(key.0, m);
                m
            }
        };
        st.pipelines.insert(key.clone(), Slot::Building);
        Ok(Claim::Mine(module))
    }

    /// Creates a claimed pipeline outside the lock, publishes it and wakes the waiters. On
    /// failure the claim is dropped, so a later `get` retries and reports its own error.
    fn create(&self, key: Key, module: vk::ShaderModule) -> Result<vk::Pipeline, GpuError> {
        let t = Instant::now();
        let (shader, spec) = (key.0, &key.1);
        let entries: Vec<vk::SpecializationMapEntry> = (0..spec.len() as u32)
            .map(|i| vk::SpecializationMapEntry::default().constant_id(i).offset(i * 4).size(4))
            .collect();
        let data: &[u8] = bytemuck::cast_slice(spec);
        let sinfo = vk::SpecializationInfo::default().map_entries(&entries).data(data);
        let stage = vk::PipelineShaderStageCreateInfo::default()
            .stage(vk::ShaderStageFlags::COMPUTE)
            .module(module)
            .name(c"main")
            .specialization_info(&sinfo);
        let cinfo = [vk::ComputePipelineCreateInfo::default().stage(stage).layout(self.layout)];
        // SAFETY: all referenced objects are alive; the pipeline is destroyed in `destroy`.
        let r = unsafe { self.device.create_compute_pipelines(self.cache, &cinfo, None) }
            .map(|p| p[0])
            .map_err(|(_, r)| GpuError::vk("vkCreateComputePipelines", r));
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let mut st = self.state.lock().unwrap();
        match r {
            Ok(p) => {
                super::set_name(self.names.as_ref(), p, &format!("{} {spec:?} ({})", shader.name(), shader.source()));
                st.pipelines.insert(key.clone(), Slot::Ready(p));
                st.created.push(Creation { key, ms });
            }
            Err(_) => {
                st.pipelines.remove(&key);
            }
        }
        drop(st);
        self.built.notify_all();
        r
    }

    /// The keys kernels asked for so far, in first-use order.
    pub(crate) fn demanded(&self) -> Vec<Key> {
        self.state.lock().unwrap().demanded.clone()
    }

    /// Whether a kernel has asked for `key` yet.
    pub(crate) fn was_demanded(&self, key: &Key) -> bool {
        self.state.lock().unwrap().demanded.contains(key)
    }

    /// Every pipeline created so far and how long it took; the recording thread's stall.
    pub(crate) fn creations(&self) -> (Vec<Creation>, f64) {
        let st = self.state.lock().unwrap();
        (st.created.clone(), st.stalled_ms)
    }

    /// Writes the VkPipelineCache atomically (`io::write_atomic`); failures are not fatal.
    pub(crate) fn save(&self) {
        let Some(path) = &self.path else { return };
        // SAFETY: the cache is alive.
        let Ok(data) = (unsafe { self.device.get_pipeline_cache_data(self.cache) }) else { return };
        if data.is_empty() {
            return;
        }
        if let Some(dir) = path.parent() {
            let _ = std::fs::create_dir_all(dir);
        }
        let _ = crate::io::write_file(path, &data);
    }

    /// Destroys every pipeline, module and the layouts. The caller has stopped the plan
    /// helper and made the device idle.
    pub(crate) fn destroy(&self) {
        let mut st = self.state.lock().unwrap();
        // SAFETY: called once from Shared::drop after the device went idle and the helper joined.
        unsafe {
            for (_, slot) in st.pipelines.drain() {
                if let Slot::Ready(p) = slot {
                    self.device.destroy_pipeline(p, None);
                }
            }
            for (_, m) in st.modules.drain() {
                self.device.destroy_shader_module(m, None);
            }
            self.device.destroy_pipeline_cache(self.cache, None);
            self.device.destroy_pipeline_layout(self.layout, None);
            if self.set_layout != vk::DescriptorSetLayout::null() {
                self.device.destroy_descriptor_set_layout(self.set_layout, None);
            }
        }
    }
}

/// What a plan's keys must have been recorded on: the device facts that choose kernels and
/// their specialisations (device type, subgroup size, uniform windows, 16-bit storage, float
/// and 64-bit atomics, cooperative matrices). Not the device name, so a plan recorded on one
/// lavapipe serves another LLVM version's.
pub(crate) fn signature(info: &DeviceInfo, caps: &Caps) -> String {
    format!(
        "{}-sg{}-win{}-f16{}-fatom{}-i64atom{}-coop{}",
        info.kind.to_lowercase(),
        caps.subgroup_size,
        caps.uniform_slots,
        caps.storage_16bit as u8,
        caps.atomic_float_add as u8,
        caps.int64_atomics as u8,
        caps.cooperative_matrix as u8
    )
}

/// The plans shipped with dimer (`assets/pipelines/`), recorded on lavapipe by the runs their
/// files name; a device with another signature ignores them.
const SHIPPED: &[(&str, &str)] = &[
    ("reconstruct-small-rgb", include_str!("../../assets/pipelines/reconstruct-small-rgb.txt")),
    ("reconstruct-mini", include_str!("../../assets/pipelines/reconstruct-mini.txt")),
    ("reconstruct-tiny-rgb", include_str!("../../assets/pipelines/reconstruct-tiny-rgb.txt")),
];

/// A plan file: a `# signature: SIG` line, then one `variant spec,spec,…` line per pipeline.
/// `Err` names the line that is not one (an unknown variant, a bad number).
pub(crate) fn parse_plan(text: &str) -> Result<(Option<String>, Vec<Key>), String> {
    let mut sig = None;
    let mut keys = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if let Some(s) = line.strip_prefix("# signature:") {
            sig = Some(s.trim().to_string());
            continue;
        }
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let (name, spec) = line.split_once(' ').unwrap_or((line, ""));
        let shader = Shader::ALL
            .iter()
            .copied()
            .find(|s| s.name() == name)
            .ok_or_else(|| format!("line {}: no shader variant `{name}`", n + 1))?;
        let spec = spec
            .split(',')
            .filter(|s| !s.trim().is_empty())
            .map(|v| v.trim().parse::<u32>().map_err(|_| format!("line {}: `{v}` is not a u32", n + 1)))
            .collect::<Result<Vec<u32>, String>>()?;
        keys.push((shader, spec));
    }
    Ok((sig, keys))
}

/// The text `parse_plan` reads.
pub(crate) fn format_plan(name: &str, sig: &str, keys: &[Key]) -> String {
    let mut s = format!("# dimer pipeline plan `{name}`: the pipelines in first-use order\n# signature: {sig}\n");
    for (shader, spec) in keys {
        let spec: Vec<String> = spec.iter().map(|v| v.to_string()).collect();
        s += &format!("{} {}\n", shader.name(), spec.join(","));
    }
    s
}

/// Where this machine's plan `name` for devices of signature `sig` lives.
pub(crate) fn learned_path(name: &str, sig: &str) -> Option<PathBuf> {
    Some(crate::io::cache_dir()?.join("plans").join(format!("{name}-{sig}.txt")))
}

/// The keys to compile ahead for plan `name`: this machine's learned plan, else the shipped one
/// when its signature matches, else none. A learned file that does not parse is ignored (it
/// is rewritten at exit).
pub(crate) fn plan_keys(name: &str, sig: &str) -> Vec<Key> {
    if let Some(text) = learned_path(name, sig).and_then(|p| std::fs::read_to_string(p).ok()) {
        if let Ok((_, keys)) = parse_plan(&text) {
            return keys;
        }
    }
    SHIPPED
        .iter()
        .find(|(n, _)| *n == name)
        .and_then(|(_, text)| parse_plan(text).ok())
        .filter(|(s, _)| s.as_deref() == Some(sig))
        .map(|(_, keys)| keys)
        .unwrap_or_default()
}

/// The helper compiling a plan from its end on a second context (see the module header);
/// `finish` stops it after its current kernel and waits for it (`Shared::drop` does, before
/// destroying anything).
pub(crate) struct Prefetch {
    pub name: String,
    stop: Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl Prefetch {
    /// Starts the helper: `open` makes its context; it compiles `keys` from the last while
    /// `stop` is clear and `main` has not asked for the next one itself.
    pub(crate) fn start(
        name: String,
        keys: Vec<Key>,
        main: Arc<PipelineCache>,
        open: impl FnOnce() -> Option<super::Context> + Send + 'static,
    ) -> Prefetch {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        // No thread for an empty plan; a thread that cannot be spawned only loses the head start.
        let handle = (!keys.is_empty())
            .then(|| {
                std::thread::Builder::new().name("dimer-plan".into()).spawn(move || {
                    let Some(ctx) = open() else { return };
                    let Ok(dummy) = ctx.alloc(super::WINDOW_BYTES, "plan helper dummy") else { return };
                    for key in keys.iter().rev() {
                        if flag.load(Ordering::Relaxed) || main.was_demanded(key) {
                            break;
                        }
                        // A failure is left for the kernel that needs the pipeline to report.
                        if ctx.dispatch_empty(key.0, &key.1, &dummy).and_then(|_| ctx.sync()).is_err() {
                            break;
                        }
                    }
                    // With validation on, the helper's dispatches are checked too; nobody else
                    // reads its messages, so they go to stderr (a validated run's test sees them).
                    for m in ctx.validation_messages() {
                        eprintln!("dimer: pipeline plan helper: validation: {m}");
                    }
                })
            })
            .and_then(Result::ok);
        Prefetch { name, stop, handle }
    }

    /// Stops the helper after its current kernel and waits for it.
    pub(crate) fn finish(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plans_round_trip_and_bad_lines_are_named() {
        let keys = vec![(Shader::ALL[0], vec![256, 8]), (Shader::ALL[1], vec![])];
        let text = format_plan("t", "cpu-sg8", &keys);
        assert_eq!(parse_plan(&text).unwrap(), (Some("cpu-sg8".to_string()), keys));
        let e = parse_plan("# signature: s\nno_such_variant 1,2\n").unwrap_err();
        assert!(e.contains("line 2") && e.contains("no_such_variant"), "{e}");
        let e = parse_plan(&format!("{} 1,x\n", Shader::ALL[0].name())).unwrap_err();
        assert!(e.contains("line 1") && e.contains("`x`"), "{e}");
    }

    #[test]
    fn every_shipped_plan_parses_and_names_its_devices() {
        for (name, text) in SHIPPED {
            let (sig, keys) = parse_plan(text).unwrap_or_else(|e| panic!("assets/pipelines/{name}.txt: {e}"));
            assert!(sig.is_some_and(|s| s.starts_with("cpu-sg")), "{name}: no lavapipe signature");
            assert!(keys.len() >= 10, "{name}: {} pipelines", keys.len());
            let mut seen = std::collections::HashSet::new();
            assert!(keys.iter().all(|k| seen.insert(k.clone())), "{name}: a pipeline listed twice");
        }
    }
}
