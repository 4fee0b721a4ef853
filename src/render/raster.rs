//! The compute rasterizer: per pixel the triangle id (+1, 0 = empty), perspective-correct
//! barycentrics and depth, nvdiffrast-style. This is the shared first pass: ground-truth
//! shading (`gt`) and the differentiable renderer build on its output.
//!
//! Method (`glsl/raster.comp`): a setup kernel transforms every triangle to camera space and
//! stores its three edge normals (b×c, c×a, a×b), det(a,b,c) and a pixel bounding box. A
//! per-triangle kernel then loops over the box twice: pass 0 takes `atomicMin` of the z-depth
//! bits (positive floats order like their bit patterns), pass 1 writes the triangle index with
//! `atomicMin` where its depth equals the stored one (ties between coplanar duplicates → the
//! lowest index). Triangles whose box holds more than 256 pixels do not loop on one lane: their
//! 16×16 tiles are counted, scanned (`ops::scan`) and run as one work group per tile with one
//! invocation per pixel (an indirect dispatch; no count is read back). A per-pixel resolve
//! recomputes the barycentrics of the winning triangle.
//!
//! Conventions: pixel centres at +0.5, row 0 at the top (as `Camera::ray`); the pixel ray is
//! `d = ((x+.5)/S − .5)/f, (.5 − (y+.5)/S)/f, −1)` in camera space; both triangle
//! orientations are rasterized; pixels exactly on a shared edge go to exactly one triangle (a
//! top-left rule on the edge's inward normal, exact because the edge functions are computed
//! without FMA contraction); samples nearer than the camera's near plane (0.1) are discarded
//! per pixel, which is exact near-plane clipping. `bary = (u, v, z, dist)`: the hit is
//! `u·v0 + v·v1 + (1−u−v)·v2`, z is the camera-space depth (along −z) and dist the Euclidean
//! distance from the camera centre.

use super::camera::Camera;
use super::texture::pack_materials;
use crate::autodiff::{grad_if, record, Backward};
use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::mesh::Mesh;
use crate::ops::scan::scan;
use crate::ops::scatter::ScatterAcc;
use crate::tensor::{DType, Tensor};
use crate::{Context, Error, Result};

/// Largest raster side (the depth, id and barycentric buffers are 24 bytes a pixel).
pub const MAX_RES: u32 = 8192;

/// Which normal the shading uses (`--normals vertex|face`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum NormalMode {
    /// Geometric face normals (flat).
    Face,
    /// Interpolated vertex normals: the mesh's own, or, when it has none, area-weighted face
    /// normals splatted to vertices (nvdiffrec's `auto_normals`; a degenerate one → +Z).
    Vertex,
}

/// A mesh on the device, in the frame it is rendered in (the triplane frame for `Camera`s).
pub struct GpuMesh {
    pub(crate) ctx: Context,
    pub positions: Tensor,
    pub triangles: Tensor,
    /// [T, 3] unit geometric normals from the winding (zero for degenerate triangles).
    pub face_normals: Tensor,
    pub normals: Option<Tensor>,
    pub uvs: Option<Tensor>,
    pub colors: Option<Tensor>,
    pub triangle_material: Option<Tensor>,
    pub materials: Tensor,
    pub texels: Tensor,
    pub num_vertices: usize,
    pub num_triangles: usize,
}

/// Area-weighted vertex normals (nvdiffrec `auto_normals`).
pub fn auto_normals(mesh: &Mesh) -> Vec<[f32; 3]> {
    mesh.compute_normals()
}

