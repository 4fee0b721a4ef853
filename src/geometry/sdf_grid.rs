//! Ground-truth signed distance of a triangle mesh, at arbitrary points or at the vertices of
//! DiMeR's grid, and its on-disk cache. Two backends ([`SdfBackend`]) compute the same values:
//! `glsl/sdf.comp` on a GPU, and host threads (`sdf_host.rs`) on a CPU device such as lavapipe,
//! where a BVH traversal's scattered loads are ≈ 0.1 G/s.
//!
//! **Magnitude** is the exact unsigned distance to the nearest triangle (f32), found by a
//! nearest-first BVH traversal with box-distance pruning (`bvh.rs`). On the grid, each GPU
//! subgroup (8 lanes on lavapipe: a 2×2×2 block of vertices) walks the BVH once for all its
//! vertices and spreads a leaf's triangles over its lanes, so a triangle is loaded once per
//! packet rather than once per vertex. Each vertex still prunes with its own best distance and
//! takes the minimum of the same point–triangle routine, and every node its own traversal would
//! open is opened, so the values are those of one traversal per vertex (bit for bit on lavapipe;
//! `tests/geometry.rs` checks the grid against the points kernel at N = 37). The host threads
//! run the same routines, seeding each traversal with the distance to the previous vertex's
//! nearest triangle (the minimum is unchanged): bit-identical to the kernel on the 193³ grid of
//! tower_holes.
//!
//! Cost (`cargo bench --bench sdf`, the 193³ grid of the 97K-triangle tower_holes mesh, 2-vCPU
//! VM): host threads 16.5 s; the kernel on lavapipe 62 s idle (107 s loaded; 169 s with one
//! traversal per vertex); libigl 41.6 s in the same run.
//!
//! **Sign** is the generalised winding number w(p) = Σ solid angle / 4π (Jacobson et al. 2013),
//! evaluated through the same BVH as Barill et al. 2018's fast winding number: a node whose
//! enclosing sphere is far (|p − c| > β·r, β = 2) contributes as one dipole, nearer nodes are
//! opened and their triangles' solid angles are summed exactly. A point is **inside** (negative
//! SDF) when |w| > 0.5. What this means on real meshes:
//! * closed, consistently oriented meshes: w is 1 inside and 0 outside, so the sign is exact up
//!   to the far-field approximation. That first-order error is at most ~2e-2 in w (measured on
//!   an open icosphere, where it does not cancel), far from mattering next to the 0.5 cut;
//! * **open meshes** (scans with holes, missing bottoms): w varies smoothly across the hole
//!   instead of jumping, roughly 1 − (solid angle of the hole seen from p)/4π inside. Points
//!   well inside stay inside; points that "see" the hole over about half their sphere (right at
//!   a large hole's mouth) become outside. The distance stays exact either way, so the field is
//!   continuous in magnitude and its zero set closes the hole along the w = 0.5 level set;
//! * an open sheet (a single plane, a disk) has |w| < 0.5 everywhere: it is treated as outside
//!   on both sides (an unsigned distance);
//! * meshes that are inside-out as a whole give w ≈ −1 inside; |w| makes that inside too.
//!   Locally flipped patches lower |w| near them, like a hole does;
//! * nested or overlapping shells add up (w = 2): still inside.
//!
//! Grid vertex (i, j, k) is at ((i/N − 0.5)·scale, (j/N − 0.5)·scale, (k/N − 0.5)·scale), flat
//! index i·(N+1)² + j·(N+1) + k (docs/architecture.md §2.5).

use super::bvh::Bvh;
use super::sdf_host::HostSdf;
use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::mesh::Mesh;
use crate::tensor::{DType, Tensor};
use crate::{Context, Error, Result};
use std::path::Path;

/// DiMeR's SDF grid: `res` cubes per side, `(res+1)³` vertices spanning [−scale/2, scale/2]³.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Grid {
    pub res: u32,
    pub scale: f32,
}

impl Default for Grid {
    /// DiMeR's `grid_res: 192`, `grid_scale: 2.1`.
    fn default() -> Self {
        Grid { res: 192, scale: 2.1 }
    }
}

