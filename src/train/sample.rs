//! Training samples drawn on the fly from an object's normalised mesh: a random similarity
//! (scale and translation, so the model sees objects that do not fill the [−1, 1] box as well as
//! the paper's normalisation), random input and supervision cameras (DiMeR's ranges), the input
//! maps rendered at the model's input size, the supervision maps at their own size and the GT
//! SDF grid of the moved mesh. Everything is a function of (object, draw seed), so a resumed
//! run sees the same samples as an uninterrupted one.

use super::geometry::{GeometrySample, SupView};
use crate::geometry::{Grid, SdfMesh};
use crate::io::image::Image;
use crate::mesh::Mesh;
use crate::model::vit;
use crate::render::camera::Camera;
use crate::render::diff::Surface;
use crate::render::gt::{render_view, GtOptions, GtView, Pass};
use crate::render::losses::ViewTargets;
use crate::render::raster::{GpuMesh, NormalMode};
use crate::seeded::SplitMix64;
use crate::tensor::Tensor;
use crate::{Context, Error, Result};
use glam::Vec3;

/// Which network a sample feeds: normal maps to the geometry branch, RGB to the texture branch.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Branch {
    #[default]
    Geometry,
    Texture,
}

impl std::str::FromStr for Branch {
    type Err = Error;
    fn from_str(s: &str) -> Result<Branch> {
        match s {
            "geometry" => Ok(Branch::Geometry),
            "texture" => Ok(Branch::Texture),
            _ => Err(Error::invalid("train", format!("branch `{s}`: expected geometry or texture"))),
        }
    }
}

/// How samples are drawn.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DrawOptions {
    /// Input views K.
    pub views: usize,
    /// Supervision views per sample and their size.
    pub sup_views: usize,
    pub sup_res: u32,
    /// Camera-embedding noise U(−a, a) (DiMeR: 0.02).
    pub camera_noise: f32,
    /// Probability that a sample is moved: scale U(`min_scale`, 1) (the longest side then spans
    /// 2·scale), translation U(−`shift`, `shift`) per axis, kept inside [−1, 1]³.
    pub augment: f32,
    pub min_scale: f32,
    pub shift: f32,
}

impl Default for DrawOptions {
    fn default() -> Self {
        DrawOptions {
            views: 4,
            sup_views: 4,
            sup_res: 64,
            camera_noise: 0.02,
            augment: 0.5,
            min_scale: 0.5,
            shift: 0.1,
        }
    }
}

/// A similarity p ↦ s·p + t.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity {
    pub scale: f32,
    pub shift: Vec3,
}

impl Similarity {
    pub const IDENTITY: Similarity = Similarity { scale: 1.0, shift: Vec3::ZERO };

    pub fn is_identity(&self) -> bool {
        *self == Self::IDENTITY
    }

    /// The similarity of draw `seed` (the first numbers of its stream; identity with
    /// probability 1 − `augment`).
    pub fn of_draw(o: &DrawOptions, seed: u64) -> Similarity {
        Similarity::draw(o, &mut SplitMix64::new(seed))
    }

    fn draw(o: &DrawOptions, rng: &mut SplitMix64) -> Similarity {
        if rng.uniform() as f32 >= o.augment {
            return Self::IDENTITY;
        }
        let s = o.min_scale + (1.0 - o.min_scale) * rng.uniform() as f32;
        let room = (1.0 - s).min(o.shift);
        let mut u = || room * (2.0 * rng.uniform() as f32 - 1.0);
        let shift = Vec3::new(u(), u(), u());
        Similarity { scale: s, shift }
    }

    fn apply(&self, mesh: &Mesh) -> Mesh {
        let mut m = mesh.clone();
        for p in m.positions.iter_mut() {
            *p = (Vec3::from_array(*p) * self.scale + self.shift).to_array();
        }
        m
    }
}

/// DiMeR's random training cameras: azimuth U(0, 360), elevation U(−60, 60), radius 4, fov 30°
/// (`ViewSet::Random`'s ranges).
fn random_camera(rng: &mut SplitMix64) -> Camera {
    let az = 360.0 * rng.uniform();
    let el = -60.0 + 120.0 * rng.uniform();
    Camera::orbit(az as f32, el as f32, 4.0, 30.0)
}

