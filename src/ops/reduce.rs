//! `glsl/reduce.comp`: deterministic sum / mean / max over the last dimension and over all
//! elements, the mean squared error, and the column sums other families' backward passes use.
//!
//! Every reduction is a fixed tree: a row is cut into segments of at most `SEG` elements, one
//! work group reduces a segment, and the pass repeats over the partial results until one value
//! per row is left. No atomics, so results are bit-identical from run to run.

use crate::autodiff::{record, Backward};
use crate::gpu::{codes, grid_1d, push_block, Args, Shader};
use crate::tensor::{DType, Shape, Tensor};
use crate::{Error, Result};

push_block! {
    /// Mirrors `Push` in glsl/reduce.comp (the fields are reused per variant, see the shader).
    struct Push {
        a: u64,
        b: u64,
        c: u64,
        d: u64,
        e: u64,
        f: u64,
        n0: u32,
        n1: u32,
        n2: u32,
        n3: u32,
        op: u32,
        scale: f32,
    }
}

/// Elements one work group reduces per pass.
const SEG: usize = 4096;
/// Rows one thread sums per pass in `reduce_cols`.
const CHUNK: usize = 256;
const COLS_WG: u32 = 64;
const BWD_WG: u32 = 256;
const MAX_GRID: usize = 65535;

#[derive(Clone, Copy, PartialEq)]
enum SegOp {
    Sum = codes::SEG_SUM as isize,
    Max = codes::SEG_MAX as isize,
    SqDiff = codes::SEG_SQDIFF as isize,
}

/// Power-of-two work-group size for reducing `len` elements in one group.
pub(crate) fn wg_for(len: usize) -> u32 {
    (len.next_power_of_two() as u32).clamp(16, 256)
}

pub(crate) fn check_u32(op: &'static str, t: &Tensor) -> Result<()> {
    if t.numel() > u32::MAX as usize {
        return Err(Error::invalid(op, format!("{} elements exceed the 32-bit index range", t.numel())));
    }
    Ok(())
}

/// Reduces x viewed as [rows, cols] to one value per row (a flat [rows] tensor), with the argmax
/// for `SegOp::Max`. `x2` is the second operand of `SqDiff`. The last pass multiplies by `scale`.
fn reduce_rows(
    x: &Tensor,
    x2: Option<&Tensor>,
    rows: usize,
    cols: usize,
    op: SegOp,
    scale: f32,
) -> Result<(Tensor, Option<Tensor>)> {
    let ctx = x.ctx();
    let mut cur = x.detach();
    let mut cur_idx: Option<Tensor> = None;
    let mut c = cols;
    let mut first = true;
    loop {
        let spr = c.div_ceil(SEG);
        let seg = if spr == 1 { c } else { SEG };
        let last = spr == 1;
        let nseg = rows * spr;
        let out = Tensor::empty(ctx, nseg, DType::F32)?;
        let idx_out = if op == SegOp::Max { Some(Tensor::empty(ctx, nseg, DType::U32)?) } else { None };
        let pass_op = if op == SegOp::SqDiff && !first { SegOp::Sum } else { op };
        let mut g = Args::new();
        let push = Push {
            a: g.read(&cur),
            b: g.read_opt(if pass_op == SegOp::SqDiff { x2 } else { None }),
            c: g.read_opt(cur_idx.as_ref()),
            d: g.write(&out),
            e: g.write_opt(idx_out.as_ref()),
            f: 0,
            n0: nseg as u32,
            n1: c as u32,
            n2: seg as u32,
            n3: spr as u32,
            op: pass_op as u32,
            scale: if last { scale } else { 1.0 },
        };
        let g = g.spec(&[wg_for(seg)]).flops((rows * c) as u64);
        ctx.launch(Shader::ReduceSeg, &push, g, grid_1d(nseg as u64, 1))?;
        if last {
            return Ok((out, idx_out));
        }
        cur = out;
        cur_idx = idx_out;
        c = spr;
        first = false;
    }
}

/// Column sums: a (and b) viewed as [batches, rows, cols] → a flat [batches·cols] tensor with
/// out[bt, col] = Σ_r a[bt, r, col] (· b[bt, r, col] when `b` is given), summed in a fixed order.
pub(crate) fn sum_cols(
    op: &'static str,
    a: &Tensor,
    b: Option<&Tensor>,
    batches: usize,
    rows: usize,
    cols: usize,
) -> Result<Tensor> {
    sum_cols_at(op, a, 0, b, batches, rows, cols)
}

