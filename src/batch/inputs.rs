//! The input readers of `dimer batch`, one per kind, each producing the same decoded item: per
//! view its camera, unit normals in the triplane frame, a foreground mask and (when given) an RGB
//! image over white, as a [`FitViews`] (what `train::fit` consumes) plus the RGB images.
//!
//! Kinds:
//! * **views**: a folder with `cameras.json` as `dimer render` writes it (`io::views`, read by
//!   `FitViews::load`): `NAME.exr` or `NAME_normal_world.png` + `NAME_mask.png`, optional
//!   `NAME_depth.png`, optional `NAME_rgb.png`. Normals are world normals (render frame).
//! * **zero123pp**: zero123++ v1.2 output, a grid of 2 columns × 3 rows of square tiles (320² in
//!   the original, so 640×960), for RGB and the same grid of normal maps. Views in row-major
//!   order have azimuth 30°, 90°, …, 330° and elevation 20°, −10° alternating, at radius 4 and a
//!   30° field of view (`ViewSet::Zero123pp`, docs/architecture.md §4.1).
//! * **kiss3d**: a Kiss3DGen 3D bundle image, 4 columns × 2 rows of square tiles (512² in the
//!   original, so 2048×1024): RGB on the top row, normals on the bottom row, azimuth 0°, 90°,
//!   180°, 270° at elevation 5°, radius 3.5, fov 30° (`ViewSet::Demo4`, §6).
//!
//! Grids: **normals** are encoded (n + 1)/2 either in camera space (the default for both grid
//! kinds: the Lotus / StableNormal / Kiss3DGen convention of §4.3, n_l = diag(−1, 1, 1)·R_w2c·n,
//! turned back into world normals with `local_to_world_normal`) or in world space (the render
//! frame (y_t, z_t, x_t) of §2.6, as `dimer render`'s `_normal_world.png`). **Masks** come from
//! the alpha channel (of the RGB image, else of the normal image) when one is present and not
//! fully opaque, else from the normal map's background colour: white (1, 1, 1) or grey
//! (0.5, 0.5, 0.5), detected from the tile border unless given. Neither colour encodes a unit
//! normal (every unit normal is ≥ 0.21 away from white and ≥ 0.29 from grey in some channel), so
//! the mask is solved from it (`background_mask`: 0 within 0.02 of the background colour, 1 inside,
//! the coverage on the rim) and the normal under a partly covered pixel is un-composited with it. RGB is re-composited over white
//! (what the texture branch was trained on, §3).

use crate::io::image::{self, Image};
use crate::io::views::read_images;
use crate::render::camera::{local_to_world_normal, render_to_triplane, Camera, ViewSet};
use crate::train::fit_views::{FitViews, ViewMaps};
use crate::{Error, Result};
use glam::Vec3;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The kind of an item's inputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum InputKind {
    Views,
    Zero123pp,
    Kiss3d,
}

impl InputKind {
    pub fn name(self) -> &'static str {
        match self {
            InputKind::Views => "views",
            InputKind::Zero123pp => "zero123pp",
            InputKind::Kiss3d => "kiss3d",
        }
    }

    /// Parses `views`, `zero123pp` (or `zero123++`) and `kiss3d` (or `kiss3dgen`).
    pub fn parse(s: &str) -> Option<InputKind> {
        match s.trim().to_ascii_lowercase().as_str() {
            "views" => Some(InputKind::Views),
            "zero123pp" | "zero123++" => Some(InputKind::Zero123pp),
            "kiss3d" | "kiss3dgen" => Some(InputKind::Kiss3d),
            _ => None,
        }
    }
}

/// The space grid normal maps are encoded in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum NormalSpace {
    /// Camera space, Lotus / StableNormal convention (x flipped), (n_l + 1)/2.
    Camera,
    /// World space in the render frame (y_t, z_t, x_t), (n + 1)/2.
    World,
}

/// The background colour of grid images.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Background {
    /// Detected from the tile border: white or grey.
    #[default]
    Auto,
    White,
    Grey,
}

