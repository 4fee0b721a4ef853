//! Split-sum PBR for DiMeR's light-map losses (PRM `src/utils/render.py::shade_with_env`,
//! nvdiffrec's `EnvironmentLight`), computed on the GPU. Conventions, the LUT recipe, the
//! mip/roughness schedule, the frames and the deviations from PRM are in docs/pbr.md.
//!
//! * [`EnvMap`] (envmap.rs, glsl/pbr_env.comp): equirect `.hdr`/`.exr` → cube `[6, N, N, 3]`
//!   (N = 512, OpenGL faces, nvdiffrec's `cube_to_dir`) → box mips to 16² → GGX-prefiltered
//!   levels at roughness 0.04, 0.28, 0.52, 0.76, 1.0, 1.0 → irradiance `[6, 16, 16, 3]`;
//!   cached under `io::cache_dir()/envmaps/`.
//! * [`brdf_lut`] (lut.rs, glsl/pbr_lut.comp): the `[256, 256, 2]` BRDF table.
//! * [`light_maps`] / [`shade`] (shade.rs, glsl/pbr_shade.comp): per-pixel diffuse and
//!   specular light maps (and the shaded image) of one view, sRGB and clamped, differentiable
//!   with respect to the normals and positions.
//!
//! Frames: normals, positions and cameras are in the triplane (world, Z-up) frame; the env is
//! looked up in the official render frame (Y-up), i.e. a world direction (x, y, z) reads the
//! env at (y, z, x) (`camera::triplane_to_render`), as the official code whose buffers are in
//! that frame.
//!
//! ```ignore
//! let env = EnvMap::load(&ctx, "studio_small_03_1k.hdr", &EnvOptions::default())?;
//! let lm = light_maps(&env, &GBuffer { normals: &n, positions: &p, mask: &m, camera: &cam }, 0.3)?;
//! // lm.diffuse, lm.specular: [H, W, 3], tracked when n or p are.
//! ```

pub mod envmap;
pub mod lut;
pub mod shade;

pub use envmap::{load_equirect, EnvMap, EnvOptions};
pub use lut::{brdf_lut, brdf_lut_with};
pub use shade::{light_maps, shade, GBuffer, LightMaps, Material, ShadeOptions};
