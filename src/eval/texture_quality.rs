//! How much colour the export pipeline keeps, with the ground truth standing in for the texture
//! model (no trained one exists): a GT mesh is re-meshed as a reconstruction would be (its SDF
//! on a grid → DMC), and that mesh is coloured from the GT surface two ways, as `dimer batch`
//! exports colours:
//!
//! * **baked**: our UV atlas (`mesh::atlas`) with a base-colour texture in which each texel
//!   holds the GT colour (`Mesh::base_color_at`: factor × texture × vertex colour) at the GT
//!   surface point closest to the texel's surface point (`geometry::closest`), seams dilated;
//! * **vertex**: the GT colour at the GT point closest to each vertex, as `COLOR_0`.
//!
//! Each is rendered with the ground-truth renderer (`render::gt`, the unlit albedo pass over
//! white, antialiased) from the 8 eval views and scored against the GT mesh's own renders:
//! PSNR, SSIM and LPIPS per view, averaged. Both exports sit on the same extracted surface, so
//! their difference is the colour representation alone; what they share (the re-meshing, the
//! closest-point transfer) bounds both.

use super::image::{psnr, ssim};
use super::lpips::Lpips;
use crate::geometry::closest::ClosestPoints;
use crate::geometry::flexicubes::{extract, Method};
use crate::geometry::{Grid, SdfMesh};
use crate::io::image::{linear_to_srgb, Image};
use crate::mesh::{atlas, Material, Mesh};
use crate::render::camera::{Camera, ViewSet};
use crate::render::gt::{render_view, GtOptions, Pass};
use crate::render::raster::{GpuMesh, NormalMode};
use crate::{Context, Error, Result};

/// Settings of one measurement.
#[derive(Clone, Debug, PartialEq)]
pub struct QualityOptions {
    /// Cubes per side of the SDF grid the GT is re-meshed on (DMC), over [−1.05, 1.05]³.
    pub grid: u32,
    /// Side of the baked texture in texels.
    pub texture_res: u32,
    /// Side of a rendered view, and its supersampling factor.
    pub render_res: u32,
    pub ss: u32,
}

impl Default for QualityOptions {
    /// The table's settings: a 128 grid, `dimer batch`'s 1024² texture, 512² views with 2×2
    /// supersampling.
    fn default() -> Self {
        QualityOptions { grid: 128, texture_res: 1024, render_res: 512, ss: 2 }
    }
}

/// Means over the views of one export against the GT renders.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Scores {
    pub psnr: f64,
    pub ssim: f64,
    /// `None` when no LPIPS network was given.
    pub lpips: Option<f64>,
}

/// One mesh's measurement.
#[derive(Clone, Debug)]
pub struct Quality {
    pub baked: Scores,
    pub vertex: Scores,
    /// The re-meshed surface both exports share.
    pub vertices: usize,
    pub triangles: usize,
    pub charts: usize,
    /// View 0 of the GT, baked and vertex-coloured renders (sRGB RGB), for a look.
    pub first_views: [Image; 3],
    /// Seconds per step: remesh, bake, vertex, render, score.
    pub seconds: Vec<(&'static str, f64)>,
}

/// Measures `gt` (normalised, triplane frame, with colours or a base-colour texture), with
/// LPIPS when `lpips` is given.
pub fn measure(ctx: &Context, gt: &Mesh, o: &QualityOptions, lpips: Option<&Lpips>) -> Result<Quality> {
    let mut seconds = Vec::new();
    let mut t = std::time::Instant::now();
    let mut lap = |name: &'static str| {
        seconds.push((name, t.elapsed().as_secs_f64()));
        t = std::time::Instant::now();
    };
    let surface = remesh(ctx, gt, o.grid)?;
    lap("remesh");
    let closest = ClosestPoints::new("texture_quality", gt)?;
    let colour = |pts: &[[f32; 3]]| -> Vec<[f32; 4]> {
        closest.query_all(pts).iter().map(|h| gt.base_color_at(h.triangle as usize, h.bary)).collect()
    };
    let (baked, charts) = bake_from(&surface, o.texture_res, &colour)?;
    lap("bake");
    let mut vertex = surface.clone();
    vertex.colors = Some(colour(&surface.positions).into_iter().map(|c| [c[0], c[1], c[2], 1.0]).collect());
    lap("vertex");
    let cams = ViewSet::Eval8.cameras();
    let go = GtOptions { res: o.render_res, ss: o.ss, ..Default::default() };
    let ref_views = albedo_views(ctx, gt, &cams, &go)?;
    let baked_views = albedo_views(ctx, &baked, &cams, &go)?;
    let vertex_views = albedo_views(ctx, &vertex, &cams, &go)?;
    lap("render");
    let baked_scores = score(ctx, &baked_views, &ref_views, lpips)?;
    let vertex_scores = score(ctx, &vertex_views, &ref_views, lpips)?;
    lap("score");
    Ok(Quality {
        baked: baked_scores,
        vertex: vertex_scores,
        vertices: surface.positions.len(),
        triangles: surface.triangles.len(),
        charts,
        first_views: [ref_views[0].clone(), baked_views[0].clone(), vertex_views[0].clone()],
        seconds,
    })
}

