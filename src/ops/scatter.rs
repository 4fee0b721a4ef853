//! Scatter-add targets for backward kernels that add many contributions into one element
//! (vertex gradients of the rasterizer, the interpolator, antialiasing and vertex normals).
//!
//! Two strategies behind one type, chosen by the device (`Context::deterministic_scatter`):
//! * **64-bit fixed point** (default where `shaderBufferInt64Atomics` exists, as on lavapipe and
//!   desktop GPUs): each contribution is rounded to 2^-32 and added as an integer, so the sum is
//!   bit-identical whatever the order; a conversion pass (`glsl/fixed.comp`) turns it into f32.
//!   Sums must stay within ±2^31.
//! * **f32 atomics**, native (`atomicAdd(float)`) or compare-and-swap, opt in with
//!   `ContextOptions::cas_atomics` or on devices without 64-bit atomics: faster on some GPUs,
//!   the last bits depend on the order.
//!
//! Kernels include `atomics.glsl` and call `scatter_add(acc, i, v)` (bind the accumulator with
//! `Args::write`, it is `Bind`); each such kernel has three
//! variants (`FIXED_ATOMICS`, `NATIVE_FLOAT_ATOMICS`, `CAS_ATOMICS`) and [`ScatterAcc::pick`]
//! names the one to launch.

use crate::gpu::{grid_1d, push_block, Args, Bind, Buffer, Shader};
use crate::tensor::{DType, Shape, Tensor};
use crate::{Context, Result};

push_block! {
    /// Mirrors `Push` in glsl/fixed.comp (checked at launch).
    struct FixedPush { src: u64, dst: u64, n: u32, _pad: u32 }
}

enum Target {
    Fixed(Buffer),
    Float(Tensor),
}

/// A zeroed accumulator of `n` f32 values, in fixed point or f32 by the device's policy.
pub struct ScatterAcc {
    ctx: Context,
    n: usize,
    target: Target,
}

/// Which variant of a scatter kernel runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScatterMode {
    Fixed,
    Native,
    Cas,
}

impl ScatterMode {
    /// The device's policy (see the module doc).
    pub fn of(ctx: &Context) -> ScatterMode {
        if ctx.deterministic_scatter() {
            ScatterMode::Fixed
        } else if ctx.native_float_atomics() {
            ScatterMode::Native
        } else {
            ScatterMode::Cas
        }
    }
}

impl ScatterAcc {
    pub fn new(ctx: &Context, n: usize, what: &str) -> Result<ScatterAcc> {
        let target = match ScatterMode::of(ctx) {
            ScatterMode::Fixed => {
                let b = ctx.alloc(8 * n.max(1) as u64, &format!("{what} (fixed point)"))?;
                ctx.fill(&b, 0)?;
                Target::Fixed(b)
            }
            _ => Target::Float(Tensor::zeros(ctx, n.max(1), DType::F32)?),
        };
        Ok(ScatterAcc { ctx: ctx.clone(), n, target })
    }

    pub fn mode(&self) -> ScatterMode {
        match self.target {
            Target::Fixed(_) => ScatterMode::Fixed,
            Target::Float(_) => ScatterMode::of(&self.ctx),
        }
    }

    /// Of three variants of a scatter kernel, the one this accumulator needs.
    pub fn pick(&self, fixed: Shader, native: Shader, cas: Shader) -> Shader {
        match self.mode() {
            ScatterMode::Fixed => fixed,
            ScatterMode::Native => native,
            ScatterMode::Cas => cas,
        }
    }

    /// The sums as an f32 tensor of `shape` (n elements).
    pub fn finish(self, shape: impl Into<Shape>) -> Result<Tensor> {
        let shape = shape.into();
        debug_assert_eq!(shape.numel(), self.n);
        match self.target {
            Target::Float(t) => Ok(t.with_shape(shape)),
            Target::Fixed(b) => {
                let out = Tensor::empty(&self.ctx, shape, DType::F32)?;
                if self.n > 0 {
                    let mut a = Args::new();
                    let p = FixedPush { src: a.read(&b), dst: a.write(&out), n: self.n as u32, ..Default::default() };
                    self.ctx.launch(Shader::Fixed, &p, a.spec(&[256]), grid_1d(self.n as u64, 256))?;
                }
                Ok(out)
            }
        }
    }
}

impl Bind for ScatterAcc {
    fn bound_buffer(&self) -> &Buffer {
        match &self.target {
            Target::Fixed(b) => b,
            Target::Float(t) => t.buffer(),
        }
    }
}
