//! The recorder: kernels are recorded into one command buffer with exactly the barriers their
//! data dependencies need, and submitted when a result is read back (or every
//! `MAX_PER_SUBMIT` dispatches). Buffers of recorded work are held until it completes.

use super::device::{Context, Shared};
use super::memory::Buffer;
use super::pipeline::PUSH_BYTES;
use super::profile::Profiler;
use super::{GpuError, Shader};
use ash::vk;
use gpu_allocator::MemoryLocation;
use std::collections::HashSet;
use std::sync::Mutex;

const MAX_PER_SUBMIT: u32 = 512;

/// One dispatch: which shader, its specialization constants (ids 0..), the push-constant block
/// (≤ 128 bytes, tensors as device addresses), the grid, and which buffers it reads and writes
/// (used for barriers and for keeping them alive). `flops` feeds the profiler's GFLOP/s.
pub(crate) struct Kernel<'a> {
    pub shader: Shader,
    pub spec: &'a [u32],
    pub push: &'a [u8],
    pub groups: [u32; 3],
    pub reads: &'a [&'a Buffer],
    pub writes: &'a [&'a Buffer],
    pub uniforms: &'a [super::args::Window<'a>],
    pub texels: &'a [(&'a Buffer, vk::BufferView)],
    pub flops: u64,
    pub bytes: u64,
}

pub(crate) struct Recorder {
    pool: vk::CommandPool,
    cmd: vk::CommandBuffer,
    fence: vk::Fence,
    recording: bool,
    count: u32,
    keep: Vec<Buffer>,
    pending: HashSet<u64>,
    /// Buffers written / read since the last barrier.
    written: HashSet<u64>,
    read: HashSet<u64>,
    query: Option<vk::QueryPool>,
    labels: Vec<(Shader, u64, u64)>, // kernel, flops, bytes
    pub barriers: u64,
}

impl Recorder {
    pub(crate) fn new(device: &ash::Device, family: u32, profile: bool) -> Result<Self, GpuError> {
        // SAFETY: plain object creation; destroyed in `destroy`.
        unsafe {
            let pool = device
                .create_command_pool(
                    &vk::CommandPoolCreateInfo::default()
                        .queue_family_index(family)
                        .flags(vk::CommandPoolCreateFlags::RESET_COMMAND_BUFFER),
                    None,
                )
                .map_err(|r| GpuError::vk("vkCreateCommandPool", r))?;
            let cmd = device
                .allocate_command_buffers(
                    &vk::CommandBufferAllocateInfo::default()
                        .command_pool(pool)
                        .level(vk::CommandBufferLevel::PRIMARY)
                        .command_buffer_count(1),
                )
                .map_err(|r| GpuError::vk("vkAllocateCommandBuffers", r))?[0];
            let fence = device
                .create_fence(&vk::FenceCreateInfo::default(), None)
                .map_err(|r| GpuError::vk("vkCreateFence", r))?;
            let query = if profile {
                Some(
                    device
                        .create_query_pool(
                            &vk::QueryPoolCreateInfo::default()
                                .query_type(vk::QueryType::TIMESTAMP)
                                .query_count(MAX_PER_SUBMIT + 1),
                            None,
                        )
                        .map_err(|r| GpuError::vk("vkCreateQueryPool", r))?,
                )
            } else {
                None
            };
            Ok(Recorder {
                pool,
                cmd,
                fence,
                recording: false,
                count: 0,
                keep: Vec::new(),
                pending: HashSet::new(),
                written: HashSet::new(),
                read: HashSet::new(),
                query,
                labels: Vec::new(),
                barriers: 0,
            })
        }
    }

    fn begin(&mut self, device: &ash::Device) -> Result<(), GpuError> {
        if self.recording {
            return Ok(());
        }
        // SAFETY: the command buffer is not in use (the previous submit was waited for).
        unsafe {
            device
                .begin_command_buffer(
                    self.cmd,
                    &vk::CommandBufferBeginInfo::default().flags(vk::CommandBufferUsageFlags::ONE_TIME_SUBMIT),
                )
                .map_err(|r| GpuError::vk("vkBeginCommandBuffer", r))?;
            if let Some(q) = self.query {
                device.cmd_reset_query_pool(self.cmd, q, 0, MAX_PER_SUBMIT + 1);
                device.cmd_write_timestamp(self.cmd, vk::PipelineStageFlags::TOP_OF_PIPE, q, 0);
            }
        }
        self.recording = true;
        Ok(())
    }

