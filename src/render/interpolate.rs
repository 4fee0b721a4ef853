//! Attribute interpolation over a `Raster` (nvdiffrast's `interpolate`, forward):
//! `out[pixel] = u·attr[v0] + v·attr[v1] + (1−u−v)·attr[v2]` for the pixel's triangle, zeros
//! where the pixel is empty. The barycentrics are perspective-correct, so interpolating
//! positions gives the exact ray–triangle hit point.

use super::raster::{GpuMesh, Raster};
use crate::autodiff::refuse_tracked;
use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::tensor::{DType, Tensor};
use crate::{Error, Result};

push_block! {
    /// Mirrors `Push` in glsl/interpolate.comp (checked at launch).
    struct Push { attr: u64, tris: u64, ids: u64, bary: u64, out_: u64, npix: u32, channels: u32 }
}

/// attr: [V, C] f32 per vertex of `mesh` → [res, res, C]. Forward-only: a tracked `attr` is
/// refused (there is no `interpolate_bwd` yet).
pub fn interpolate(mesh: &GpuMesh, raster: &Raster, attr: &Tensor) -> Result<Tensor> {
    refuse_tracked("interpolate", &[attr, &raster.bary])?;
    attr.expect_dtype("interpolate", DType::F32)?;
    let d = attr.dims();
    if d.len() != 2 || d[0] != mesh.num_vertices || d[1] == 0 {
        return Err(Error::Shape {
            op: "interpolate",
            expected: format!("[{}, C]", mesh.num_vertices),
            got: d.to_vec(),
        });
    }
    let c = d[1];
    let r = raster.res as usize;
    let out = Tensor::empty(&mesh.ctx, vec![r, r, c], DType::F32)?;
    let mut a = Args::new();
    let p = Push {
        attr: a.read(attr),
        tris: a.read(&mesh.triangles),
        ids: a.read(&raster.ids),
        bary: a.read(&raster.bary),
        out_: a.write(&out),
        npix: (r * r) as u32,
        channels: c as u32,
    };
    mesh.ctx.launch(Shader::Interpolate, &p, a.spec(&[256]), grid_1d((r * r) as u64, 256))?;
    Ok(out)
}
