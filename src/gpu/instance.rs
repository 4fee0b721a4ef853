//! Vulkan loader, instance, validation messenger and device choice.

use super::device::DeviceInfo;
use super::GpuError;
use ash::vk;
use std::ffi::{c_void, CStr};
use std::sync::Mutex;

pub(crate) const VALIDATION_LAYER: &CStr = c"VK_LAYER_KHRONOS_validation";
const LOADER_HINT: &str =
    "install a Vulkan loader and driver (Debian: apt install libvulkan1 mesa-vulkan-drivers, or run tools/setup.sh)";

pub(crate) fn load_entry() -> Result<ash::Entry, GpuError> {
    // SAFETY: dlopen of the system Vulkan loader; no other thread is loading it concurrently in a
    // way that matters (the loader is reentrant).
    unsafe { ash::Entry::load() }.map_err(|e| GpuError::NoVulkan { detail: e.to_string(), hint: LOADER_HINT })
}

pub(crate) struct InstanceBundle {
    pub entry: ash::Entry,
    pub instance: ash::Instance,
    pub debug: Option<(ash::ext::debug_utils::Instance, vk::DebugUtilsMessengerEXT)>,
}

/// Validation messages land here; the box's address is the messenger's user data.
pub(crate) type MessageSink = Mutex<Vec<String>>;

unsafe extern "system" fn debug_callback(
    severity: vk::DebugUtilsMessageSeverityFlagsEXT,
    _types: vk::DebugUtilsMessageTypeFlagsEXT,
    data: *const vk::DebugUtilsMessengerCallbackDataEXT<'_>,
    user: *mut c_void,
) -> vk::Bool32 {
    // SAFETY: the loader passes a valid callback-data pointer for the duration of the call, and
    // `user` is the `MessageSink` box owned by the Context, which outlives the messenger.
    let msg = unsafe {
        if data.is_null() || (*data).p_message.is_null() {
            "(no message)".to_string()
        } else {
            CStr::from_ptr((*data).p_message).to_string_lossy().into_owned()
        }
    };
    let line = format!("[vulkan {severity:?}] {msg}");
    eprintln!("{line}");
    if !user.is_null() {
        // SAFETY: see above.
        let sink = unsafe { &*(user as *const MessageSink) };
        if let Ok(mut v) = sink.lock() {
            v.push(line);
        }
    }
    vk::FALSE
}

pub(crate) fn create_instance(validate: bool, sink: *const MessageSink) -> Result<InstanceBundle, GpuError> {
    let entry = load_entry()?;
    // SAFETY: plain query on a loaded entry.
    let layers = unsafe { entry.enumerate_instance_layer_properties() }
        .map_err(|r| GpuError::vk("vkEnumerateInstanceLayerProperties", r))?;
    let have_validation = layers.iter().any(|l| l.layer_name_as_c_str().ok() == Some(VALIDATION_LAYER));
    if validate && !have_validation {
        return Err(GpuError::NoValidationLayer);
    }
    let app = vk::ApplicationInfo::default()
        .application_name(c"dimer")
        .engine_name(c"dimer")
        .api_version(vk::API_VERSION_1_2);
    let layer_ptrs = if validate { vec![VALIDATION_LAYER.as_ptr()] } else { vec![] };
    let ext_ptrs = if validate { vec![ash::ext::debug_utils::NAME.as_ptr()] } else { vec![] };
    let mut dbg_info = vk::DebugUtilsMessengerCreateInfoEXT::default()
        .message_severity(vk::DebugUtilsMessageSeverityFlagsEXT::WARNING | vk::DebugUtilsMessageSeverityFlagsEXT::ERROR)
        .message_type(
            vk::DebugUtilsMessageTypeFlagsEXT::VALIDATION
                | vk::DebugUtilsMessageTypeFlagsEXT::GENERAL
                | vk::DebugUtilsMessageTypeFlagsEXT::PERFORMANCE,
        )
        .pfn_user_callback(Some(debug_callback))
        .user_data(sink as *mut c_void);
    let mut info = vk::InstanceCreateInfo::default()
        .application_info(&app)
        .enabled_layer_names(&layer_ptrs)
        .enabled_extension_names(&ext_ptrs);
    if validate {
        info = info.push_next(&mut dbg_info);
    }
    // SAFETY: all pointers in `info` live until the call returns.
    let instance = unsafe { entry.create_instance(&info, None) }.map_err(|r| match r {
        vk::Result::ERROR_INCOMPATIBLE_DRIVER => GpuError::NoDevice { hint: LOADER_HINT },
        r => GpuError::vk("vkCreateInstance", r),
    })?;
    let debug = if validate {
        let du = ash::ext::debug_utils::Instance::new(&entry, &instance);
        // SAFETY: `dbg_info` is valid; the messenger is destroyed before the instance.
        let m = unsafe { du.create_debug_utils_messenger(&dbg_info, None) }
            .map_err(|r| GpuError::vk("vkCreateDebugUtilsMessengerEXT", r))?;
        Some((du, m))
    } else {
        None
    };
    Ok(InstanceBundle { entry, instance, debug })
}