impl Grid {
    pub fn new(res: u32, scale: f32) -> Self {
        Grid { res, scale }
    }
    /// Vertices per side, N + 1.
    pub fn side(&self) -> usize {
        self.res as usize + 1
    }
    /// (N + 1)³.
    pub fn num_vertices(&self) -> usize {
        self.side().pow(3)
    }
    /// Flat index of vertex (i, j, k).
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (i * self.side() + j) * self.side() + k
    }
    /// Position of vertex (i, j, k), computed as the kernel does (f32).
    pub fn position(&self, i: usize, j: usize, k: usize) -> [f32; 3] {
        [i, j, k].map(|v| (v as f32 / self.res as f32 - 0.5) * self.scale)
    }
    fn check(&self, op: &'static str) -> Result<()> {
        // (N+1)³ must fit a u32 index in the kernel.
        if self.res == 0 || self.res > 1600 {
            return Err(Error::invalid(op, format!("grid resolution {} is outside 1..=1600", self.res)));
        }
        if !(self.scale.is_finite() && self.scale > 0.0) {
            return Err(Error::invalid(op, format!("grid scale {} must be positive and finite", self.scale)));
        }
        Ok(())
    }
}

/// Far-field acceptance ratio of the winding number (libigl's default accuracy scale).
const BETA: f32 = 2.0;
/// Dispatch sizing: the first chunk has `FIRST_CHUNK` work items; later ones are scaled from the
/// measured time of the previous one toward `TARGET_SECS` (at most ×4 per step, within
/// [`MIN_CHUNK`, `MAX_CHUNK`]), so a single dispatch stays well under ~2 s on lavapipe whatever
/// the mesh, while a fast GPU gets few, large dispatches.
const FIRST_CHUNK: u32 = 1 << 12;
const MIN_CHUNK: u32 = 1 << 8;
const MAX_CHUNK: u32 = 1 << 22;
const TARGET_SECS: f64 = 0.25;
const WG: u32 = 64;

push_block! {
    /// Mirrors `Push` in glsl/sdf.comp (checked at launch).
    struct Push {
        nodes: u64,
        tris: u64,
        points: u64,
        out_sdf: u64,
        out_w: u64,
        offset: u32,
        n: u32,
        count: u32,
        res: u32,
        scale: f32,
        beta: f32,
    }
}

/// One query of [`SdfMesh::run`]: `outputs` values from `items` work items (equal for points;
/// bricks × 64 for the grid).
struct Query<'a> {
    shader: Shader,
    outputs: usize,
    items: usize,
    /// [M, 3] f32 (`Shader::SdfPoints`), or `None` for the grid.
    points: Option<&'a Tensor>,
    grid: Grid,
    with_winding: bool,
}

/// Where [`SdfMesh`] queries run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SdfBackend {
    /// `glsl/sdf.comp` on the context's device.
    Device,
    /// The same traversals in native threads on the host (`sdf_host.rs`), one per core.
    Host,
}

impl SdfBackend {
    /// `Host` on a device of type CPU (lavapipe, SwiftShader: their scattered loads, all a BVH
    /// traversal does, run at ≈ 0.1 G/s), `Device` otherwise; `DIMER_SDF=host|device` overrides.
    pub fn auto(ctx: &Context) -> SdfBackend {
        if crate::gpu::prefer_host(ctx, "DIMER_SDF") {
            SdfBackend::Host
        } else {
            SdfBackend::Device
        }
    }
}

/// The BVH where the queries read it.
enum Store {
    Device { nodes: Tensor, tris: Tensor },
    Host(Bvh),
}

/// A mesh's BVH, on the device or the host ([`SdfBackend`]): build once, query many times.
/// Results are device tensors either way.
pub struct SdfMesh {
    ctx: Context,
    store: Store,
    pub num_nodes: usize,
    pub num_triangles: usize,
    pub depth: usize,
}

impl SdfMesh {
    /// Builds the BVH on the host and, for [`SdfBackend::Device`], uploads it; the backend is
    /// [`SdfBackend::auto`]'s. `op` names the caller in errors.
    pub fn new(ctx: &Context, op: &'static str, mesh: &Mesh) -> Result<SdfMesh> {
        Self::with_backend(ctx, op, mesh, SdfBackend::auto(ctx))
    }

