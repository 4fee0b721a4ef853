//! Index-space helpers shared by the strided kernels (glsl/layout.comp, glsl/binary.comp): dims
//! are coalesced on the host, then carried right-aligned in rank-6 u32 arrays.

use crate::{Error, Result};

/// Most dimensions a strided kernel walks (after coalescing).
pub(crate) const MAX_RANK: usize = 6;

/// Drops size-1 dimensions and merges adjacent dimensions that are contiguous in every operand
/// (`strides[k][d] == strides[k][d + 1] · shape[d + 1]`, which includes broadcast strides of 0).
/// Returns the reduced shape and the matching strides of each operand (rank 0 for one element).
pub(crate) fn coalesce(shape: &[usize], strides: &[&[usize]]) -> (Vec<usize>, Vec<Vec<usize>>) {
    let mut out_shape: Vec<usize> = Vec::new();
    let mut out_strides: Vec<Vec<usize>> = vec![Vec::new(); strides.len()];
    for (d, &n) in shape.iter().enumerate() {
        if n == 1 {
            continue;
        }
        let mergeable =
            !out_shape.is_empty() && strides.iter().zip(&out_strides).all(|(s, o)| *o.last().unwrap() == s[d] * n);
        if mergeable {
            *out_shape.last_mut().unwrap() *= n;
            for (s, o) in strides.iter().zip(out_strides.iter_mut()) {
                *o.last_mut().unwrap() = s[d];
            }
        } else {
            out_shape.push(n);
            for (s, o) in strides.iter().zip(out_strides.iter_mut()) {
                o.push(s[d]);
            }
        }
    }
    (out_shape, out_strides)
}

/// Right-aligns `v` in a rank-6 array padded with `fill`. `v.len() <= MAX_RANK` and every value
/// fits in u32 (callers check `check_rank` and `check_u32` first).
pub(crate) fn pack(v: &[usize], fill: u32) -> [u32; MAX_RANK] {
    let mut a = [fill; MAX_RANK];
    let start = MAX_RANK - v.len();
    for (i, &x) in v.iter().enumerate() {
        a[start + i] = x as u32;
    }
    a
}

pub(crate) fn check_rank(op: &'static str, coalesced: &[usize], original: &[usize]) -> Result<()> {
    if coalesced.len() > MAX_RANK {
        return Err(Error::invalid(
            op,
            format!(
                "shape {original:?} needs {} strided dimensions; at most {MAX_RANK} are supported",
                coalesced.len()
            ),
        ));
    }
    Ok(())
}

/// Element counts and offsets travel as u32.
pub(crate) fn check_u32(op: &'static str, n: usize) -> Result<()> {
    if n > u32::MAX as usize {
        return Err(Error::invalid(op, format!("{n} elements exceed the 2^32 element limit of the strided kernels")));
    }
    Ok(())
}

/// Row-major contiguous strides of `dims`.
pub(crate) fn contiguous(dims: &[usize]) -> Vec<usize> {
    crate::Shape::new(dims.to_vec()).strides()
}
