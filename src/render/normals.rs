//! Differentiable normals for the renderer (`glsl/normals.comp`):
//! * [`vertex_normals`]: area-weighted vertex normals of a triangle mesh, n_v = normalize(Σ_f
//!   (b − a)×(c − a)) over the faces holding v (nvdiffrec's `auto_normals`), with the gradient
//!   through the normalisation and the cross products to the positions;
//! * [`normalize3`]: rows of [N, 3] to unit length (0 where the row is 0);
//! * [`shading_normals`]: pixel normals of a raster: the interpolated vertex normals
//!   normalised and flipped to face the camera (two-sided, as `dimer render`'s GT normal maps).
//!
//! The face sums scatter through `ops::scatter` (deterministic by default); the
//! normalisations are per row.

use super::camera::Camera;
use crate::autodiff::{grad_if, record, Backward};
use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::ops::scatter::ScatterAcc;
use crate::tensor::{DType, Tensor};
use crate::{Error, Result};

push_block! {
    /// Mirrors `Push` in glsl/normals.comp (checked at launch).
    struct Push { x: u64, tris: u64, gy: u64, dst: u64, cam: u64, n: u32, _pad: u32 }
}

fn rows3(op: &'static str, x: &Tensor) -> Result<usize> {
    x.expect_dtype(op, DType::F32)?;
    if x.dims().last() != Some(&3) {
        return Err(Error::Shape { op, expected: "[.., 3]".into(), got: x.dims().to_vec() });
    }
    Ok(x.numel() / 3)
}

/// Area-weighted unit vertex normals [V, 3] of triangles [T, 3] u32 over positions [V, 3];
/// a vertex with no (or only degenerate) faces gets 0. Differentiable in the positions.
pub fn vertex_normals(positions: &Tensor, triangles: &Tensor) -> Result<Tensor> {
    normalize3(&face_sums(positions, triangles)?)
}

/// Σ over the faces of each vertex of (b − a)×(c − a), [V, 3].
fn face_sums(positions: &Tensor, triangles: &Tensor) -> Result<Tensor> {
    const OP: &str = "vertex_normals";
    let nv = rows3(OP, positions)?;
    triangles.expect_dtype(OP, DType::U32)?;
    let nt = triangles.numel() / 3;
    let ctx = positions.ctx();
    let acc = ScatterAcc::new(ctx, 3 * nv, "vertex normal sums")?;
    if nt > 0 {
        let mut a = Args::new();
        let p = Push {
            x: a.read(positions),
            tris: a.read(triangles),
            dst: a.write(&acc),
            n: nt as u32,
            ..Default::default()
        };
        let shader = acc.pick(Shader::VnFaces, Shader::VnFacesNative, Shader::VnFacesCas);
        ctx.launch(shader, &p, a.spec(&[256]), grid_1d(nt as u64, 256))?;
    }
    let out = acc.finish([nv, 3])?;
    let bwd = FaceSumsBwd { positions: positions.detach(), triangles: triangles.clone() };
    Ok(record(&[positions], out, || Box::new(bwd)))
}

struct FaceSumsBwd {
    positions: Tensor,
    triangles: Tensor,
}

impl Backward for FaceSumsBwd {
    fn backward(&self, gy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let g = grad_if(needs[0], || {
            let ctx = gy.ctx();
            let nv = self.positions.dims()[0];
            let nt = self.triangles.numel() / 3;
            let acc = ScatterAcc::new(ctx, 3 * nv, "vertex normals d positions")?;
            if nt > 0 {
                let mut a = Args::new();
                let p = Push {
                    x: a.read(&self.positions),
                    tris: a.read(&self.triangles),
                    gy: a.read(gy),
                    dst: a.write(&acc),
                    n: nt as u32,
                    ..Default::default()
                };
                let shader = acc.pick(Shader::VnFacesBwd, Shader::VnFacesBwdNative, Shader::VnFacesBwdCas);
                ctx.launch(shader, &p, a.spec(&[256]), grid_1d(nt as u64, 256))?;
            }
            acc.finish([nv, 3])
        })?;
        Ok(vec![g])
    }
    fn name(&self) -> &'static str {
        "vertex_normals"
    }
}

/// Rows of `x` [.., 3] divided by their length (0 for a zero row). Differentiable.
pub fn normalize3(x: &Tensor) -> Result<Tensor> {
    norm_op(x, None)
}

/// Pixel normals [res, res, 3] from interpolated vertex normals [res, res, 3] of a raster seen
/// by `cam`: normalised and flipped where they face away from the pixel's ray. Differentiable.
pub fn shading_normals(interpolated: &Tensor, cam: &Camera) -> Result<Tensor> {
    let d = interpolated.dims();
    if d.len() != 3 || d[0] != d[1] || d[2] != 3 {
        return Err(Error::Shape { op: "shading_normals", expected: "[res, res, 3]".into(), got: d.to_vec() });
    }
    let r = cam.c2w;
    let mut c = Vec::with_capacity(13);
    for row in 0..3 {
        for col in 0..3 {
            c.push(r.col(col)[row]);
        }
    }
    c.extend([cam.focal(), d[0] as f32, 0.0, 0.0]);
    norm_op(interpolated, Some(Tensor::from_f32(interpolated.ctx(), &c, c.len())?))
}

fn norm_op(x: &Tensor, cam: Option<Tensor>) -> Result<Tensor> {
    let n = rows3("normalize3", x)?;
    let ctx = x.ctx();
    let out = Tensor::empty(ctx, x.shape().clone(), DType::F32)?;
    if n > 0 {
        let mut a = Args::new();
        let p =
            Push { x: a.read(x), dst: a.write(&out), cam: a.read_opt(cam.as_ref()), n: n as u32, ..Default::default() };
        ctx.launch(Shader::Normalize3, &p, a.spec(&[256]), grid_1d(n as u64, 256))?;
    }
    let bwd = NormBwd { x: x.detach(), cam };
    Ok(record(&[x], out, || Box::new(bwd)))
}

struct NormBwd {
    x: Tensor,
    cam: Option<Tensor>,
}

impl Backward for NormBwd {
    fn backward(&self, gy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let g = grad_if(needs[0], || {
            let ctx = gy.ctx();
            let n = self.x.numel() / 3;
            let out = Tensor::empty(ctx, self.x.shape().clone(), DType::F32)?;
            if n > 0 {
                let mut a = Args::new();
                let p = Push {
                    x: a.read(&self.x),
                    gy: a.read(gy),
                    dst: a.write(&out),
                    cam: a.read_opt(self.cam.as_ref()),
                    n: n as u32,
                    ..Default::default()
                };
                ctx.launch(Shader::Normalize3Bwd, &p, a.spec(&[256]), grid_1d(n as u64, 256))?;
            }
            Ok(out)
        })?;
        Ok(vec![g])
    }
    fn name(&self) -> &'static str {
        "normalize3"
    }
}
