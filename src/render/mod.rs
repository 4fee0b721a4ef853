//! Cameras, the compute rasterizer and the ground-truth shading passes.

pub mod antialias;
pub mod camera;
pub mod diff;
pub mod gt;
pub mod interpolate;
pub mod losses;
pub mod normals;
pub mod raster;
pub mod texture;
