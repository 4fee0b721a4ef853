//! `glsl/cast.comp`: f32 <-> f16 conversion (round to nearest even). Differentiable: the
//! gradient of a cast is the cast back of the incoming gradient.

use crate::autodiff::{record, Backward};
use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::tensor::{DType, Tensor};
use crate::{Error, Result};

push_block! {
    /// Mirrors `Push` in glsl/cast.comp.
    struct Push {
        x: u64,
        y: u64,
        n: u32,
        rows: u32,
        cols: u32,
        _pad: u32,
    }
}

const WG: u32 = 256;

fn launch(op: &'static str, x: &Tensor, from: DType, to: DType, shader: Shader) -> Result<Tensor> {
    x.expect_dtype(op, from)?;
    if !x.ctx().caps().storage_16bit {
        return Err(Error::invalid(op, format!("device `{}` lacks 16-bit storage", x.ctx().info().name)));
    }
    if x.numel() > u32::MAX as usize {
        return Err(Error::invalid(op, format!("{} elements exceed the 2^32 index range", x.numel())));
    }
    let out = Tensor::empty(x.ctx(), x.shape().clone(), to)?;
    let n = x.numel() as u32;
    let mut g = Args::new();
    let push = Push { x: g.read(x), y: g.write(&out), n, ..Default::default() };
    x.ctx().launch(shader, &push, g.spec(&[WG]), grid_1d(n as u64, WG))?;
    Ok(out)
}

/// f32 [..] → f16 [..] (values beyond ±65504 become ±inf).
pub fn to_f16(x: &Tensor) -> Result<Tensor> {
    let y = launch("to_f16", x, DType::F32, DType::F16, Shader::CastF32ToF16)?;
    Ok(record(&[x], y, || Box::new(CastBwd { to: DType::F32 })))
}

/// f16 [..] → f32 [..] (exact).
pub fn to_f32(x: &Tensor) -> Result<Tensor> {
    let y = launch("to_f32", x, DType::F16, DType::F32, Shader::CastF16ToF32)?;
    Ok(record(&[x], y, || Box::new(CastBwd { to: DType::F16 })))
}

/// f16 x [batch, rows, cols] (its elements in that order, any shape) → [batch, cols, rows] in one
/// pass of 16-bit moves (the layout ops move 32-bit words, so an f16 transpose through them is
/// three passes: to f32, transpose, back). Not recorded on a tape: for the kernels' operand layouts
/// (the f16 GEMM's B), on detached tensors.
pub fn transpose_f16(x: &Tensor, batch: usize, rows: usize, cols: usize) -> Result<Tensor> {
    const OP: &str = "transpose_f16";
    x.expect_dtype(OP, DType::F16)?;
    if batch * rows * cols != x.numel() {
        return Err(Error::invalid(OP, format!("[{batch}, {rows}, {cols}] does not cover {} elements", x.numel())));
    }
    if x.is_tracked() {
        return Err(Error::invalid(OP, "the input is tracked by a tape; transpose_f16 records no backward"));
    }
    if !x.ctx().caps().storage_16bit {
        return Err(Error::invalid(OP, format!("device `{}` lacks 16-bit storage", x.ctx().info().name)));
    }
    if x.numel() > u32::MAX as usize {
        return Err(Error::invalid(OP, format!("{} elements exceed the 2^32 index range", x.numel())));
    }
    let out = Tensor::empty(x.ctx(), [batch, cols, rows], DType::F16)?;
    let n = x.numel() as u32;
    let mut g = Args::new();
    let push = Push { x: g.read(x), y: g.write(&out), n, rows: rows as u32, cols: cols as u32, ..Default::default() };
    x.ctx().launch(Shader::TransposeF16, &push, g.spec(&[WG]), grid_1d(n as u64, WG))?;
    Ok(out)
}

struct CastBwd {
    /// The dtype of the input, which its gradient takes.
    to: DType,
}

impl Backward for CastBwd {
    fn backward(&self, gy: &Tensor, _needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let g = match self.to {
            DType::F32 => launch("to_f16 backward", gy, DType::F16, DType::F32, Shader::CastF16ToF32)?,
            _ => launch("to_f32 backward", gy, DType::F32, DType::F16, Shader::CastF32ToF16)?,
        };
        Ok(vec![Some(g)])
    }
    fn name(&self) -> &'static str {
        "cast"
    }
}
