//! Compute pipelines, created lazily per (shader, specialization constants) and cached; the
//! driver's VkPipelineCache is persisted in the user cache directory.

use super::device::DeviceInfo;
use super::{GpuError, Shader};
use ash::vk;
use std::collections::HashMap;
use std::path::PathBuf;

/// Size of the one push-constant range every kernel shares.
pub const PUSH_BYTES: u32 = 128;

pub(crate) struct PipelineCache {
    pub layout: vk::PipelineLayout,
    /// Set 0: `UNIFORM_SLOTS` uniform buffers (push descriptors); null without them.
    set_layout: vk::DescriptorSetLayout,
    cache: vk::PipelineCache,
    modules: HashMap<Shader, vk::ShaderModule>,
    pipelines: HashMap<(Shader, Vec<u32>), vk::Pipeline>,
    path: Option<PathBuf>,
    /// Debug names for pipelines (with validation): the variant and its specialization.
    pub(crate) names: Option<ash::ext::debug_utils::Device>,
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
    pub(crate) fn new(device: &ash::Device, info: &DeviceInfo, uniform_slots: u32) -> Result<Self, GpuError> {
        let ranges =
            [vk::PushConstantRange::default().stage_flags(vk::ShaderStageFlags::COMPUTE).offset(0).size(PUSH_BYTES)];
        let mut set_layout = vk::DescriptorSetLayout::null();
        if uniform_slots > 0 {
            let bindings = [vk::DescriptorSetLayoutBinding::default()
                .binding(0)
                .descriptor_type(vk::DescriptorType::UNIFORM_BUFFER)
                .descriptor_count(uniform_slots)
                .stage_flags(vk::ShaderStageFlags::COMPUTE)];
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
        // fails, start empty.
        let mk = |data: &[u8]| {
            // SAFETY: `data` lives across the call.
            unsafe { device.create_pipeline_cache(&vk::PipelineCacheCreateInfo::default().initial_data(data), None) }
        };
        let cache = match mk(&initial) {
            Ok(c) => c,
            Err(_) => mk(&[]).map_err(|r| GpuError::vk("vkCreatePipelineCache", r))?,
        };
        Ok(PipelineCache {
            layout,
            set_layout,
            cache,
            modules: HashMap::new(),
            pipelines: HashMap::new(),
            path,
            names: None,
        })
    }

    pub(crate) fn get(&mut self, device: &ash::Device, shader: Shader, spec: &[u32]) -> Result<vk::Pipeline, GpuError> {
        if let Some(&p) = self.pipelines.get(&(shader, spec.to_vec())) {
            return Ok(p);
        }
        let module = match self.modules.get(&shader) {
            Some(&m) => m,
            None => {
                let words = ash::util::read_spv(&mut std::io::Cursor::new(shader.spirv()))
                    .expect("build.rs embeds valid SPIR-V");
                // SAFETY: `words` is SPIR-V produced by shaderc at build time.
                let m =
                    unsafe { device.create_shader_module(&vk::ShaderModuleCreateInfo::default().code(&words), None) }
                        .map_err(|r| GpuError::vk("vkCreateShaderModule", r))?;
                self.modules.insert(shader, m);
                m
            }
        };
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
        let p = unsafe { device.create_compute_pipelines(self.cache, &cinfo, None) }
            .map_err(|(_, r)| GpuError::vk("vkCreateComputePipelines", r))?[0];
        super::set_name(self.names.as_ref(), p, &format!("{} {spec:?} ({})", shader.name(), shader.source()));
        self.pipelines.insert((shader, spec.to_vec()), p);
        Ok(p)
    }

    /// Writes the VkPipelineCache atomically (`io::write_atomic`); failures are not fatal.
    pub(crate) fn save(&self, device: &ash::Device) {
        let Some(path) = &self.path else { return };
        // SAFETY: the cache is alive.
        let Ok(data) = (unsafe { device.get_pipeline_cache_data(self.cache) }) else { return };
        if data.is_empty() {
            return;
        }
        if let Some(dir) = path.parent() {
            let _ = std::fs::create_dir_all(dir);
        }
        let _ = crate::io::write_file(path, &data);
    }

    pub(crate) fn destroy(&mut self, device: &ash::Device) {
        // SAFETY: called once from Shared::drop after the device went idle.
        unsafe {
            for (_, p) in self.pipelines.drain() {
                device.destroy_pipeline(p, None);
            }
            for (_, m) in self.modules.drain() {
                device.destroy_shader_module(m, None);
            }
            device.destroy_pipeline_cache(self.cache, None);
            device.destroy_pipeline_layout(self.layout, None);
            if self.set_layout != vk::DescriptorSetLayout::null() {
                device.destroy_descriptor_set_layout(self.set_layout, None);
            }
        }
    }
}
