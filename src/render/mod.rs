//! Cameras, the compute rasterizer and its differentiable ops (raster, interpolate, antialias,
//! normals, the geometry losses), split-sum PBR, and the ground-truth shading passes.

pub mod antialias;
pub mod camera;
pub mod diff;
pub mod gt;
pub mod interpolate;
pub mod losses;
pub mod normals;
pub mod pbr;
pub mod raster;
pub mod texture;
