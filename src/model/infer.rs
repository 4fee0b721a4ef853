//! Inference (§1, §4.3, §6): normal maps + cameras → triplane → SDF on the (N+1)³ grid (fused
//! sampling + MLP) → dual marching cubes → mesh in the triplane frame; RGB images → texture
//! triplane → `net_rgb` at the mesh vertices → vertex colours. Export with
//! `Mesh::from_triplane_frame` (Y-up, §2.6).

use super::heads::{Head, PackedHead};
use super::preprocess::{demo_preprocess, resize_bilinear, NormalEncoding};
use super::{triplane, vit, Weights};
use crate::geometry::flexicubes::{extract, Method};
use crate::io::image::Image;
use crate::mesh::Mesh;
use crate::render::camera::Camera;
use crate::tensor::Tensor;
use crate::{Context, Error, Result};
use std::time::Instant;

const OP: &str = "reconstruct";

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
            CameraInput::Embedding(e) => Camera::from_embedding(e),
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

/// Per point: base colour (sRGB-encoded, [0, 1]) and (metallic, roughness).
pub type TextureFields = (Vec<[f32; 3]>, Vec<[f32; 2]>);

/// The texture model's fields at arbitrary points (triplane frame, the views' frame as for
/// `vertex_colors`): `net_rgb` clamped to [0, 1] and `net_material` (metallic, roughness).
pub fn texture_fields(
    ctx: &Context,
    w: &Weights,
    rgb: &[Image],
    cameras: &[CameraInput],
    points: &[[f32; 3]],
    stages: &mut Vec<StageTime>,
) -> Result<TextureFields> {
    check_inputs(rgb, cameras)?;
    let planes = forward_planes(ctx, w, rgb, cameras, stages)?;
    if points.is_empty() {
        return Ok((Vec::new(), Vec::new()));
    }
    let t0 = Instant::now();
    let pts: Vec<f32> = points.iter().flatten().copied().collect();
    let pts = Tensor::from_f32(ctx, &pts, [points.len(), 3])?;
    let col = PackedHead::new(w, Head::Rgb)?.query(&planes, &pts)?.to_vec_f32()?;
    let mat = PackedHead::new(w, Head::Material)?.query(&planes, &pts)?.to_vec_f32()?;
    stages.push(StageTime { stage: "texture fields", seconds: t0.elapsed().as_secs_f64(), flops: 0 });
    Ok((
        col.chunks_exact(3).map(|c| [c[0].clamp(0.0, 1.0), c[1].clamp(0.0, 1.0), c[2].clamp(0.0, 1.0)]).collect(),
        mat.chunks_exact(2).map(|m| [m[0].clamp(0.0, 1.0), m[1].clamp(0.0, 1.0)]).collect(),
    ))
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
