//! Buffers (gpu-allocator sub-allocations with a device address), the memory budget, and the
//! live/peak byte counters.

use super::device::Caps;
use super::GpuError;
use ash::vk;
use gpu_allocator::vulkan::{Allocation, AllocationCreateDesc, AllocationScheme, Allocator, AllocatorCreateDesc};
use gpu_allocator::MemoryLocation;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

pub(crate) struct MemoryState {
    alloc: Mutex<Option<Allocator>>,
    device: ash::Device,
    live: AtomicU64,
    peak: AtomicU64,
    budget: u64,
    max_alloc: u64,
    next_id: AtomicU64,
    /// Debug names for buffers (with validation).
    pub(crate) names: Option<ash::ext::debug_utils::Device>,
}

/// Bytes in use on the device: now, the most since start (or the last `reset_peak`), the budget.
#[derive(Clone, Copy, Debug)]
pub struct MemoryStats {
    pub live: u64,
    pub peak: u64,
    pub budget: u64,
}

impl MemoryState {
    pub(crate) fn new(
        instance: &ash::Instance,
        device: &ash::Device,
        physical: vk::PhysicalDevice,
        caps: &Caps,
        cap: Option<u64>,
    ) -> Result<Arc<Self>, GpuError> {
        let alloc = Allocator::new(&AllocatorCreateDesc {
            instance: instance.clone(),
            device: device.clone(),
            physical_device: physical,
            debug_settings: Default::default(),
            buffer_device_address: true,
            allocation_sizes: Default::default(),
        })
        .map_err(|e| GpuError::Vk { call: "gpu_allocator::Allocator::new", result: map_alloc_err(&e) })?;
        // The largest device-local heap, or less when the caller caps it.
        let heap = caps.heaps.iter().filter(|h| h.1).map(|h| h.0).max().unwrap_or(0);
        let budget = cap.map_or(heap, |c| heap.min(c));
        Ok(Arc::new(MemoryState {
            alloc: Mutex::new(Some(alloc)),
            device: device.clone(),
            live: AtomicU64::new(0),
            peak: AtomicU64::new(0),
            budget,
            max_alloc: caps.max_allocation_size,
            next_id: AtomicU64::new(1),
            names: None,
        }))
    }

    pub(crate) fn stats(&self) -> MemoryStats {
        MemoryStats {
            live: self.live.load(Ordering::Relaxed),
            peak: self.peak.load(Ordering::Relaxed),
            budget: self.budget,
        }
    }

    pub(crate) fn reset_peak(&self) {
        self.peak.store(self.live.load(Ordering::Relaxed), Ordering::Relaxed);
    }

    /// Drops the allocator (freeing its blocks); later buffer drops become no-ops.
    pub(crate) fn destroy(&self) {
        if let Ok(mut a) = self.alloc.lock() {
            a.take();
        }
    }