    /// Inserts a barrier when this command touches a buffer in a way that conflicts with work
    /// recorded since the last barrier: read-after-write, write-after-write or write-after-read.
    fn hazard(&mut self, device: &ash::Device, reads: &[&Buffer], writes: &[&Buffer]) {
        let conflict = reads.iter().any(|b| self.written.contains(&b.id()))
            || writes.iter().any(|b| self.written.contains(&b.id()) || self.read.contains(&b.id()));
        if conflict {
            let mb = [vk::MemoryBarrier::default()
                .src_access_mask(vk::AccessFlags::SHADER_WRITE | vk::AccessFlags::TRANSFER_WRITE)
                .dst_access_mask(
                    vk::AccessFlags::SHADER_READ
                        | vk::AccessFlags::UNIFORM_READ
                        | vk::AccessFlags::SHADER_WRITE
                        | vk::AccessFlags::TRANSFER_READ
                        | vk::AccessFlags::TRANSFER_WRITE
                        | vk::AccessFlags::INDIRECT_COMMAND_READ,
                )];
            let stages = vk::PipelineStageFlags::COMPUTE_SHADER | vk::PipelineStageFlags::TRANSFER;
            // Indirect dispatch arguments are read in DRAW_INDIRECT.
            let dst = stages | vk::PipelineStageFlags::DRAW_INDIRECT;
            // SAFETY: recording is active.
            unsafe { device.cmd_pipeline_barrier(self.cmd, stages, dst, vk::DependencyFlags::empty(), &mb, &[], &[]) };
            self.written.clear();
            self.read.clear();
            self.barriers += 1;
        }
        for b in reads {
            self.read.insert(b.id());
        }
        for b in writes {
            self.written.insert(b.id());
        }
        for b in reads.iter().chain(writes) {
            if self.pending.insert(b.id()) {
                self.keep.push((*b).clone());
            }
        }
    }

    fn after_command(&mut self, shared: &Shared, label: Option<(Shader, u64, u64)>) -> Result<(), GpuError> {
        if let (Some(q), Some(l)) = (self.query, label) {
            self.labels.push(l);
            // SAFETY: recording; index < MAX_PER_SUBMIT + 1.
            unsafe {
                shared.device.cmd_write_timestamp(
                    self.cmd,
                    vk::PipelineStageFlags::BOTTOM_OF_PIPE,
                    q,
                    self.labels.len() as u32,
                )
            };
        }
        self.count += 1;
        if self.count >= MAX_PER_SUBMIT {
            self.flush(shared)?;
        }
        Ok(())
    }

    pub(crate) fn flush(&mut self, shared: &Shared) -> Result<(), GpuError> {
        self.flush_raw(&shared.device, shared.queue, shared.profiler.as_ref())
    }

    pub(crate) fn flush_raw(
        &mut self,
        device: &ash::Device,
        queue: vk::Queue,
        profiler: Option<&Mutex<Profiler>>,
    ) -> Result<(), GpuError> {
        if !self.recording {
            return Ok(());
        }
        self.recording = false;
        let result = (|| {
            // SAFETY: recording was begun on this buffer; the fence is unsignalled; we wait for
            // completion before touching the buffer or the kept resources again.
            unsafe {
                device.end_command_buffer(self.cmd).map_err(|r| GpuError::vk("vkEndCommandBuffer", r))?;
                let cmds = [self.cmd];
                let submit = [vk::SubmitInfo::default().command_buffers(&cmds)];
                device.queue_submit(queue, &submit, self.fence).map_err(|r| GpuError::vk("vkQueueSubmit", r))?;
                device
                    .wait_for_fences(&[self.fence], true, u64::MAX)
                    .map_err(|r| GpuError::vk("vkWaitForFences", r))?;
                device.reset_fences(&[self.fence]).map_err(|r| GpuError::vk("vkResetFences", r))?;
                device
                    .reset_command_buffer(self.cmd, vk::CommandBufferResetFlags::empty())
                    .map_err(|r| GpuError::vk("vkResetCommandBuffer", r))?;
            }
            if let (Some(q), Some(p)) = (self.query, profiler) {
                let n = self.labels.len();
                if n > 0 {
                    let mut ts = vec![0u64; n + 1];
                    // SAFETY: the queries 0..=n were written by the completed submit.
                    unsafe {
                        device
                            .get_query_pool_results(
                                q,
                                0,
                                &mut ts,
                                vk::QueryResultFlags::TYPE_64 | vk::QueryResultFlags::WAIT,
                            )
                            .map_err(|r| GpuError::vk("vkGetQueryPoolResults", r))?
                    };
                    let mut prof = p.lock().unwrap();
                    for (i, (shader, flops, bytes)) in self.labels.iter().enumerate() {
                        prof.add(*shader, ts[i + 1].saturating_sub(ts[i]), *flops, *bytes);
                    }
                }
            }
            Ok(())
        })();
        self.labels.clear();
        self.count = 0;
        self.written.clear();
        self.read.clear();
        self.pending.clear();
        self.keep.clear();
        result
    }

