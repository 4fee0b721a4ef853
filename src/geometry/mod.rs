//! Geometry: mesh extraction from SDF grids (FlexiCubes-style dual marching cubes and classic
//! marching cubes) and the 3-D supervision losses.

pub mod flexicubes;
pub mod flexicubes_tables;
pub mod losses;
pub mod marching_cubes;