/// [`sum_cols`] of the batches·rows·cols elements of `a` from element `offset` (a block inside a
/// larger scratch tensor, read in place: the same sums, in the same order, as of a copy of it).
pub(crate) fn sum_cols_at(
    op: &'static str,
    a: &Tensor,
    offset: usize,
    b: Option<&Tensor>,
    batches: usize,
    rows: usize,
    cols: usize,
) -> Result<Tensor> {
    if batches > MAX_GRID {
        return Err(Error::invalid(op, format!("{batches} batches exceed the grid limit of {MAX_GRID}")));
    }
    if offset + batches * rows * cols > a.numel() || b.is_some_and(|b| b.numel() < batches * rows * cols) {
        return Err(Error::invalid(
            op,
            format!("[{batches}, {rows}, {cols}] from element {offset} exceeds a tensor of {}", a.numel()),
        ));
    }
    let ctx = a.ctx();
    let mut cur = a.detach();
    let mut off = offset as u64;
    let mut mul = b.map(|t| t.detach());
    let mut r = rows;
    loop {
        if r == 1 && mul.is_none() && off == 0 {
            return Ok(cur.with_shape(Shape::new([batches * cols])));
        }
        let chunk = CHUNK.max(r.div_ceil(MAX_GRID));
        let chunks = r.div_ceil(chunk);
        let out = Tensor::empty(ctx, batches * chunks * cols, DType::F32)?;
        let mut g = Args::new();
        let push = Push {
            a: g.read(&cur) + 4 * off,
            b: g.read_opt(mul.as_ref()),
            d: g.write(&out),
            n0: batches as u32,
            n1: r as u32,
            n2: cols as u32,
            n3: chunk as u32,
            op: if mul.is_some() { codes::COLS_SUM_PRODUCT } else { codes::COLS_SUM },
            scale: 1.0,
            ..Default::default()
        };
        let groups = [cols.div_ceil(COLS_WG as usize) as u32, chunks as u32, batches as u32];
        ctx.launch(Shader::ReduceCols, &push, g.spec(&[COLS_WG]).flops((batches * r * cols) as u64), groups)?;
        cur = out;
        off = 0;
        mul = None;
        r = chunks;
    }
}

/// The backward kernel: `op` 0 broadcasts gy[r]·scale, 1 routes gy[r] to the argmax, 2 is mse.
#[allow(clippy::too_many_arguments)]
fn bwd(
    ctx: &crate::Context,
    op: u32,
    gy: &Tensor,
    idx: Option<&Tensor>,
    ab: Option<(&Tensor, &Tensor)>,
    shape: &Shape,
    want_out2: bool,
    scale: f32,
) -> Result<(Tensor, Option<Tensor>)> {
    let n = shape.numel();
    let cols = shape.last().max(1);
    let out = Tensor::empty(ctx, shape.clone(), DType::F32)?;
    let out2 = if want_out2 { Some(Tensor::empty(ctx, shape.clone(), DType::F32)?) } else { None };
    let mut g = Args::new();
    let push = Push {
        a: g.read(gy),
        b: g.read_opt(idx),
        c: g.read_opt(ab.map(|(a, _)| a)),
        d: g.read_opt(ab.map(|(_, b)| b)),
        e: g.write(&out),
        f: g.write_opt(out2.as_ref()),
        n0: n as u32,
        n1: if op == codes::RBWD_SQDIFF { n.max(1) as u32 } else { cols as u32 },
        op,
        scale,
        ..Default::default()
    };
    ctx.launch(Shader::ReduceBwd, &push, g.spec(&[BWD_WG]).flops(n as u64), grid_1d(n as u64, BWD_WG))?;
    Ok((out, out2))
}

/// Checks an f32, non-empty input of rank ≥ 1 and returns (rows, cols) of its last dimension.
fn last_dim(op: &'static str, x: &Tensor) -> Result<(usize, usize)> {
    x.expect_dtype(op, DType::F32)?;
    check_u32(op, x)?;
    if x.shape().rank() == 0 || x.numel() == 0 {
        return Err(Error::Shape { op, expected: "a non-empty tensor of rank >= 1".into(), got: x.dims().to_vec() });
    }
    Ok(x.shape().rows_cols())
}

fn all_elems(op: &'static str, x: &Tensor) -> Result<usize> {
    x.expect_dtype(op, DType::F32)?;
    check_u32(op, x)?;
    if x.numel() == 0 {
        return Err(Error::Shape { op, expected: "a non-empty tensor".into(), got: x.dims().to_vec() });
    }
    Ok(x.numel())
}

fn drop_last(x: &Tensor) -> Shape {
    let d = x.dims();
    Shape::new(&d[..d.len() - 1])
}

fn sum_like(op: &'static str, x: &Tensor, mean: bool) -> Result<Tensor> {
    let (rows, cols) = last_dim(op, x)?;
    let scale = if mean { 1.0 / cols as f32 } else { 1.0 };
    let (y, _) = reduce_rows(x, None, rows, cols, SegOp::Sum, scale)?;
    let y = y.with_shape(drop_last(x));
    Ok(record(&[x], y, || Box::new(SumBwd { shape: x.shape().clone(), scale, all: false })))
}