impl GpuMesh {
    /// Uploads positions, triangles and the shading attributes. The mesh must be valid
    /// (`Mesh::validate`); an empty mesh is allowed and renders nothing.
    pub fn upload(ctx: &Context, mesh: &Mesh, normals: NormalMode) -> Result<GpuMesh> {
        let nv = mesh.positions.len();
        let nt = mesh.triangles.len();
        if let Some(t) = mesh.triangles.iter().find(|t| t.iter().any(|&i| i as usize >= nv)) {
            return Err(Error::invalid("GpuMesh::upload", format!("triangle {t:?} indexes past the {nv} vertices")));
        }
        if nv > (u32::MAX / 4) as usize || nt > (u32::MAX / 4) as usize {
            return Err(Error::invalid("GpuMesh::upload", format!("{nv} vertices / {nt} triangles is too many")));
        }
        let flat = |v: &[[f32; 3]]| -> Vec<f32> { v.iter().flatten().copied().collect() };
        let pos = if nv == 0 { vec![0.0; 3] } else { flat(&mesh.positions) };
        let tris: Vec<u32> = if nt == 0 { vec![0; 3] } else { mesh.triangles.iter().flatten().copied().collect() };
        let positions = Tensor::from_f32(ctx, &pos, vec![pos.len() / 3, 3])?;
        let triangles = Tensor::from_u32(ctx, &tris, vec![tris.len() / 3, 3])?;
        let fnrm: Vec<f32> = if nt == 0 {
            vec![0.0; 3]
        } else {
            mesh.triangles
                .iter()
                .flat_map(|t| {
                    let [a, b, c] = t.map(|i| glam::Vec3::from_array(mesh.positions[i as usize]).as_dvec3());
                    let n = (b - a).cross(c - a);
                    let l = n.length();
                    (if l > 0.0 { n / l } else { glam::DVec3::ZERO }).as_vec3().to_array()
                })
                .collect()
        };
        let face_normals = Tensor::from_f32(ctx, &fnrm, vec![fnrm.len() / 3, 3])?;
        let normals = match normals {
            NormalMode::Face => None,
            NormalMode::Vertex if nv == 0 => None,
            NormalMode::Vertex => {
                let n = match &mesh.normals {
                    Some(n) => n.clone(),
                    None => auto_normals(mesh),
                };
                Some(Tensor::from_f32(ctx, &flat(&n), vec![nv, 3])?)
            }
        };
        let uvs = match &mesh.uvs {
            Some(uv) if nv > 0 => {
                let d: Vec<f32> = uv.iter().flatten().copied().collect();
                Some(Tensor::from_f32(ctx, &d, vec![nv, 2])?)
            }
            _ => None,
        };
        let colors = match &mesh.colors {
            Some(c) if nv > 0 => {
                let d: Vec<f32> = c.iter().flatten().copied().collect();
                Some(Tensor::from_f32(ctx, &d, vec![nv, 4])?)
            }
            _ => None,
        };
        let triangle_material = if !mesh.triangle_material.is_empty() && nt > 0 {
            let nm = mesh.materials.len().max(1) as u32;
            if let Some(m) = mesh.triangle_material.iter().find(|&&m| m >= nm) {
                return Err(Error::invalid("GpuMesh::upload", format!("material index {m} past the {nm} materials")));
            }
            Some(Tensor::from_u32(ctx, &mesh.triangle_material, nt)?)
        } else {
            None
        };
        let table = pack_materials(mesh);
        let materials = Tensor::from_f32(ctx, &table.records, table.records.len())?;
        let texels = Tensor::from_u32(ctx, &table.texels, table.texels.len())?;
        Ok(GpuMesh {
            ctx: ctx.clone(),
            positions,
            triangles,
            face_normals,
            normals,
            uvs,
            colors,
            triangle_material,
            materials,
            texels,
            num_vertices: nv,
            num_triangles: nt,
        })
    }

    pub fn ctx(&self) -> &Context {
        &self.ctx
    }
}

/// The rasterizer's output at `res`² pixels.
pub struct Raster {
    pub res: u32,
    /// [res, res] u32: triangle index + 1, 0 where no triangle covers the pixel centre.
    pub ids: Tensor,
    /// [res, res, 4] f32: (u, v, z-depth, Euclidean distance); zeros where empty. Recorded on
    /// the tape of tracked positions: its gradient flows to them (`raster_bwd`).
    pub bary: Tensor,
    /// The rasterized geometry and view (positions detached), for the ops that follow.
    pub positions: Tensor,
    pub triangles: Tensor,
    pub camera: Camera,
}

