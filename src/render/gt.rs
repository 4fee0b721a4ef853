//! Ground-truth renders, as DiMeR's training/visualisation renders (docs/architecture.md §4.3,
//! §5.1): world-space and local (Lotus) normal maps, depth (Euclidean distance and z-depth), an
//! antialiased mask, unlit albedo and a simple lit image, composited over a white background.
//!
//! Pipeline per view: `rasterize` at `res·ss` (the shared first pass) → `glsl/gt_shade.comp`
//! shades every sample and box-filters each `ss×ss` block to one output pixel. Antialiasing is
//! plain supersampling: the mask is the covered fraction of the ss² samples; colours and
//! normals are averaged over the covered samples and composited over white with that mask
//! (`mask·value + (1 − mask)·1`), as nvdiffrast's antialias + `lerp(background, ·, mask)`.
//! Depth is averaged over covered samples too (foreground only, 0 on the background).
//!
//! Frames: the mesh and cameras are in the triplane frame (Z-up, `Camera`). World normal maps
//! are written in the official render frame `(y_t, z_t, x_t)` encoded `(n + 1)/2`, as DiMeR's
//! `gb_normal`; local normals are `n_l = diag(−1,1,1)·R_w2c·n`, encoded `(n_l + 1)/2`. Normals
//! are two-sided: flipped to face the camera. Lit = albedo · (a + (1 − a)·max(n·l, 0)) with a
//! headlight l (towards the camera) and ambient a = `GtOptions::ambient`. Colour is computed in
//! linear space and stored sRGB-encoded in 8-bit images (linear in EXR).

use super::camera::{triplane_to_render, Camera};
use super::raster::{rasterize, w2c_rows, GpuMesh};
use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::io::image::{linear_to_srgb, save_exr, save_png, srgb_to_linear, to_u8, Image, PngDepth};
use crate::io::views::{View, ViewsFile};
use crate::tensor::{DType, Tensor};
use crate::{Error, Result};
use glam::Vec3;
use std::path::{Path, PathBuf};

/// Render settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GtOptions {
    /// Output side in pixels.
    pub res: u32,
    /// Supersampling factor per axis (ss² samples a pixel); 1 disables antialiasing.
    pub ss: u32,
    /// Ambient term of the lit image.
    pub ambient: f32,
}

impl Default for GtOptions {
    fn default() -> Self {
        GtOptions { res: 512, ss: 2, ambient: 0.25 }
    }
}

/// Channels per pixel of `GtView::data` (the layout of glsl/gt_shade.comp).
pub const CHANNELS: usize = 16;

/// One rendered view: float maps, not composited.
#[derive(Clone, Debug)]
pub struct GtView {
    pub camera: Camera,
    pub res: u32,
    /// [res, res, 16]: mask, world normal (triplane frame) ×3, local normal ×3, albedo ×3,
    /// lit ×3, distance, z-depth, covered sample count.
    pub data: Vec<f32>,
}

/// The passes written as images.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pass {
    Lit,
    Albedo,
    NormalWorld,
    NormalLocal,
    Mask,
    Depth,
    ZDepth,
}

impl Pass {
    pub const ALL: [Pass; 7] =
        [Pass::Lit, Pass::Albedo, Pass::NormalWorld, Pass::NormalLocal, Pass::Mask, Pass::Depth, Pass::ZDepth];

    pub fn name(self) -> &'static str {
        match self {
            Pass::Lit => "rgb",
            Pass::Albedo => "albedo",
            Pass::NormalWorld => "normal_world",
            Pass::NormalLocal => "normal_local",
            Pass::Mask => "mask",
            Pass::Depth => "depth",
            Pass::ZDepth => "zdepth",
        }
    }
}

