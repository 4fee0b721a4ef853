//! `glsl/layout.comp`: one strided-copy kernel (rank ≤ 6 after merging contiguous dims) behind
//! permute, transpose, slice, concat, broadcast_to and copy; reshape reuses the buffer. All are
//! recorded on the tape. Copies move 32-bit words, so f32 and u32 tensors are both supported.

use super::binary::{broadcast_strides, check_reducible, sum_to_shape};
use super::strided::{check_rank, check_u32, coalesce, contiguous, pack, MAX_RANK};
use crate::autodiff::{record, Backward, PassThrough};
use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::tensor::{DType, Shape, Tensor};
use crate::{Error, Result};

push_block! {
    /// Mirrors `Push` in glsl/layout.comp.
    struct Push {
        src: u64,
        dst: u64,
        n: u32,
        src_off: u32,
        dst_off: u32,
        acc: u32,
        rank: u32,
        _pad: u32,
        shape: [u32; MAX_RANK],
        sstr: [u32; MAX_RANK],
        dstr: [u32; MAX_RANK],
    }
}

const WG: u32 = 256;
/// Elements per invocation along the last dimension (`CH` in the shader).
const CH: usize = 8;

/// A strided view of a tensor's buffer: the element offset of index 0 and one stride (in
/// elements) per dimension of the copied index space.
#[derive(Clone, Copy, Debug)]
pub struct View<'a> {
    pub offset: usize,
    pub strides: &'a [usize],
}

fn expect_words(op: &'static str, t: &Tensor) -> Result<()> {
    if t.dtype() == DType::F16 {
        return Err(Error::DType { op, expected: DType::F32, got: DType::F16 });
    }
    Ok(())
}

/// Records the copy; views already validated by the caller.
#[allow(clippy::too_many_arguments)]
fn launch(
    op: &'static str,
    src: &Tensor,
    src_off: usize,
    sstr: &[usize],
    dst: &Tensor,
    dst_off: usize,
    dstr: &[usize],
    shape: &[usize],
    acc: bool,
) -> Result<()> {
    let n: usize = shape.iter().product();
    if n == 0 {
        return Ok(());
    }
    check_u32(op, n)?;
    check_u32(op, src.numel())?;
    check_u32(op, dst.numel())?;
    let (cs, st) = coalesce(shape, &[sstr, dstr]);
    check_rank(op, &cs, shape)?;
    let inner = cs.last().copied().unwrap_or(1); // no dims left: one element
    let items = n / inner * inner.div_ceil(CH);
    let mut a = Args::new();
    let push = Push {
        src: a.read(src),
        // With `acc` the kernel reads dst too; a write covers both.
        dst: a.write(dst),
        n: items as u32,
        src_off: src_off as u32,
        dst_off: dst_off as u32,
        acc: acc as u32,
        rank: cs.len() as u32,
        shape: pack(&cs, 1),
        sstr: pack(&st[0], 0),
        dstr: pack(&st[1], 0),
        ..Default::default()
    };
    let flops = if acc { n as u64 } else { 0 };
    src.ctx().launch(Shader::Layout, &push, a.spec(&[WG, CH as u32]).flops(flops), grid_1d(items as u64, WG))?;
    Ok(())
}

/// Copies (or with `accumulate`, adds) the `shape`-indexed elements of `src` seen through
/// `src_view` into `dst` seen through `dst_view`, in place. Not recorded on the tape, so `dst`
/// must be untracked. Both views must stay inside their tensors, `dst_view` must not map two
/// indices to one element, and src and dst must be different buffers. `accumulate` needs f32.
pub fn copy_strided(
    src: &Tensor,
    src_view: View,
    dst: &Tensor,
    dst_view: View,
    shape: &[usize],
    accumulate: bool,
) -> Result<()> {
    const OP: &str = "copy_strided";
    expect_words(OP, src)?;
    dst.expect_dtype(OP, src.dtype())?;
    if accumulate {
        src.expect_dtype(OP, DType::F32)?;
    }
    if dst.is_tracked() {
        return Err(Error::invalid(OP, "dst is tracked by a tape; in-place writes would corrupt its records"));
    }
    if src.buffer().id() == dst.buffer().id() {
        return Err(Error::invalid(OP, "src and dst share a buffer"));
    }
    for (what, v, t) in [("src", &src_view, src), ("dst", &dst_view, dst)] {
        if v.strides.len() != shape.len() {
            return Err(Error::invalid(OP, format!("{what} view has {} strides for shape {shape:?}", v.strides.len())));
        }
        if shape.contains(&0) {
            continue;
        }
        let last = v.offset + shape.iter().zip(v.strides).map(|(&n, &s)| (n - 1) * s).sum::<usize>();
        if last >= t.numel() {
            return Err(Error::invalid(
                OP,
                format!(
                    "{what} view (offset {}, strides {:?}) over {shape:?} reaches element {last} of {}",
                    v.offset,
                    v.strides,
                    t.numel()
                ),
            ));
        }
    }
    // Sufficient condition for distinct destinations: sorted by stride, each stride exceeds the
    // extent of all smaller dims.
    let mut dims: Vec<(usize, usize)> =
        shape.iter().zip(dst_view.strides).filter(|(&n, _)| n > 1).map(|(&n, &s)| (s, n)).collect();
    dims.sort();
    let mut extent = 0usize;
    for (s, n) in dims {
        if s <= extent {
            return Err(Error::invalid(OP, format!("dst strides {:?} over {shape:?} overlap", dst_view.strides)));
        }
        extent += s * (n - 1);
    }
    launch(OP, src, src_view.offset, src_view.strides, dst, dst_view.offset, dst_view.strides, shape, accumulate)
}

