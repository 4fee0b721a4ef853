//! What a dispatch touches, declared once.
//!
//! Kernels receive their buffers as device addresses inside the push block, and the hazard
//! tracker (`record.rs`) inserts barriers from the buffers a dispatch declares it reads and
//! writes. Synchronization validation cannot see buffer-device-address accesses, so a buffer
//! whose address is pushed but not declared would be a silent race. [`Args`] closes that gap: the
//! only way to get an address for a push field is `args.read(&x)` / `args.write(&y)`, which
//! records the access in the same expression:
//!
//! ```ignore
//! let mut a = Args::new();
//! let push = Push { x: a.read(x), y: a.write(&y), n: n as u32, ..Default::default() };
//! ctx.launch(Shader::Axpy, &push, a.spec(&[WG]), grid_1d(n as u64, WG))?;
//! ```
//!
//! The push struct itself is declared with [`push_block!`](crate::gpu::push_block), which
//! records its field names, offsets and sizes; `launch` compares them with the block that
//! build.rs read from the shader's SPIR-V ([`Shader::push_members`]), so a Rust mirror that
//! drifted from its GLSL block fails on its first dispatch instead of reading garbage.

use super::memory::Buffer;
use super::record::Kernel;
use super::{Context, GpuError, Shader};

/// Anything that lives in one device buffer and is handed to kernels by its address.
pub trait Bind {
    /// The buffer holding the data (tracked for barriers and kept alive by the recorder).
    fn bound_buffer(&self) -> &Buffer;
    /// The device address kernels receive.
    fn bound_address(&self) -> u64 {
        self.bound_buffer().address()
    }
}

impl Bind for Buffer {
    fn bound_buffer(&self) -> &Buffer {
        self
    }
}

/// A Rust mirror of a GLSL push-constant block: its fields as (name, byte offset, byte size).
/// Implemented by [`push_block!`](crate::gpu::push_block). Padding: Rust fields whose names start
/// with `_` need no GLSL member, and GLSL members named `pad…` or `_…` need no Rust field.
pub trait PushBlock: bytemuck::Pod {
    const FIELDS: &'static [(&'static str, usize, usize)];
}