impl GtView {
    fn px(&self, i: usize) -> &[f32] {
        &self.data[i * CHANNELS..(i + 1) * CHANNELS]
    }
    pub fn mask(&self, i: usize) -> f32 {
        self.px(i)[0]
    }
    /// Unit world normal in the triplane frame (zero on the background).
    pub fn normal_world(&self, i: usize) -> Vec3 {
        let p = self.px(i);
        Vec3::new(p[1], p[2], p[3])
    }
    /// World normal in the official render frame (y_t, z_t, x_t).
    pub fn normal_render(&self, i: usize) -> Vec3 {
        triplane_to_render(self.normal_world(i))
    }
    pub fn normal_local(&self, i: usize) -> Vec3 {
        let p = self.px(i);
        Vec3::new(p[4], p[5], p[6])
    }
    pub fn albedo(&self, i: usize) -> Vec3 {
        let p = self.px(i);
        Vec3::new(p[7], p[8], p[9])
    }
    pub fn lit(&self, i: usize) -> Vec3 {
        let p = self.px(i);
        Vec3::new(p[10], p[11], p[12])
    }
    pub fn distance(&self, i: usize) -> f32 {
        self.px(i)[13]
    }
    pub fn zdepth(&self, i: usize) -> f32 {
        self.px(i)[14]
    }

    /// The composited 8-bit RGB image of a colour or normal pass (white background), or the
    /// mask replicated to RGB; depth passes give a visualisation (near bright, far dark).
    pub fn rgb8(&self, pass: Pass) -> Vec<u8> {
        let n = (self.res * self.res) as usize;
        let mut out = Vec::with_capacity(n * 3);
        let (lo, hi) = self.depth_range(pass);
        for i in 0..n {
            let m = self.mask(i);
            let v: Vec3 = match pass {
                Pass::Lit => self.lit(i).to_array().map(linear_to_srgb).into(),
                Pass::Albedo => self.albedo(i).to_array().map(linear_to_srgb).into(),
                Pass::NormalWorld => (self.normal_render(i) + Vec3::ONE) * 0.5,
                Pass::NormalLocal => (self.normal_local(i) + Vec3::ONE) * 0.5,
                Pass::Mask => Vec3::ONE,
                Pass::Depth | Pass::ZDepth => {
                    let d = if pass == Pass::Depth { self.distance(i) } else { self.zdepth(i) };
                    let t = if hi > lo { ((d - lo) / (hi - lo)).clamp(0.0, 1.0) } else { 0.0 };
                    Vec3::splat(0.9 - 0.8 * t)
                }
            };
            let c = if pass == Pass::Mask { Vec3::splat(m) } else { v * m + Vec3::splat(1.0 - m) };
            out.extend_from_slice(&[to_u8(c.x), to_u8(c.y), to_u8(c.z)]);
        }
        out
    }

    fn depth_range(&self, pass: Pass) -> (f32, f32) {
        let n = (self.res * self.res) as usize;
        let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
        for i in 0..n {
            if self.mask(i) > 0.0 {
                let d = if pass == Pass::ZDepth { self.zdepth(i) } else { self.distance(i) };
                lo = lo.min(d);
                hi = hi.max(d);
            }
        }
        (lo, hi)
    }

    /// 16-bit depth (Euclidean distance or z-depth): value = round(depth / scale), 0 on the
    /// background; the scale is 1e-4 (so 6.5535 at most) unless the depth is larger, then
    /// max/65535. Returns (pixels, scale).
    pub fn depth16(&self, pass: Pass) -> (Vec<u16>, f32) {
        let n = (self.res * self.res) as usize;
        let get = |i: usize| if pass == Pass::ZDepth { self.zdepth(i) } else { self.distance(i) };
        let max = (0..n).filter(|&i| self.mask(i) > 0.0).map(get).fold(0.0f32, f32::max);
        let scale = if max <= 6.5535 { 1e-4 } else { max / 65535.0 };
        let px = (0..n)
            .map(|i| if self.mask(i) > 0.0 { (get(i) / scale).round().clamp(1.0, 65535.0) as u16 } else { 0 })
            .collect();
        (px, scale)
    }
}

