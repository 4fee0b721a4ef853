//! The geometry branch's losses (paper §3.2), composed from taped ops so that their gradients
//! reach every weight: L_sdf on the grid vertices and L_eik at random points on the network's
//! SDF; [`image_loss`] (MSE + LPIPS) and the light-map losses L_spec + L_diff
//! ([`light_map_loss`]) on rendered views. L_nor, L_dep and L_mask are
//! `render::losses::view_losses`.

use crate::eval::lpips::Lpips;
use crate::model::heads::PackedHead;
use crate::ops::axpy::{axpby, scale};
use crate::ops::binary::{add_scalar, mul};
use crate::ops::gemm::matmul;
use crate::ops::layout::reshape;
use crate::ops::reduce::{mean_all, mse, sum};
use crate::ops::unary::{unary, Unary};
use crate::render::antialias::coverage;
use crate::render::camera::Camera;
use crate::render::diff::{render_geometry, GeometryRender, Surface};
use crate::render::interpolate::interpolate_raster;
use crate::render::losses::{view_losses, ViewTargets};
use crate::render::pbr::{light_maps, EnvMap, GBuffer, LightMaps};
use crate::tensor::DType;
use crate::tensor::Tensor;
use crate::{Error, Result};

/// L_sdf = mean over the (N+1)³ grid vertices of (SDF(v) − SDF_gt(v))², the network's SDF
/// queried on the extraction grid (vertex (i/N − 0.5)·scale) and `gt` [(N+1)³] in grid order.
pub fn sdf_grid_loss(head: &PackedHead, planes: &Tensor, gt: &Tensor, n: usize, scale: f32) -> Result<Tensor> {
    let m = (n + 1).pow(3);
    gt.expect_shape("sdf_grid_loss", &[m])?;
    let pred = reshape(&head.query_grid(planes, n, scale)?, [m])?;
    mse(&pred, gt)
}

/// L_eik = mean over `points` [M, 3] of (‖∇SDF(x)‖ − 1)², with ∇ by central differences of step
/// `h` (6 queries per point, one batched head query), so its gradient needs only the head's
/// first-order backward.
pub fn eikonal_loss(head: &PackedHead, planes: &Tensor, points: &[[f32; 3]], h: f32) -> Result<Tensor> {
    if points.is_empty() {
        return Err(Error::invalid("eikonal_loss", "no points"));
    }
    if !(h > 0.0 && h.is_finite()) {
        return Err(Error::invalid("eikonal_loss", format!("step {h} must be positive")));
    }
    let ctx = planes.ctx();
    let m = points.len();
    let mut q = Vec::with_capacity(m * 18);
    for p in points {
        for k in 0..3 {
            for s in [h, -h] {
                let mut x = *p;
                x[k] += s;
                q.extend_from_slice(&x);
            }
        }
    }
    let qt = Tensor::from_f32(ctx, &q, [6 * m, 3])?;
    let f = reshape(&head.query(planes, &qt)?, [m, 6])?;
    // ∇ = f · D, D [6, 3]: column k takes (f(x + h e_k) − f(x − h e_k)) / 2h.
    let mut d = vec![0.0f32; 18];
    for k in 0..3 {
        d[(2 * k) * 3 + k] = 0.5 / h;
        d[(2 * k + 1) * 3 + k] = -0.5 / h;
    }
    let grad = matmul(&f, &Tensor::from_f32(ctx, &d, [6, 3])?)?;
    let sq = sum(&mul(&grad, &grad)?)?; // [M]
    let norm = unary(Unary::Sqrt, &add_scalar(&sq, 1e-12)?)?;
    let dev = add_scalar(&norm, -1.0)?;
    mean_all(&unary(Unary::Square, &dev)?)
}