/// The supervision maps of a GT view: targets (unit normals, Euclidean distance, mask) and the
/// albedo composited over white.
fn sup_view(ctx: &Context, v: &GtView, what: &str) -> Result<SupView> {
    let n = (v.res * v.res) as usize;
    let normals: Vec<[f32; 3]> = (0..n).map(|i| v.normal_world(i).normalize_or_zero().to_array()).collect();
    let depth: Vec<f32> = (0..n).map(|i| v.distance(i)).collect();
    let mask: Vec<f32> = (0..n).map(|i| v.mask(i)).collect();
    let targets = ViewTargets::new(ctx, v.res, &normals, &depth, &mask, what)?;
    let mut albedo = Vec::with_capacity(3 * n);
    for i in 0..n {
        let m = v.mask(i);
        albedo.extend_from_slice(&(v.albedo(i) * m + Vec3::splat(1.0 - m)).to_array());
    }
    let r = v.res as usize;
    Ok(SupView { camera: v.camera, targets, albedo: Tensor::from_f32(ctx, &albedo, [r, r, 3])? })
}

/// One object as the sampler needs it.
pub struct Source<'a> {
    pub name: &'a str,
    /// Normalised, in the triplane frame.
    pub mesh: &'a Mesh,
    /// The cached GT SDF of the unmoved mesh on the training grid, if any.
    pub sdf: Option<&'a Tensor>,
}

/// The sample of draw `seed` of `src` for `branch`: inputs at `input_res`, the GT SDF on the
/// (N+1)³ grid of extent `grid_scale`. `move_it = false` keeps the paper's normalisation
/// (validation).
#[allow(clippy::too_many_arguments)]
pub fn draw(
    ctx: &Context,
    src: &Source,
    o: &DrawOptions,
    branch: Branch,
    input_res: usize,
    grid_n: usize,
    grid_scale: f32,
    seed: u64,
    move_it: bool,
) -> Result<GeometrySample> {
    if o.views == 0 || o.sup_views == 0 || o.sup_res == 0 {
        return Err(Error::invalid("train", "need at least one input view, one supervision view and a size"));
    }
    let mut rng = SplitMix64::new(seed);
    let sim = if move_it { Similarity::draw(o, &mut rng) } else { Similarity::IDENTITY };
    let mesh = sim.apply(src.mesh);
    let gpu = GpuMesh::upload(ctx, &mesh, NormalMode::Vertex)?;
    let pass = match branch {
        Branch::Geometry => Pass::NormalWorld,
        Branch::Texture => Pass::Lit,
    };
    let mut images = Vec::with_capacity(o.views);
    let mut embs = Vec::with_capacity(o.views);
    for _ in 0..o.views {
        let cam = random_camera(&mut rng);
        let v = render_view(&gpu, &cam, &GtOptions { res: input_res as u32, ss: 2, ambient: 0.25 })?;
        images.push(Image::from_u8(input_res, input_res, 3, &v.rgb8(pass))?.data);
        let mut e = cam.embedding();
        for x in e.iter_mut() {
            *x += o.camera_noise * (2.0 * rng.uniform() as f32 - 1.0);
        }
        embs.push(e);
    }
    let (inputs, cameras) = vit::upload_inputs(ctx, &images, input_res, &embs)?;
    let mut views = Vec::with_capacity(o.sup_views);
    for i in 0..o.sup_views {
        let cam = random_camera(&mut rng);
        let v = render_view(&gpu, &cam, &GtOptions { res: o.sup_res, ss: 2, ambient: 0.25 })?;
        views.push(sup_view(ctx, &v, &format!("{} supervision view {i}", src.name))?);
    }
    let sdf = match src.sdf {
        Some(t) if sim.is_identity() => t.clone(),
        _ => SdfMesh::new(ctx, "train", &mesh)?.grid(&Grid::new(grid_n as u32, grid_scale), false)?.0,
    };
    let flat: Vec<f32> = mesh.positions.iter().flatten().copied().collect();
    let tris: Vec<u32> = mesh.triangles.iter().flatten().copied().collect();
    let positions = Tensor::from_f32(ctx, &flat, [mesh.positions.len(), 3])?;
    let triangles = Tensor::from_u32(ctx, &tris, [mesh.triangles.len(), 3])?;
    Ok(GeometrySample {
        images: inputs,
        cameras,
        sdf,
        grid_n,
        grid_scale,
        views,
        gt: Some(Surface::new(&positions, &triangles)?),
    })
}