/// Σ over the last dimension: [.., C] → [..] (a [C] input gives a rank-0, one-element tensor).
pub fn sum(x: &Tensor) -> Result<Tensor> {
    sum_like("sum", x, false)
}

/// Mean over the last dimension: [.., C] → [..].
pub fn mean(x: &Tensor) -> Result<Tensor> {
    sum_like("mean", x, true)
}

/// Max over the last dimension: [.., C] → [..]. The gradient goes to the first maximal element.
pub fn max(x: &Tensor) -> Result<Tensor> {
    Ok(max_with_argmax(x)?.0)
}

/// Max over the last dimension and its index (the first on ties) as a U32 tensor of shape [..].
pub fn max_with_argmax(x: &Tensor) -> Result<(Tensor, Tensor)> {
    let (rows, cols) = last_dim("max", x)?;
    let (y, idx) = reduce_rows(x, None, rows, cols, SegOp::Max, 1.0)?;
    let shape = drop_last(x);
    let y = y.with_shape(shape.clone());
    let idx = idx.expect("max pass yields indices").with_shape(shape);
    let saved = idx.clone();
    let y = record(&[x], y, || Box::new(MaxBwd { shape: x.shape().clone(), idx: saved }));
    Ok((y, idx))
}

fn sum_all_like(op: &'static str, x: &Tensor, mean: bool) -> Result<Tensor> {
    let n = all_elems(op, x)?;
    let scale = if mean { (1.0f64 / n as f64) as f32 } else { 1.0 };
    let (y, _) = reduce_rows(x, None, 1, n, SegOp::Sum, scale)?;
    let y = y.with_shape(Shape::new([1]));
    Ok(record(&[x], y, || Box::new(SumBwd { shape: x.shape().clone(), scale, all: true })))
}

/// Σ of every element, as a [1] tensor.
pub fn sum_all(x: &Tensor) -> Result<Tensor> {
    sum_all_like("sum_all", x, false)
}

/// Mean of every element, as a [1] tensor.
pub fn mean_all(x: &Tensor) -> Result<Tensor> {
    sum_all_like("mean_all", x, true)
}

/// Mean squared error mean((a − b)²) over all elements, as a [1] tensor (one fused pass).
pub fn mse(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let n = all_elems("mse", a)?;
    b.expect_dtype("mse", DType::F32)?;
    b.expect_shape("mse", a.dims())?;
    let scale = (1.0f64 / n as f64) as f32;
    let (y, _) = reduce_rows(a, Some(b), 1, n, SegOp::SqDiff, scale)?;
    let y = y.with_shape(Shape::new([1]));
    Ok(record(&[a, b], y, || Box::new(MseBwd { a: a.detach(), b: b.detach(), scale })))
}

/// dx = broadcast(gy)·scale over the reduced dimension(s).
struct SumBwd {
    shape: Shape,
    scale: f32,
    /// Reduced over every element (gy is [1]) rather than the last dimension.
    all: bool,
}

impl Backward for SumBwd {
    fn backward(&self, gy: &Tensor, _needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let shape = if self.all { Shape::new([self.shape.numel()]) } else { self.shape.clone() };
        let (dx, _) = bwd(gy.ctx(), codes::RBWD_BROADCAST, gy, None, None, &shape, false, self.scale)?;
        Ok(vec![Some(dx.with_shape(self.shape.clone()))])
    }
    fn name(&self) -> &'static str {
        "sum"
    }
}

/// dx = gy at the saved argmax of each row, 0 elsewhere.
struct MaxBwd {
    shape: Shape,
    idx: Tensor,
}

impl Backward for MaxBwd {
    fn backward(&self, gy: &Tensor, _needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let (dx, _) = bwd(gy.ctx(), codes::RBWD_ARGMAX, gy, Some(&self.idx), None, &self.shape, false, 1.0)?;
        Ok(vec![Some(dx)])
    }
    fn name(&self) -> &'static str {
        "max"
    }
}

/// da = 2(a − b)/n · g, db = −da.
struct MseBwd {
    a: Tensor,
    b: Tensor,
    scale: f32,
}

impl Backward for MseBwd {
    fn backward(&self, gy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let (da, db) = bwd(
            gy.ctx(),
            codes::RBWD_SQDIFF,
            gy,
            None,
            Some((&self.a, &self.b)),
            self.a.shape(),
            needs[1],
            self.scale,
        )?;
        Ok(vec![needs[0].then_some(da), db])
    }
    fn name(&self) -> &'static str {
        "mse"
    }
}