/// Where grid masks come from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum MaskSource {
    /// Alpha when an image has a not fully opaque alpha channel, else the background colour.
    #[default]
    Auto,
    Alpha,
    Background,
}

/// How to interpret an item's images (the per-item overrides of a manifest).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputOptions {
    /// Grid normals' space; `None`: camera space (grids; a views folder always has world normals).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub normal_space: Option<NormalSpace>,
    #[serde(default)]
    pub background: Background,
    #[serde(default)]
    pub mask: MaskSource,
}

/// The files of one item.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ItemSource {
    /// A views folder with cameras.json.
    Views { dir: PathBuf },
    /// A zero123++ v1.2 normal grid and, optionally, the RGB grid.
    Zero123pp { normals: PathBuf, rgb: Option<PathBuf> },
    /// A Kiss3DGen bundle image.
    Kiss3d { bundle: PathBuf },
}

impl ItemSource {
    pub fn kind(&self) -> InputKind {
        match self {
            ItemSource::Views { .. } => InputKind::Views,
            ItemSource::Zero123pp { .. } => InputKind::Zero123pp,
            ItemSource::Kiss3d { .. } => InputKind::Kiss3d,
        }
    }

    /// Every file the item reads, sorted (what its hash covers). A views folder contributes its
    /// regular files (not sub-folders).
    pub fn files(&self) -> Result<Vec<PathBuf>> {
        let mut v = match self {
            ItemSource::Views { dir } => {
                let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
                let mut v = Vec::new();
                for e in rd {
                    let p = e.map_err(|e| Error::io(dir, e))?.path();
                    if p.is_file() {
                        v.push(p);
                    }
                }
                v
            }
            ItemSource::Zero123pp { normals, rgb } => std::iter::once(normals.clone()).chain(rgb.clone()).collect(),
            ItemSource::Kiss3d { bundle } => vec![bundle.clone()],
        };
        v.sort();
        Ok(v)
    }
}

/// A decoded item.
pub struct Decoded {
    /// Cameras, world normals (triplane frame), masks and depth (views folders only).
    pub views: FitViews,
    /// One RGB image per view over white, when the item has RGB.
    pub rgb: Option<Vec<Image>>,
    /// Notes for the item's report (unusual tile sizes, missing RGB...).
    pub warnings: Vec<String>,
}

/// Reads and checks one item's inputs. Errors name the file and the problem.
pub fn read_item(src: &ItemSource, opts: &InputOptions) -> Result<Decoded> {
    match src {
        ItemSource::Views { dir } => read_views(dir, opts),
        ItemSource::Zero123pp { normals, rgb } => {
            let n = image::load(normals)?;
            let tiles_n =
                split_grid(&n, 2, 3, normals, "a zero123++ v1.2 grid is 2 columns × 3 rows (640×960 for 320² tiles)")?;
            let mut warnings = Vec::new();
            let tiles_rgb = match rgb {
                Some(p) => {
                    let r = image::load(p)?;
                    if (r.width, r.height) != (n.width, n.height) {
                        return Err(Error::format(
                            p,
                            format!(
                                "{}×{}, but the normal grid {} is {}×{}",
                                r.width,
                                r.height,
                                normals.display(),
                                n.width,
                                n.height
                            ),
                        ));
                    }
                    Some(split_grid(&r, 2, 3, p, "")?)
                }
                None => {
                    warnings.push("no RGB grid: the mesh gets no colours".into());
                    None
                }
            };
            if tiles_n[0].width != 320 {
                warnings.push(format!("{}² tiles (zero123++ v1.2 writes 320²)", tiles_n[0].width));
            }
            let d = decode_tiles(normals, tiles_n, tiles_rgb, &ViewSet::Zero123pp.cameras(), opts, warnings)?;
            Ok(d)
        }
        ItemSource::Kiss3d { bundle } => {
            let b = image::load(bundle)?;
            let mut tiles =
                split_grid(&b, 4, 2, bundle, "a Kiss3DGen bundle is 4 columns × 2 rows (2048×1024 for 512² tiles)")?;
            let normals = tiles.split_off(4);
            let mut warnings = Vec::new();
            if normals[0].width != 512 {
                warnings.push(format!("{}² tiles (Kiss3DGen writes 512²)", normals[0].width));
            }
            decode_tiles(bundle, normals, Some(tiles), &ViewSet::Demo4.cameras(), opts, warnings)
        }
    }
}