    pub(crate) fn destroy(&mut self, device: &ash::Device) {
        // SAFETY: the device is idle (Shared::drop).
        unsafe {
            if let Some(q) = self.query.take() {
                device.destroy_query_pool(q, None);
            }
            device.destroy_fence(self.fence, None);
            device.destroy_command_pool(self.pool, None);
        }
        self.keep.clear();
    }
}

/// Binds the pipeline, its push block and its uniform windows (push descriptors; unused slots
/// repeat the first window so that every array element the shader may index is valid).
///
/// # Safety
/// `cmd` is recording; `layout` and `pipeline` are alive; the windows lie inside their buffers.
unsafe fn bind(
    sh: &Shared,
    cmd: vk::CommandBuffer,
    layout: vk::PipelineLayout,
    pipeline: vk::Pipeline,
    k: &Kernel<'_>,
) {
    sh.device.cmd_bind_pipeline(cmd, vk::PipelineBindPoint::COMPUTE, pipeline);
    if !k.push.is_empty() {
        sh.device.cmd_push_constants(cmd, layout, vk::ShaderStageFlags::COMPUTE, 0, k.push);
    }
    if k.uniforms.is_empty() && k.texels.is_empty() {
        return;
    }
    let pd = sh.push_descriptor.as_ref().expect("uniform windows need VK_KHR_push_descriptor (Caps::uniform_slots)");
    let mut infos = Vec::new();
    if let Some(first) = k.uniforms.first() {
        let n = sh.caps.uniform_slots as usize;
        assert!(k.uniforms.len() <= n, "{}: {} uniform windows, {n} slots", k.shader.name(), k.uniforms.len());
        for w in k.uniforms {
            assert!(
                w.offset % sh.caps.uniform_align == 0
                    && w.bytes > 0
                    && w.bytes <= super::WINDOW_BYTES
                    && w.offset + w.bytes <= w.buffer.size(),
                "{}: uniform window of {} bytes at {} (buffer of {}, alignment {})",
                k.shader.name(),
                w.bytes,
                w.offset,
                w.buffer.size(),
                sh.caps.uniform_align
            );
        }
        infos = (0..n)
            .map(|i| {
                let w = k.uniforms.get(i).unwrap_or(first);
                vk::DescriptorBufferInfo::default().buffer(w.buffer.raw()).offset(w.offset).range(w.bytes)
            })
            .collect();
    }
    let slots = super::codes::TEXEL_SLOTS as usize;
    assert!(k.texels.len() <= slots, "{}: {} texel buffers, {slots} slots", k.shader.name(), k.texels.len());
    let views: Vec<vk::BufferView> = match k.texels.first() {
        Some(first) => (0..slots).map(|i| k.texels.get(i).unwrap_or(first).1).collect(),
        None => Vec::new(),
    };
    let mut writes = Vec::with_capacity(2);
    if !infos.is_empty() {
        writes.push(
            vk::WriteDescriptorSet::default()
                .dst_binding(0)
                .dst_array_element(0)
                .descriptor_type(vk::DescriptorType::UNIFORM_BUFFER)
                .buffer_info(&infos),
        );
    }
    if !views.is_empty() {
        writes.push(
            vk::WriteDescriptorSet::default()
                .dst_binding(1)
                .dst_array_element(0)
                .descriptor_type(vk::DescriptorType::UNIFORM_TEXEL_BUFFER)
                .texel_buffer_view(&views),
        );
    }
    pd.cmd_push_descriptor_set(cmd, vk::PipelineBindPoint::COMPUTE, layout, 0, &writes);
}

impl Context {
    /// Records one kernel dispatch. Nothing runs until `sync` or a read-back.
    pub(crate) fn dispatch(&self, k: &Kernel<'_>) -> Result<(), GpuError> {
        assert!(
            k.push.len() as u32 <= PUSH_BYTES,
            "{}: push block of {} bytes exceeds {PUSH_BYTES}",
            k.shader.name(),
            k.push.len()
        );
        assert!(k.push.len() % 4 == 0, "{}: push block must be a multiple of 4 bytes", k.shader.name());
        if k.groups.contains(&0) {
            return Ok(());
        }
        self.record_dispatch(k, Some((k.shader, k.flops, k.bytes)))
    }

