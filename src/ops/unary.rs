//! `glsl/unary.comp`: elementwise activations, forward and backward.

use crate::autodiff::{record, Backward};
use crate::gpu::{codes, grid_1d, push_block, Args, Shader};
use crate::tensor::{DType, Tensor};
use crate::Result;

/// Which function (`op` in glsl/unary.comp: an ACT_* code of include/codes.glsl).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Unary {
    Relu,
    /// The erf form, 0.5·x·(1 + erf(x/√2)), as PyTorch's default `GELU()`.
    Gelu,
    Silu,
    Sigmoid,
    Tanh,
    /// a·x + b.
    Affine(f32, f32),
    Square,
    Sqrt,
}

impl Unary {
    fn code(self) -> (u32, f32, f32) {
        match self {
            Unary::Relu => (codes::ACT_RELU, 0.0, 0.0),
            Unary::Gelu => (codes::ACT_GELU, 0.0, 0.0),
            Unary::Silu => (codes::ACT_SILU, 0.0, 0.0),
            Unary::Sigmoid => (codes::ACT_SIGMOID, 0.0, 0.0),
            Unary::Tanh => (codes::ACT_TANH, 0.0, 0.0),
            Unary::Affine(a, b) => (codes::ACT_AFFINE, a, b),
            Unary::Square => (codes::ACT_SQUARE, 0.0, 0.0),
            Unary::Sqrt => (codes::ACT_SQRT, 0.0, 0.0),
        }
    }
}

push_block! {
    /// Mirrors `Push` in glsl/unary.comp.
    struct Push {
        x: u64,
        dy: u64,
        y: u64,
        n: u32,
        op: u32,
        a: f32,
        b: f32,
    }
}

const WG: u32 = 256;

fn launch(shader: Shader, f: Unary, x: &Tensor, dy: Option<&Tensor>) -> Result<Tensor> {
    x.expect_dtype(shader.name(), DType::F32)?;
    let out = Tensor::empty(x.ctx(), x.shape().clone(), DType::F32)?;
    let (op, a, b) = f.code();
    let n = x.numel() as u32;
    if let Some(dy) = dy {
        dy.expect_shape(shader.name(), x.dims())?;
    }
    let mut g = Args::new();
    let push = Push { x: g.read(x), dy: g.read_opt(dy), y: g.write(&out), n, op, a, b };
    x.ctx().launch(shader, &push, g.spec(&[WG]), grid_1d(n as u64, WG))?;
    Ok(out)
}

/// y = f(x), elementwise. x: [..] f32.
pub fn unary(f: Unary, x: &Tensor) -> Result<Tensor> {
    let y = launch(Shader::UnaryFwdF32, f, x, None)?;
    Ok(record(&[x], y, || Box::new(UnaryBwd { f, x: x.detach() })))
}

/// dx = dy · f'(x), the backward kernel on its own (tests call it directly).
pub fn unary_bwd(f: Unary, x: &Tensor, dy: &Tensor) -> Result<Tensor> {
    launch(Shader::UnaryBwdF32, f, x, Some(dy))
}

struct UnaryBwd {
    f: Unary,
    x: Tensor,
}

impl Backward for UnaryBwd {
    fn backward(&self, gy: &Tensor, _needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        Ok(vec![Some(unary_bwd(self.f, &self.x, gy)?)])
    }
    fn name(&self) -> &'static str {
        "unary"
    }
}

pub fn relu(x: &Tensor) -> Result<Tensor> {
    unary(Unary::Relu, x)
}
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    unary(Unary::Gelu, x)
}
pub fn silu(x: &Tensor) -> Result<Tensor> {
    unary(Unary::Silu, x)
}
pub fn sigmoid(x: &Tensor) -> Result<Tensor> {
    unary(Unary::Sigmoid, x)
}