push_block! {
    /// `Push` of glsl/raster.comp under PASS_SETUP (checked at launch).
    struct SetupPush { pos: u64, tris: u64, setup: u64, tiles: u64, ntri: u32, res: u32, focal: f32, near: f32, w2c: [f32; 12] }
}

push_block! {
    /// `Push` of glsl/raster.comp for the per-triangle passes and the resolve (checked at launch).
    struct TriPush { setup: u64, depth: u64, ids: u64, bary: u64, tiles: u64, counts: u64, ntri: u32, res: u32, focal: f32, pass: u32 }
}

push_block! {
    /// `Push` of glsl/raster.comp under PASS_BWD (checked at launch).
    struct BwdPush { pos: u64, tris: u64, ids: u64, gbary: u64, acc: u64, res: u32, focal: f32, w2c: [f32; 12] }
}

/// Camera-space near plane, as `Camera::projection`.
pub const NEAR: f32 = 0.1;

/// Rows of the 3×4 world-to-camera matrix.
pub(crate) fn w2c_rows(cam: &Camera) -> [f32; 12] {
    let m = cam.w2c();
    let mut r = [0.0; 12];
    for row in 0..3 {
        for col in 0..4 {
            r[row * 4 + col] = m.col(col)[row];
        }
    }
    r
}

/// Rasterizes `mesh` (world = the camera's frame) from `cam` at `res`² pixels.
pub fn rasterize(mesh: &GpuMesh, cam: &Camera, res: u32) -> Result<Raster> {
    raster(&mesh.positions, &mesh.triangles, cam, res)
}

/// Rasterizes triangles [T, 3] u32 over positions [V, 3] f32 (world = the camera's frame) from
/// `cam` at `res`² pixels. Tracked positions record the backward: d(bary) → d(positions),
/// the exact derivative of the resolve's barycentrics, z-depth and distance for the fixed
/// triangle of each pixel (coverage changes are antialiasing's business, `antialias`).
pub fn raster(positions: &Tensor, triangles: &Tensor, cam: &Camera, res: u32) -> Result<Raster> {
    const OP: &str = "rasterize";
    positions.expect_dtype(OP, DType::F32)?;
    triangles.expect_dtype(OP, DType::U32)?;
    let nt = match triangles.shape().dims2(OP)? {
        (t, 3) => t,
        _ => return Err(Error::Shape { op: OP, expected: "[T, 3]".into(), got: triangles.dims().to_vec() }),
    };
    if positions.dims()[1] != 3 {
        return Err(Error::Shape { op: OP, expected: "[V, 3]".into(), got: positions.dims().to_vec() });
    }
    if res == 0 || res > MAX_RES {
        return Err(Error::invalid("rasterize", format!("resolution {res} is outside 1..={MAX_RES}")));
    }
    if !(cam.fov_deg > 0.0 && cam.fov_deg < 180.0) {
        return Err(Error::invalid("rasterize", format!("field of view {}° is outside (0, 180)", cam.fov_deg)));
    }
    let ctx = positions.ctx();
    let npix = res as usize * res as usize;
    let nt = nt as u32;
    let setup = Tensor::empty(ctx, vec![(nt as usize).max(1), 16], DType::F32)?;
    let depth = Tensor::empty(ctx, npix, DType::U32)?;
    let ids = Tensor::empty(ctx, vec![res as usize, res as usize], DType::U32)?;
    let bary = Tensor::empty(ctx, vec![res as usize, res as usize, 4], DType::F32)?;
    ctx.fill(depth.buffer(), f32::INFINITY.to_bits())?;
    ctx.fill(ids.buffer(), u32::MAX)?;
    let focal = cam.focal();
    let tri = TriPush { ntri: nt, res, focal, ..Default::default() };
    if nt > 0 {
        let tiles = ctx.alloc(4 * nt as u64, "raster big-triangle tiles")?;
        let counts = ctx.alloc(32, "raster tile count")?;
        let mut a = Args::new();
        let sp = SetupPush {
            pos: a.read(positions),
            tris: a.read(triangles),
            setup: a.write(&setup),
            tiles: a.write(&tiles),
            ntri: nt,
            res,
            focal,
            near: NEAR,
            w2c: w2c_rows(cam),
        };
        ctx.launch(Shader::RasterSetup, &sp, a.spec(&[64]), grid_1d(nt as u64, 64))?;
        // Big triangles: tile offsets and the dispatch arguments of the tiled pass.
        scan(ctx, &tiles, nt as u64, &counts, 0, None)?;
        let mut a = Args::new();
        let ap = TriPush { counts: a.write(&counts), ..tri };
        ctx.launch(Shader::RasterArgs, &ap, a.spec(&[64]), [1, 1, 1])?;
        for pass in 0..2 {
            // Pass 0: atomicMin of the depth bits; pass 1: the triangle index where its depth
            // equals the stored one. Small triangles loop over their box, big ones are tiled.
            let mut a = Args::new();
            let tp = TriPush {
                setup: a.read(&setup),
                depth: if pass == 0 { a.write(&depth) } else { a.read(&depth) },
                ids: if pass == 1 { a.write(&ids) } else { 0 },
                pass,
                ..tri
            };
            ctx.launch(Shader::RasterTri, &tp, a.spec(&[64]), grid_1d(nt as u64, 64))?;
            let mut a = Args::new();
            let tp = TriPush {
                setup: a.read(&setup),
                depth: if pass == 0 { a.write(&depth) } else { a.read(&depth) },
                ids: if pass == 1 { a.write(&ids) } else { 0 },
                tiles: a.read(&tiles),
                counts: a.read(&counts),
                pass,
                ..tri
            };
            ctx.launch_indirect(Shader::RasterBig, &tp, a.spec(&[256]), &counts, 16)?;
        }
    }
    let mut a = Args::new();
    let tp = TriPush { setup: a.read(&setup), ids: a.write(&ids), bary: a.write(&bary), pass: 2, ..tri };
    ctx.launch(Shader::RasterResolve, &tp, a.spec(&[256]), grid_1d(npix as u64, 256))?;
    let (pos, tris, camera) = (positions.detach(), triangles.clone(), *cam);
    let saved = (pos.clone(), ids.clone());
    let bary = record(&[positions], bary, || {
        Box::new(RasterBwd { positions: saved.0, triangles: tris.clone(), ids: saved.1, camera, res })
    });
    Ok(Raster { res, ids, bary, positions: pos, triangles: tris, camera })
}

