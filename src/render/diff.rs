//! The differentiable geometry renders of a mesh, as DiMeR's geometry losses use them:
//! per view the two-sided world normal (interpolated area-weighted vertex normals,
//! normalised), the Euclidean depth (the rasterizer's distance channel, the same definition
//! as `dimer render`'s GT depth) and the antialiased silhouette mask. All three are on the tape
//! of tracked positions (e.g. DMC vertices of a tracked SDF grid).
//!
//! Gradient routes: normals → interpolate → (vertex normals → positions) and (barycentrics →
//! positions); depth → barycentrics → positions; mask → antialias → silhouette-edge vertices.
//! Scatter sums are deterministic by default (`ops::scatter`).

use super::antialias::{antialias, coverage, EdgeTable};
use super::camera::Camera;
use super::interpolate::interpolate_raster;
use super::normals::{shading_normals, vertex_normals};
use super::raster::{raster, Raster};
use crate::ops::layout::slice;
use crate::tensor::Tensor;
use crate::Result;

/// A mesh prepared for rendering many views: its vertex normals and edge table are computed
/// once.
pub struct Surface {
    pub positions: Tensor,
    pub triangles: Tensor,
    pub vertex_normals: Tensor,
    pub edges: EdgeTable,
}

impl Surface {
    /// positions [V, 3] f32 (may be tracked), triangles [T, 3] u32.
    pub fn new(positions: &Tensor, triangles: &Tensor) -> Result<Surface> {
        Ok(Surface {
            positions: positions.clone(),
            triangles: triangles.clone(),
            vertex_normals: vertex_normals(positions, triangles)?,
            edges: EdgeTable::build(positions.ctx(), triangles)?,
        })
    }
}

/// One view's renders at `res`² pixels.
pub struct GeometryRender {
    /// [res, res, 3] unit world normals (triplane frame) facing the camera, 0 on the background.
    pub normal: Tensor,
    /// [res, res, 1] Euclidean distance from the camera centre, 0 on the background.
    pub depth: Tensor,
    /// [res, res, 1] antialiased coverage.
    pub mask: Tensor,
    pub raster: Raster,
}

pub fn render_geometry(s: &Surface, cam: &Camera, res: u32) -> Result<GeometryRender> {
    let raster = raster(&s.positions, &s.triangles, cam, res)?;
    let normal = shading_normals(&interpolate_raster(&raster, &s.vertex_normals)?, cam)?;
    let depth = slice(&raster.bary, 2, 3, 1)?;
    let mask = antialias(&coverage(&raster)?, &raster, &s.positions, &s.edges)?;
    Ok(GeometryRender { normal, depth, mask, raster })
}
