//! Training data on disk: one folder per object, built from mesh files by [`build`] (`dimer
//! dataset`) and read back by [`Dataset::load`] (`dimer train`).
//!
//! `DATA/<name>/` holds `mesh.glb` (the normalised mesh with its materials, in the triplane
//! frame), `views/` (what `dimer render` writes: per view `view_NN_normal_world.png`, RGB,
//! albedo, masks, depth, and `cameras.json`), `sdf.sdf` (the GT SDF grid, `dimer sdf`'s format)
//! and, written last, `object.json` (source mesh, views, grid, split, format version): an object
//! without it, or of an older version, is unfinished and is rebuilt on the next run, so a build
//! killed at any point resumes. The mesh is normalised as DiMeR's training data (AABB centre at
//! the origin, longest side spanning [−1, 1]) and moved to the triplane frame (Z-up) for the
//! mesh, the views and the SDF. About one object in ten (by a hash of its name) is held out from
//! training (`split: "val"`).
//!
//! Training draws its samples from `mesh.glb` (`train::sample`: moved, random cameras, rendered
//! on the fly); the cached views are the fixed inputs for evaluation (`dimer reconstruct` /
//! `tools/eval_geometry.sh` on the held-out split) and the cached SDF serves unmoved draws.

use crate::geometry::{Grid, Precision, SdfCache, SdfMesh};
use crate::mesh::Mesh;
use crate::render::camera::ViewSet;
use crate::render::gt::{render_view, write_views, GtOptions, Provenance};
use crate::render::raster::{GpuMesh, NormalMode};
use crate::seeded::Fnv1a;
use crate::{Context, Error, Result};
use std::path::{Path, PathBuf};

/// How `build` makes each object.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BuildOptions {
    /// Views per object (random cameras, seeded by the object's name).
    pub views: usize,
    /// Rendered resolution of the views.
    pub res: u32,
    /// SDF grid cubes per side N ((N+1)³ values) and its extent.
    pub grid: u32,
    pub grid_scale: f32,
}

impl Default for BuildOptions {
    fn default() -> Self {
        BuildOptions { views: 8, res: 128, grid: 32, grid_scale: 2.1 }
    }
}

/// The folder layout `build_object` writes (1: no `mesh.glb`).
pub const FORMAT: u32 = 2;

/// `object.json`: what an object folder holds.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ObjectInfo {
    #[serde(default = "format_1")]
    pub format: u32,
    pub name: String,
    pub mesh: String,
    pub split: String,
    pub views: usize,
    pub res: u32,
    pub grid: u32,
    pub grid_scale: f32,
    pub triangles: usize,
}

fn format_1() -> u32 {
    1
}

/// What happened to one input mesh.
#[derive(Clone, Debug, PartialEq)]
pub enum Outcome {
    Built,
    /// Already complete from an earlier run.
    Kept,
    Failed(String),
}

/// The split of an object by its name: about 10% "val".
pub fn split_of(name: &str) -> &'static str {
    let mut h = Fnv1a::default();
    h.update(name.as_bytes());
    if h.finish() % 10 == 0 {
        "val"
    } else {
        "train"
    }
}

/// Builds (or completes) the object folder of `mesh_path` under `out`.
pub fn build_object(ctx: &Context, mesh_path: &Path, out: &Path, o: &BuildOptions) -> Result<Outcome> {
    let name = mesh_path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .ok_or_else(|| Error::invalid("dataset", format!("{}: no file name", mesh_path.display())))?;
    let dir = out.join(&name);
    let info_path = dir.join("object.json");
    if let Ok(bytes) = std::fs::read(&info_path) {
        if let Ok(info) = serde_json::from_slice::<ObjectInfo>(&bytes) {
            if info.format == FORMAT
                && info.views == o.views
                && info.res == o.res
                && info.grid == o.grid
                && info.grid_scale == o.grid_scale
            {
                return Ok(Outcome::Kept);
            }
        }
    }
    let mut mesh = Mesh::load(mesh_path)?;
    if mesh.triangles.is_empty() {
        return Err(Error::format(mesh_path, "the mesh has no triangles"));
    }
    let (c, s) = mesh.normalize();
    mesh.to_triplane_frame();
    // Views: random cameras seeded by the name, so a rebuild gives the same files.
    let mut h = Fnv1a::default();
    h.update(name.as_bytes());
    let set = ViewSet::parse(&format!("random:{}:{}", o.views, h.finish() % 1_000_000_007))
        .ok_or_else(|| Error::invalid("dataset", "bad view count"))?;
    let gpu = GpuMesh::upload(ctx, &mesh, NormalMode::Vertex)?;
    let gt = GtOptions { res: o.res, ss: 2, ..Default::default() };
    let views = set.cameras().iter().map(|cam| render_view(&gpu, cam, &gt)).collect::<Result<Vec<_>>>()?;
    let prov = Provenance {
        mesh: mesh_path.display().to_string(),
        transform: "p <- (p - normalize_center) * normalize_scale; then (x, y, z) -> (-z, x, y)".into(),
        normalize_center: Some(c),
        normalize_scale: Some(s),
        frame_scale: None,
    };
    write_views(&dir.join("views"), &views, &gt, &prov)?;
    mesh.save(dir.join("mesh.glb"))?;
    let grid = Grid::new(o.grid, o.grid_scale);
    let sdf = SdfMesh::new(ctx, "dataset", &mesh)?.grid(&grid, false)?.0;
    SdfCache::from_tensor(&sdf, &mesh, &grid, Precision::F32)?.save(dir.join("sdf.sdf"))?;
    let info = ObjectInfo {
        format: FORMAT,
        name: name.clone(),
        mesh: mesh_path.display().to_string(),
        split: split_of(&name).into(),
        views: o.views,
        res: o.res,
        grid: o.grid,
        grid_scale: o.grid_scale,
        triangles: mesh.triangles.len(),
    };
    let json = serde_json::to_vec_pretty(&info).map_err(|e| Error::invalid("dataset", e.to_string()))?;
    crate::io::write_file(&info_path, &json)?;
    Ok(Outcome::Built)
}

