//! The targets of `dimer fit`: a views folder as `dimer render` writes it (cameras.json, and per
//! view `NAME.exr` with raw maps, or the PNGs: `NAME_normal_world.png`, `NAME_mask.png`,
//! optional `NAME_depth.png` with `depth_png_scale`), read into host maps in the triplane frame.

use crate::io::image::{self, load_exr};
use crate::io::views::{ViewEntry, ViewsFile};
use crate::render::camera::{render_to_triplane, Camera};
use crate::render::losses::ViewTargets;
use crate::{Context, Error, Result};
use glam::Vec3;
use std::path::{Path, PathBuf};

/// One view's maps at `res`² pixels (row 0 at the top).
pub struct ViewMaps {
    pub name: String,
    pub camera: Camera,
    /// Unit normals in the triplane frame (0 on the background).
    pub normals: Vec<[f32; 3]>,
    pub mask: Vec<f32>,
    /// Euclidean depth, `None` when the folder has none.
    pub depth: Option<Vec<f32>>,
}

/// All views of a folder.
pub struct FitViews {
    pub dir: PathBuf,
    pub res: u32,
    pub views: Vec<ViewMaps>,
    /// The factor `dimer render --frame fit` scaled the normalised object by (1 without it).
    pub frame_scale: f32,
}

impl FitViews {
    pub fn load(dir: &Path) -> Result<FitViews> {
        let path = dir.join("cameras.json");
        if !path.is_file() {
            return Err(Error::format(&path, "missing: a views folder needs cameras.json (see `dimer render`)"));
        }
        let file = ViewsFile::read(&path)?;
        let entries = file.entries(&path)?;
        let frame_scale = file.frame_scale();
        if !(frame_scale.is_finite() && frame_scale > 0.0) {
            return Err(Error::format(&path, format!("`frame_scale` {frame_scale} is not a positive number")));
        }
        let mut views = Vec::with_capacity(entries.len());
        let mut res = 0u32;
        for (i, e) in entries.iter().enumerate() {
            let depth_scale = file.views[i].depth_png_scale;
            let v = read_view(dir, e, depth_scale)?;
            let r = (v.mask.len() as f64).sqrt() as u32;
            if i == 0 {
                res = r;
            } else if r != res {
                return Err(Error::format(dir.join(&e.name), format!("{r}² pixels, but the first view has {res}²")));
            }
            views.push(v);
        }
        Ok(FitViews { dir: dir.to_path_buf(), res, views, frame_scale })
    }

    /// Whether every view has depth.
    pub fn has_depth(&self) -> bool {
        self.views.iter().all(|v| v.depth.is_some())
    }

    /// The targets at `res`² (the folder's resolution divided by an integer), box-filtered:
    /// mask and depth·mask averaged (depth renormalised by the mask), normals averaged and
    /// renormalised.
    pub fn targets(&self, ctx: &Context, res: u32) -> Result<Vec<ViewTargets>> {
        if res == 0 || self.res % res != 0 {
            return Err(Error::invalid("fit", format!("render size {res} does not divide the views' {}", self.res)));
        }
        let k = (self.res / res) as usize;
        let (src, dst) = (self.res as usize, res as usize);
        self.views
            .iter()
            .map(|v| {
                let mut n = vec![[0f32; 3]; dst * dst];
                let mut m = vec![0f32; dst * dst];
                let mut d = vec![0f32; dst * dst];
                for y in 0..dst {
                    for x in 0..dst {
                        let (mut ns, mut ms, mut ds) = (Vec3::ZERO, 0.0, 0.0);
                        for yy in 0..k {
                            for xx in 0..k {
                                let i = (y * k + yy) * src + x * k + xx;
                                let w = v.mask[i];
                                ns += Vec3::from_array(v.normals[i]) * w;
                                ms += w;
                                ds += v.depth.as_ref().map_or(0.0, |dd| dd[i] * w);
                            }
                        }
                        let o = y * dst + x;
                        m[o] = ms / (k * k) as f32;
                        n[o] = ns.normalize_or_zero().to_array();
                        d[o] = if ms > 0.0 { ds / ms } else { 0.0 };
                    }
                }
                ViewTargets::new(ctx, res, &n, &d, &m, &v.name)
            })
            .collect()
    }
}

fn read_view(dir: &Path, e: &ViewEntry, depth_scale: Option<f32>) -> Result<ViewMaps> {
    let camera = Camera::from_embedding(&e.embedding);
    let exr = dir.join(format!("{}.exr", e.name));
    if exr.is_file() {
        let (img, names) = load_exr(&exr)?;
        let ch = |n: &str| -> Result<usize> {
            names.iter().position(|x| x == n).ok_or_else(|| Error::format(&exr, format!("no `{n}` channel")))
        };
        if img.width != img.height {
            return Err(Error::format(&exr, format!("{}×{} is not square", img.width, img.height)));
        }
        let (cm, cx, cy, cz) = (ch("mask")?, ch("normal_world.X")?, ch("normal_world.Y")?, ch("normal_world.Z")?);
        let cd = names.iter().position(|x| x == "depth");
        let n = img.width * img.height;
        let px = |i: usize, c: usize| img.data[i * img.channels + c];
        let normals = (0..n)
            .map(|i| render_to_triplane(Vec3::new(px(i, cx), px(i, cy), px(i, cz))).normalize_or_zero().to_array())
            .collect();
        let mask = (0..n).map(|i| px(i, cm).clamp(0.0, 1.0)).collect();
        let depth = cd.map(|c| (0..n).map(|i| px(i, c)).collect());
        return Ok(ViewMaps { name: e.name.clone(), camera, normals, mask, depth });
    }
    // PNGs: normals composited over white with the mask.
    let np = dir.join(format!("{}_normal_world.png", e.name));
    let mp = dir.join(format!("{}_mask.png", e.name));
    for p in [&np, &mp] {
        if !p.is_file() {
            return Err(Error::format(
                p,
                format!("missing (view `{}` has neither {}.exr nor this PNG)", e.name, e.name),
            ));
        }
    }
    let nimg = image::load(&np)?.to_rgb();
    let mimg = image::load(&mp)?.to_gray();
    if (nimg.width, nimg.height) != (mimg.width, mimg.height) || nimg.width != nimg.height {
        return Err(Error::format(
            &mp,
            format!("{}×{} mask for a {}×{} normal map", mimg.width, mimg.height, nimg.width, nimg.height),
        ));
    }
    let n = nimg.width * nimg.height;
    let mask: Vec<f32> = mimg.data.iter().map(|v| v.clamp(0.0, 1.0)).collect();
    let normals = (0..n)
        .map(|i| {
            let m = mask[i];
            if m < 1e-3 {
                return [0.0; 3];
            }
            let c = Vec3::from_slice(nimg.pixel(i % nimg.width, i / nimg.width));
            let enc = (c - Vec3::splat(1.0 - m)) / m;
            render_to_triplane(enc * 2.0 - Vec3::ONE).normalize_or_zero().to_array()
        })
        .collect();
    let dp = dir.join(format!("{}_depth.png", e.name));
    let depth = match (dp.is_file(), depth_scale) {
        (true, Some(s)) => {
            let d = image::load(&dp)?;
            if d.width * d.height != n {
                return Err(Error::format(&dp, "depth size differs from the mask's"));
            }
            // Image::from_u16 maps to [0, 1] as v / 65535: back to the stored integer times scale.
            Some(d.to_gray().data.iter().map(|v| (v * 65535.0).round() * s).collect())
        }
        _ => None,
    };
    Ok(ViewMaps { name: e.name.clone(), camera, normals, mask, depth })
}
