//! `glsl/modulate.comp`: the adaLN modulation y = x·(1 + scale) + shift, with x [B, N, C] and
//! scale, shift [B, C] broadcast over N. dscale and dshift are deterministic column sums over N
//! (`reduce_cols` in glsl/reduce.comp).

use crate::autodiff::{grad_if, record, Backward};
use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::ops::reduce::{check_u32, sum_cols};
use crate::tensor::{DType, Shape, Tensor};
use crate::Result;

push_block! {
    /// Mirrors `Push` in glsl/modulate.comp.
    struct Push {
        x: u64,
        scale: u64,
        shift: u64,
        y: u64,
        n: u32,
        nc: u32,
        cols: u32,
        _pad: u32,
    }
}

const WG: u32 = 256;
const OP: &str = "modulate";

fn launch(shader: Shader, x: &Tensor, scale: &Tensor, shift: Option<&Tensor>) -> Result<Tensor> {
    let (_, n, c) = x.shape().dims3(OP)?;
    let n_all = x.numel();
    let out = Tensor::empty(x.ctx(), x.shape().clone(), DType::F32)?;
    let mut a = Args::new();
    let push = Push {
        x: a.read(x),
        scale: a.read(scale),
        shift: a.read_opt(shift),
        y: a.write(&out),
        n: n_all as u32,
        nc: (n * c).max(1) as u32,
        cols: c.max(1) as u32,
        ..Default::default()
    };
    let groups = if n_all == 0 { [0, 1, 1] } else { grid_1d(n_all as u64, WG) };
    x.ctx().launch(shader, &push, a.spec(&[WG]).flops(2 * n_all as u64), groups)?;
    Ok(out)
}

fn check(x: &Tensor, scale: &Tensor, shift: Option<&Tensor>) -> Result<(usize, usize, usize)> {
    x.expect_dtype(OP, DType::F32)?;
    scale.expect_dtype(OP, DType::F32)?;
    check_u32(OP, x)?;
    let (b, n, c) = x.shape().dims3(OP)?;
    scale.expect_shape(OP, &[b, c])?;
    if let Some(s) = shift {
        s.expect_dtype(OP, DType::F32)?;
        s.expect_shape(OP, &[b, c])?;
    }
    Ok((b, n, c))
}

/// y = x·(1 + scale) + shift. x: [B, N, C]; scale, shift: [B, C] (broadcast over N); f32.
pub fn modulate(x: &Tensor, scale: &Tensor, shift: &Tensor) -> Result<Tensor> {
    check(x, scale, Some(shift))?;
    let y = launch(Shader::ModulateFwd, x, scale, Some(shift))?;
    Ok(record(&[x, scale, shift], y, || Box::new(ModulateBwd { x: x.detach(), scale: scale.detach() })))
}

/// The backward kernels on their own: (dx, dscale, dshift) for upstream gradient dy [B, N, C].
pub fn modulate_bwd(x: &Tensor, scale: &Tensor, dy: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
    let (b, n, c) = check(x, scale, None)?;
    dy.expect_dtype(OP, DType::F32)?;
    dy.expect_shape(OP, x.dims())?;
    let dx = launch(Shader::ModulateBwd, dy, scale, None)?;
    let (ds, dsh) = param_grads(x, dy, (b, n, c), true, true)?;
    Ok((dx, ds.expect("requested"), dsh.expect("requested")))
}

/// Σ_n dy·x (dscale) when `want_scale`, and Σ_n dy (dshift) when `want_shift`, as [B, C].
fn param_grads(
    x: &Tensor,
    dy: &Tensor,
    (b, n, c): (usize, usize, usize),
    want_scale: bool,
    want_shift: bool,
) -> Result<(Option<Tensor>, Option<Tensor>)> {
    let shape = Shape::new([b, c]);
    let one = |mul: Option<&Tensor>| -> Result<Tensor> {
        if n == 0 {
            return Tensor::zeros(x.ctx(), shape.clone(), DType::F32);
        }
        Ok(sum_cols(OP, dy, mul, b, n, c)?.with_shape(shape.clone()))
    };
    let ds = if want_scale { Some(one(Some(x))?) } else { None };
    let dsh = if want_shift { Some(one(None)?) } else { None };
    Ok((ds, dsh))
}

struct ModulateBwd {
    x: Tensor,
    scale: Tensor,
}

impl Backward for ModulateBwd {
    fn backward(&self, gy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let dims = self.x.shape().dims3(OP)?;
        let dx = grad_if(needs[0], || launch(Shader::ModulateBwd, gy, &self.scale, None))?;
        let (ds, dsh) = param_grads(&self.x, gy, dims, needs[1], needs[2])?;
        Ok(vec![dx, ds, dsh])
    }
    fn name(&self) -> &'static str {
        "modulate"
    }
}
