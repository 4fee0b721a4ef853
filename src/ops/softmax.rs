//! `glsl/softmax.comp`: numerically stable softmax over the last dimension.

use crate::autodiff::{record, Backward};
use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::ops::reduce::{check_u32, wg_for};
use crate::tensor::{DType, Tensor};
use crate::{Error, Result};

push_block! {
    /// Mirrors `Push` in glsl/softmax.comp.
    struct Push {
        x: u64,
        dy: u64,
        y: u64,
        rows: u32,
        cols: u32,
    }
}

fn launch(shader: Shader, x: &Tensor, dy: Option<&Tensor>) -> Result<Tensor> {
    let op = "softmax";
    x.expect_dtype(op, DType::F32)?;
    check_u32(op, x)?;
    if x.shape().rank() == 0 {
        return Err(Error::Shape { op, expected: "rank >= 1".into(), got: x.dims().to_vec() });
    }
    if let Some(dy) = dy {
        dy.expect_dtype(op, DType::F32)?;
        dy.expect_shape(op, x.dims())?;
    }
    let (rows, cols) = x.shape().rows_cols();
    let out = Tensor::empty(x.ctx(), x.shape().clone(), DType::F32)?;
    let mut g = Args::new();
    let push = Push { x: g.read(x), dy: g.read_opt(dy), y: g.write(&out), rows: rows as u32, cols: cols as u32 };
    let groups = if x.numel() == 0 { [0, 1, 1] } else { grid_1d(rows as u64, 1) };
    x.ctx().launch(shader, &push, g.spec(&[wg_for(cols)]).flops(5 * x.numel() as u64), groups)?;
    Ok(out)
}

/// y = softmax(x) over the last dimension: y = exp(x − max) / Σ exp(x − max). x: [.., C] f32.
pub fn softmax(x: &Tensor) -> Result<Tensor> {
    let y = launch(Shader::SoftmaxFwd, x, None)?;
    let saved = y.detach();
    Ok(record(&[x], y, || Box::new(SoftmaxBwd { y: saved })))
}

/// dx = y ∘ (dy − rowsum(dy ∘ y)), the backward kernel on its own (tests call it directly).
pub fn softmax_bwd(y: &Tensor, dy: &Tensor) -> Result<Tensor> {
    launch(Shader::SoftmaxBwd, y, Some(dy))
}

struct SoftmaxBwd {
    y: Tensor,
}

impl Backward for SoftmaxBwd {
    fn backward(&self, gy: &Tensor, _needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        Ok(vec![Some(softmax_bwd(&self.y, gy)?)])
    }
    fn name(&self) -> &'static str {
        "softmax"
    }
}