fn read_views(dir: &Path, opts: &InputOptions) -> Result<Decoded> {
    if opts.normal_space == Some(NormalSpace::Camera) {
        return Err(Error::format(
            dir,
            "a views folder carries world normals; `normal_space: camera` applies to grids",
        ));
    }
    if !dir.is_dir() {
        return Err(Error::format(dir, "not a folder (a views item is a folder with cameras.json)"));
    }
    let views = FitViews::load(dir)?;
    for v in &views.views {
        // EXR maps can hold NaN or infinity; PNGs cannot.
        let file = dir.join(format!("{}.exr", v.name));
        let bad = |what: &str| Err(Error::format(&file, format!("non-finite values in the {what}")));
        if v.mask.iter().any(|x| !x.is_finite()) {
            return bad("mask");
        }
        if v.normals.iter().flatten().any(|x| !x.is_finite()) {
            return bad("normals");
        }
        if v.depth.as_ref().is_some_and(|d| d.iter().any(|x| !x.is_finite())) {
            return bad("depth");
        }
        if v.mask.iter().all(|&m| m < 0.5) {
            return Err(Error::format(dir.join(&v.name), "the mask is empty (no foreground)"));
        }
    }
    let mut warnings = Vec::new();
    let entries = crate::io::views::read_cameras(dir.join("cameras.json"))?;
    let has_rgb = entries.iter().all(|e| dir.join(format!("{}_rgb.png", e.name)).is_file());
    let rgb = if has_rgb {
        let imgs = read_images(dir, &entries, "rgb")?;
        if imgs[0].width as u32 != views.res {
            return Err(Error::format(
                dir.join(format!("{}_rgb.png", entries[0].name)),
                format!("{}² but the normal maps are {}²", imgs[0].width, views.res),
            ));
        }
        Some(imgs)
    } else {
        warnings.push("no NAME_rgb.png for every view: the mesh gets no colours".into());
        None
    };
    Ok(Decoded { views, rgb, warnings })
}

/// Cuts `img` into `cols`×`rows` square tiles, row-major; `expect` says what the grid should be.
pub fn split_grid(img: &Image, cols: usize, rows: usize, path: &Path, expect: &str) -> Result<Vec<Image>> {
    let (w, h) = (img.width, img.height);
    let t = w / cols;
    if t == 0 || w % cols != 0 || h % rows != 0 || h / rows != t {
        return Err(Error::format(
            path,
            format!(
                "{w}×{h} is not a grid of {cols}×{rows} square tiles{}{expect}",
                if expect.is_empty() { "" } else { ": " }
            ),
        ));
    }
    if img.data.iter().any(|v| !v.is_finite()) {
        return Err(Error::format(path, "non-finite pixel values"));
    }
    let c = img.channels;
    let mut out = Vec::with_capacity(cols * rows);
    for r in 0..rows {
        for col in 0..cols {
            let mut data = Vec::with_capacity(t * t * c);
            for y in 0..t {
                let o = ((r * t + y) * w + col * t) * c;
                data.extend_from_slice(&img.data[o..o + t * c]);
            }
            out.push(Image { width: t, height: t, channels: c, data });
        }
    }
    Ok(out)
}

/// Whether `img` has an alpha channel that is not everywhere opaque.
fn has_alpha(img: &Image) -> bool {
    matches!(img.channels, 2 | 4) && img.data.chunks_exact(img.channels).any(|p| p[img.channels - 1] < 0.999)
}

fn alpha(img: &Image) -> Vec<f32> {
    img.data.chunks_exact(img.channels).map(|p| p[img.channels - 1].clamp(0.0, 1.0)).collect()
}

