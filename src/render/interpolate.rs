//! Attribute interpolation over a `Raster` (nvdiffrast's `interpolate`):
//! `out[pixel] = u·attr[v0] + v·attr[v1] + (1−u−v)·attr[v2]` for the pixel's triangle, zeros
//! where the pixel is empty. The barycentrics are perspective-correct, so interpolating
//! positions gives the exact ray–triangle hit point.
//!
//! Backward (`glsl/interpolate.comp` PASS_BWD, one invocation per pixel): d(attr[v_k]) +=
//! λ_k·gy, scatter-added (`ops::scatter`: 64-bit fixed point, deterministic, by default), and
//! d(bary) = (Σ_c gy·(a0 − a2), Σ_c gy·(a1 − a2), 0, 0) per pixel (no atomics), which the
//! raster's backward carries on to the positions.

use super::raster::{GpuMesh, Raster};
use crate::autodiff::{grad_if, record, Backward};
use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::ops::scatter::ScatterAcc;
use crate::tensor::{DType, Tensor};
use crate::{Error, Result};

push_block! {
    /// Mirrors `Push` in glsl/interpolate.comp (checked at launch).
    struct Push { attr: u64, tris: u64, ids: u64, bary: u64, out_: u64, gy: u64, acc: u64, gbary: u64, npix: u32, channels: u32 }
}

/// attr: [V, C] f32 per vertex of `mesh` → [res, res, C].
pub fn interpolate(mesh: &GpuMesh, raster: &Raster, attr: &Tensor) -> Result<Tensor> {
    let nv = mesh.num_vertices;
    check(attr, nv)?;
    interpolate_raster(raster, attr)
}

fn check(attr: &Tensor, nv: usize) -> Result<usize> {
    attr.expect_dtype("interpolate", DType::F32)?;
    let d = attr.dims();
    if d.len() != 2 || d[0] != nv || d[1] == 0 {
        return Err(Error::Shape { op: "interpolate", expected: format!("[{nv}, C]"), got: d.to_vec() });
    }
    Ok(d[1])
}

/// attr: [V, C] f32 per vertex of the raster's positions → [res, res, C]. Differentiable with
/// respect to `attr` and (through `raster.bary`) the positions.
pub fn interpolate_raster(raster: &Raster, attr: &Tensor) -> Result<Tensor> {
    let c = check(attr, raster.positions.dims()[0])?;
    let r = raster.res as usize;
    let ctx = attr.ctx();
    let out = Tensor::empty(ctx, vec![r, r, c], DType::F32)?;
    let mut a = Args::new();
    let p = Push {
        attr: a.read(attr),
        tris: a.read(&raster.triangles),
        ids: a.read(&raster.ids),
        bary: a.read(&raster.bary),
        out_: a.write(&out),
        npix: (r * r) as u32,
        channels: c as u32,
        ..Default::default()
    };
    ctx.launch(Shader::Interpolate, &p, a.spec(&[256]), grid_1d((r * r) as u64, 256))?;
    let bwd = InterpolateBwd {
        attr: attr.detach(),
        tris: raster.triangles.clone(),
        ids: raster.ids.clone(),
        bary: raster.bary.detach(),
        res: raster.res,
    };
    Ok(record(&[attr, &raster.bary], out, || Box::new(bwd)))
}

struct InterpolateBwd {
    attr: Tensor,
    tris: Tensor,
    ids: Tensor,
    bary: Tensor,
    res: u32,
}

impl Backward for InterpolateBwd {
    fn backward(&self, gy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let (nv, c) = self.attr.shape().dims2("interpolate_bwd")?;
        let r = self.res as usize;
        gy.expect_shape("interpolate_bwd", &[r, r, c])?;
        let ctx = gy.ctx();
        let acc = if needs[0] { Some(ScatterAcc::new(ctx, nv * c, "interpolate_bwd d attr")?) } else { None };
        let gbary = if needs[1] { Some(Tensor::empty(ctx, vec![r, r, 4], DType::F32)?) } else { None };
        if acc.is_none() && gbary.is_none() {
            return Ok(vec![None, None]);
        }
        let mut a = Args::new();
        let p = Push {
            attr: a.read(&self.attr),
            tris: a.read(&self.tris),
            ids: a.read(&self.ids),
            bary: a.read(&self.bary),
            gy: a.read(gy),
            acc: a.write_opt(acc.as_ref()),
            gbary: a.write_opt(gbary.as_ref()),
            npix: (r * r) as u32,
            channels: c as u32,
            ..Default::default()
        };
        let shader = match &acc {
            Some(acc) => acc.pick(Shader::InterpolateBwd, Shader::InterpolateBwdNative, Shader::InterpolateBwdCas),
            None => Shader::InterpolateBwd,
        };
        ctx.launch(shader, &p, a.spec(&[256]), grid_1d((r * r) as u64, 256))?;
        let dattr = grad_if(needs[0], || acc.expect("allocated when needed").finish([nv, c]))?;
        Ok(vec![dattr, gbary])
    }
    fn name(&self) -> &'static str {
        "interpolate"
    }
}
