//! Inference (§1, §4.3, §6): normal maps + cameras → triplane → SDF on the (N+1)³ grid (fused
//! sampling + MLP) → dual marching cubes → mesh in the triplane frame; RGB images → texture
//! triplane → `net_rgb` at the mesh vertices → vertex colours. Export with
//! `Mesh::from_triplane_frame` (Y-up, §2.6).

use super::heads::{Head, PackedHead};
use super::{triplane, vit, Weights};
use crate::geometry::flexicubes::{extract, Method};
use crate::io::image::Image;
use crate::mesh::Mesh;
use crate::render::camera::Camera;
use crate::tensor::Tensor;
use crate::{Context, Error, Result};
use glam::{Mat3, Vec3};
use std::time::Instant;

const OP: &str = "reconstruct";

/// PyTorch `F.interpolate(mode='bilinear', align_corners=False, antialias=False)` of every channel:
/// src = (dst + 0.5)·in/out − 0.5, negative src clamped to 0, upper tap clamped to the border.
pub fn resize_bilinear(img: &Image, w: usize, h: usize) -> Image {
    if img.width == w && img.height == h {
        return img.clone();
    }
    let coord = |o: usize, n_in: usize, n_out: usize| -> (usize, usize, f32) {
        let s = ((o as f32 + 0.5) * (n_in as f32 / n_out as f32) - 0.5).max(0.0);
        let i0 = (s.floor() as usize).min(n_in - 1);
        let i1 = (i0 + 1).min(n_in - 1);
        (i0, i1, s - i0 as f32)
    };
    let c = img.channels;
    let mut data = Vec::with_capacity(w * h * c);
    for oy in 0..h {
        let (y0, y1, ly) = coord(oy, img.height, h);
        for ox in 0..w {
            let (x0, x1, lx) = coord(ox, img.width, w);
            let (a, b, cc, d) = (img.pixel(x0, y0), img.pixel(x1, y0), img.pixel(x0, y1), img.pixel(x1, y1));
            for ch in 0..c {
                let top = (1.0 - lx) * a[ch] + lx * b[ch];
                let bot = (1.0 - lx) * cc[ch] + lx * d[ch];
                data.push((1.0 - ly) * top + ly * bot);
            }
        }
    }
    Image { width: w, height: h, channels: c, data }
}

/// How the normal maps given to `reconstruct_geometry` are encoded (§4.3).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormalEncoding {
    /// World normals in the render frame, (n + 1)/2, white background: what `dimer render`
    /// writes as `view_NN_normal_world.png`. Only resized to `input_res`.
    Clean,
    /// The official demo's preprocessing of the Lotus/Kiss3DGen *local* maps ((n_l + 1)/2,
    /// `view_NN_normal_local.png`), exactly as `DiMeR_reconstruct` does it, [0,1] values
    /// rotated without decoding: G = F·R_id·R_i⁻¹·L, G /= ‖G‖, G = G·fg + (1 − fg), pad 50 px
    /// (scaled by H/512 for other sizes) with 1.0, bilinear resize to `input_res`, clamp [0, 1].
    DemoExact,
}

impl NormalEncoding {
    pub fn parse(s: &str) -> Option<NormalEncoding> {
        match s {
            "clean" => Some(NormalEncoding::Clean),
            "demo" | "demo-exact" => Some(NormalEncoding::DemoExact),
            _ => None,
        }
    }
}

/// The per-view matrix of the demo's local→global rotation, F·R_id·R_i⁻¹ with F = diag(−1,1,1),
/// R_id = [[0,0,1],[0,1,0],[−1,0,0]] and R_i the demo's "blender" w2c. §4.3 establishes that this
/// product maps a decoded local normal n_l = diag(−1,1,1)·R_w2c·n to the render-frame world
/// normal P·n (P: (x,y,z) ↦ (y,z,x)) for the demo cameras; we use that closed form,
/// M = P·R_c2w·diag(−1,1,1), which is the same matrix for any camera looking at the origin.
pub fn demo_rotation(cam: &Camera) -> Mat3 {
    let p = Mat3::from_cols(Vec3::new(0.0, 0.0, 1.0), Vec3::new(1.0, 0.0, 0.0), Vec3::new(0.0, 1.0, 0.0));
    let f = Mat3::from_diagonal(Vec3::new(-1.0, 1.0, 1.0));
    p * Mat3::from_mat4(cam.c2w) * f
}

