//! DiMeR's rendered geometry losses for one view (paper §3.2), as means over the image's
//! pixels: `L_nor = mean(M_gt ⊗ (1 − N̂·N_gt))`, `L_dep = mean(M_gt ⊗ |D̂ − D_gt|)`,
//! `L_mask = mean((M̂ − M_gt)²)`. One fused kernel (`glsl/view_losses.comp`) makes the
//! per-pixel terms and their backward to N̂, D̂ and M̂; the means are `ops::reduce::mean`.

use crate::autodiff::{record, Backward};
use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::ops::reduce::mean;
use crate::tensor::{DType, Tensor};
use crate::{Context, Error, Result};

push_block! {
    /// Mirrors `Push` in glsl/view_losses.comp (checked at launch).
    struct Push { normal: u64, depth: u64, mask: u64, gt: u64, gy: u64, dst: u64, ddepth: u64, dmask: u64, npix: u32, _pad: u32 }
}

/// One view's targets on the GPU: [P, 5] per pixel (unit normal in the triplane frame ×3,
/// Euclidean depth, mask in [0, 1]).
pub struct ViewTargets {
    pub res: u32,
    pub data: Tensor,
}

impl ViewTargets {
    /// From host maps of `res`² pixels: normals [P, 3] (triplane frame), depth [P] (0 where
    /// unknown), mask [P]. Non-finite values are an error naming `what`.
    pub fn new(ctx: &Context, res: u32, normals: &[[f32; 3]], depth: &[f32], mask: &[f32], what: &str) -> Result<Self> {
        let n = (res * res) as usize;
        if normals.len() != n || depth.len() != n || mask.len() != n {
            return Err(Error::invalid(
                "ViewTargets",
                format!(
                    "{what}: {} normals, {} depths, {} mask values for {n} pixels",
                    normals.len(),
                    depth.len(),
                    mask.len()
                ),
            ));
        }
        let mut d = Vec::with_capacity(5 * n);
        for i in 0..n {
            d.extend(normals[i]);
            d.extend([depth[i], mask[i]]);
        }
        if let Some(i) = d.iter().position(|v| !v.is_finite()) {
            return Err(Error::invalid("ViewTargets", format!("{what}: a non-finite value at pixel {}", i / 5)));
        }
        Ok(ViewTargets { res, data: Tensor::from_f32(ctx, &d, vec![n, 5])? })
    }
}

/// [L_nor, L_dep, L_mask] as a [3] tensor, for rendered normals [res, res, 3], depth
/// [res, res, 1] and mask [res, res, 1]. Differentiable in all three renders.
pub fn view_losses(normal: &Tensor, depth: &Tensor, mask: &Tensor, gt: &ViewTargets) -> Result<Tensor> {
    const OP: &str = "view_losses";
    let r = gt.res as usize;
    normal.expect_shape(OP, &[r, r, 3])?;
    depth.expect_shape(OP, &[r, r, 1])?;
    mask.expect_shape(OP, &[r, r, 1])?;
    for t in [normal, depth, mask] {
        t.expect_dtype(OP, DType::F32)?;
    }
    let ctx = normal.ctx();
    let npix = r * r;
    let terms = Tensor::empty(ctx, vec![3, npix], DType::F32)?;
    let bwd = ViewBwd { normal: normal.detach(), depth: depth.detach(), mask: mask.detach(), gt: gt.data.clone() };
    let mut a = Args::new();
    let p = Push { dst: a.write(&terms), ..bwd.push(&mut a, npix) };
    ctx.launch(Shader::ViewLosses, &p, a.spec(&[256]), grid_1d(npix as u64, 256))?;
    let terms = record(&[normal, depth, mask], terms, || Box::new(bwd));
    mean(&terms)
}

struct ViewBwd {
    normal: Tensor,
    depth: Tensor,
    mask: Tensor,
    gt: Tensor,
}

impl ViewBwd {
    fn push<'a>(&'a self, a: &mut Args<'a>, npix: usize) -> Push {
        Push {
            normal: a.read(&self.normal),
            depth: a.read(&self.depth),
            mask: a.read(&self.mask),
            gt: a.read(&self.gt),
            npix: npix as u32,
            ..Default::default()
        }
    }
}

impl Backward for ViewBwd {
    fn backward(&self, gy: &Tensor, _needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        let ctx = gy.ctx();
        let npix = self.depth.numel();
        let dn = Tensor::empty(ctx, self.normal.shape().clone(), DType::F32)?;
        let dd = Tensor::empty(ctx, self.depth.shape().clone(), DType::F32)?;
        let dm = Tensor::empty(ctx, self.mask.shape().clone(), DType::F32)?;
        let mut a = Args::new();
        let p = Push {
            gy: a.read(gy),
            dst: a.write(&dn),
            ddepth: a.write(&dd),
            dmask: a.write(&dm),
            ..self.push(&mut a, npix)
        };
        ctx.launch(Shader::ViewLossesBwd, &p, a.spec(&[256]), grid_1d(npix as u64, 256))?;
        Ok(vec![Some(dn), Some(dd), Some(dm)])
    }
    fn name(&self) -> &'static str {
        "view_losses"
    }
}