    /// [`SdfMesh::new`] on the given backend.
    pub fn with_backend(ctx: &Context, op: &'static str, mesh: &Mesh, backend: SdfBackend) -> Result<SdfMesh> {
        let bvh = Bvh::build(op, mesh)?;
        let (num_nodes, num_triangles, depth) = (bvh.nodes.len(), bvh.tris.len(), bvh.depth);
        let store = match backend {
            SdfBackend::Host => Store::Host(bvh),
            SdfBackend::Device => {
                let node_f32: &[f32] = bytemuck::cast_slice(&bvh.nodes);
                let tri_f32: &[f32] = bytemuck::cast_slice(&bvh.tris);
                Store::Device {
                    nodes: Tensor::from_f32(ctx, node_f32, [node_f32.len()])?,
                    tris: Tensor::from_f32(ctx, tri_f32, [tri_f32.len()])?,
                }
            }
        };
        Ok(SdfMesh { ctx: ctx.clone(), store, num_nodes, num_triangles, depth })
    }

    pub fn backend(&self) -> SdfBackend {
        match self.store {
            Store::Device { .. } => SdfBackend::Device,
            Store::Host(_) => SdfBackend::Host,
        }
    }

    /// Host results as device tensors.
    fn upload(&self, (sdf, w): (Vec<f32>, Option<Vec<f32>>)) -> Result<(Tensor, Option<Tensor>)> {
        let up = |v: &[f32]| Tensor::from_f32(&self.ctx, v, [v.len()]);
        Ok((up(&sdf)?, w.as_deref().map(up).transpose()?))
    }

    /// Signed distances (and, with `with_winding`, winding numbers) at `points` [M, 3] f32.
    pub fn points(&self, points: &Tensor, with_winding: bool) -> Result<(Tensor, Option<Tensor>)> {
        const OP: &str = "sdf_points";
        points.expect_dtype(OP, DType::F32)?;
        let (m, three) = points.shape().dims2(OP)?;
        if three != 3 {
            return Err(Error::Shape { op: OP, expected: "[M, 3]".into(), got: points.dims().to_vec() });
        }
        let (nodes, tris) = match &self.store {
            Store::Device { nodes, tris } => (nodes, tris),
            Store::Host(bvh) => {
                let flat = points.to_vec_f32()?;
                return self.upload(HostSdf::new(bvh, BETA).points(bytemuck::cast_slice(&flat), with_winding));
            }
        };
        let q = Query {
            shader: Shader::SdfPoints,
            outputs: m,
            items: m,
            points: Some(points),
            grid: Grid::default(),
            with_winding,
        };
        self.run(nodes, tris, q, &mut |_, _| {})
    }

    /// Signed distances at the (N+1)³ grid vertices, flat index i·(N+1)² + j·(N+1) + k.
    pub fn grid(&self, grid: &Grid, with_winding: bool) -> Result<(Tensor, Option<Tensor>)> {
        self.grid_with_progress(grid, with_winding, &mut |_, _| {})
    }

    /// [`SdfMesh::grid`], calling `progress(done, total)` (work items) after each dispatch.
    pub fn grid_with_progress(
        &self,
        grid: &Grid,
        with_winding: bool,
        progress: &mut dyn FnMut(u64, u64),
    ) -> Result<(Tensor, Option<Tensor>)> {
        grid.check("sdf_grid")?;
        let (nodes, tris) = match &self.store {
            Store::Device { nodes, tris } => (nodes, tris),
            Store::Host(bvh) => return self.upload(HostSdf::new(bvh, BETA).grid(grid, with_winding, progress)),
        };
        // glsl/sdf.comp: each subgroup measures a packet of one 64-vertex brick.
        let sg = self.ctx.caps().subgroup_size;
        if sg == 0 || WG % sg != 0 {
            return Err(Error::invalid(
                "sdf_grid",
                format!("subgroup size {sg} does not divide the {WG}-vertex brick"),
            ));
        }
        let bricks = grid.side().div_ceil(4).pow(3);
        let q = Query {
            shader: Shader::SdfGrid,
            outputs: grid.num_vertices(),
            items: bricks * 64,
            points: None,
            grid: *grid,
            with_winding,
        };
        self.run(nodes, tris, q, progress)
    }

