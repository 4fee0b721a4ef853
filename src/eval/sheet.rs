//! The side-by-side PNG of `dimer eval` (`<out>/<name>_sheet.png`): for one scored pair, the
//! ground truth and the prediction rendered from the same cameras, the prediction coloured by its
//! error.
//!
//! * Frame: both meshes go through exactly the transforms the scoring applied (`Alignment`:
//!   per-set recentre + rescale of the sampled points, then the ICP motion of the prediction), so
//!   what is drawn is what was scored. With `Align::None` the coordinates are scored as given;
//!   for the picture only, both meshes then also go through one common similarity (the GT mesh's
//!   AABB centre to the origin, longest side to [−1, 1]) so they are in view — relative placement
//!   and the colours are unchanged. Then the file frame (Y-up) → triplane frame (Z-up), as
//!   `dimer render` does, and the cameras are `ViewSet::Eval8` views 0, 2, 4, 6 (azimuth
//!   0/90/180/270, elevation 20°, radius 4, fov 30°).
//! * Top row: the GT's lit pass (its base colour / texture ×0.8 under a headlight, ambient 0.25).
//! * Bottom row: the prediction, each vertex coloured by its distance to the nearest GT surface
//!   sample (the scoring's GT points, exact GPU nearest neighbour), mapped through viridis over
//!   [0, τ] (purple = 0, yellow = τ or more), interpolated across faces, shaded with the same
//!   headlight at ambient 0.6 so the shape stays readable without hiding the colour.
//! * A legend strip at the bottom: the colour bar, labelled `0` and τ.
//!
//! Composited over white; written atomically (`io::write_atomic`).

use super::chamfer::{Align, Alignment, Scored};
use crate::io::image::{save_png, srgb_to_linear, Image, PngDepth};
use crate::mesh::{Material, Mesh};
use crate::render::camera::ViewSet;
use crate::render::gt::{render_view, GtOptions, Pass};
use crate::render::raster::{GpuMesh, NormalMode};
use crate::{Context, Error, Result};
use std::path::{Path, PathBuf};

/// Default side of one view in the sheet.
pub const DEFAULT_SHEET_RES: u32 = 256;
/// Which `ViewSet::Eval8` cameras the sheet shows.
pub const SHEET_VIEWS: [usize; 4] = [0, 2, 4, 6];
/// Ambient term of the prediction row (the GT row uses `GtOptions::default().ambient`).
pub const PRED_AMBIENT: f32 = 0.6;

/// Factor on the GT's base colours in the sheet (linear).
pub const GT_TINT: f32 = 0.8;

/// matplotlib's viridis at t = 0, 1/8, …, 1 (sRGB, 8-bit); piecewise-linear in between.
const VIRIDIS: [[u8; 3]; 9] = [
    [68, 1, 84],
    [71, 44, 122],
    [59, 82, 139],
    [44, 114, 142],
    [33, 145, 140],
    [39, 173, 129],
    [92, 200, 99],
    [170, 220, 50],
    [253, 231, 37],
];

/// Viridis at t (clamped to [0, 1]), sRGB in [0, 1].
pub fn viridis(t: f32) -> [f32; 3] {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 1.0 };
    let x = t * (VIRIDIS.len() - 1) as f32;
    let i = (x.floor() as usize).min(VIRIDIS.len() - 2);
    let f = x - i as f32;
    [0, 1, 2].map(|k| ((1.0 - f) * VIRIDIS[i][k] as f32 + f * VIRIDIS[i + 1][k] as f32) / 255.0)
}

/// What was drawn, for the report.
#[derive(Clone, Debug)]
pub struct SheetInfo {
    pub path: PathBuf,
    pub width: u32,
    pub height: u32,
    /// Largest per-vertex distance of the prediction to the GT samples (scoring units).
    pub max_vertex_distance: f64,
    /// Fraction of predicted vertices farther than τ (drawn saturated).
    pub over_tau: f64,
}

fn apply(m: &mut Mesh, f: impl Fn([f32; 3]) -> [f32; 3]) {
    for p in &mut m.positions {
        *p = f(*p);
    }
}

