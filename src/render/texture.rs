//! The material/texel tables the shading kernel reads (`glsl/gt_shade.comp`); the sRGB transfer
//! functions are in `io::image`.
//!
//! Textures are sRGB-encoded RGBA8 (`mesh::Texture`). The kernel decodes each of the four
//! bilinear taps to linear before filtering, multiplies by the material's linear base-colour
//! factor (and linear vertex colours, if any), and the host re-encodes the result to sRGB for
//! 8-bit images. Wrap mode is repeat (glTF's default). UVs follow the OBJ/OpenGL convention:
//! v = 0 is the bottom row of the image (row 0 of `Texture` is the top).

use crate::mesh::{Material, Mesh};

/// The packed tables: 8 floats per material (linear base rgba, texel offset, width, height,
/// has-texture — the last four as u32 bits) and every texture's texels, RGBA8 in one u32 each.
pub struct MaterialTable {
    pub records: Vec<f32>,
    pub texels: Vec<u32>,
}

/// Packs `mesh.materials` (a mesh without materials gets one white default).
pub fn pack_materials(mesh: &Mesh) -> MaterialTable {
    let default = [Material::default()];
    let mats: &[Material] = if mesh.materials.is_empty() { &default } else { &mesh.materials };
    let mut records = Vec::with_capacity(mats.len() * 8);
    let mut texels: Vec<u32> = Vec::new();
    for m in mats {
        records.extend_from_slice(&m.base_color);
        match &m.base_color_texture {
            Some(t) if t.width > 0 && t.height > 0 && t.rgba8.len() >= (t.width * t.height * 4) as usize => {
                let off = texels.len() as u32;
                texels.extend(
                    t.rgba8
                        .chunks_exact(4)
                        .take((t.width * t.height) as usize)
                        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])),
                );
                records.extend_from_slice(&[
                    f32::from_bits(off),
                    f32::from_bits(t.width),
                    f32::from_bits(t.height),
                    f32::from_bits(1),
                ]);
            }
            _ => {
                records.extend_from_slice(&[f32::from_bits(0), f32::from_bits(0), f32::from_bits(0), f32::from_bits(0)])
            }
        }
    }
    if texels.is_empty() {
        texels.push(0); // buffers cannot be empty
    }
    MaterialTable { records, texels }
}