    /// Records `k` as it is (zero groups included); `profiled` goes to the profiler.
    fn record_dispatch(&self, k: &Kernel<'_>, profiled: Option<(Shader, u64, u64)>) -> Result<(), GpuError> {
        let sh = &*self.shared;
        let pipeline = sh.pipelines.get(k.shader, k.spec)?;
        let mut r = sh.recorder.lock().unwrap();
        r.begin(&sh.device)?;
        r.hazard(&sh.device, k.reads, k.writes);
        // SAFETY: recording is active; pipeline and layout are alive; the push block fits, and
        // the windows lie in their buffers (checked by `Args`, or `dispatch_empty`'s dummy).
        unsafe {
            bind(sh, r.cmd, sh.pipelines.layout, pipeline, k);
            sh.device.cmd_dispatch(r.cmd, k.groups[0], k.groups[1], k.groups[2]);
        }
        r.after_command(sh, profiled)
    }

    /// Records a dispatch of zero work groups of `shader` with `spec`: nothing runs, but
    /// lavapipe JIT-compiles a kernel at its first dispatch (pipeline creation only translates
    /// it), so this compiles it, on the queue's thread, when the work is submitted. The push
    /// block is zeros; uniform windows and texel buffers, where the device has them, all view `dummy`.
    pub(crate) fn dispatch_empty(&self, shader: Shader, spec: &[u32], dummy: &Buffer) -> Result<(), GpuError> {
        let sh = &*self.shared;
        let push = [0u8; PUSH_BYTES as usize];
        let bytes = dummy.size().min(super::WINDOW_BYTES);
        let window = [super::args::Window { buffer: dummy, offset: 0, bytes }];
        let uniforms: &[super::args::Window] = if sh.caps.uniform_slots > 0 { &window } else { &[] };
        let texel = [(dummy, if sh.caps.uniform_slots > 0 { dummy.texel_view()? } else { vk::BufferView::null() })];
        let texels: &[(&Buffer, vk::BufferView)] = if sh.caps.uniform_slots > 0 { &texel } else { &[] };
        let k = Kernel {
            shader,
            spec,
            push: &push,
            groups: [0, 0, 0],
            reads: &[dummy],
            writes: &[],
            uniforms,
            texels,
            flops: 0,
            bytes: 0,
        };
        self.record_dispatch(&k, None)
    }

    /// Records a dispatch whose work-group counts are three u32 at byte `offset` of `args`,
    /// written by an earlier kernel (so a count that lives on the GPU sizes the grid without a
    /// read-back). `k.groups` is ignored; `args` is tracked as a read.
    pub(crate) fn dispatch_indirect(&self, k: &Kernel<'_>, args: &Buffer, offset: u64) -> Result<(), GpuError> {
        assert!(
            k.push.len() as u32 <= PUSH_BYTES,
            "{}: push block of {} bytes exceeds {PUSH_BYTES}",
            k.shader.name(),
            k.push.len()
        );
        assert!(k.push.len() % 4 == 0, "{}: push block must be a multiple of 4 bytes", k.shader.name());
        assert!(offset % 4 == 0 && offset + 12 <= args.size(), "{}: indirect arguments out of bounds", k.shader.name());
        let sh = &*self.shared;
        let pipeline = sh.pipelines.get(k.shader, k.spec)?;
        let layout = sh.pipelines.layout;
        let mut r = sh.recorder.lock().unwrap();
        r.begin(&sh.device)?;
        let mut reads: Vec<&Buffer> = k.reads.to_vec();
        reads.push(args);
        r.hazard(&sh.device, &reads, k.writes);
        // SAFETY: recording is active; pipeline and layout are alive; the push block fits; the
        // arguments lie inside `args`, which has INDIRECT_BUFFER usage.
        unsafe {
            bind(sh, r.cmd, layout, pipeline, k);
            sh.device.cmd_dispatch_indirect(r.cmd, args.raw(), offset);
        }
        r.after_command(sh, Some((k.shader, k.flops, k.bytes)))
    }

    /// A new device buffer of `bytes` bytes (contents undefined).
    ///
    /// Out of budget, it first finishes the recorded work and retries: the recorder holds every
    /// buffer of un-submitted work, so temporaries the caller already dropped (a forward's
    /// intermediates, up to `MAX_PER_SUBMIT` commands of them) are only freed by a submit.
    pub fn alloc(&self, bytes: u64, name: &str) -> Result<Buffer, GpuError> {
        let sh = &*self.shared;
        match sh.memory.create_buffer(bytes, MemoryLocation::GpuOnly, name) {
            // try_lock: an allocation made while this thread records (it holds the lock) cannot
            // flush, and with nothing kept there is nothing to free; either reports the error.
            Err(e @ GpuError::OutOfMemory { .. }) => match sh.recorder.try_lock() {
                Ok(mut r) if !r.keep.is_empty() => {
                    r.flush(sh)?;
                    drop(r);
                    sh.memory.create_buffer(bytes, MemoryLocation::GpuOnly, name)
                }
                _ => Err(e),
            },
            r => r,
        }
    }

