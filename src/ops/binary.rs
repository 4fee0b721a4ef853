//! `glsl/binary.comp`: f32 add, sub, mul, div with NumPy broadcasting (rank ≤ 6 after merging
//! contiguous dims), scalar add/mul, and the deterministic `sum_to_shape` reduction that takes
//! broadcast gradients back to each input's shape.

use super::strided::{check_rank, check_u32, coalesce, contiguous, pack, MAX_RANK};
use crate::autodiff::{record, Backward, PassThrough};
use crate::gpu::{codes, grid_1d, push_block, Args, Shader};
use crate::tensor::{DType, Shape, Tensor};
use crate::{Error, Result};

/// Which operation (`op` in glsl/binary.comp: BIN_* of include/codes.glsl).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BinaryOp {
    Add,
    Sub,
    Mul,
    Div,
}

impl BinaryOp {
    fn code(self) -> u32 {
        match self {
            BinaryOp::Add => codes::BIN_ADD,
            BinaryOp::Sub => codes::BIN_SUB,
            BinaryOp::Mul => codes::BIN_MUL,
            BinaryOp::Div => codes::BIN_DIV,
        }
    }
    fn name(self) -> &'static str {
        match self {
            BinaryOp::Add => "add",
            BinaryOp::Sub => "sub",
            BinaryOp::Mul => "mul",
            BinaryOp::Div => "div",
        }
    }
}

push_block! {
    /// Mirrors `Push` of `PASS_BINARY` in glsl/binary.comp.
    struct Push {
        a: u64,
        b: u64,
        y: u64,
        n: u32,
        op: u32,
        s: f32,
        rank: u32,
        shape: [u32; MAX_RANK],
        astr: [u32; MAX_RANK],
        bstr: [u32; MAX_RANK],
    }
}

push_block! {
    /// Mirrors `Push` of `PASS_SUM` in glsl/binary.comp.
    struct SumPush {
        x: u64,
        y: u64,
        n: u32,
        chunks: u32,
        chunk_len: u32,
        ranks: u32,
        kshape: [u32; MAX_RANK],
        kstr: [u32; MAX_RANK],
        rshape: [u32; MAX_RANK],
        rstr: [u32; MAX_RANK],
    }
}

const WG: u32 = 256;

/// The NumPy broadcast of two shapes: right-aligned, each pair of dims equal or one of them 1.
pub fn broadcast_shapes(op: &'static str, a: &[usize], b: &[usize]) -> Result<Vec<usize>> {
    let r = a.len().max(b.len());
    let mut out = vec![0; r];
    for (d, o) in out.iter_mut().enumerate() {
        let da = if d + a.len() >= r { a[d + a.len() - r] } else { 1 };
        let db = if d + b.len() >= r { b[d + b.len() - r] } else { 1 };
        *o = if da == db || db == 1 {
            da
        } else if da == 1 {
            db
        } else {
            return Err(Error::Shape { op, expected: format!("a shape broadcastable with {a:?}"), got: b.to_vec() });
        };
    }
    Ok(out)
}

/// Strides (in elements) of a contiguous tensor of shape `dims` seen in the broadcast index space
/// `out` (right-aligned): 0 on missing and broadcast dims.
pub(crate) fn broadcast_strides(dims: &[usize], out: &[usize]) -> Vec<usize> {
    let own = contiguous(dims);
    let lead = out.len() - dims.len();
    (0..out.len()).map(|d| if d < lead || (dims[d - lead] == 1 && out[d] != 1) { 0 } else { own[d - lead] }).collect()
}

fn launch(op: &'static str, code: u32, a: &Tensor, b: &Tensor, s: f32, out_dims: &[usize]) -> Result<Tensor> {
    let out = Tensor::empty(a.ctx(), Shape::new(out_dims.to_vec()), DType::F32)?;
    let n = out.numel();
    check_u32(op, n)?;
    if n == 0 {
        return Ok(out);
    }
    let sa = broadcast_strides(a.dims(), out_dims);
    let sb = broadcast_strides(b.dims(), out_dims);
    let (shape, st) = coalesce(out_dims, &[&sa, &sb]);
    check_rank(op, &shape, out_dims)?;
    // Flat in vec4s (rank 0 in the shader): one contiguous index space for a, b and y.
    let flat = shape.len() == 1
        && st.iter().all(|s| s[0] == 1)
        && n % 4 == 0
        && [a, b, &out].iter().all(|t| t.addr() % 16 == 0);
    // One element coalesces to rank 0; rank 1 of size 1 reads it the same way.
    let (rank, invocations) = if flat { (0, n / 4) } else { (shape.len().max(1) as u32, n) };
    let mut g = Args::new();
    let push = Push {
        a: g.read(a),
        b: g.read(b),
        y: g.write(&out),
        n: invocations as u32,
        op: code,
        s,
        rank,
        shape: pack(&shape, 1),
        astr: pack(&st[0], 0),
        bstr: pack(&st[1], 0),
    };
    let grid = grid_1d(invocations as u64, WG);
    a.ctx().launch(Shader::BinaryF32, &push, g.spec(&[WG]).flops(n as u64), grid)?;
    Ok(out)
}