push_block! {
    /// Mirrors `Push` in glsl/gt_shade.comp (checked at launch).
    struct ShadePush {
        ids: u64,
        bary: u64,
        fnrm: u64,
        tris: u64,
        nrm: u64,
        uv: u64,
        col: u64,
        tmat: u64,
        mats: u64,
        texels: u64,
        cam: u64,
        out_: u64,
        res: u32,
        ss: u32,
        flags: u32,
        ambient: f32,
    }
}

/// Renders one view of `mesh` (triplane frame) from `cam`.
pub fn render_view(mesh: &GpuMesh, cam: &Camera, opts: &GtOptions) -> Result<GtView> {
    if opts.ss == 0 || opts.ss > 8 {
        return Err(Error::invalid("render_view", format!("supersampling {} is outside 1..=8", opts.ss)));
    }
    if opts.res == 0 {
        return Err(Error::invalid("render_view", "resolution 0"));
    }
    let s = opts.res.checked_mul(opts.ss).ok_or_else(|| Error::invalid("render_view", "resolution overflow"))?;
    let raster = rasterize(mesh, cam, s)?;
    let ctx = mesh.ctx();
    let mut camv = w2c_rows(cam).to_vec();
    camv.extend_from_slice(&cam.position().to_array());
    camv.push(cam.focal());
    camv.extend((0..256).map(|b| srgb_to_linear(b as f32 / 255.0)));
    for row in 0..3 {
        for col in 0..3 {
            camv.push(cam.c2w.col(col)[row]);
        }
    }
    let camt = Tensor::from_f32(ctx, &camv, camv.len())?;
    let npix = opts.res as usize * opts.res as usize;
    let out = Tensor::empty(ctx, vec![npix, CHANNELS], DType::F32)?;
    // Optional attributes: bit 1 normals, 2 uvs, 4 colours, 8 per-triangle materials.
    let flags = 16
        | mesh.normals.is_some() as u32
        | (mesh.uvs.is_some() as u32) << 1
        | (mesh.colors.is_some() as u32) << 2
        | (mesh.triangle_material.is_some() as u32) << 3;
    let mut a = Args::new();
    let p = ShadePush {
        ids: a.read(&raster.ids),
        bary: a.read(&raster.bary),
        fnrm: a.read(&mesh.face_normals),
        tris: a.read(&mesh.triangles),
        nrm: a.read_opt(mesh.normals.as_ref()),
        uv: a.read_opt(mesh.uvs.as_ref()),
        col: a.read_opt(mesh.colors.as_ref()),
        tmat: a.read_opt(mesh.triangle_material.as_ref()),
        mats: a.read(&mesh.materials),
        texels: a.read(&mesh.texels),
        cam: a.read(&camt),
        out_: a.write(&out),
        res: opts.res,
        ss: opts.ss,
        flags,
        ambient: opts.ambient,
    };
    ctx.launch(Shader::GtShade, &p, a.spec(&[64]), grid_1d(npix as u64, 64))?;
    let data = out.to_vec_f32()?;
    Ok(GtView { camera: *cam, res: opts.res, data })
}

