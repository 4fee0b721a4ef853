//! Classic marching cubes, the second extraction method (`Method::Mc`), sharing the pipeline of
//! `flexicubes.rs` (kernels in glsl/flexicubes.comp, mode 2).
//!
//! Per cube, the polygons are the loops of `flexicubes_tables.rs` (the iso-contour of each face,
//! followed around the cube), triangulated as fans; the face ambiguity is resolved by the same
//! rule in both cubes sharing a face, so the surface is closed. One vertex per surface grid edge,
//! at the linear zero crossing, stored by the lowest cube that contains the edge (shared-edge
//! deduplication: neighbours look the index up instead of duplicating it). Gradients w.r.t. the
//! SDF flow through the crossings exactly as for DMC.

use super::flexicubes::{extract, Extracted, Method};
use crate::tensor::Tensor;
use crate::Result;

/// Marching cubes of `sdf` ([(res+1)³] f32) on the grid of `res` cubes spanning
/// `[-scale/2, scale/2]³`; triangles face positive SDF.
pub fn marching_cubes(sdf: &Tensor, res: usize, scale: f32) -> Result<Extracted> {
    extract(sdf, res, scale, Method::Mc)
}