/// a OP b with NumPy broadcasting; a, b: f32. The result has the broadcast shape.
pub fn binary(op: BinaryOp, a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let name = op.name();
    a.expect_dtype(name, DType::F32)?;
    b.expect_dtype(name, DType::F32)?;
    let out_dims = broadcast_shapes(name, a.dims(), b.dims())?;
    let y = launch(name, op.code(), a, b, 0.0, &out_dims)?;
    Ok(record(&[a, b], y, || {
        let keep = matches!(op, BinaryOp::Mul | BinaryOp::Div);
        Box::new(BinaryBwd {
            op,
            a_shape: a.shape().clone(),
            b_shape: b.shape().clone(),
            a: keep.then(|| a.detach()),
            b: keep.then(|| b.detach()),
        })
    }))
}

struct BinaryBwd {
    op: BinaryOp,
    a_shape: Shape,
    b_shape: Shape,
    /// Saved inputs (mul and div only).
    a: Option<Tensor>,
    b: Option<Tensor>,
}

impl Backward for BinaryBwd {
    fn backward(&self, gy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let saved = |t: &Option<Tensor>| t.clone().ok_or_else(|| Error::invalid("binary backward", "input not saved"));
        let ga = if !needs[0] {
            None
        } else {
            let g = match self.op {
                BinaryOp::Add | BinaryOp::Sub => gy.clone(),
                BinaryOp::Mul => mul(gy, &saved(&self.b)?)?,
                BinaryOp::Div => div(gy, &saved(&self.b)?)?,
            };
            Some(sum_to_shape(&g, &self.a_shape)?)
        };
        let gb = if !needs[1] {
            None
        } else {
            let g = match self.op {
                BinaryOp::Add => gy.clone(),
                BinaryOp::Sub => mul_scalar(gy, -1.0)?,
                BinaryOp::Mul => mul(gy, &saved(&self.a)?)?,
                BinaryOp::Div => {
                    // d(a/b)/db = -a / b²
                    let b = saved(&self.b)?;
                    let q = div(&mul(gy, &saved(&self.a)?)?, &mul(&b, &b)?)?;
                    mul_scalar(&q, -1.0)?
                }
            };
            Some(sum_to_shape(&g, &self.b_shape)?)
        };
        Ok(vec![ga, gb])
    }
    fn name(&self) -> &'static str {
        self.op.name()
    }
}

/// a + b, broadcast.
pub fn add(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary(BinaryOp::Add, a, b)
}
/// a - b, broadcast.
pub fn sub(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary(BinaryOp::Sub, a, b)
}
/// a · b, broadcast.
pub fn mul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary(BinaryOp::Mul, a, b)
}
/// a / b, broadcast (IEEE division: x/0 is ±inf or NaN).
pub fn div(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary(BinaryOp::Div, a, b)
}

fn scalar_op(op: &'static str, code: u32, x: &Tensor, s: f32) -> Result<Tensor> {
    x.expect_dtype(op, DType::F32)?;
    launch(op, code, x, x, s, x.dims())
}

/// x + s.
pub fn add_scalar(x: &Tensor, s: f32) -> Result<Tensor> {
    let y = scalar_op("add_scalar", codes::BIN_ADD_SCALAR, x, s)?;
    Ok(record(&[x], y, || Box::new(PassThrough("add_scalar"))))
}

/// x · s.
pub fn mul_scalar(x: &Tensor, s: f32) -> Result<Tensor> {
    let y = scalar_op("mul_scalar", codes::BIN_MUL_SCALAR, x, s)?;
    Ok(record(&[x], y, || Box::new(MulScalarBwd { s })))
}

struct MulScalarBwd {
    s: f32,
}

impl Backward for MulScalarBwd {
    fn backward(&self, gy: &Tensor, _needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        Ok(vec![Some(mul_scalar(gy, self.s)?)])
    }
    fn name(&self) -> &'static str {
        "mul_scalar"
    }
}