    /// A buffer of at least `size` bytes usable as storage, device address and transfer target.
    pub(crate) fn create_buffer(
        self: &Arc<Self>,
        size: u64,
        location: MemoryLocation,
        name: &str,
    ) -> Result<Buffer, GpuError> {
        let size = variant_stable_size(size);
        if size > self.max_alloc {
            return Err(GpuError::TooLarge { requested: size, max: self.max_alloc });
        }
        let live = self.live.load(Ordering::Relaxed);
        if location == MemoryLocation::GpuOnly && live + size > self.budget {
            return Err(GpuError::OutOfMemory { requested: size, live, budget: self.budget });
        }
        let info = vk::BufferCreateInfo::default()
            .size(size)
            .usage(
                vk::BufferUsageFlags::STORAGE_BUFFER
                    | vk::BufferUsageFlags::UNIFORM_BUFFER
                    | vk::BufferUsageFlags::UNIFORM_TEXEL_BUFFER
                    | vk::BufferUsageFlags::INDIRECT_BUFFER
                    | vk::BufferUsageFlags::SHADER_DEVICE_ADDRESS
                    | vk::BufferUsageFlags::TRANSFER_SRC
                    | vk::BufferUsageFlags::TRANSFER_DST,
            )
            .sharing_mode(vk::SharingMode::EXCLUSIVE);
        // SAFETY: valid create info; the buffer is destroyed in BufferInner::drop.
        let raw = unsafe { self.device.create_buffer(&info, None) }.map_err(|r| GpuError::vk("vkCreateBuffer", r))?;
        // SAFETY: `raw` was just created on this device.
        let requirements = unsafe { self.device.get_buffer_memory_requirements(raw) };
        let allocation = {
            let mut guard = self.alloc.lock().unwrap();
            let a = guard.as_mut().expect("allocator used after the context was destroyed");
            a.allocate(&AllocationCreateDesc {
                name,
                requirements,
                location,
                linear: true,
                allocation_scheme: AllocationScheme::GpuAllocatorManaged,
            })
        };
        let allocation = match allocation {
            Ok(a) => a,
            Err(e) => {
                // SAFETY: not bound, not in use.
                unsafe { self.device.destroy_buffer(raw, None) };
                return Err(match e {
                    gpu_allocator::AllocationError::OutOfMemory => {
                        GpuError::OutOfMemory { requested: size, live, budget: self.budget }
                    }
                    e => GpuError::Vk { call: "gpu_allocator::allocate", result: map_alloc_err(&e) },
                });
            }
        };
        // SAFETY: memory and offset come from an allocation made for these requirements.
        unsafe { self.device.bind_buffer_memory(raw, allocation.memory(), allocation.offset()) }
            .map_err(|r| GpuError::vk("vkBindBufferMemory", r))?;
        // SAFETY: the buffer has SHADER_DEVICE_ADDRESS usage and bound memory.
        let address =
            unsafe { self.device.get_buffer_device_address(&vk::BufferDeviceAddressInfo::default().buffer(raw)) };
        let mapped = allocation.mapped_ptr().map(|p| p.as_ptr() as usize);
        let now = self.live.fetch_add(size, Ordering::Relaxed) + size;
        self.peak.fetch_max(now, Ordering::Relaxed);
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        if self.names.is_some() {
            super::set_name(self.names.as_ref(), raw, &format!("{name} #{id} ({size} B)"));
        }
        Ok(Buffer(Arc::new(BufferInner {
            raw,
            allocation: Mutex::new(Some(allocation)),
            size,
            address,
            mapped,
            mem: self.clone(),
            id,
            view: std::sync::OnceLock::new(),
        })))
    }
}

fn map_alloc_err(e: &gpu_allocator::AllocationError) -> vk::Result {
    match e {
        gpu_allocator::AllocationError::OutOfMemory => vk::Result::ERROR_OUT_OF_DEVICE_MEMORY,
        _ => vk::Result::ERROR_UNKNOWN,
    }
}

pub(crate) struct BufferInner {
    pub raw: vk::Buffer,
    allocation: Mutex<Option<Allocation>>,
    pub size: u64,
    pub address: u64,
    /// Host pointer when the memory is host-visible and coherent (unified memory fast path).
    mapped: Option<usize>,
    mem: Arc<MemoryState>,
    pub id: u64,
    /// The whole buffer as a uniform texel buffer of RGBA32F, made on first use (`texel_view`).
    view: std::sync::OnceLock<vk::BufferView>,
}

/// A device buffer. Cheap to clone; freed when the last clone (including the recorder's, which
/// holds every buffer of un-finished work) drops.
#[derive(Clone)]
pub struct Buffer(pub(crate) Arc<BufferInner>);

impl std::fmt::Debug for Buffer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Buffer#{}({} bytes)", self.0.id, self.0.size)
    }
}

impl Buffer {
    pub fn size(&self) -> u64 {
        self.0.size
    }
    /// The device address the kernels receive in their push constants.
    pub fn address(&self) -> u64 {
        self.0.address
    }
    pub fn id(&self) -> u64 {
        self.0.id
    }
    pub(crate) fn raw(&self) -> vk::Buffer {
        self.0.raw
    }

    /// The whole buffer as an RGBA32F uniform texel buffer (one texel = 16 bytes; the size is a
    /// multiple of 16), created on first use and destroyed with the buffer. The caller checks
    /// that its texels fit the device's `maxTexelBufferElements` ([`Caps::max_texels`]).
    ///
    /// [`Caps::max_texels`]: super::Caps::max_texels
    pub(crate) fn texel_view(&self) -> Result<vk::BufferView, GpuError> {
        if let Some(v) = self.0.view.get() {
            return Ok(*v);
        }
        let info = vk::BufferViewCreateInfo::default()
            .buffer(self.0.raw)
            .format(vk::Format::R32G32B32A32_SFLOAT)
            .offset(0)
            .range(self.0.size);
        // SAFETY: the buffer is alive and was created with UNIFORM_TEXEL_BUFFER usage; the
        // view is destroyed in BufferInner::drop, after the recorder released the buffer.
        let view = unsafe { self.0.mem.device.create_buffer_view(&info, None) }
            .map_err(|r| GpuError::vk("vkCreateBufferView", r))?;
        if let Err(view) = self.0.view.set(view) {
            // Another thread made one first: keep theirs.
            // SAFETY: ours was never used.
            unsafe { self.0.mem.device.destroy_buffer_view(view, None) };
        }
        Ok(*self.0.view.get().expect("set above"))
    }