    /// Records a fill of the whole buffer with the 32-bit pattern `value` (0 for zeros).
    pub fn fill(&self, buf: &Buffer, value: u32) -> Result<(), GpuError> {
        let sh = &*self.shared;
        let mut r = sh.recorder.lock().unwrap();
        r.begin(&sh.device)?;
        r.hazard(&sh.device, &[], &[buf]);
        // SAFETY: recording; the buffer has TRANSFER_DST usage and a size that is a multiple of 4.
        unsafe { sh.device.cmd_fill_buffer(r.cmd, buf.raw(), 0, vk::WHOLE_SIZE, value) };
        r.after_command(sh, None)
    }

    /// Records a copy of `bytes` bytes between two buffers.
    pub fn copy(
        &self,
        src: &Buffer,
        src_offset: u64,
        dst: &Buffer,
        dst_offset: u64,
        bytes: u64,
    ) -> Result<(), GpuError> {
        if bytes == 0 {
            return Ok(());
        }
        assert!(src_offset + bytes <= src.size() && dst_offset + bytes <= dst.size(), "copy out of bounds");
        let sh = &*self.shared;
        let mut r = sh.recorder.lock().unwrap();
        r.begin(&sh.device)?;
        r.hazard(&sh.device, &[src], &[dst]);
        let region = [vk::BufferCopy::default().src_offset(src_offset).dst_offset(dst_offset).size(bytes)];
        // SAFETY: recording; bounds checked above; both have transfer usage.
        unsafe { sh.device.cmd_copy_buffer(r.cmd, src.raw(), dst.raw(), &region) };
        r.after_command(sh, None)
    }

    /// Uploads `bytes` to the start of `buf`. On unified memory this is a plain memcpy (after
    /// waiting for pending work that touches `buf`); elsewhere a staging copy is recorded.
    pub fn upload(&self, buf: &Buffer, bytes: &[u8]) -> Result<(), GpuError> {
        assert!(bytes.len() as u64 <= buf.size(), "upload of {} bytes into {buf:?}", bytes.len());
        let sh = &*self.shared;
        if sh.caps.unified_memory && buf.is_mapped() {
            let busy = sh.recorder.lock().unwrap().pending.contains(&buf.id());
            if busy {
                self.sync()?;
            }
            buf.write_mapped(0, bytes);
            return Ok(());
        }
        let staging = sh.memory.create_buffer(bytes.len() as u64, MemoryLocation::CpuToGpu, "staging-up")?;
        if !staging.write_mapped(0, bytes) {
            return Err(GpuError::MissingFeature {
                device: sh.info.name.clone(),
                feature: "host-visible staging memory",
            });
        }
        self.copy(&staging, 0, buf, 0, bytes.len() as u64)
    }

    /// Waits for all recorded work, then reads `out.len()` bytes from the start of `buf`.
    pub fn download(&self, buf: &Buffer, out: &mut [u8]) -> Result<(), GpuError> {
        assert!(out.len() as u64 <= buf.size(), "download of {} bytes from {buf:?}", out.len());
        self.sync()?;
        let sh = &*self.shared;
        if sh.caps.unified_memory && buf.read_mapped(0, out) {
            return Ok(());
        }
        let staging = sh.memory.create_buffer(out.len() as u64, MemoryLocation::GpuToCpu, "staging-down")?;
        self.copy(buf, 0, &staging, 0, out.len() as u64)?;
        self.sync()?;
        if !staging.read_mapped(0, out) {
            return Err(GpuError::MissingFeature {
                device: sh.info.name.clone(),
                feature: "host-visible staging memory",
            });
        }
        Ok(())
    }

    /// Device memory now in use, the peak, and the budget (largest device-local heap).
    pub fn memory_stats(&self) -> super::MemoryStats {
        self.shared.memory.stats()
    }

    pub fn reset_peak_memory(&self) {
        self.shared.memory.reset_peak()
    }

    /// Barriers recorded since the context was created (for tests of the hazard tracking).
    pub fn barrier_count(&self) -> u64 {
        self.shared.recorder.lock().unwrap().barriers
    }
}