/// Checks that `x` broadcasts from `shape` (x's shape is the broadcast of `shape` and itself).
pub(crate) fn check_reducible(op: &'static str, x: &[usize], shape: &[usize]) -> Result<()> {
    let lead = x.len().checked_sub(shape.len());
    let ok = lead.is_some_and(|lead| shape.iter().enumerate().all(|(d, &s)| s == x[lead + d] || s == 1));
    if !ok {
        return Err(Error::Shape { op, expected: format!("a shape that broadcasts to {x:?}"), got: shape.to_vec() });
    }
    Ok(())
}

/// Sums `x` over its broadcast dimensions down to `shape` (right-aligned: leading dims of x that
/// `shape` lacks, and dims where `shape` has 1, are summed). Deterministic: every output is a
/// fixed-order sum (in chunks of at most a few hundred elements when the reduction is long,
/// combined by the same kernel). Recorded on the tape (backward: `broadcast_to`).
pub fn sum_to_shape(x: &Tensor, shape: &Shape) -> Result<Tensor> {
    const OP: &str = "sum_to_shape";
    x.expect_dtype(OP, DType::F32)?;
    check_reducible(OP, x.dims(), shape.dims())?;
    if x.dims() == shape.dims() {
        return Ok(x.clone());
    }
    let y = reduce(x, shape)?;
    Ok(record(&[x], y, || Box::new(SumToShapeBwd { shape: x.shape().clone() })))
}

struct SumToShapeBwd {
    shape: Shape,
}

impl Backward for SumToShapeBwd {
    fn backward(&self, gy: &Tensor, _needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        Ok(vec![Some(super::layout::broadcast_to(gy, &self.shape)?)])
    }
    fn name(&self) -> &'static str {
        "sum_to_shape"
    }
}

/// The untracked reduction (shapes already checked).
fn reduce(x: &Tensor, shape: &Shape) -> Result<Tensor> {
    const OP: &str = "sum_to_shape";
    let m = shape.numel();
    if m == 0 {
        return Tensor::empty(x.ctx(), shape.clone(), DType::F32);
    }
    if x.numel() == 0 {
        return Tensor::zeros(x.ctx(), shape.clone(), DType::F32);
    }
    let xd = x.dims();
    check_u32(OP, x.numel())?;
    let xs = contiguous(xd);
    let lead = xd.len() - shape.rank();
    // Split x's dims into kept (present in the output) and reduced; size-1 dims of x drop out.
    let (mut kshape, mut kstr, mut rshape, mut rstr) = (vec![], vec![], vec![], vec![]);
    for d in 0..xd.len() {
        let kept = d >= lead && shape.dims()[d - lead] == xd[d];
        if kept {
            kshape.push(xd[d]);
            kstr.push(xs[d]);
        } else {
            rshape.push(xd[d]);
            rstr.push(xs[d]);
        }
    }
    let (kshape, kst) = coalesce(&kshape, &[&kstr]);
    let (rshape, rst) = coalesce(&rshape, &[&rstr]);
    check_rank(OP, &kshape, xd)?;
    check_rank(OP, &rshape, xd)?;
    let r = x.numel() / m;
    // Long reductions over few outputs are split into chunks so that enough invocations run;
    // the partial sums [m, chunks] are then reduced by the same kernel.
    let chunks = if r <= 1024 || m >= 65536 { 1 } else { r.div_ceil(256).min(65536usize.div_ceil(m)) };
    let chunk_len = r.div_ceil(chunks).max(1);
    let chunks = r.div_ceil(chunk_len).max(1);
    let partial = if chunks == 1 {
        Tensor::empty(x.ctx(), shape.clone(), DType::F32)?
    } else {
        Tensor::empty(x.ctx(), [m, chunks], DType::F32)?
    };
    let n = m * chunks;
    check_u32(OP, n)?;
    let mut a = Args::new();
    let push = SumPush {
        x: a.read(x),
        y: a.write(&partial),
        n: n as u32,
        chunks: chunks as u32,
        chunk_len: chunk_len as u32,
        ranks: kshape.len() as u32 | (rshape.len() as u32) << 16,
        kshape: pack(&kshape, 1),
        kstr: pack(&kst[0], 0),
        rshape: pack(&rshape, 1),
        rstr: pack(&rst[0], 0),
    };
    x.ctx().launch(Shader::SumToShapeF32, &push, a.spec(&[WG]).flops(x.numel() as u64), grid_1d(n as u64, WG))?;
    if chunks == 1 {
        Ok(partial)
    } else {
        Ok(reduce(&partial, &Shape::new([m, 1]))?.with_shape(shape.clone()))
    }
}
