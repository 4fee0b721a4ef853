//! An item's preview: one row per input view (at most 6), the inputs (RGB when given, the normal
//! map) beside the result rendered from the same camera (its world normals and its shaded
//! colour), plus the contact-sheet thumbnail (the result's shaded view 0) and the contact sheet
//! itself.

use super::inputs::Decoded;
use crate::io::image::{linear_to_srgb, to_u8, Image};
use crate::mesh::Mesh;
use crate::render::camera::triplane_to_render;
use crate::render::gt::{render_view, GtOptions, GtView, Pass};
use crate::render::raster::{GpuMesh, NormalMode};
use crate::{Context, Result};
use glam::Vec3;

/// Side of a contact-sheet thumbnail.
pub const THUMB: usize = 96;
const GAP: usize = 4;
const MAX_ROWS: usize = 6;

/// The preview image and the thumbnail (`THUMB`² RGB) of `mesh` (triplane frame, in the units
/// of the views' frame before `frame_scale`) against the decoded inputs.
pub fn preview(ctx: &Context, d: &Decoded, mesh: &Mesh, tile: usize) -> Result<(Image, Image)> {
    let mut m = mesh.clone();
    let s = d.views.frame_scale;
    for p in m.positions.iter_mut() {
        *p = p.map(|x| x * s);
    }
    let gpu = GpuMesh::upload(ctx, &m, NormalMode::Vertex)?;
    let rows = d.views.views.len().min(MAX_ROWS);
    let cols = if d.rgb.is_some() { 4 } else { 3 };
    let (w, h) = (cols * (tile + GAP) + GAP, rows * (tile + GAP) + GAP);
    let mut px = vec![255u8; w * h * 3];
    let src = d.views.res as usize;
    let mut put = |row: usize, col: usize, get: &dyn Fn(usize, usize) -> [u8; 3]| {
        for y in 0..tile {
            for x in 0..tile {
                let o = ((GAP + row * (tile + GAP) + y) * w + GAP + col * (tile + GAP) + x) * 3;
                px[o..o + 3].copy_from_slice(&get(x, y));
            }
        }
    };
    let opts = GtOptions { res: tile as u32, ss: 2, ambient: 0.35 };
    let mut thumb = None;
    for (row, v) in d.views.views.iter().take(rows).enumerate() {
        let at = |x: usize, y: usize| (y * src / tile) * src + x * src / tile;
        let mut col = 0;
        if let Some(rgb) = &d.rgb {
            let img = &rgb[row];
            put(row, 0, &|x, y| {
                let i = at(x, y);
                [0, 1, 2].map(|c| to_u8(img.data[i * 3 + c]))
            });
            col = 1;
        }
        put(row, col, &|x, y| {
            let i = at(x, y);
            let m = v.mask[i];
            let n = (triplane_to_render(Vec3::from_array(v.normals[i])) + Vec3::ONE) * 0.5;
            (n * m + Vec3::splat(1.0 - m)).to_array().map(to_u8)
        });
        let r = render_view(&gpu, &v.camera, &opts)?;
        let normal = r.rgb8(Pass::NormalWorld);
        let lit = shaded(&r);
        put(row, col + 1, &|x, y| {
            let j = (y * tile + x) * 3;
            [normal[j], normal[j + 1], normal[j + 2]]
        });
        put(row, col + 2, &|x, y| {
            let j = (y * tile + x) * 3;
            [lit[j], lit[j + 1], lit[j + 2]]
        });
        if row == 0 {
            let t = render_view(&gpu, &v.camera, &GtOptions { res: THUMB as u32, ..opts })?;
            thumb = Some(Image::from_u8(THUMB, THUMB, 3, &shaded(&t))?);
        }
    }
    let thumb = thumb.expect("a decoded item has at least one view");
    Ok((Image::from_u8(w, h, 3, &px)?, thumb))
}

/// The lit pass over a light grey background (an uncoloured mesh is white, so over white its
/// outline would vanish), 8-bit sRGB.
fn shaded(v: &GtView) -> Vec<u8> {
    let n = (v.res * v.res) as usize;
    (0..n)
        .flat_map(|i| {
            let m = v.mask(i);
            v.lit(i).to_array().map(|c| to_u8(linear_to_srgb(c) * m + BACKDROP * (1.0 - m)))
        })
        .collect()
}

const BACKDROP: f32 = 0.82;

/// The contact sheet: thumbnails in a grid of `cols` columns, a red tile for a failed item and
/// a grey one for an item without a thumbnail.
pub fn contact_sheet(thumbs: &[Option<&Image>], failed: &[bool], cols: usize) -> Image {
    let n = thumbs.len().max(1);
    let cols = cols.clamp(1, n);
    let rows = n.div_ceil(cols);
    let (w, h) = (cols * (THUMB + GAP) + GAP, rows * (THUMB + GAP) + GAP);
    let mut data = vec![1.0f32; w * h * 3];
    for (k, t) in thumbs.iter().enumerate() {
        let (x0, y0) = (GAP + (k % cols) * (THUMB + GAP), GAP + (k / cols) * (THUMB + GAP));
        for y in 0..THUMB {
            for x in 0..THUMB {
                let o = ((y0 + y) * w + x0 + x) * 3;
                let c: [f32; 3] = match t {
                    Some(img) if img.width == THUMB && img.height == THUMB && img.channels == 3 => {
                        let i = (y * THUMB + x) * 3;
                        [img.data[i], img.data[i + 1], img.data[i + 2]]
                    }
                    _ if failed[k] => [0.85, 0.2, 0.2],
                    _ => [0.7, 0.7, 0.7],
                };
                data[o..o + 3].copy_from_slice(&c);
            }
        }
    }
    Image { width: w, height: h, channels: 3, data }
}