pub(crate) fn describe(instance: &ash::Instance, pd: vk::PhysicalDevice, index: usize) -> DeviceInfo {
    // SAFETY: `pd` comes from this instance.
    let props = unsafe { instance.get_physical_device_properties(pd) };
    let name = props.device_name_as_c_str().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    DeviceInfo {
        index,
        name,
        kind: match props.device_type {
            vk::PhysicalDeviceType::DISCRETE_GPU => "discrete GPU",
            vk::PhysicalDeviceType::INTEGRATED_GPU => "integrated GPU",
            vk::PhysicalDeviceType::VIRTUAL_GPU => "virtual GPU",
            vk::PhysicalDeviceType::CPU => "CPU",
            _ => "other",
        },
        rank: match props.device_type {
            vk::PhysicalDeviceType::DISCRETE_GPU => 0,
            vk::PhysicalDeviceType::INTEGRATED_GPU => 1,
            vk::PhysicalDeviceType::VIRTUAL_GPU => 2,
            vk::PhysicalDeviceType::CPU => 3,
            _ => 4,
        },
        vendor_id: props.vendor_id,
        device_id: props.device_id,
        driver_version: props.driver_version,
        api_version: format!(
            "{}.{}.{}",
            vk::api_version_major(props.api_version),
            vk::api_version_minor(props.api_version),
            vk::api_version_patch(props.api_version)
        ),
    }
}

/// Picks a device: `query` (an index or a case-insensitive name substring) when given, else the
/// best rank (discrete, integrated, virtual, CPU).
pub(crate) fn choose(
    instance: &ash::Instance,
    query: Option<&str>,
) -> Result<(vk::PhysicalDevice, DeviceInfo), GpuError> {
    // SAFETY: plain enumeration on a live instance.
    let pds =
        unsafe { instance.enumerate_physical_devices() }.map_err(|r| GpuError::vk("vkEnumeratePhysicalDevices", r))?;
    if pds.is_empty() {
        return Err(GpuError::NoDevice { hint: LOADER_HINT });
    }
    let infos: Vec<DeviceInfo> = pds.iter().enumerate().map(|(i, &pd)| describe(instance, pd, i)).collect();
    let pick = match query {
        Some(q) if !q.trim().is_empty() => {
            let q = q.trim();
            let found = match q.parse::<usize>() {
                Ok(i) => infos.iter().position(|d| d.index == i),
                Err(_) => infos.iter().position(|d| d.name.to_lowercase().contains(&q.to_lowercase())),
            };
            found.ok_or_else(|| GpuError::DeviceNotFound {
                query: q.to_string(),
                available: infos.iter().map(|d| format!("{}: {}", d.index, d.name)).collect::<Vec<_>>().join(", "),
            })?
        }
        _ => (0..infos.len()).min_by_key(|&i| (infos[i].rank, i)).unwrap(),
    };
    Ok((pds[pick], infos[pick].clone()))
}

/// Every Vulkan device the loader sees, without creating a logical device.
pub fn list_devices() -> Result<Vec<DeviceInfo>, GpuError> {
    let b = create_instance(false, std::ptr::null())?;
    // SAFETY: enumeration on the instance we just created; destroyed right after.
    let pds = unsafe { b.instance.enumerate_physical_devices() };
    let out = pds
        .map(|pds| pds.iter().enumerate().map(|(i, &pd)| describe(&b.instance, pd, i)).collect())
        .map_err(|r| GpuError::vk("vkEnumeratePhysicalDevices", r));
    // SAFETY: no child objects were created.
    unsafe { b.instance.destroy_instance(None) };
    out
}