/// A contiguous copy of `x` with its own buffer (gradient passes straight through).
pub fn copy(x: &Tensor) -> Result<Tensor> {
    expect_words("copy", x)?;
    let out = Tensor::empty(x.ctx(), x.shape().clone(), x.dtype())?;
    let s = contiguous(x.dims());
    launch("copy", x, 0, &s, &out, 0, &s, x.dims(), false)?;
    Ok(record(&[x], out, || Box::new(PassThrough("copy"))))
}

/// out[i_0, .., i_{r-1}] = x[.., i_k at position dims[k], ..]: output dim k is input dim
/// `dims[k]` (as `torch.permute`). `dims` must be a permutation of 0..rank.
pub fn permute(x: &Tensor, dims: &[usize]) -> Result<Tensor> {
    const OP: &str = "permute";
    expect_words(OP, x)?;
    let r = x.shape().rank();
    let mut seen = vec![false; r];
    if dims.len() != r || dims.iter().any(|&d| d >= r || std::mem::replace(&mut seen[d], true)) {
        return Err(Error::invalid(OP, format!("{dims:?} is not a permutation of the {r} dims of {:?}", x.dims())));
    }
    let xs = contiguous(x.dims());
    let out_dims: Vec<usize> = dims.iter().map(|&d| x.dims()[d]).collect();
    let sstr: Vec<usize> = dims.iter().map(|&d| xs[d]).collect();
    let out = Tensor::empty(x.ctx(), Shape::new(out_dims.clone()), x.dtype())?;
    launch(OP, x, 0, &sstr, &out, 0, &contiguous(&out_dims), &out_dims, false)?;
    let mut inv = vec![0; r];
    for (k, &d) in dims.iter().enumerate() {
        inv[d] = k;
    }
    Ok(record(&[x], out, || Box::new(PermuteBwd { inv })))
}

struct PermuteBwd {
    inv: Vec<usize>,
}

impl Backward for PermuteBwd {
    fn backward(&self, gy: &Tensor, _needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        Ok(vec![Some(permute(gy, &self.inv)?)])
    }
    fn name(&self) -> &'static str {
        "permute"
    }
}

/// Swaps dims `d0` and `d1` (a permute).
pub fn transpose(x: &Tensor, d0: usize, d1: usize) -> Result<Tensor> {
    let r = x.shape().rank();
    if d0 >= r || d1 >= r {
        return Err(Error::invalid("transpose", format!("dims ({d0}, {d1}) out of range for {:?}", x.dims())));
    }
    let mut dims: Vec<usize> = (0..r).collect();
    dims.swap(d0, d1);
    permute(x, &dims)
}

fn check_slice(op: &'static str, dims: &[usize], dim: usize, start: usize, len: usize) -> Result<()> {
    if dim >= dims.len() {
        return Err(Error::invalid(op, format!("dim {dim} out of range for {dims:?}")));
    }
    if start.checked_add(len).is_none_or(|end| end > dims[dim]) {
        return Err(Error::invalid(op, format!("[{start}, {start}+{len}) exceeds dim {dim} of {dims:?}")));
    }
    Ok(())
}

/// Elements `start .. start + len` of dimension `dim` (a narrow), as a new contiguous tensor.
pub fn slice(x: &Tensor, dim: usize, start: usize, len: usize) -> Result<Tensor> {
    const OP: &str = "slice";
    expect_words(OP, x)?;
    check_slice(OP, x.dims(), dim, start, len)?;
    let xs = contiguous(x.dims());
    let mut out_dims = x.dims().to_vec();
    out_dims[dim] = len;
    let out = Tensor::empty(x.ctx(), Shape::new(out_dims.clone()), x.dtype())?;
    launch(OP, x, start * xs[dim], &xs, &out, 0, &contiguous(&out_dims), &out_dims, false)?;
    Ok(record(&[x], out, || Box::new(SliceBwd { shape: x.shape().clone(), dim, start })))
}

struct SliceBwd {
    shape: Shape,
    dim: usize,
    start: usize,
}

