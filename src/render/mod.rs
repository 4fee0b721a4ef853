//! Cameras, view sets and (later) the rasterizer and shading passes.

pub mod camera;