    /// Runs `q` in chunks sized from the measured time of the previous one.
    fn run(
        &self,
        nodes: &Tensor,
        tris: &Tensor,
        q: Query<'_>,
        progress: &mut dyn FnMut(u64, u64),
    ) -> Result<(Tensor, Option<Tensor>)> {
        let Query { shader, outputs: m, items, points, grid, with_winding } = q;
        let ctx = &self.ctx;
        if m > u32::MAX as usize / 3 || items > u32::MAX as usize {
            return Err(Error::invalid(shader.name(), format!("{m} points exceed the kernel's u32 indexing")));
        }
        let out = Tensor::empty(ctx, [m], DType::F32)?;
        let w = if with_winding { Some(Tensor::empty(ctx, [m], DType::F32)?) } else { None };
        let mut offset = 0u32;
        let mut chunk = FIRST_CHUNK;
        while (offset as usize) < items {
            let count = chunk.min(items as u32 - offset);
            let t0 = std::time::Instant::now();
            let mut a = Args::new();
            let push = Push {
                nodes: a.read(nodes),
                tris: a.read(tris),
                points: a.read_opt(points),
                out_sdf: a.write(&out),
                out_w: a.write_opt(w.as_ref()),
                offset,
                n: items as u32,
                count,
                res: grid.res,
                scale: grid.scale,
                beta: BETA,
            };
            ctx.launch(shader, &push, a.spec(&[WG]), grid_1d(count as u64, WG))?;
            // One submit per chunk: no single submission runs long enough to trip a watchdog.
            ctx.sync()?;
            offset += count;
            progress(offset as u64, items as u64);
            let secs = t0.elapsed().as_secs_f64().max(1e-6);
            let scaled = (count as f64 * (TARGET_SECS / secs).min(4.0)) as u32;
            chunk = scaled.clamp(MIN_CHUNK, MAX_CHUNK).div_ceil(WG) * WG;
        }
        Ok((out, w))
    }
}

/// Signed distance of `mesh` at `points` [M, 3] f32 → [M] f32, negative inside (module docs).
pub fn sdf_points(ctx: &Context, mesh: &Mesh, points: &Tensor) -> Result<Tensor> {
    Ok(SdfMesh::new(ctx, "sdf_points", mesh)?.points(points, false)?.0)
}

/// Signed distance of `mesh` at the (N+1)³ vertices of `grid` → [(N+1)³] f32, negative inside.
pub fn sdf_grid(ctx: &Context, mesh: &Mesh, grid: &Grid) -> Result<Tensor> {
    Ok(SdfMesh::new(ctx, "sdf_grid", mesh)?.grid(grid, false)?.0)
}

/// Generalised winding numbers of `mesh` at `points` [M, 3] → [M] (the sign's input).
pub fn winding_points(ctx: &Context, mesh: &Mesh, points: &Tensor) -> Result<Tensor> {
    let (_, w) = SdfMesh::new(ctx, "winding_points", mesh)?.points(points, true)?;
    Ok(w.expect("winding requested"))
}

// ---------------------------------------------------------------------------------------------
// Cache

pub use crate::seeded::Fnv1a;

/// Content hash of a mesh's geometry: FNV-1a over the vertex and triangle counts, then the
/// positions (f32 little-endian) and triangle indices (u32 little-endian). Attributes,
/// materials and UVs do not affect the SDF and are not hashed.
pub fn mesh_hash(mesh: &Mesh) -> u64 {
    let mut h = Fnv1a::default();
    h.update(&(mesh.positions.len() as u64).to_le_bytes());
    h.update(&(mesh.triangles.len() as u64).to_le_bytes());
    for p in &mesh.positions {
        for c in p {
            h.update(&c.to_le_bytes());
        }
    }
    for t in &mesh.triangles {
        for v in t {
            h.update(&v.to_le_bytes());
        }
    }
    h.finish()
}

