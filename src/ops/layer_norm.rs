//! `glsl/layer_norm.comp`: layer normalisation over the last dimension with optional affine
//! weight and bias. The forward saves mean and 1/std per row; dweight and dbias are column sums
//! over rows done in a fixed order (chunk partials, then `reduce_cols`), never with atomics.

use crate::autodiff::{record, Backward};
use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::ops::reduce::{check_u32, sum_cols};
use crate::tensor::{DType, Shape, Tensor};
use crate::{Error, Result};

push_block! {
    /// Mirrors `Push` in glsl/layer_norm.comp.
    struct Push {
        x: u64,
        w: u64,
        b: u64,
        y: u64,
        mean: u64,
        rstd: u64,
        db: u64,
        rows: u32,
        cols: u32,
        eps: f32,
        flags: u32,
    }
}

const OP: &str = "layer_norm";
/// Invocations per work group of the row passes (one subgroup per row).
const ROW_WG: u32 = 64;
/// Rows per partial sum in the dweight / dbias pass.
const WB_CHUNK: usize = 256;
const WB_WG: u32 = 64;

fn check(x: &Tensor, weight: Option<&Tensor>, bias: Option<&Tensor>) -> Result<(usize, usize)> {
    x.expect_dtype(OP, DType::F32)?;
    check_u32(OP, x)?;
    if x.shape().rank() == 0 || x.shape().last() == 0 {
        return Err(Error::Shape {
            op: OP,
            expected: "rank >= 1 with a non-empty last dimension".into(),
            got: x.dims().to_vec(),
        });
    }
    let (rows, cols) = x.shape().rows_cols();
    for t in [weight, bias].into_iter().flatten() {
        t.expect_dtype(OP, DType::F32)?;
        t.expect_shape(OP, &[cols])?;
    }
    Ok((rows, cols))
}

fn flags(w: bool, b: bool) -> u32 {
    w as u32 | (b as u32) << 1
}

/// Specialisation (work-group size, rows per work group) and groups of a row pass.
fn row_launch(x: &Tensor, rows: usize) -> ([u32; 2], [u32; 3]) {
    let sg = x.ctx().caps().subgroup_size.clamp(1, ROW_WG);
    let per = ROW_WG / sg;
    let groups = if rows == 0 { [0, 1, 1] } else { grid_1d(rows.div_ceil(per as usize) as u64, 1) };
    ([ROW_WG, per], groups)
}

/// The layer norm forward and the saved statistics: (y, mean [rows], rstd [rows]).
pub fn layer_norm_fwd(
    x: &Tensor,
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f32,
) -> Result<(Tensor, Tensor, Tensor)> {
    let (rows, cols) = check(x, weight, bias)?;
    if !(eps >= 0.0 && eps.is_finite()) {
        return Err(Error::invalid(OP, format!("eps must be finite and >= 0, got {eps}")));
    }
    let ctx = x.ctx();
    let y = Tensor::empty(ctx, x.shape().clone(), DType::F32)?;
    let mean = Tensor::empty(ctx, rows, DType::F32)?;
    let rstd = Tensor::empty(ctx, rows, DType::F32)?;
    let mut a = Args::new();
    let push = Push {
        x: a.read(x),
        w: a.read_opt(weight),
        b: a.read_opt(bias),
        y: a.write(&y),
        mean: a.write(&mean),
        rstd: a.write(&rstd),
        rows: rows as u32,
        cols: cols as u32,
        eps,
        flags: flags(weight.is_some(), bias.is_some()),
        ..Default::default()
    };
    let (spec, groups) = row_launch(x, rows);
    ctx.launch(Shader::LayerNormFwd, &push, a.spec(&spec).flops(8 * x.numel() as u64), groups)?;
    Ok((y, mean, rstd))
}

/// y = (x − mean) / sqrt(var + eps) · weight + bias over the last dimension of x [.., C];
/// weight and bias are optional [C] tensors; var is the biased (population) variance.
pub fn layer_norm(x: &Tensor, weight: Option<&Tensor>, bias: Option<&Tensor>, eps: f32) -> Result<Tensor> {
    let (y, mean, rstd) = layer_norm_fwd(x, weight, bias, eps)?;
    let mut inputs = vec![x];
    inputs.extend(weight);
    inputs.extend(bias);
    Ok(record(&inputs, y, || {
        Box::new(LayerNormBwd {
            x: x.detach(),
            weight: weight.map(|t| t.detach()),
            has_bias: bias.is_some(),
            mean,
            rstd,
        })
    }))
}

