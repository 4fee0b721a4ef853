//! Cameras, the compute rasterizer and the ground-truth shading passes.

pub mod camera;
pub mod gt;
pub mod interpolate;
pub mod pbr;
pub mod raster;
pub mod texture;