/// The demo's preprocessing of one local normal map L ([0,1]-encoded) with its foreground mask
/// (same size, [0, 1]) → the encoder input at `res`².
pub fn demo_preprocess(local: &Image, mask: &[f32], cam: &Camera, res: usize) -> Result<Image> {
    let (w, h) = (local.width, local.height);
    if local.channels != 3 {
        return Err(Error::invalid(
            "demo normal preprocessing",
            format!("the normal map has {} channels, expected 3", local.channels),
        ));
    }
    if mask.len() != w * h {
        return Err(Error::invalid(
            "demo normal preprocessing",
            format!("mask has {} values for a {w}×{h} map", mask.len()),
        ));
    }
    let m = demo_rotation(cam);
    let pad = ((50.0 * h as f64 / 512.0).round() as usize).max(if h >= 11 { 1 } else { 0 });
    let (pw, ph) = (w + 2 * pad, h + 2 * pad);
    let mut padded = vec![1.0f32; pw * ph * 3];
    for y in 0..h {
        for x in 0..w {
            let p = local.pixel(x, y);
            let l = Vec3::new(p[0], p[1], p[2]);
            let g = m * l;
            let len = g.length();
            let g = if len > 0.0 { g / len } else { g };
            let fg = mask[y * w + x];
            let o = ((y + pad) * pw + x + pad) * 3;
            for ch in 0..3 {
                padded[o + ch] = g[ch] * fg + (1.0 - fg);
            }
        }
    }
    let mut out = resize_bilinear(&Image { width: pw, height: ph, channels: 3, data: padded }, res, res);
    for v in &mut out.data {
        *v = v.clamp(0.0, 1.0);
    }
    Ok(out)
}

/// Options of `reconstruct_geometry`.
#[derive(Clone, Debug)]
pub struct ReconstructOptions {
    pub encoding: NormalEncoding,
    /// Cubes per side of the extraction grid (the config's `grid_res` when `None`).
    pub grid_res: Option<usize>,
    /// Foreground masks per view ([H·W] in [0,1]), needed by `DemoExact`.
    pub masks: Option<Vec<Vec<f32>>>,
}

impl Default for ReconstructOptions {
    fn default() -> Self {
        ReconstructOptions { encoding: NormalEncoding::Clean, grid_res: None, masks: None }
    }
}

/// Wall time (after a device sync) and nominal FLOPs of one pipeline stage.
#[derive(Clone, Debug)]
pub struct StageTime {
    pub stage: &'static str,
    pub seconds: f64,
    pub flops: u64,
}

/// What `reconstruct_geometry` returns: the mesh in the triplane frame (Z-up, not yet exported)
/// plus the intermediate tensors for inspection.
pub struct Geometry {
    pub mesh: Mesh,
    /// [3, C, 2R, 2R].
    pub planes: Tensor,
    /// [(N+1)³, 1] SDF values on the grid.
    pub sdf: Tensor,
    pub grid_res: usize,
    pub num_surface_cubes: usize,
    pub stages: Vec<StageTime>,
}

/// A camera as the encoder wants it: a `Camera` or its 16-d embedding.
#[derive(Clone, Copy, Debug)]
pub enum CameraInput {
    Camera(Camera),
    Embedding([f32; 16]),
}

impl CameraInput {
    pub fn embedding(&self) -> [f32; 16] {
        match self {
            CameraInput::Camera(c) => c.embedding(),
            CameraInput::Embedding(e) => *e,
        }
    }
    /// The camera itself: an embedding's c2w rows and focal length rebuilt into a `Camera`.
    pub fn camera(&self) -> Camera {
        match self {
            CameraInput::Camera(c) => *c,
            CameraInput::Embedding(e) => {
                let col = |j: usize| glam::Vec4::new(e[j], e[4 + j], e[8 + j], if j == 3 { 1.0 } else { 0.0 });
                let c2w = glam::Mat4::from_cols(col(0), col(1), col(2), col(3));
                let pos = c2w.w_axis.truncate();
                let fov = (2.0 * (0.5 / e[12] as f64).atan()).to_degrees() as f32;
                let r = pos.length();
                let el = (pos.z / r.max(1e-12)).clamp(-1.0, 1.0).asin().to_degrees();
                let az = pos.y.atan2(pos.x).to_degrees();
                Camera { c2w, fov_deg: fov, azimuth_deg: az, elevation_deg: el, radius: r }
            }
        }
    }
}

fn check_inputs(images: &[Image], cameras: &[CameraInput]) -> Result<()> {
    if images.is_empty() {
        return Err(Error::invalid(OP, "no input views"));
    }
    if images.len() != cameras.len() {
        return Err(Error::invalid(OP, format!("{} images but {} cameras", images.len(), cameras.len())));
    }
    for (i, im) in images.iter().enumerate() {
        if im.channels != 3 || im.width == 0 || im.height == 0 {
            return Err(Error::invalid(
                OP,
                format!("image {i} is {}×{}×{}, expected RGB (3 channels)", im.width, im.height, im.channels),
            ));
        }
    }
    for (i, e) in cameras.iter().enumerate() {
        if e.embedding().iter().any(|v| !v.is_finite()) {
            return Err(Error::invalid(OP, format!("camera {i} has a non-finite embedding value")));
        }
    }
    Ok(())
}