    /// Copies `bytes` to the start of a mapped buffer. The caller guarantees the GPU is not
    /// using it (the recorder holds no pending work on it).
    pub(crate) fn write_mapped(&self, offset: u64, bytes: &[u8]) -> bool {
        let Some(p) = self.0.mapped else { return false };
        assert!(offset + bytes.len() as u64 <= self.0.size, "write past the end of {self:?}");
        // SAFETY: the mapping covers `size` bytes, checked above; no GPU access is in flight.
        unsafe { std::ptr::copy_nonoverlapping(bytes.as_ptr(), (p as *mut u8).add(offset as usize), bytes.len()) };
        true
    }

    pub(crate) fn read_mapped(&self, offset: u64, out: &mut [u8]) -> bool {
        let Some(p) = self.0.mapped else { return false };
        assert!(offset + out.len() as u64 <= self.0.size, "read past the end of {self:?}");
        // SAFETY: as in write_mapped; the caller waited for all GPU work on the buffer.
        unsafe { std::ptr::copy_nonoverlapping((p as *const u8).add(offset as usize), out.as_mut_ptr(), out.len()) };
        true
    }

    pub(crate) fn is_mapped(&self) -> bool {
        self.0.mapped.is_some()
    }
}

impl Drop for BufferInner {
    fn drop(&mut self) {
        let mut guard = self.mem.alloc.lock().unwrap();
        if let Some(alloc) = guard.as_mut() {
            if let Some(a) = self.allocation.get_mut().unwrap().take() {
                let _ = alloc.free(a);
            }
            // SAFETY: the recorder held this buffer until its work completed, so the GPU no
            // longer uses it or its view; the device is alive while the allocator is.
            unsafe {
                if let Some(v) = self.view.get() {
                    self.mem.device.destroy_buffer_view(*v, None);
                }
                self.mem.device.destroy_buffer(self.raw, None)
            };
            self.mem.live.fetch_sub(self.size, Ordering::Relaxed);
        }
    }
}

/// The bytes allocated for a request of `size`: a multiple of 16 (a texel) that is neither a
/// power of two nor has bits 8–15 all zero. llvmpipe keys each compiled kernel on the state of
/// every texel buffer it reads, and two fields of that state come from the buffer's byte size:
/// `pot_width` (a power of two) and `level_zero_only` (read from the view's `u.tex.last_level`,
/// which shares its bits with bits 8–15 of `u.buf.size`). Without this, a texel kernel compiled
/// for one set of tensor sizes was compiled again for the next (a second run still compiled),
/// and the plan helper's zero-work-group dispatches, on a 64 KiB dummy, compiled a variant no
/// command used. At most 272 bytes more per buffer.
pub(crate) fn variant_stable_size(size: u64) -> u64 {
    let mut s = size.max(16).next_multiple_of(16);
    if s.is_power_of_two() {
        s += 16;
    }
    if (s >> 8) & 0xff == 0 {
        s += 256; // bit 8 set; not a power of two (s had bits 8-15 clear and was not one)
    }
    s
}

#[cfg(test)]
mod tests {
    use super::variant_stable_size;

    /// Every request gets a size that holds it, is whole texels, is never a power of two and never
    /// has bits 8–15 clear (llvmpipe's `pot_width` and `level_zero_only` stay false), within 272
    /// bytes of the request.
    #[test]
    fn allocation_sizes_keep_llvmpipes_texel_key_constant() {
        let mut sizes: Vec<u64> = (0..70_000).collect();
        for k in 4..40 {
            let p = 1u64 << k;
            sizes.extend([257, 256, 255, 16, 1].map(|d| p.saturating_sub(d)));
            sizes.extend([0, 1, 16, 255, 256].map(|d| p + d));
        }
        for s in sizes {
            let a = variant_stable_size(s);
            assert!(a >= s.max(16) && a % 16 == 0, "{s} -> {a}");
            assert!(!a.is_power_of_two(), "{s} -> {a}: a power of two");
            assert_ne!((a >> 8) & 0xff, 0, "{s} -> {a}: bits 8-15 clear");
            assert!(a - s.max(16).next_multiple_of(16) <= 272, "{s} -> {a}: too much padding");
        }
    }
}