/// Writes one float32 EXR with every map of the view as a named channel: `mask`,
/// `normal_world.{X,Y,Z}` (render frame, raw [−1,1]), `normal_local.{X,Y,Z}`, `albedo.{R,G,B}`
/// and `rgb.{R,G,B}` (linear, not composited), `depth` (Euclidean) and `zdepth`; 0 on the
/// background.
pub fn write_exr(path: &Path, v: &GtView) -> Result<()> {
    let n = (v.res * v.res) as usize;
    let maps: [(&str, &dyn Fn(usize) -> f32); 15] = [
        ("mask", &|i| v.mask(i)),
        ("normal_world.X", &|i| v.normal_render(i).x),
        ("normal_world.Y", &|i| v.normal_render(i).y),
        ("normal_world.Z", &|i| v.normal_render(i).z),
        ("normal_local.X", &|i| v.normal_local(i).x),
        ("normal_local.Y", &|i| v.normal_local(i).y),
        ("normal_local.Z", &|i| v.normal_local(i).z),
        ("albedo.R", &|i| v.albedo(i).x),
        ("albedo.G", &|i| v.albedo(i).y),
        ("albedo.B", &|i| v.albedo(i).z),
        ("rgb.R", &|i| v.lit(i).x),
        ("rgb.G", &|i| v.lit(i).y),
        ("rgb.B", &|i| v.lit(i).z),
        ("depth", &|i| v.distance(i)),
        ("zdepth", &|i| v.zdepth(i)),
    ];
    let data = (0..n).flat_map(|i| maps.iter().map(move |(_, f)| f(i))).collect();
    let img = Image::new(v.res as usize, v.res as usize, maps.len(), data)?;
    let names: Vec<&str> = maps.iter().map(|(name, _)| *name).collect();
    save_exr(path, &img, &names)
}

/// The contact sheet: one row per view, one column per pass (rgb, albedo, normal_world,
/// normal_local, mask, depth), each tile box-downsampled to at most `tile` pixels, 4-px gaps.
pub fn contact_sheet(views: &[GtView], tile: u32) -> (u32, u32, Vec<u8>) {
    let cols = [Pass::Lit, Pass::Albedo, Pass::NormalWorld, Pass::NormalLocal, Pass::Mask, Pass::Depth];
    let res = views.first().map_or(1, |v| v.res);
    let f = res.div_ceil(tile.max(1)).max(1);
    let t = res / f;
    let gap = 4u32;
    let w = cols.len() as u32 * (t + gap) + gap;
    let h = views.len() as u32 * (t + gap) + gap;
    let mut img = vec![128u8; (w * h * 3) as usize];
    for (r, v) in views.iter().enumerate() {
        for (c, &pass) in cols.iter().enumerate() {
            let src = v.rgb8(pass);
            let (ox, oy) = (gap + c as u32 * (t + gap), gap + r as u32 * (t + gap));
            for y in 0..t {
                for x in 0..t {
                    let mut acc = [0u32; 3];
                    for sy in 0..f {
                        for sx in 0..f {
                            let i = (((y * f + sy) * res + x * f + sx) * 3) as usize;
                            for k in 0..3 {
                                acc[k] += src[i + k] as u32;
                            }
                        }
                    }
                    let o = (((oy + y) * w + ox + x) * 3) as usize;
                    for k in 0..3 {
                        img[o + k] = ((acc[k] + f * f / 2) / (f * f)) as u8;
                    }
                }
            }
        }
    }
    (w, h, img)
}

/// A matrix as row-major rows, the views file's layout.
fn rows(m: glam::Mat4) -> [[f32; 4]; 4] {
    m.transpose().to_cols_array_2d()
}

/// What `write_views` records about how the mesh was prepared (goes into cameras.json).
#[derive(Clone, Debug, Default)]
pub struct Provenance {
    pub mesh: String,
    pub transform: String,
    pub normalize_center: Option<[f32; 3]>,
    pub normalize_scale: Option<f32>,
    /// `--frame fit`'s factor (`None`: `--frame box`, not written).
    pub frame_scale: Option<f32>,
}

/// How `dimer render` frames the object (`--frame`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Frame {
    /// As prepared (normalised to [−1, 1] along its longest side): a view may cut the object.
    #[default]
    Box,
    /// Scaled about the origin by [`fit_scale`], so every view shows the whole object.
    Fit,
}

/// `--frame fit` keeps this fraction of each view's half-angle free.
pub const FRAME_MARGIN: f32 = 0.05;