/// Element type of a cache file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Precision {
    F32,
    F16,
}

impl Precision {
    fn code(self) -> u32 {
        match self {
            Precision::F32 => 0,
            Precision::F16 => 1,
        }
    }
    fn bytes(self) -> usize {
        match self {
            Precision::F32 => 4,
            Precision::F16 => 2,
        }
    }
}

/// `.sdf` cache file: a 48-byte little-endian header, then (N+1)³ values in grid order.
///
/// | offset | field |
/// |---|---|
/// | 0 | magic `DIMERSDF` |
/// | 8 | version u32 (= 1) |
/// | 12 | dtype u32: 0 f32, 1 f16 |
/// | 16 | N u32 (cubes per side) |
/// | 20 | scale f32 |
/// | 24 | mesh hash u64 (`mesh_hash`) |
/// | 32 | value count u64 (= (N+1)³) |
/// | 40 | FNV-1a of the data bytes u64 |
#[derive(Clone, Debug, PartialEq)]
pub struct SdfCache {
    pub grid: Grid,
    pub mesh_hash: u64,
    /// Precision the file was (or will be) stored in.
    pub precision: Precision,
    /// (N+1)³ values in grid order; f16 files are widened on load.
    pub values: Vec<f32>,
}

pub const MAGIC: &[u8; 8] = b"DIMERSDF";
pub const VERSION: u32 = 1;
pub const HEADER_BYTES: usize = 48;

impl SdfCache {
    /// Downloads a grid SDF computed by `sdf_grid` for `mesh`.
    pub fn from_tensor(sdf: &Tensor, mesh: &Mesh, grid: &Grid, precision: Precision) -> Result<SdfCache> {
        sdf.expect_shape("SdfCache::from_tensor", &[grid.num_vertices()])?;
        Ok(SdfCache { grid: *grid, mesh_hash: mesh_hash(mesh), precision, values: sdf.to_vec_f32()? })
    }

    /// The values as a [(N+1)³] f32 tensor.
    pub fn to_tensor(&self, ctx: &Context) -> Result<Tensor> {
        Tensor::from_f32(ctx, &self.values, [self.values.len()])
    }