/// d(bary) [res, res, 4] → d(positions) [V, 3] (glsl/raster.comp PASS_BWD; scatter by
/// `ops::scatter`, deterministic by default).
struct RasterBwd {
    positions: Tensor,
    triangles: Tensor,
    ids: Tensor,
    camera: Camera,
    res: u32,
}

impl RasterBwd {
    fn grad(&self, gbary: &Tensor) -> Result<Tensor> {
        let r = self.res as usize;
        gbary.expect_dtype("raster_bwd", DType::F32)?;
        gbary.expect_shape("raster_bwd", &[r, r, 4])?;
        let ctx = self.positions.ctx();
        let nv = self.positions.dims()[0];
        let acc = ScatterAcc::new(ctx, 3 * nv, "raster_bwd d positions")?;
        let mut a = Args::new();
        let p = BwdPush {
            pos: a.read(&self.positions),
            tris: a.read(&self.triangles),
            ids: a.read(&self.ids),
            gbary: a.read(gbary),
            acc: a.write(&acc),
            res: self.res,
            focal: self.camera.focal(),
            w2c: w2c_rows(&self.camera),
        };
        let shader = acc.pick(Shader::RasterBwd, Shader::RasterBwdNative, Shader::RasterBwdCas);
        ctx.launch(shader, &p, a.spec(&[256]), grid_1d((r * r) as u64, 256))?;
        acc.finish([nv, 3])
    }
}

impl Backward for RasterBwd {
    fn backward(&self, gy: &Tensor, needs: &[bool]) -> Result<Vec<Option<Tensor>>> {
        Ok(vec![grad_if(needs[0], || self.grad(gy))?])
    }
    fn name(&self) -> &'static str {
        "rasterize"
    }
}
