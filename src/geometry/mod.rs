//! Geometry on the GPU: ground-truth SDFs of triangle meshes (BVH + exact distance +
//! winding-number sign) and their cache; mesh extraction from SDF grids (FlexiCubes-style dual
//! marching cubes and classic marching cubes); the 3-D supervision losses.

pub mod bvh;
pub mod closest;
pub mod flexicubes;
pub mod flexicubes_tables;
pub mod losses;
pub mod marching_cubes;
pub mod sdf_grid;
mod sdf_host;

pub use sdf_grid::{
    mesh_hash, sdf_grid, sdf_grid_cached, sdf_points, winding_points, Grid, Precision, SdfBackend, SdfCache, SdfMesh,
};
