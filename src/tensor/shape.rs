//! Shapes with typed accessors: `dims2("op")` returns a tuple or an error naming the op.

use crate::{Error, Result};

#[derive(Clone, Debug, PartialEq, Eq, Hash, Default)]
pub struct Shape(Vec<usize>);

impl Shape {
    pub fn new(dims: impl Into<Vec<usize>>) -> Self {
        Shape(dims.into())
    }
    pub fn dims(&self) -> &[usize] {
        &self.0
    }
    pub fn rank(&self) -> usize {
        self.0.len()
    }
    pub fn numel(&self) -> usize {
        self.0.iter().product()
    }
    /// Size of the last dimension (1 for a scalar).
    pub fn last(&self) -> usize {
        self.0.last().copied().unwrap_or(1)
    }
    /// Row-major strides in elements.
    pub fn strides(&self) -> Vec<usize> {
        let mut s = vec![1; self.0.len()];
        for i in (0..self.0.len().saturating_sub(1)).rev() {
            s[i] = s[i + 1] * self.0[i + 1];
        }
        s
    }

    fn err(&self, op: &'static str, n: usize) -> Error {
        Error::Shape { op, expected: format!("{n} dimensions"), got: self.0.clone() }
    }
    pub fn dims1(&self, op: &'static str) -> Result<usize> {
        match self.0[..] {
            [a] => Ok(a),
            _ => Err(self.err(op, 1)),
        }
    }
    pub fn dims2(&self, op: &'static str) -> Result<(usize, usize)> {
        match self.0[..] {
            [a, b] => Ok((a, b)),
            _ => Err(self.err(op, 2)),
        }
    }
    pub fn dims3(&self, op: &'static str) -> Result<(usize, usize, usize)> {
        match self.0[..] {
            [a, b, c] => Ok((a, b, c)),
            _ => Err(self.err(op, 3)),
        }
    }
    pub fn dims4(&self, op: &'static str) -> Result<(usize, usize, usize, usize)> {
        match self.0[..] {
            [a, b, c, d] => Ok((a, b, c, d)),
            _ => Err(self.err(op, 4)),
        }
    }
    /// (product of all but the last dimension, last dimension).
    pub fn rows_cols(&self) -> (usize, usize) {
        let c = self.last();
        (self.numel().checked_div(c).unwrap_or(0), c)
    }
}

impl From<Vec<usize>> for Shape {
    fn from(v: Vec<usize>) -> Self {
        Shape(v)
    }
}
impl From<&[usize]> for Shape {
    fn from(v: &[usize]) -> Self {
        Shape(v.to_vec())
    }
}
impl<const N: usize> From<[usize; N]> for Shape {
    fn from(v: [usize; N]) -> Self {
        Shape(v.to_vec())
    }
}
impl From<usize> for Shape {
    fn from(v: usize) -> Self {
        Shape(vec![v])
    }
}
impl From<&Shape> for Shape {
    fn from(v: &Shape) -> Self {
        v.clone()
    }
}