/// The image loss of PRM's `compute_loss` (docs/architecture.md §5.2), which DiMeR's L_spec and
/// L_diff use on the rendered light maps: with both images mapped from [0,1] to [−1,1],
/// `mse(2·pred − 1, 2·target − 1) + w_lpips·LPIPS(pred, target)` (PRM: w_lpips = 2, VGG), as a
/// [1] tensor. The MSE on [−1,1] is 4× the MSE on [0,1]; LPIPS maps to [−1,1] itself
/// ([`Lpips::loss`]). `lpips` = None leaves the MSE term alone (e.g. without LPIPS weights).
///
/// `pred`, `target`: [H, W, 3] f32 in [0,1]; `pred` may be tracked, `target` must not be.
pub fn image_loss(lpips: Option<&Lpips>, pred: &Tensor, target: &Tensor, w_lpips: f32) -> Result<Tensor> {
    let m = mse(pred, target)?;
    match lpips {
        None => scale(&m, 4.0),
        Some(lp) => axpby(4.0, &m, w_lpips, &lp.loss(pred, target)?),
    }
}

/// The light maps (diffuse, specular) of a rendered view of a surface under `env` at roughness
/// `r`: the G-buffer is the render's normals, its interpolated surface points and its coverage
/// (the pixels a triangle covers; the light maps do not differentiate the mask, the antialiased
/// mask loss does).
pub fn light_maps_of(env: &EnvMap, surf: &Surface, view: &GeometryRender, r: f32) -> Result<LightMaps> {
    let positions = interpolate_raster(&view.raster, &surf.positions)?;
    let mask = coverage(&view.raster)?.detach();
    light_maps(
        env,
        &GBuffer { normals: &view.normal, positions: &positions, mask: &mask, camera: &view.raster.camera },
        r,
    )
}

/// DiMeR's L_spec + L_diff for one view (paper §3.2, PRM's light-map supervision): the
/// predicted surface's specular and diffuse light maps against the ground truth's, under the
/// same environment, roughness and view, each by `image_loss` (MSE on [−1, 1] + `w_lpips`·LPIPS;
/// PRM: VGG, 2). Returns [L_spec, L_diff] summed as one [1] tensor, differentiable in the
/// predicted surface's positions (through normals and surface points).
pub fn light_map_loss(
    env: &EnvMap,
    surf: &Surface,
    view: &GeometryRender,
    gt: &LightMaps,
    r: f32,
    lpips: Option<&Lpips>,
    w_lpips: f32,
) -> Result<Tensor> {
    let p = light_maps_of(env, surf, view, r)?;
    let spec = image_loss(lpips, &p.specular, &gt.specular.detach(), w_lpips)?;
    let diff = image_loss(lpips, &p.diffuse, &gt.diffuse.detach(), w_lpips)?;
    crate::ops::axpy::add(&spec, &diff)
}

/// The rendered geometry terms over several views: the taped total
/// Σ_views (w_nor·L_nor + w_dep·L_dep + w_mask·L_mask) / views, the unweighted means
/// [L_nor, L_dep, L_mask] and each view's render (for further losses on the same renders).
pub struct RenderedLosses {
    pub total: Tensor,
    pub parts: [f32; 3],
    pub renders: Vec<GeometryRender>,
}

/// [`RenderedLosses`] of `surf` seen from each (camera, targets) at the targets' size.
pub fn rendered_view_losses(surf: &Surface, views: &[(&Camera, &ViewTargets)], w: [f32; 3]) -> Result<RenderedLosses> {
    if views.is_empty() {
        return Err(Error::invalid("rendered_view_losses", "no views"));
    }
    let ctx = surf.positions.ctx();
    let wt = Tensor::from_f32(ctx, &w, 3)?;
    let k = 1.0 / views.len() as f32;
    let mut total: Option<Tensor> = None;
    let mut parts = Tensor::zeros(ctx, 3, DType::F32)?;
    let mut renders = Vec::with_capacity(views.len());
    for (cam, gt) in views {
        let r = render_geometry(surf, cam, gt.res)?;
        let l = view_losses(&r.normal, &r.depth, &r.mask, gt)?;
        parts = axpby(1.0, &parts, k, &l.detach())?;
        let lw = crate::ops::reduce::sum_all(&mul(&l, &wt)?)?;
        total = Some(match total {
            None => scale(&lw, k)?,
            Some(t) => axpby(1.0, &t, k, &lw)?,
        });
        renders.push(r);
    }
    let p = parts.to_vec_f32()?;
    Ok(RenderedLosses { total: total.expect("at least one view"), parts: [p[0], p[1], p[2]], renders })
}