/// How a sheet is drawn: the alignment it was scored with, the F-score threshold that sets the
/// colour scale, and the resolution of each view.
#[derive(Clone, Copy, Debug)]
pub struct SheetOpts {
    pub align: Align,
    pub tau: f64,
    pub res: u32,
}

/// Renders and writes the sheet of one pair. `pred` and `gt` are the meshes as loaded (file
/// coordinates); `scored` is what `score_points_aligned` returned for their samples.
pub fn write_sheet(
    ctx: &Context,
    path: &Path,
    pred: &Mesh,
    gt: &Mesh,
    scored: &Scored,
    opts: SheetOpts,
) -> Result<SheetInfo> {
    let SheetOpts { align, tau, res } = opts;
    let what = path.display().to_string();
    if res == 0 || res > 2048 {
        return Err(Error::invalid("eval::sheet", format!("{what}: sheet resolution {res} is outside 1..=2048")));
    }
    if !(tau > 0.0 && tau.is_finite()) {
        return Err(Error::invalid("eval::sheet", format!("{what}: tau {tau} must be positive")));
    }
    let al: &Alignment = &scored.alignment;
    // The prediction in the scoring frame, and its per-vertex error.
    let mut pm = pred.clone();
    apply(&mut pm, |p| al.pred(p));
    if let Some(n) = &mut pm.normals {
        let r = &al.rotation;
        for v in n.iter_mut() {
            let q = v.map(|x| x as f64);
            *v = [0, 1, 2].map(|i| (r[i][0] * q[0] + r[i][1] * q[1] + r[i][2] * q[2]) as f32);
        }
    }
    let dist: Vec<f32> = if pm.positions.is_empty() {
        Vec::new()
    } else {
        scored.gt_grid.query(&pm.positions)?.dist2.iter().map(|d| d.max(0.0).sqrt()).collect()
    };
    let max_vertex_distance = dist.iter().fold(0.0f32, |a, &b| a.max(b)) as f64;
    let over_tau = dist.iter().filter(|&&d| d as f64 > tau).count() as f64 / dist.len().max(1) as f64;
    pm.colors = Some(
        dist.iter()
            .map(|&d| {
                let c = viridis((d as f64 / tau) as f32).map(srgb_to_linear);
                [c[0], c[1], c[2], 1.0]
            })
            .collect(),
    );
    pm.uvs = None;
    pm.materials = vec![Material::default()];
    pm.triangle_material.clear();
    let mut gm = gt.clone();
    apply(&mut gm, |g| al.gt(g));
    // Base colours (and textures) at GT_TINT so a white surface facing the headlight still stands
    // out from the white background.
    if gm.materials.is_empty() {
        gm.materials.push(Material::default());
    }
    for m in &mut gm.materials {
        for c in &mut m.base_color[..3] {
            *c *= GT_TINT;
        }
    }
    if align == Align::None {
        // Display only: one common similarity so both are in view.
        if let Some((lo, hi)) = gm.bounds() {
            let c = [0, 1, 2].map(|k| 0.5 * (lo[k] as f64 + hi[k] as f64));
            let ext = (0..3).map(|k| (hi[k] - lo[k]) as f64).fold(0.0, f64::max);
            let s = if ext > 0.0 { 2.0 / ext } else { 1.0 };
            let f = |p: [f32; 3]| [0, 1, 2].map(|k| ((p[k] as f64 - c[k]) * s) as f32);
            apply(&mut gm, f);
            apply(&mut pm, f);
        }
    }
    gm.to_triplane_frame();
    pm.to_triplane_frame();
    let ggpu = GpuMesh::upload(ctx, &gm, NormalMode::Vertex)?;
    let pgpu = GpuMesh::upload(ctx, &pm, NormalMode::Vertex)?;
    let cams = ViewSet::Eval8.cameras();
    let nv = SHEET_VIEWS.len() as u32;
    let legend = (res / 6).max(24);
    let (w, h) = (nv * res, 2 * res + legend);
    let mut img = vec![255u8; (w * h * 3) as usize];
    let blit = |img: &mut [u8], rgb: &[u8], col: u32, row: u32| {
        for y in 0..res {
            let dst = (((row * res + y) * w + col * res) * 3) as usize;
            let src = (y * res * 3) as usize;
            img[dst..dst + (res * 3) as usize].copy_from_slice(&rgb[src..src + (res * 3) as usize]);
        }
    };
    let gopt = GtOptions { res, ss: 2, ..Default::default() };
    let popt = GtOptions { ambient: PRED_AMBIENT, ..gopt };
    for (k, &vi) in SHEET_VIEWS.iter().enumerate() {
        let cam = &cams[vi];
        blit(&mut img, &render_view(&ggpu, cam, &gopt)?.rgb8(Pass::Lit), k as u32, 0);
        blit(&mut img, &render_view(&pgpu, cam, &popt)?.rgb8(Pass::Lit), k as u32, 1);
    }
    draw_legend(&mut img, w, 2 * res, legend, tau);
    save_png(path, &Image::from_u8(w as usize, h as usize, 3, &img)?, PngDepth::Eight)?;
    Ok(SheetInfo { path: path.into(), width: w, height: h, max_vertex_distance, over_tau })
}