/// The RGB of pixel `i` ignoring alpha (grey replicated).
fn rgb_at(img: &Image, i: usize) -> Vec3 {
    let p = &img.data[i * img.channels..(i + 1) * img.channels];
    if img.channels < 3 {
        Vec3::splat(p[0])
    } else {
        Vec3::new(p[0], p[1], p[2])
    }
}

/// The background grey level of a tile: given, or the median border pixel, which must be
/// white or grey.
fn background(tile: &Image, bg: Background, path: &Path, view: usize) -> Result<f32> {
    match bg {
        Background::White => return Ok(1.0),
        Background::Grey => return Ok(0.5),
        Background::Auto => {}
    }
    let t = tile.width;
    let mut border: Vec<f32> = Vec::new();
    for k in 0..t {
        for i in [k, (t - 1) * t + k, k * t, k * t + t - 1] {
            let c = rgb_at(tile, i);
            border.push((c.x + c.y + c.z) / 3.0);
        }
    }
    border.sort_by(f32::total_cmp);
    let m = border[border.len() / 2];
    if m > 0.9 {
        Ok(1.0)
    } else if (0.4..=0.6).contains(&m) {
        Ok(0.5)
    } else {
        Err(Error::format(
            path,
            format!(
                "view {view}: the background (border median {m:.2}) is neither white nor grey; give `background` or an alpha channel"
            ),
        ))
    }
}

/// Mask ramp on the distance to the background colour (module docs).
const MASK_LO: f32 = 0.02;
const MASK_HI: f32 = 0.2;

/// The coverage of each pixel of a normal tile composited over the grey level `bg` (module
/// docs). With c' = 2c − 1 = m·n + (1 − m)·b, b = (2bg − 1)·(1, 1, 1) and n a unit normal:
/// background where c is within `MASK_LO` of the background colour; 1 inside (the pixel and
/// its 8 neighbours differ from it); on the rim, for grey (b = 0) exactly m = |c'|, for white
/// the least-squares m of c' − b = m·(n₀ − b) with n₀ the nearest inside pixel's normal (5×5),
/// else the distance ramp.
fn background_mask(img: &Image, bg: f32) -> Vec<f32> {
    let t = img.width;
    let b = Vec3::splat(2.0 * bg - 1.0);
    let dist: Vec<f32> = (0..t * t).map(|k| (rgb_at(img, k) - Vec3::splat(bg)).abs().max_element()).collect();
    let fg = |x: i64, y: i64| {
        x < 0 || y < 0 || x >= t as i64 || y >= t as i64 || dist[y as usize * t + x as usize] > MASK_LO
    };
    let inside: Vec<bool> = (0..t * t)
        .map(|k| {
            let (x, y) = ((k % t) as i64, (k / t) as i64);
            (-1..=1).all(|dy| (-1..=1).all(|dx| fg(x + dx, y + dy)))
        })
        .collect();
    (0..t * t)
        .map(|k| {
            if dist[k] <= MASK_LO {
                return 0.0;
            }
            if inside[k] {
                return 1.0;
            }
            let c = rgb_at(img, k) * 2.0 - Vec3::ONE;
            if bg == 0.5 {
                return c.length().min(1.0);
            }
            let (x, y) = ((k % t) as i64, (k / t) as i64);
            let mut best: Option<(i64, usize)> = None;
            for dy in -2..=2i64 {
                for dx in -2..=2i64 {
                    let (xx, yy) = (x + dx, y + dy);
                    if xx < 0 || yy < 0 || xx >= t as i64 || yy >= t as i64 {
                        continue;
                    }
                    let j = yy as usize * t + xx as usize;
                    let r = dx * dx + dy * dy;
                    if inside[j] && best.is_none_or(|(r0, _)| r < r0) {
                        best = Some((r, j));
                    }
                }
            }
            match best {
                Some((_, j)) => {
                    let n0 = (rgb_at(img, j) * 2.0 - Vec3::ONE).normalize_or_zero() - b;
                    ((c - b).dot(n0) / n0.length_squared().max(1e-6)).clamp(0.0, 1.0)
                }
                None => ((dist[k] - MASK_LO) / (MASK_HI - MASK_LO)).clamp(0.0, 1.0),
            }
        })
        .collect()
}