/// dx for upstream gradient dy, from the saved mean and rstd (tests call it directly).
pub fn layer_norm_bwd_dx(
    x: &Tensor,
    weight: Option<&Tensor>,
    mean: &Tensor,
    rstd: &Tensor,
    dy: &Tensor,
) -> Result<Tensor> {
    let (rows, cols) = check(x, weight, None)?;
    check_grad_inputs(x, rows, mean, rstd, dy)?;
    let ctx = x.ctx();
    let dx = Tensor::empty(ctx, x.shape().clone(), DType::F32)?;
    let mut a = Args::new();
    let push = Push {
        x: a.read(x),
        w: a.read_opt(weight),
        b: a.read(dy),
        y: a.write(&dx),
        mean: a.read(mean),
        rstd: a.read(rstd),
        rows: rows as u32,
        cols: cols as u32,
        flags: flags(weight.is_some(), false),
        ..Default::default()
    };
    let (spec, groups) = row_launch(x, rows);
    ctx.launch(Shader::LayerNormBwdDx, &push, a.spec(&spec).flops(10 * x.numel() as u64), groups)?;
    Ok(dx)
}

/// (dweight, dbias), each [C]: Σ over rows of dy·x̂ and of dy, in a fixed order.
pub fn layer_norm_bwd_wb(x: &Tensor, mean: &Tensor, rstd: &Tensor, dy: &Tensor) -> Result<(Tensor, Tensor)> {
    let (rows, cols) = check(x, None, None)?;
    check_grad_inputs(x, rows, mean, rstd, dy)?;
    let ctx = x.ctx();
    if rows == 0 {
        return Ok((Tensor::zeros(ctx, cols, DType::F32)?, Tensor::zeros(ctx, cols, DType::F32)?));
    }
    let chunk = WB_CHUNK.max(rows.div_ceil(65535));
    let chunks = rows.div_ceil(chunk);
    let dw_part = Tensor::empty(ctx, chunks * cols, DType::F32)?;
    let db_part = Tensor::empty(ctx, chunks * cols, DType::F32)?;
    let mut a = Args::new();
    let push = Push {
        x: a.read(x),
        b: a.read(dy),
        y: a.write(&dw_part),
        mean: a.read(mean),
        rstd: a.read(rstd),
        db: a.write(&db_part),
        rows: rows as u32,
        cols: cols as u32,
        flags: chunk as u32,
        ..Default::default()
    };
    let groups = [cols.div_ceil(WB_WG as usize) as u32, chunks as u32, 1];
    ctx.launch(Shader::LayerNormBwdWb, &push, a.spec(&[WB_WG]).flops(4 * x.numel() as u64), groups)?;
    let shape = Shape::new([cols]);
    let dw = sum_cols(OP, &dw_part, None, 1, chunks, cols)?.with_shape(shape.clone());
    let db = sum_cols(OP, &db_part, None, 1, chunks, cols)?.with_shape(shape);
    Ok((dw, db))
}

fn check_grad_inputs(x: &Tensor, rows: usize, mean: &Tensor, rstd: &Tensor, dy: &Tensor) -> Result<()> {
    for t in [mean, rstd, dy] {
        t.expect_dtype(OP, DType::F32)?;
    }
    mean.expect_shape(OP, &[rows])?;
    rstd.expect_shape(OP, &[rows])?;
    dy.expect_shape(OP, x.dims())
}

struct LayerNormBwd {
    x: Tensor,
    weight: Option<Tensor>,
    has_bias: bool,
    mean: Tensor,
    rstd: Tensor,
}

impl Backward for LayerNormBwd {
    fn backward(&self, gy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let mut out = Vec::with_capacity(needs.len());
        out.push(if needs[0] {
            Some(layer_norm_bwd_dx(&self.x, self.weight.as_ref(), &self.mean, &self.rstd, gy)?)
        } else {
            None
        });
        if needs[1..].iter().any(|&n| n) {
            let (dw, db) = layer_norm_bwd_wb(&self.x, &self.mean, &self.rstd, gy)?;
            if self.weight.is_some() {
                out.push(Some(dw));
            }
            if self.has_bias {
                out.push(Some(db));
            }
        } else {
            out.resize(needs.len(), None);
        }
        Ok(out)
    }
    fn name(&self) -> &'static str {
        "layer_norm"
    }
}