/// 3×5 glyphs (rows top to bottom, 3 bits each, MSB left) for the legend labels.
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        'e' => [0, 7, 7, 4, 7],
        _ => return None,
    })
}

fn draw_text(img: &mut [u8], w: u32, x0: u32, y0: u32, scale: u32, text: &str) {
    let mut x = x0;
    for c in text.chars() {
        if let Some(g) = glyph(c) {
            for (r, bits) in g.iter().enumerate() {
                for b in 0..3u32 {
                    if bits & (4 >> b) != 0 {
                        for dy in 0..scale {
                            for dx in 0..scale {
                                let (px, py) = (x + b * scale + dx, y0 + r as u32 * scale + dy);
                                if px < w {
                                    let i = ((py * w + px) * 3) as usize;
                                    if i + 2 < img.len() {
                                        img[i..i + 3].copy_from_slice(&[0, 0, 0]);
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        x += 4 * scale;
    }
}

/// The colour bar over [0, τ] in rows `y0 .. y0 + hgt`, with `0` under its left end and τ under
/// its right end.
fn draw_legend(img: &mut [u8], w: u32, y0: u32, hgt: u32, tau: f64) {
    let (x0, x1) = (w / 10, w - w / 10);
    let (b0, b1) = (y0 + hgt / 8, y0 + hgt / 2);
    for y in b0..b1 {
        for x in x0..x1 {
            let c = viridis((x - x0) as f32 / (x1 - x0 - 1).max(1) as f32);
            let i = ((y * w + x) * 3) as usize;
            img[i..i + 3].copy_from_slice(&c.map(|v| (v * 255.0).round() as u8));
        }
    }
    let scale = ((hgt * 3 / 8) / 5).max(1);
    let ty = b1 + hgt / 16;
    draw_text(img, w, x0, ty, scale, "0");
    let label = format!("{tau}");
    let lw = label.chars().count() as u32 * 4 * scale;
    draw_text(img, w, x1.saturating_sub(lw), ty, scale, &label);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn viridis_ends_and_monotone_blue_fraction() {
        assert_eq!(viridis(0.0), [68.0 / 255.0, 1.0 / 255.0, 84.0 / 255.0]);
        assert_eq!(viridis(1.0), [253.0 / 255.0, 231.0 / 255.0, 37.0 / 255.0]);
        assert_eq!(viridis(7.0), viridis(1.0));
        let bf = |c: [f32; 3]| c[2] / (c[0] + c[1] + c[2]);
        for i in 0..20 {
            let (a, b) = (viridis(i as f32 / 20.0), viridis((i + 1) as f32 / 20.0));
            assert!(bf(b) <= bf(a) + 1e-6, "blue fraction rises at {i}");
        }
    }
}