/// The largest factor s ≤ 1 for which the bounding sphere about the origin of `positions`
/// (radius max ‖p‖), scaled by s, lies inside every camera's frustum shrunk by [`FRAME_MARGIN`]
/// (`Camera::inscribed_radius`). 1 for an empty or point-like mesh; an error when the origin is
/// outside a view (no scale fits).
pub fn fit_scale(cams: &[Camera], positions: &[[f32; 3]]) -> Result<f32> {
    let r = positions.iter().map(|p| glam::Vec3::from(*p).length()).fold(0.0f32, f32::max);
    let fit = cams.iter().map(|c| c.inscribed_radius(FRAME_MARGIN)).fold(f32::INFINITY, f32::min);
    if fit <= 0.0 {
        return Err(Error::invalid("render --frame fit", "the origin is not inside every view, no scale fits"));
    }
    Ok(if r > 0.0 { (fit / r).min(1.0) } else { 1.0 })
}

/// Writes every view's files into `dir` (created if needed), `cameras.json` and
/// `contact_sheet.png`. Per view `i`: `view_{i:02}_{rgb,albedo,normal_world,normal_local}.png`
/// (8-bit RGB, white background), `view_{i:02}_mask.png` (8-bit grey), `view_{i:02}_{depth,
/// zdepth}.png` (16-bit grey, see `GtView::depth16`) and `view_{i:02}.exr`. Returns the paths.
pub fn write_views(dir: &Path, views: &[GtView], opts: &GtOptions, prov: &Provenance) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let mut written = Vec::new();
    let mut file = ViewsFile::new(prov.mesh.clone(), prov.transform.clone());
    file.normalize_center = prov.normalize_center;
    file.normalize_scale = prov.normalize_scale;
    file.frame_scale = prov.frame_scale;
    file.resolution = Some(opts.res);
    file.supersampling = Some(opts.ss);
    for (i, v) in views.iter().enumerate() {
        let n = v.res as usize;
        let stem = format!("view_{i:02}");
        for pass in [Pass::Lit, Pass::Albedo, Pass::NormalWorld, Pass::NormalLocal] {
            let p = dir.join(format!("{stem}_{}.png", pass.name()));
            save_png(&p, &Image::from_u8(n, n, 3, &v.rgb8(pass))?, PngDepth::Eight)?;
            written.push(p);
        }
        let mask = Image::new(n, n, 1, (0..n * n).map(|k| v.mask(k)).collect())?;
        let p = dir.join(format!("{stem}_mask.png"));
        save_png(&p, &mask, PngDepth::Eight)?;
        written.push(p);
        let mut scales = Vec::new();
        for pass in [Pass::Depth, Pass::ZDepth] {
            let (d, scale) = v.depth16(pass);
            let p = dir.join(format!("{stem}_{}.png", pass.name()));
            save_png(&p, &Image::from_u16(n, n, 1, &d)?, PngDepth::Sixteen)?;
            written.push(p);
            scales.push(scale);
        }
        let p = dir.join(format!("{stem}.exr"));
        write_exr(&p, v)?;
        written.push(p);
        let c = &v.camera;
        file.views.push(View {
            index: Some(i),
            name: Some(stem),
            azimuth_deg: Some(c.azimuth_deg),
            elevation_deg: Some(c.elevation_deg),
            radius: Some(c.radius),
            fov_deg: Some(c.fov_deg),
            embedding: c.embedding().to_vec(),
            c2w: Some(rows(c.c2w)),
            w2c: Some(rows(c.w2c())),
            projection: Some(rows(c.projection())),
            depth_png_scale: Some(scales[0]),
            zdepth_png_scale: Some(scales[1]),
        });
    }
    let p = dir.join("cameras.json");
    file.write(&p)?;
    written.push(p);
    let (w, h, sheet) = contact_sheet(views, 256);
    let p = dir.join("contact_sheet.png");
    save_png(&p, &Image::from_u8(w as usize, h as usize, 3, &sheet)?, PngDepth::Eight)?;
    written.push(p);
    Ok(written)
}