    fn encode(&self) -> Vec<u8> {
        let data: Vec<u8> = match self.precision {
            Precision::F32 => self.values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            Precision::F16 => self.values.iter().flat_map(|&v| half::f16::from_f32(v).to_le_bytes()).collect(),
        };
        let mut h = Fnv1a::default();
        h.update(&data);
        let mut out = Vec::with_capacity(HEADER_BYTES + data.len());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&VERSION.to_le_bytes());
        out.extend_from_slice(&self.precision.code().to_le_bytes());
        out.extend_from_slice(&self.grid.res.to_le_bytes());
        out.extend_from_slice(&self.grid.scale.to_le_bytes());
        out.extend_from_slice(&self.mesh_hash.to_le_bytes());
        out.extend_from_slice(&(self.values.len() as u64).to_le_bytes());
        out.extend_from_slice(&h.finish().to_le_bytes());
        out.extend_from_slice(&data);
        out
    }

    /// Writes the file atomically (`io::write_atomic`).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        if self.values.len() != self.grid.num_vertices() {
            return Err(Error::format(
                path,
                format!(
                    "{} values for a {}³-cube grid ({} vertices)",
                    self.values.len(),
                    self.grid.res,
                    self.grid.num_vertices()
                ),
            ));
        }
        let bytes = self.encode();
        crate::io::write_file(path, &bytes)
    }

    /// Reads and validates a file: magic, version, dtype, size against the header, data hash.
    pub fn load(path: impl AsRef<Path>) -> Result<SdfCache> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|source| Error::io(path, source))?;
        let bad = |msg: String| Error::format(path, msg);
        if bytes.len() < HEADER_BYTES {
            return Err(bad(format!(
                "truncated: {} bytes, shorter than the {HEADER_BYTES}-byte SDF header",
                bytes.len()
            )));
        }
        if &bytes[0..8] != MAGIC {
            return Err(bad(format!(
                "not a dimer SDF file (magic {:?}, expected {:?})",
                String::from_utf8_lossy(&bytes[0..8]),
                "DIMERSDF"
            )));
        }
        let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().unwrap());
        let u64_at = |o: usize| u64::from_le_bytes(bytes[o..o + 8].try_into().unwrap());
        let version = u32_at(8);
        if version != VERSION {
            return Err(bad(format!("unsupported SDF file version {version} (this build reads {VERSION})")));
        }
        let precision = match u32_at(12) {
            0 => Precision::F32,
            1 => Precision::F16,
            d => return Err(bad(format!("unknown dtype code {d} (0 = f32, 1 = f16)"))),
        };
        let grid = Grid { res: u32_at(16), scale: f32::from_le_bytes(bytes[20..24].try_into().unwrap()) };
        let hash = u64_at(24);
        let count = u64_at(32);
        let data_hash = u64_at(40);
        if grid.res == 0 || grid.res > 1600 || count != grid.num_vertices() as u64 {
            return Err(bad(format!("header says {count} values for N = {}, expected (N+1)³", grid.res)));
        }
        let want = HEADER_BYTES as u64 + count * precision.bytes() as u64;
        if bytes.len() as u64 != want {
            let what = if (bytes.len() as u64) < want { "truncated" } else { "size mismatch" };
            return Err(bad(format!(
                "{what}: {} bytes, but the header ({count} {precision:?} values) needs {want}",
                bytes.len()
            )));
        }
        let data = &bytes[HEADER_BYTES..];
        let mut h = Fnv1a::default();
        h.update(data);
        if h.finish() != data_hash {
            return Err(bad(format!(
                "data checksum mismatch (stored {data_hash:016x}, computed {:016x}): the file is corrupt",
                h.finish()
            )));
        }
        let values: Vec<f32> = match precision {
            Precision::F32 => data.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect(),
            Precision::F16 => {
                data.chunks_exact(2).map(|c| half::f16::from_le_bytes(c.try_into().unwrap()).to_f32()).collect()
            }
        };
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            let n_bad = values.iter().filter(|v| !v.is_finite()).count();
            let s = grid.side();
            return Err(bad(format!(
                "{n_bad} non-finite value(s); the first, {}, is at grid vertex ({}, {}, {})",
                values[i],
                i / (s * s),
                (i / s) % s,
                i % s
            )));
        }
        Ok(SdfCache { grid, mesh_hash: hash, precision, values })
    }

    /// `load`, then checks that the file was made for this mesh and grid.
    pub fn load_for(path: impl AsRef<Path>, mesh: &Mesh, grid: &Grid) -> Result<SdfCache> {
        let path = path.as_ref();
        let c = SdfCache::load(path)?;
        let h = mesh_hash(mesh);
        if c.mesh_hash != h {
            return Err(Error::format(
                path,
                format!("stale cache: made for mesh hash {:016x}, this mesh hashes to {h:016x}", c.mesh_hash),
            ));
        }
        if c.grid != *grid {
            return Err(Error::format(
                path,
                format!(
                    "cache is for grid N = {} scale {}, wanted N = {} scale {}",
                    c.grid.res, c.grid.scale, grid.res, grid.scale
                ),
            ));
        }
        Ok(c)
    }
}

/// The grid SDF of `mesh` from the cache at `path` when it matches (mesh hash, N, scale),
/// otherwise (missing, stale, or failing validation: corrupt, truncated) computed on the GPU and
/// saved there, replacing the bad file. Returns the values and whether the cache hit. Use
/// `SdfCache::load_for` to get the validation error instead.
pub fn sdf_grid_cached(
    ctx: &Context,
    mesh: &Mesh,
    grid: &Grid,
    path: impl AsRef<Path>,
    precision: Precision,
) -> Result<(Tensor, bool)> {
    let path = path.as_ref();
    if path.exists() {
        if let Ok(c) = SdfCache::load_for(path, mesh, grid) {
            return Ok((c.to_tensor(ctx)?, true));
        }
    }
    let sdf = sdf_grid(ctx, mesh, grid)?;
    SdfCache::from_tensor(&sdf, mesh, grid, precision)?.save(path)?;
    Ok((sdf, false))
}
