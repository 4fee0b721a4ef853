//! Geometry on the GPU: ground-truth SDFs of triangle meshes (BVH + exact distance + winding-number
//! sign) and their cache.

pub mod bvh;
pub mod sdf_grid;

pub use sdf_grid::{mesh_hash, sdf_grid, sdf_grid_cached, sdf_points, winding_points, Grid, Precision, SdfCache, SdfMesh};