/// Declares a `#[repr(C)]` push struct (Pod, Default) and its [`PushBlock`] field table.
/// Field names must be the GLSL member names.
macro_rules! push_block {
    ($(#[$m:meta])* $vis:vis struct $name:ident { $($(#[$fm:meta])* $fvis:vis $f:ident : $t:ty),* $(,)? }) => {
        $(#[$m])*
        #[repr(C)]
        #[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
        $vis struct $name { $($(#[$fm])* $fvis $f: $t),* }
        impl $crate::gpu::PushBlock for $name {
            const FIELDS: &'static [(&'static str, usize, usize)] =
                &[$((stringify!($f), ::std::mem::offset_of!($name, $f), ::std::mem::size_of::<$t>())),*];
        }
    };
}
pub(crate) use push_block;

/// A uniform-buffer window of one dispatch.
#[derive(Clone, Copy)]
pub(crate) struct Window<'a> {
    pub buffer: &'a Buffer,
    pub offset: u64,
    pub bytes: u64,
}

/// The buffers one dispatch reads and writes, its specialization constants and its flop count
/// (for the profiler). Addresses for the push block come only from here.
#[derive(Default)]
#[must_use = "an Args value only matters when it is passed to Context::launch"]
pub struct Args<'a> {
    reads: Vec<&'a Buffer>,
    writes: Vec<&'a Buffer>,
    uniforms: Vec<Window<'a>>,
    texels: Vec<(&'a Buffer, ash::vk::BufferView)>,
    spec: Vec<u32>,
    flops: u64,
    bytes: Option<u64>,
}

impl<'a> Args<'a> {
    pub fn new() -> Self {
        Self::default()
    }

    /// Declares that the kernel reads `b`; returns its address.
    pub fn read<B: Bind + ?Sized>(&mut self, b: &'a B) -> u64 {
        self.reads.push(b.bound_buffer());
        b.bound_address()
    }

    /// Declares that the kernel writes `b` (and may read it); returns its address.
    pub fn write<B: Bind + ?Sized>(&mut self, b: &'a B) -> u64 {
        self.writes.push(b.bound_buffer());
        b.bound_address()
    }

    /// Binds bytes `[offset, offset + bytes)` of `b` as the next uniform-buffer window (set 0,
    /// binding 0, array element = the returned slot) and declares the read. The caller checks
    /// first that the device has windows ([`Caps::uniform_slots`](super::Caps)), that `offset`
    /// is a multiple of `Caps::uniform_align` and that `bytes` ≤ `WINDOW_BYTES`; the dispatch
    /// panics on a window that breaks them or leaves its buffer (a kernel bug, not bad input).
    /// Slots left unbound repeat the first window.
    pub fn uniform<B: Bind + ?Sized>(&mut self, b: &'a B, offset: u64, bytes: u64) -> u32 {
        let buf = b.bound_buffer();
        self.reads.push(buf);
        self.uniforms.push(Window { buffer: buf, offset, bytes });
        self.uniforms.len() as u32 - 1
    }

    /// Binds bytes `[offset, offset + bytes)` of `b` as consecutive windows of
    /// `WINDOW_BYTES` (the last one shorter), as `uniform` does; returns the first slot.
    pub fn uniform_range<B: Bind + ?Sized>(&mut self, b: &'a B, offset: u64, bytes: u64) -> u32 {
        let first = self.uniforms.len() as u32;
        for off in (offset..offset + bytes).step_by(super::WINDOW_BYTES as usize) {
            self.uniform(b, off, super::WINDOW_BYTES.min(offset + bytes - off));
        }
        first
    }

    /// Binds the whole of `b`'s buffer as the next uniform texel buffer (RGBA32F, set 0,
    /// binding 1, array element = the returned slot) and declares the read. The caller checks
    /// first that the device has the binding (`Caps::uniform_slots` > 0) and that the buffer's
    /// texels fit `Caps::max_texels`; at most `TEXEL_SLOTS` per dispatch (more panics at the
    /// dispatch, a kernel bug). Slots left unbound repeat the first.
    pub fn texel<B: Bind + ?Sized>(&mut self, b: &'a B) -> Result<u32, GpuError> {
        let buf = b.bound_buffer();
        let view = buf.texel_view()?;
        self.reads.push(buf);
        self.texels.push((buf, view));
        Ok(self.texels.len() as u32 - 1)
    }

    /// `read` for an optional input; 0 (the kernels' "absent") when `None`.
    pub fn read_opt<B: Bind>(&mut self, b: Option<&'a B>) -> u64 {
        b.map_or(0, |b| self.read(b))
    }

    /// `write` for an optional output; 0 when `None`.
    pub fn write_opt<B: Bind>(&mut self, b: Option<&'a B>) -> u64 {
        b.map_or(0, |b| self.write(b))
    }

    /// Specialization constants, ids 0.. (default: none, the shader's own defaults).
    pub fn spec(mut self, spec: &[u32]) -> Self {
        self.spec = spec.to_vec();
        self
    }

    /// Floating-point operations, for the profiler's GFLOP/s column (default 0).
    pub fn flops(mut self, flops: u64) -> Self {
        self.flops = flops;
        self
    }

    /// Bytes the kernel moves to and from memory, for the profiler's GB/s column (default: the
    /// sizes of the distinct buffers it declares, i.e. each read and written once).
    pub fn bytes(mut self, bytes: u64) -> Self {
        self.bytes = Some(bytes);
        self
    }

    /// The recorder's view of this dispatch.
    fn kernel<'s>(&'s self, shader: Shader, push: &'s [u8], groups: [u32; 3]) -> Kernel<'s> {
        // Each buffer once (a buffer bound as several uniform windows is also one read).
        let bytes = self.bytes.unwrap_or_else(|| {
            let mut seen = std::collections::HashSet::new();
            self.reads.iter().chain(&self.writes).filter(|b| seen.insert(b.id())).map(|b| b.size()).sum()
        });
        Kernel {
            shader,
            spec: &self.spec,
            push,
            groups,
            reads: &self.reads,
            writes: &self.writes,
            uniforms: &self.uniforms,
            texels: &self.texels,
            flops: self.flops,
            bytes,
        }
    }
}

/// Compares a Rust push mirror with the block the shader's SPIR-V declares.
pub(crate) fn check_push<P: PushBlock>(shader: Shader) -> Result<(), GpuError> {
    let glsl = shader.push_members();
    let rust = P::FIELDS;
    let mismatch = |detail: String| GpuError::PushMismatch { shader: shader.name(), file: shader.source(), detail };
    for &(name, offset, size) in glsl {
        if name.starts_with("pad") || name.starts_with('_') {
            continue; // padding; the members after it are checked at their offsets
        }
        match rust.iter().find(|f| f.0 == name) {
            None => return Err(mismatch(format!("GLSL member `{name}` (offset {offset}) has no Rust field"))),
            Some(&(_, o, s)) if o != offset as usize || s != size as usize => {
                return Err(mismatch(format!(
                    "`{name}` is at offset {o} ({s} bytes) in Rust but at offset {offset} ({size} bytes) in GLSL"
                )))
            }
            Some(_) => {}
        }
    }
    if let Some(f) = rust.iter().find(|f| !f.0.starts_with('_') && !glsl.iter().any(|g| g.0 == f.0)) {
        return Err(mismatch(format!("Rust field `{}` is not a member of the GLSL block", f.0)));
    }
    let end = glsl.iter().map(|g| (g.1 + g.2) as usize).max().unwrap_or(0);
    if std::mem::size_of::<P>() < end {
        return Err(mismatch(format!("Rust struct has {} bytes, GLSL block {end}", std::mem::size_of::<P>())));
    }
    Ok(())
}

impl Context {
    /// Records one dispatch of `shader` over `groups` work groups with push block `push`, whose
    /// addresses came from `args` (which also says what the kernel reads and writes). The push
    /// struct is checked against the shader's block first. Nothing runs until a read-back or
    /// `sync`.
    pub fn launch<P: PushBlock>(
        &self,
        shader: Shader,
        push: &P,
        args: Args<'_>,
        groups: [u32; 3],
    ) -> Result<(), GpuError> {
        check_push::<P>(shader)?;
        self.dispatch(&args.kernel(shader, bytemuck::bytes_of(push), groups))
    }

    /// `launch` with the work-group counts read on the GPU from three u32 at byte `offset` of
    /// `indirect` (written by an earlier kernel; tracked as a read).
    pub fn launch_indirect<P: PushBlock>(
        &self,
        shader: Shader,
        push: &P,
        args: Args<'_>,
        indirect: &Buffer,
        offset: u64,
    ) -> Result<(), GpuError> {
        check_push::<P>(shader)?;
        self.dispatch_indirect(&args.kernel(shader, bytemuck::bytes_of(push), [0; 3]), indirect, offset)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::grid_1d;

    push_block! {
        /// glsl/axpy.comp's block, as it is.
        struct Axpy { x: u64, y_in: u64, y: u64, n: u32, a: f32, b: f32, _pad: u32 }
    }
    push_block! {
        /// The same block with `a` and `b` swapped: the same size, a different layout.
        struct Swapped { x: u64, y_in: u64, y: u64, n: u32, b: f32, a: f32, _pad: u32 }
    }
    push_block! {
        /// One field more than the shader declares.
        struct Extra { x: u64, y_in: u64, y: u64, n: u32, a: f32, b: f32, c: u32 }
    }
    push_block! {
        /// One field missing.
        struct Short { x: u64, y_in: u64, y: u64, n: u32, a: f32 }
    }

    #[test]
    fn a_drifted_push_struct_fails_and_the_true_one_passes() {
        assert!(check_push::<Axpy>(Shader::Axpy).is_ok());
        for (what, e) in [
            ("swapped", check_push::<Swapped>(Shader::Axpy)),
            ("extra", check_push::<Extra>(Shader::Axpy)),
            ("short", check_push::<Short>(Shader::Axpy)),
        ] {
            let e = e.expect_err(what).to_string();
            assert!(e.contains("axpy") && e.contains("glsl/axpy.comp"), "{what}: {e}");
        }
        let e = check_push::<Swapped>(Shader::Axpy).unwrap_err().to_string();
        assert!(e.contains("`a` is at offset 32") && e.contains("at offset 28"), "{e}");
    }

    /// Every GLSL push block the build read has named members at increasing offsets.
    #[test]
    fn every_shader_has_a_reflected_push_block() {
        for &s in Shader::ALL {
            let m = s.push_members();
            assert!(!m.is_empty(), "{}: no push block reflected", s.name());
            assert!(m.iter().all(|f| !f.0.is_empty() && f.2 > 0), "{}: {m:?}", s.name());
            assert!(m.windows(2).all(|w| w[0].1 + w[0].2 <= w[1].1), "{}: overlapping members {m:?}", s.name());
        }
    }

    /// An indirect dispatch takes its group counts from a buffer written on the GPU in the same
    /// submission (a transfer write, then a compute write), with the barrier validation expects.
    #[test]
    fn indirect_dispatch_reads_counts_written_on_the_gpu() {
        let c = Context::with_options(crate::ContextOptions { validate: true, ..Default::default() }).unwrap();
        let n = 5000usize;
        let ones = c.alloc(16, "ones").unwrap();
        c.upload(&ones, bytemuck::cast_slice(&[1.0f32; 4])).unwrap();
        let x = c.alloc((n * 4) as u64, "x").unwrap();
        c.upload(&x, bytemuck::cast_slice(&vec![1.0f32; n])).unwrap();
        let y = c.alloc((n * 4) as u64, "y").unwrap();
        c.fill(&y, 0).unwrap();
        // Group counts (3, 1, 1): the words are filled with 1 (a transfer write), then word 0
        // becomes 3 through axpy (a compute write of the f32 whose bits are 3: y = a·1).
        let counts = c.alloc(16, "counts").unwrap();
        c.fill(&counts, 1).unwrap();
        let mut a = Args::new();
        let push = Axpy {
            x: a.read(&ones),
            y_in: a.read(&ones),
            y: a.write(&counts),
            n: 1,
            a: f32::from_bits(3),
            ..Default::default()
        };
        c.launch(Shader::Axpy, &push, a.spec(&[256]), [1, 1, 1]).unwrap();
        // y = 2·x + 0·y over 3 groups of 256 lanes: 768 elements.
        let mut a = Args::new();
        let push = Axpy { x: a.read(&x), y_in: a.read(&y), y: a.write(&y), n: n as u32, a: 2.0, ..Default::default() };
        c.launch_indirect(Shader::Axpy, &push, a.spec(&[256]), &counts, 0).unwrap();
        let mut out = vec![0u8; n * 4];
        c.download(&y, &mut out).unwrap();
        let out: &[f32] = bytemuck::cast_slice(&out);
        assert!(out[..768].iter().all(|&v| v == 2.0), "{:?}", &out[..4]);
        assert!(out[768..].iter().all(|&v| v == 0.0), "lanes past the indirect grid ran");
        assert_eq!(grid_1d(768, 256), [3, 1, 1]);
        assert!(c.validation_messages().is_empty(), "{:?}", c.validation_messages());
    }
}
