//! `Tensor`: a contiguous device buffer with a shape, a dtype and, when watched by a `Tape`,
//! an identity in the recorded graph.

use crate::autodiff::Tape;
use crate::gpu::{Buffer, Context};
use crate::{Error, Result};
use std::sync::atomic::{AtomicU64, Ordering};

mod shape;
pub use shape::Shape;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    F32,
    F16,
    U32,
}

impl DType {
    pub fn size(self) -> usize {
        match self {
            DType::F32 | DType::U32 => 4,
            DType::F16 => 2,
        }
    }
}

static NEXT_ID: AtomicU64 = AtomicU64::new(1);

pub(crate) fn next_id() -> u64 {
    NEXT_ID.fetch_add(1, Ordering::Relaxed)
}

/// A row-major, contiguous tensor on the device. Cloning shares the buffer.
#[derive(Clone)]
pub struct Tensor {
    ctx: Context,
    buf: Buffer,
    shape: Shape,
    dtype: DType,
    id: u64,
    pub(crate) tape: Option<Tape>,
}

impl crate::gpu::Bind for Tensor {
    fn bound_buffer(&self) -> &Buffer {
        &self.buf
    }
}

impl std::fmt::Debug for Tensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Tensor#{}({:?}, {:?}{})",
            self.id,
            self.shape.dims(),
            self.dtype,
            if self.tape.is_some() { ", tracked" } else { "" }
        )
    }
}

impl Tensor {
    /// An uninitialised tensor; kernels that write every element use this for their outputs.
    pub fn empty(ctx: &Context, shape: impl Into<Shape>, dtype: DType) -> Result<Tensor> {
        let shape = shape.into();
        let bytes = (shape.numel() * dtype.size()) as u64;
        let buf = ctx.alloc(bytes, "tensor")?;
        Ok(Tensor { ctx: ctx.clone(), buf, shape, dtype, id: next_id(), tape: None })
    }

    pub fn zeros(ctx: &Context, shape: impl Into<Shape>, dtype: DType) -> Result<Tensor> {
        let t = Tensor::empty(ctx, shape, dtype)?;
        ctx.fill(&t.buf, 0)?;
        Ok(t)
    }

    /// A tensor filled with `value` (f32).
    pub fn full(ctx: &Context, shape: impl Into<Shape>, value: f32) -> Result<Tensor> {
        let t = Tensor::empty(ctx, shape, DType::F32)?;
        ctx.fill(&t.buf, value.to_bits())?;
        Ok(t)
    }

    pub fn from_f32(ctx: &Context, data: &[f32], shape: impl Into<Shape>) -> Result<Tensor> {
        Self::from_pod(ctx, data, shape, DType::F32)
    }

    pub fn from_f16(ctx: &Context, data: &[half::f16], shape: impl Into<Shape>) -> Result<Tensor> {
        Self::from_pod(ctx, data, shape, DType::F16)
    }

    pub fn from_u32(ctx: &Context, data: &[u32], shape: impl Into<Shape>) -> Result<Tensor> {
        Self::from_pod(ctx, data, shape, DType::U32)
    }

    fn from_pod<T: bytemuck::Pod>(ctx: &Context, data: &[T], shape: impl Into<Shape>, dtype: DType) -> Result<Tensor> {
        let shape = shape.into();
        if shape.numel() != data.len() {
            return Err(Error::Shape {
                op: "Tensor::from_slice",
                expected: format!("{} elements", data.len()),
                got: shape.dims().to_vec(),
            });
        }
        let t = Tensor::empty(ctx, shape, dtype)?;
        ctx.upload(&t.buf, bytemuck::cast_slice(data))?;
        Ok(t)
    }

    /// Reads the tensor back (waits for all recorded work). f16 and u32 are converted.
    pub fn to_vec_f32(&self) -> Result<Vec<f32>> {
        match self.dtype {
            DType::F32 => {
                let mut v = vec![0f32; self.numel()];
                self.ctx.download(&self.buf, bytemuck::cast_slice_mut(&mut v))?;
                Ok(v)
            }
            DType::F16 => {
                let mut v = vec![half::f16::ZERO; self.numel()];
                self.ctx.download(&self.buf, bytemuck::cast_slice_mut(&mut v))?;
                Ok(v.into_iter().map(f32::from).collect())
            }
            DType::U32 => Ok(self.to_vec_u32()?.into_iter().map(|x| x as f32).collect()),
        }
    }

    pub fn to_vec_u32(&self) -> Result<Vec<u32>> {
        if self.dtype == DType::F16 {
            return Err(Error::DType { op: "to_vec_u32", expected: DType::U32, got: self.dtype });
        }
        let mut v = vec![0u32; self.numel()];
        self.ctx.download(&self.buf, bytemuck::cast_slice_mut(&mut v))?;
        Ok(v)
    }

    /// The single value of a one-element tensor.
    pub fn item(&self) -> Result<f32> {
        if self.numel() != 1 {
            return Err(Error::Shape { op: "item", expected: "one element".into(), got: self.dims().to_vec() });
        }
        Ok(self.to_vec_f32()?[0])
    }

    pub fn ctx(&self) -> &Context {
        &self.ctx
    }
    pub fn buffer(&self) -> &Buffer {
        &self.buf
    }
    /// Device address of the first element (what kernels receive).
    pub fn addr(&self) -> u64 {
        self.buf.address()
    }
    pub fn shape(&self) -> &Shape {
        &self.shape
    }
    pub fn dims(&self) -> &[usize] {
        self.shape.dims()
    }
    pub fn numel(&self) -> usize {
        self.shape.numel()
    }
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    pub fn id(&self) -> u64 {
        self.id
    }
    /// True when a tape records ops on this tensor.
    pub fn is_tracked(&self) -> bool {
        self.tape.is_some()
    }
    /// The same data, outside any tape.
    pub fn detach(&self) -> Tensor {
        Tensor { tape: None, ..self.clone() }
    }

    /// Same buffer, new identity and shape (numel must match). Used by `ops::reshape`.
    pub(crate) fn with_shape(&self, shape: Shape) -> Tensor {
        Tensor { shape, id: next_id(), tape: None, ..self.clone() }
    }

    /// An f16 tensor whose last dim is even, read as u32 words (two adjacent halves each, the
    /// last dim halved): same buffer, new identity, untracked. For copies that move pairs.
    pub(crate) fn as_words(&self, op: &'static str) -> Result<Tensor> {
        self.expect_dtype(op, DType::F16)?;
        let mut dims = self.dims().to_vec();
        match dims.last_mut() {
            Some(d) if *d % 2 == 0 => *d /= 2,
            _ => return Err(Error::invalid(op, format!("f16 {:?} as words needs an even last dim", self.dims()))),
        }
        Ok(Tensor { shape: Shape::new(dims), dtype: DType::U32, id: next_id(), tape: None, ..self.clone() })
    }

    pub(crate) fn new_identity(&self) -> Tensor {
        Tensor { id: next_id(), tape: None, ..self.clone() }
    }

    /// Checks the dtype or returns an error naming `op`.
    pub fn expect_dtype(&self, op: &'static str, dtype: DType) -> Result<()> {
        if self.dtype != dtype {
            return Err(Error::DType { op, expected: dtype, got: self.dtype });
        }
        Ok(())
    }

    /// Checks the shape or returns an error naming `op`.
    pub fn expect_shape(&self, op: &'static str, dims: &[usize]) -> Result<()> {
        if self.dims() != dims {
            return Err(Error::Shape { op, expected: format!("{dims:?}"), got: self.dims().to_vec() });
        }
        Ok(())
    }
}
