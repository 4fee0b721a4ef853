//! The split-sum BRDF table, computed by `glsl/pbr_lut.comp` (no shipped binary): float32
//! `[256 roughness rows, 256 NdotV columns, 2]` at texel centres (i + 0.5)/256, channels (A, B)
//! with `F0·A + B` = the directional albedo of single-scatter GGX (α = r², Schlick Fresnel,
//! height-correlated Smith visibility), importance-sampled with Hammersley points. This is the
//! recipe that reproduces nvdiffrec's `bsdf_256_256.bin` to Monte Carlo noise (docs/pbr.md).

use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::tensor::{DType, Tensor};
use crate::{Context, Error, Result};

/// Side of the table.
pub const LUT_SIZE: usize = 256;
/// Hammersley samples per texel of `brdf_lut`.
pub const LUT_SAMPLES: u32 = 16384;

push_block! {
    /// Mirrors `Push` in glsl/pbr_lut.comp.
    struct LutPush { out_: u64, size: u32, samples: u32 }
}

/// The table with `LUT_SAMPLES` samples per texel: [256, 256, 2] f32.
pub fn brdf_lut(ctx: &Context) -> Result<Tensor> {
    brdf_lut_with(ctx, LUT_SAMPLES)
}

/// The table with `samples` Hammersley samples per texel.
pub fn brdf_lut_with(ctx: &Context, samples: u32) -> Result<Tensor> {
    if samples == 0 {
        return Err(Error::invalid("brdf_lut", "needs at least one sample per texel"));
    }
    let out = Tensor::empty(ctx, vec![LUT_SIZE, LUT_SIZE, 2], DType::F32)?;
    let mut a = Args::new();
    let push = LutPush { out_: a.write(&out), size: LUT_SIZE as u32, samples };
    let n = (LUT_SIZE * LUT_SIZE) as u64;
    ctx.launch(Shader::PbrLut, &push, a.spec(&[64]).flops(n * samples as u64 * 60), grid_1d(n, 64))?;
    Ok(out)
}