/// Encoder + triplane decoder for prepared inputs (each image already `input_res`², [0, 1]).
pub fn forward_planes(
    ctx: &Context,
    w: &Weights,
    images: &[Image],
    cameras: &[CameraInput],
    stages: &mut Vec<StageTime>,
) -> Result<Tensor> {
    let c = &w.config;
    let res = c.input_res;
    let data: Vec<Vec<f32>> = images.iter().map(|im| resize_bilinear(im, res, res).data).collect();
    let embs: Vec<[f32; 16]> = cameras.iter().map(|c| c.embedding()).collect();
    let t0 = Instant::now();
    let (imgs, cams) = vit::upload_inputs(ctx, &data, res, &embs)?;
    let context = vit::encode(w, &imgs, &cams)?;
    ctx.sync()?;
    stages.push(StageTime {
        stage: "encoder",
        seconds: t0.elapsed().as_secs_f64(),
        flops: vit::flops(c, images.len()),
    });
    let t1 = Instant::now();
    let planes = triplane::planes(w, &context)?;
    ctx.sync()?;
    stages.push(StageTime {
        stage: "triplane",
        seconds: t1.elapsed().as_secs_f64(),
        flops: triplane::flops(c, context.dims()[1]),
    });
    Ok(planes)
}

/// Geometry branch: K normal maps (any size, resized bilinearly to `input_res`) and K cameras
/// → mesh in the triplane frame. Empty (no surface cube) is a valid result.
pub fn reconstruct_geometry(
    ctx: &Context,
    w: &Weights,
    normals: &[Image],
    cameras: &[CameraInput],
    opts: &ReconstructOptions,
) -> Result<Geometry> {
    check_inputs(normals, cameras)?;
    let c = &w.config;
    let prepared: Vec<Image> = match opts.encoding {
        NormalEncoding::Clean => normals.to_vec(),
        NormalEncoding::DemoExact => {
            let masks = opts
                .masks
                .as_ref()
                .ok_or_else(|| Error::invalid(OP, "the demo normal encoding needs a foreground mask per view"))?;
            if masks.len() != normals.len() {
                return Err(Error::invalid(OP, format!("{} masks for {} views", masks.len(), normals.len())));
            }
            normals
                .iter()
                .zip(masks)
                .zip(cameras)
                .map(|((n, m), cam)| demo_preprocess(n, m, &cam.camera(), c.input_res))
                .collect::<Result<_>>()?
        }
    };
    let mut stages = Vec::new();
    let planes = forward_planes(ctx, w, &prepared, cameras, &mut stages)?;
    let n = opts.grid_res.unwrap_or(c.grid_res);
    let t0 = Instant::now();
    let head = PackedHead::new(w, Head::Sdf)?;
    let sdf = head.query_grid(&planes, n, c.grid_scale)?;
    ctx.sync()?;
    let n1 = (n + 1) as u64;
    let per_pt = 2 * (3 * c.triplane_dim * c.mlp_hidden + 2 * c.mlp_hidden * c.mlp_hidden + c.mlp_hidden) as u64;
    stages.push(StageTime { stage: "sdf grid", seconds: t0.elapsed().as_secs_f64(), flops: n1 * n1 * n1 * per_pt });
    let t1 = Instant::now();
    let ex = extract(&sdf, n, c.grid_scale, Method::Dmc)?;
    let mesh = ex.to_mesh()?;
    stages.push(StageTime { stage: "extraction", seconds: t1.elapsed().as_secs_f64(), flops: 0 });
    Ok(Geometry { mesh, planes, sdf, grid_res: n, num_surface_cubes: ex.num_surface_cubes(), stages })
}

/// Texture branch: K RGB images ([0, 1], white background) with the same cameras → `net_rgb`
/// of the texture model at the vertices of `mesh` (triplane frame), clamped to [0, 1].
pub fn vertex_colors(
    ctx: &Context,
    w: &Weights,
    rgb: &[Image],
    cameras: &[CameraInput],
    mesh: &Mesh,
    stages: &mut Vec<StageTime>,
) -> Result<Vec<[f32; 3]>> {
    check_inputs(rgb, cameras)?;
    let planes = forward_planes(ctx, w, rgb, cameras, stages)?;
    if mesh.positions.is_empty() {
        return Ok(Vec::new());
    }
    let t0 = Instant::now();
    let pts: Vec<f32> = mesh.positions.iter().flatten().copied().collect();
    let pts = Tensor::from_f32(ctx, &pts, [mesh.positions.len(), 3])?;
    let col = PackedHead::new(w, Head::Rgb)?.query(&planes, &pts)?.to_vec_f32()?;
    stages.push(StageTime { stage: "vertex colours", seconds: t0.elapsed().as_secs_f64(), flops: 0 });
    Ok(col.chunks_exact(3).map(|c| [c[0].clamp(0.0, 1.0), c[1].clamp(0.0, 1.0), c[2].clamp(0.0, 1.0)]).collect())
}

/// Formats stage times as a table (FLOPs, ms, GFLOP/s).
pub fn stage_report(stages: &[StageTime]) -> String {
    let mut s = format!("{:<16} {:>12} {:>10} {:>9}\n", "stage", "GFLOP", "ms", "GFLOP/s");
    for st in stages {
        let g = st.flops as f64 / 1e9;
        let rate = if st.flops > 0 && st.seconds > 0.0 { format!("{:.2}", g / st.seconds) } else { "-".into() };
        s += &format!("{:<16} {:>12.4} {:>10.2} {:>9}\n", st.stage, g, st.seconds * 1e3, rate);
    }
    s
}