/// Builds every mesh of `meshes` into `out`, one object at a time; a bad mesh is reported in
/// its outcome and the build goes on. `progress(done, total, name)` after each.
pub fn build(
    ctx: &Context,
    meshes: &[PathBuf],
    out: &Path,
    o: &BuildOptions,
    progress: &mut dyn FnMut(usize, usize, &str),
) -> Result<Vec<(PathBuf, Outcome)>> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let mut report = Vec::with_capacity(meshes.len());
    for (i, m) in meshes.iter().enumerate() {
        let outcome = match build_object(ctx, m, out, o) {
            Ok(x) => x,
            Err(e) => Outcome::Failed(e.to_string()),
        };
        report.push((m.clone(), outcome));
        progress(i + 1, meshes.len(), &m.display().to_string());
    }
    Ok(report)
}

/// The mesh files (OBJ, GLB/glTF, PLY) directly inside `dir`, sorted.
pub fn mesh_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut v: Vec<PathBuf> = rd
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.is_file()
                && p.extension().is_some_and(|e| {
                    let e = e.to_string_lossy().to_ascii_lowercase();
                    matches!(e.as_str(), "obj" | "glb" | "gltf" | "ply")
                })
        })
        .collect();
    v.sort();
    Ok(v)
}

/// One object in memory: its normalised mesh (triplane frame) and cached GT SDF.
pub struct Object {
    pub info: ObjectInfo,
    pub mesh: Mesh,
    pub sdf: Vec<f32>,
}

/// The finished objects of a dataset folder for one split.
pub struct Dataset {
    pub objects: Vec<Object>,
}

impl Dataset {
    /// `load_any`, and an error naming `dir` when it has no finished object of `split`.
    pub fn load(dir: &Path, split: &str) -> Result<Dataset> {
        let d = Dataset::load_any(dir, split)?;
        if d.objects.is_empty() {
            return Err(Error::format(dir, format!("no finished `{split}` objects (build them with `dimer dataset`)")));
        }
        Ok(d)
    }

    /// Reads every finished object of `split` under `dir` (possibly none). Unfinished folders
    /// (no `object.json`) are skipped; an object of an older format or whose files are bad is
    /// an error naming the file.
    pub fn load_any(dir: &Path, split: &str) -> Result<Dataset> {
        let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
        let mut dirs: Vec<PathBuf> =
            rd.flatten().map(|e| e.path()).filter(|p| p.join("object.json").is_file()).collect();
        dirs.sort();
        let mut objects = Vec::new();
        for d in dirs {
            let ip = d.join("object.json");
            let bytes = std::fs::read(&ip).map_err(|e| Error::io(&ip, e))?;
            let info: ObjectInfo = serde_json::from_slice(&bytes).map_err(|e| Error::format(&ip, e.to_string()))?;
            if info.split != split {
                continue;
            }
            if info.format != FORMAT {
                return Err(Error::format(
                    &ip,
                    format!(
                        "dataset format {} (this build reads {FORMAT}): rerun `dimer dataset` over the same --out to upgrade",
                        info.format
                    ),
                ));
            }
            let cache = SdfCache::load(d.join("sdf.sdf"))?;
            if cache.grid.res != info.grid {
                return Err(Error::format(
                    d.join("sdf.sdf"),
                    format!("grid {} but object.json says {}", cache.grid.res, info.grid),
                ));
            }
            let mesh = Mesh::load(d.join("mesh.glb"))?;
            objects.push(Object { info, mesh, sdf: cache.values });
        }
        Ok(Dataset { objects })
    }
}
