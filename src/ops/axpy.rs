//! `glsl/axpy.comp`: out = a·x + b·y, elementwise over equal shapes.

use crate::autodiff::{grad_if, record, Backward};
use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::tensor::{DType, Tensor};
use crate::Result;

push_block! {
    /// Mirrors `Push` in glsl/axpy.comp (checked at launch).
    struct Push { x: u64, y_in: u64, y: u64, n: u32, a: f32, b: f32, _pad: u32 }
}

const WG: u32 = 256;

/// a·x + b·y: x, y: [..] f32 of the same shape.
pub fn axpby(a: f32, x: &Tensor, b: f32, y: &Tensor) -> Result<Tensor> {
    x.expect_dtype("axpby", DType::F32)?;
    y.expect_dtype("axpby", DType::F32)?;
    y.expect_shape("axpby", x.dims())?;
    let out = Tensor::empty(x.ctx(), x.shape().clone(), DType::F32)?;
    let n = x.numel() as u32;
    let mut g = Args::new();
    let push = Push { x: g.read(x), y_in: g.read(y), y: g.write(&out), n, a, b, ..Default::default() };
    x.ctx().launch(Shader::Axpy, &push, g.spec(&[WG]).flops(3 * n as u64), grid_1d(n as u64, WG))?;
    Ok(record(&[x, y], out, || Box::new(AxpbyBwd { a, b })))
}

struct AxpbyBwd {
    a: f32,
    b: f32,
}

impl Backward for AxpbyBwd {
    fn backward(&self, gy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        Ok(vec![grad_if(needs[0], || scale(gy, self.a))?, grad_if(needs[1], || scale(gy, self.b))?])
    }
    fn name(&self) -> &'static str {
        "axpby"
    }
}

/// x + y (same shape).
pub fn add(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    axpby(1.0, x, 1.0, y)
}

/// x - y (same shape).
pub fn sub(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    axpby(1.0, x, -1.0, y)
}

/// a·x.
pub fn scale(x: &Tensor, a: f32) -> Result<Tensor> {
    axpby(a, x, 0.0, x)
}
