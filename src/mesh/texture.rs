//! Texture decoding (PNG, JPEG through the `image` crate), PNG encoding, sRGB transfer functions
//! and bilinear sampling.
//!
//! Colour textures are stored as their file encodes them (sRGB, 8 bits). Sampling decodes each of
//! the four texels to linear with the exact sRGB EOTF (IEC 61966-2-1:
//! `c ≤ 0.04045 ? c/12.92 : ((c+0.055)/1.055)^2.4`) *before* blending, so filtering happens in
//! linear light; alpha is linear and is blended as stored.

use super::Texture;
use crate::{Error, Result};
use std::path::Path;
use std::sync::OnceLock;

/// sRGB-encoded value in [0,1] → linear.
pub fn srgb_to_linear(c: f32) -> f32 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// Linear value → sRGB-encoded in [0,1] (clamped).
pub fn linear_to_srgb(c: f32) -> f32 {
    let c = c.clamp(0.0, 1.0);
    if c <= 0.0031308 {
        c * 12.92
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    }
}

/// 8-bit sRGB → linear, through a table.
pub fn srgb8_to_linear(b: u8) -> f32 {
    static LUT: OnceLock<[f32; 256]> = OnceLock::new();
    LUT.get_or_init(|| std::array::from_fn(|i| srgb_to_linear(i as f32 / 255.0)))[b as usize]
}

/// Linear → 8-bit sRGB, rounded to nearest (exact inverse of `srgb8_to_linear`).
pub fn linear_to_srgb8(c: f32) -> u8 {
    (linear_to_srgb(c) * 255.0).round() as u8
}

/// Decodes PNG or JPEG bytes (format sniffed from the content) into RGBA8. `path` names the
/// source (the texture's file, or the container holding it) in errors.
pub fn decode(bytes: &[u8], path: &Path) -> Result<Texture> {
    let img = image::load_from_memory(bytes).map_err(|e| Error::format(path, format!("cannot decode texture: {e}")))?;
    let rgba = img.to_rgba8();
    let (width, height) = rgba.dimensions();
    if width == 0 || height == 0 {
        return Err(Error::format(path, "texture has no pixels"));
    }
    Ok(Texture { width, height, rgba8: rgba.into_raw() })
}

/// Reads and decodes a texture file; a missing file is an `Error::Io` naming it.
pub fn load(path: &Path) -> Result<Texture> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode(&bytes, path)
}

/// Encodes a texture as PNG (RGBA8).
pub fn encode_png(tex: &Texture, path: &Path) -> Result<Vec<u8>> {
    if tex.rgba8.len() != tex.width as usize * tex.height as usize * 4 {
        return Err(Error::format(
            path,
            format!("texture has {} bytes for {}x{} RGBA", tex.rgba8.len(), tex.width, tex.height),
        ));
    }
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(&tex.rgba8, tex.width, tex.height, image::ExtendedColorType::Rgba8)
        .map_err(|e| Error::format(path, format!("cannot encode PNG: {e}")))?;
    Ok(out)
}

use image::ImageEncoder;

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
        let u = if uv[0].is_finite() { uv[0] as f64 } else { 0.0 };
        let v = if uv[1].is_finite() { uv[1] as f64 } else { 0.0 };
        let x = u * self.width as f64 - 0.5;
        let y = (1.0 - v) * self.height as f64 - 0.5;
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
        let (x0, y0) = (x0 as i64, y0 as i64);
        let lin =
            |t: [u8; 4]| [srgb8_to_linear(t[0]), srgb8_to_linear(t[1]), srgb8_to_linear(t[2]), t[3] as f32 / 255.0];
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
