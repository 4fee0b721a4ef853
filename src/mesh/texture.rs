//! Textures: decoding (PNG, JPEG) and PNG encoding through `io::image`, and bilinear sampling.
//!
//! Colour textures are stored as their file encodes them (sRGB, 8 bits). Sampling decodes each of
//! the four texels to linear with the exact sRGB EOTF (`io::image::srgb8_to_linear`) *before*
//! blending, so filtering happens in linear light; alpha is linear and is blended as stored.

use super::Texture;
use crate::io::image::{self, srgb8_to_linear, Image, PngDepth};
use crate::{Error, Result};
use std::path::Path;

/// Decodes PNG or JPEG bytes (format sniffed from the content) into RGBA8 (grey is replicated,
/// alpha is 255 when absent, 16-bit samples are rounded to 8). `path` names the source (the
/// texture's file, or the container holding it) in errors.
pub fn decode(bytes: &[u8], path: &Path) -> Result<Texture> {
    let img = image::decode(bytes, path)?;
    Ok(Texture { width: img.width as u32, height: img.height as u32, rgba8: img.to_rgba8() })
}

/// Reads and decodes a texture file; a missing file is an `Error::Io` naming it.
pub fn load(path: &Path) -> Result<Texture> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode(&bytes, path)
}

/// Encodes a texture as PNG (RGBA8).
pub fn encode_png(tex: &Texture, path: &Path) -> Result<Vec<u8>> {
    let (w, h) = (tex.width as usize, tex.height as usize);
    let img = Image::from_u8(w, h, 4, &tex.rgba8).map_err(|_| {
        Error::format(path, format!("texture has {} bytes for {}x{} RGBA", tex.rgba8.len(), tex.width, tex.height))
    })?;
    image::encode_png(&img, PngDepth::Eight, path)
}

impl Texture {
    /// The stored RGBA8 texel at (x, y), row 0 at the top; coordinates wrap (repeat).
    pub fn texel(&self, x: i64, y: i64) -> [u8; 4] {
        let (w, h) = (self.width as i64, self.height as i64);
        let (x, y) = (x.rem_euclid(w) as usize, y.rem_euclid(h) as usize);
        let i = (y * self.width as usize + x) * 4;
        [self.rgba8[i], self.rgba8[i + 1], self.rgba8[i + 2], self.rgba8[i + 3]]
    }

    /// Bilinear sample at `uv` in the OBJ convention (v = 0 at the bottom row, v = 1 at the top),
    /// repeat wrapping, texel centres at (i + ½)/width. RGB is decoded sRGB → linear per texel
    /// before blending; alpha is returned as stored (/255). Result is linear RGBA.
    pub fn sample_linear(&self, uv: [f32; 2]) -> [f32; 4] {
        let lin =
            |t: [u8; 4]| [srgb8_to_linear(t[0]), srgb8_to_linear(t[1]), srgb8_to_linear(t[2]), t[3] as f32 / 255.0];
        self.bilinear(uv, lin)
    }

    /// Bilinear sample at `uv` (as `sample_linear`) of the stored values /255, nothing decoded:
    /// for data textures such as metallic-roughness, which glTF stores linearly.
    pub fn sample_raw(&self, uv: [f32; 2]) -> [f32; 4] {
        self.bilinear(uv, |t| t.map(|x| x as f32 / 255.0))
    }

    /// Bilinear filtering of `decode`d texels at `uv` (OBJ convention, repeat wrapping).
    fn bilinear(&self, uv: [f32; 2], decode: impl Fn([u8; 4]) -> [f32; 4]) -> [f32; 4] {
        let u = if uv[0].is_finite() { uv[0] as f64 } else { 0.0 };
        let v = if uv[1].is_finite() { uv[1] as f64 } else { 0.0 };
        let x = u * self.width as f64 - 0.5;
        let y = (1.0 - v) * self.height as f64 - 0.5;
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
        let (x0, y0) = (x0 as i64, y0 as i64);
        let lin = decode;
        let c00 = lin(self.texel(x0, y0));
        let c10 = lin(self.texel(x0 + 1, y0));
        let c01 = lin(self.texel(x0, y0 + 1));
        let c11 = lin(self.texel(x0 + 1, y0 + 1));
        std::array::from_fn(|k| {
            let top = c00[k] * (1.0 - fx) + c10[k] * fx;
            let bot = c01[k] * (1.0 - fx) + c11[k] * fx;
            top * (1.0 - fy) + bot * fy
        })
    }
}