fn decode_tiles(
    path: &Path,
    normals: Vec<Image>,
    rgb: Option<Vec<Image>>,
    cams: &[Camera],
    opts: &InputOptions,
    warnings: Vec<String>,
) -> Result<Decoded> {
    let t = normals[0].width;
    let space = opts.normal_space.unwrap_or(NormalSpace::Camera);
    let mut views = Vec::with_capacity(normals.len());
    let mut rgb_out = Vec::new();
    for (i, (n, cam)) in normals.iter().zip(cams).enumerate() {
        let r = rgb.as_ref().map(|r| &r[i]);
        let alpha_src = r.filter(|r| has_alpha(r)).or(Some(n).filter(|n| has_alpha(n)));
        let use_alpha = match opts.mask {
            MaskSource::Alpha => Some(
                alpha_src
                    .ok_or_else(|| Error::format(path, format!("view {i}: `mask: alpha` but no image has alpha")))?,
            ),
            MaskSource::Auto => alpha_src,
            MaskSource::Background => None,
        };
        let bg_n = if has_alpha(n) { 1.0 } else { background(n, opts.background, path, i)? };
        let mask: Vec<f32> = match use_alpha {
            Some(img) => alpha(img),
            None => background_mask(n, bg_n),
        };
        if mask.iter().all(|&m| m < 0.5) {
            return Err(Error::format(path, format!("view {i}: the mask is empty (no foreground found)")));
        }
        let n_alpha = has_alpha(n);
        let world: Vec<[f32; 3]> = (0..t * t)
            .map(|k| {
                let m = mask[k];
                if m < 1e-3 {
                    return [0.0; 3];
                }
                let c = rgb_at(n, k);
                // Straight alpha is not composited; a background-colour mask is.
                let enc = if n_alpha { c } else { (c - Vec3::splat((1.0 - m) * bg_n)) / m };
                let v = enc * 2.0 - Vec3::ONE;
                let w = match space {
                    NormalSpace::Camera => local_to_world_normal(cam, v),
                    NormalSpace::World => render_to_triplane(v),
                };
                w.normalize_or_zero().to_array()
            })
            .collect();
        if let Some(r) = r {
            let bg_r = if has_alpha(r) { 1.0 } else { background(r, opts.background, path, i)? };
            let data = (0..t * t)
                .flat_map(|k| {
                    let m = mask[k];
                    let c = if has_alpha(r) {
                        let a = r.data[k * r.channels + r.channels - 1];
                        rgb_at(r, k) * a + Vec3::splat(1.0 - a)
                    } else {
                        rgb_at(r, k) + Vec3::splat((1.0 - m) * (1.0 - bg_r))
                    };
                    c.clamp(Vec3::ZERO, Vec3::ONE).to_array()
                })
                .collect();
            rgb_out.push(Image { width: t, height: t, channels: 3, data });
        }
        views.push(ViewMaps { name: format!("view_{i:02}"), camera: *cam, normals: world, mask, depth: None });
    }
    Ok(Decoded {
        views: FitViews { dir: path.to_path_buf(), res: t as u32, views, frame_scale: 1.0 },
        rgb: rgb.map(|_| rgb_out),
        warnings,
    })
}

/// The normal maps the network reads (`NormalEncoding::Clean`): render-frame world normals
/// encoded (n + 1)/2 and composited over white with the mask.
pub fn clean_normal_images(views: &FitViews) -> Vec<Image> {
    use crate::render::camera::triplane_to_render;
    let t = views.res as usize;
    views
        .views
        .iter()
        .map(|v| {
            let data = (0..t * t)
                .flat_map(|k| {
                    let m = v.mask[k];
                    let n = (triplane_to_render(Vec3::from_array(v.normals[k])) + Vec3::ONE) * 0.5;
                    (n * m + Vec3::splat(1.0 - m)).to_array()
                })
                .collect();
            Image { width: t, height: t, channels: 3, data }
        })
        .collect()
}