impl Backward for SliceBwd {
    fn backward(&self, gy: &Tensor, _needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let gx = Tensor::zeros(gy.ctx(), self.shape.clone(), DType::F32)?;
        let xs = contiguous(self.shape.dims());
        launch("slice backward", gy, 0, &contiguous(gy.dims()), &gx, self.start * xs[self.dim], &xs, gy.dims(), false)?;
        Ok(vec![Some(gx)])
    }
    fn name(&self) -> &'static str {
        "slice"
    }
}

/// Joins tensors along `dim`; all must have the same dtype, rank and other dims.
pub fn concat(xs: &[&Tensor], dim: usize) -> Result<Tensor> {
    const OP: &str = "concat";
    let Some(first) = xs.first() else { return Err(Error::invalid(OP, "no tensors to join")) };
    expect_words(OP, first)?;
    let r = first.shape().rank();
    if dim >= r {
        return Err(Error::invalid(OP, format!("dim {dim} out of range for {:?}", first.dims())));
    }
    let mut out_dims = first.dims().to_vec();
    out_dims[dim] = 0;
    for x in xs {
        x.expect_dtype(OP, first.dtype())?;
        let same = x.shape().rank() == r && (0..r).all(|d| d == dim || x.dims()[d] == first.dims()[d]);
        if !same {
            let mut want: Vec<String> = first.dims().iter().map(|n| n.to_string()).collect();
            want[dim] = "_".into();
            return Err(Error::Shape { op: OP, expected: format!("[{}]", want.join(", ")), got: x.dims().to_vec() });
        }
        out_dims[dim] += x.dims()[dim];
    }
    let out = Tensor::empty(first.ctx(), Shape::new(out_dims.clone()), first.dtype())?;
    let os = contiguous(&out_dims);
    let mut at = 0;
    for x in xs {
        launch(OP, x, 0, &contiguous(x.dims()), &out, at * os[dim], &os, x.dims(), false)?;
        at += x.dims()[dim];
    }
    let sizes: Vec<usize> = xs.iter().map(|x| x.dims()[dim]).collect();
    Ok(record(xs, out, || Box::new(ConcatBwd { dim, sizes })))
}

struct ConcatBwd {
    dim: usize,
    sizes: Vec<usize>,
}

impl Backward for ConcatBwd {
    fn backward(&self, gy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let mut at = 0;
        let mut out = Vec::with_capacity(self.sizes.len());
        for (&n, &need) in self.sizes.iter().zip(needs) {
            out.push(if need { Some(slice(gy, self.dim, at, n)?) } else { None });
            at += n;
        }
        Ok(out)
    }
    fn name(&self) -> &'static str {
        "concat"
    }
}

/// The same data with a new shape of equal element count; no copy (shares the buffer).
pub fn reshape(x: &Tensor, shape: impl Into<Shape>) -> Result<Tensor> {
    let shape = shape.into();
    if shape.numel() != x.numel() {
        return Err(Error::Shape {
            op: "reshape",
            expected: format!("{} elements", x.numel()),
            got: shape.dims().to_vec(),
        });
    }
    let out = x.with_shape(shape);
    Ok(record(&[x], out, || Box::new(ReshapeBwd { shape: x.shape().clone() })))
}

struct ReshapeBwd {
    shape: Shape,
}

impl Backward for ReshapeBwd {
    fn backward(&self, gy: &Tensor, _needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        Ok(vec![Some(reshape(gy, self.shape.clone())?)])
    }
    fn name(&self) -> &'static str {
        "reshape"
    }
}

/// Repeats `x` along its size-1 dims (and new leading dims) to `shape`, NumPy rules, as a new
/// contiguous tensor. Backward: `sum_to_shape`.
pub fn broadcast_to(x: &Tensor, shape: impl Into<Shape>) -> Result<Tensor> {
    const OP: &str = "broadcast_to";
    let shape = shape.into();
    expect_words(OP, x)?;
    check_reducible(OP, shape.dims(), x.dims()).map_err(|_| Error::Shape {
        op: OP,
        expected: format!("a shape that {:?} broadcasts to", x.dims()),
        got: shape.dims().to_vec(),
    })?;
    let out = Tensor::empty(x.ctx(), shape.clone(), x.dtype())?;
    let sstr = broadcast_strides(x.dims(), shape.dims());
    launch(OP, x, 0, &sstr, &out, 0, &contiguous(shape.dims()), shape.dims(), false)?;
    Ok(record(&[x], out, || Box::new(BroadcastBwd { shape: x.shape().clone() })))
}

struct BroadcastBwd {
    shape: Shape,
}

impl Backward for BroadcastBwd {
    fn backward(&self, gy: &Tensor, _needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        Ok(vec![Some(sum_to_shape(gy, &self.shape)?)])
    }
    fn name(&self) -> &'static str {
        "broadcast_to"
    }
}