/// The GT's SDF on a `grid`³ grid over [−1.05, 1.05]³, extracted by DMC: the surface a
/// reconstruction at that grid would give.
pub fn remesh(ctx: &Context, gt: &Mesh, grid: u32) -> Result<Mesh> {
    let g = Grid::new(grid, 2.1);
    let sdf = SdfMesh::new(ctx, "texture_quality", gt)?.grid(&g, false)?.0;
    let m = extract(&sdf, grid as usize, g.scale, Method::Dmc)?.to_mesh()?;
    if m.triangles.is_empty() {
        return Err(Error::invalid("texture_quality", format!("the GT's SDF has no surface on the {grid}³ grid")));
    }
    Ok(m)
}

/// Linear RGBA at each of the given surface points.
type ColourField<'a> = dyn Fn(&[[f32; 3]]) -> Vec<[f32; 4]> + 'a;

/// `surface` unwrapped into a `res`² atlas with `colour` (linear RGBA at surface points) baked
/// into its base-colour texture (stored sRGB, as `dimer batch` does). Returns the textured mesh
/// and its chart count.
fn bake_from(surface: &Mesh, res: u32, colour: &ColourField) -> Result<(Mesh, usize)> {
    let (mut m, tex, charts) = atlas::bake(surface, res, |pts| {
        Ok(colour(pts).iter().map(|c| [c[0], c[1], c[2]].map(linear_to_srgb)).collect())
    })?;
    m.colors = None;
    m.materials = vec![Material { name: "baked".into(), base_color_texture: Some(tex), ..Default::default() }];
    m.triangle_material.clear();
    Ok((m, charts))
}

/// The albedo pass of `mesh` from each camera, composited over white (sRGB RGB).
fn albedo_views(ctx: &Context, mesh: &Mesh, cams: &[Camera], go: &GtOptions) -> Result<Vec<Image>> {
    let gpu = GpuMesh::upload(ctx, mesh, NormalMode::Vertex)?;
    cams.iter()
        .map(|c| {
            let v = render_view(&gpu, c, go)?;
            Image::from_u8(go.res as usize, go.res as usize, 3, &v.rgb8(Pass::Albedo))
        })
        .collect()
}

/// Mean PSNR, SSIM (and LPIPS) of `pred` against `reference`, view by view.
fn score(ctx: &Context, pred: &[Image], reference: &[Image], lpips: Option<&Lpips>) -> Result<Scores> {
    let n = pred.len().max(1) as f64;
    let mut s = Scores { lpips: lpips.map(|_| 0.0), ..Default::default() };
    for (p, r) in pred.iter().zip(reference) {
        s.psnr += psnr(p, r)? / n;
        s.ssim += ssim(ctx, p, r)? / n;
        if let (Some(l), Some(acc)) = (lpips, s.lpips.as_mut()) {
            *acc += l.distance(p, r)? / n;
        }
    }
    Ok(s)
}
