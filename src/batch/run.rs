//! The batch loop: a reader thread hashes and decodes the next items while the GPU works on the
//! current one, and a writer thread encodes, writes and commits the finished ones and keeps the
//! summary up to date. A failing item becomes a FAILED row with the reason; the batch goes on.
//!
//! Per item, in `OUT/items/ID/` (committed as a whole, `resume`): `mesh.glb` / `mesh.obj` +
//! `mesh.mtl` / `mesh.ply` (the `--format`s), `preview.png`, `thumb.png` and `report.json`
//! (status, reason, hash, per-stage seconds, sizes, warnings, the list of outputs). Batch-wide,
//! rewritten atomically at most once a second and at the end: `summary{TAG}.jsonl`,
//! `summary{TAG}.csv` and `contact_sheet{TAG}.png`, TAG naming the shard when there are several.
//!
//! Frames and units: meshes are exported Y-up with the azimuth-0 camera on −Z (DiMeR's OBJ
//! frame, `Mesh::from_triplane_frame`, docs/architecture.md §2.6), in the normalised object
//! frame, where the object spans about [−1, 1] along its longest side: 1 unit = 1 metre in
//! glTF terms, so an object is about 2 m across; scale it to its real size downstream.

use super::inputs::{clean_normal_images, read_item, Decoded};
use super::jobs::{Item, Shard};
use super::preview::{contact_sheet, preview};
use super::resume::{finished, item_hash, Layout};
use crate::io::image::{self, srgb_to_linear, Image, PngDepth};
use crate::mesh::components::{remove_floaters, FloaterReport};
use crate::mesh::decimate::{decimate, DecimateReport};
use crate::mesh::{atlas, Material, Mesh};
use crate::model::heads::{Head, PackedHead};
use crate::model::infer::{
    reconstruct_geometry, texture_fields, vertex_colors, CameraInput, Geometry, ReconstructOptions,
};
use crate::model::preprocess::NormalEncoding;
use crate::model::{load_weights, Weights};
use crate::tensor::Tensor;
use crate::train::fit::{fit, fit_from, resample, FitOptions};
use crate::{Context, Error, Result};
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How meshes are made.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// The network: geometry from the normal maps (`model::infer`), colours from the texture
    /// model when given.
    Feedforward,
    /// `dimer fit` per item (optimisation, no weights).
    Fit,
    /// The network's SDF, refined by `dimer fit` from it (instead of from the views' hull).
    #[serde(rename = "feedforward+fit")]
    #[value(name = "feedforward+fit")]
    FeedforwardFit,
}

/// How the texture model's colours are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Colors {
    /// A baked base-colour texture in a UV atlas (`mesh::atlas`) and a metallic-roughness
    /// texture in the same atlas.
    Texture,
    /// One colour per vertex (`COLOR_0`).
    Vertex,
}

/// Output mesh formats.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    Glb,
    Obj,
    Ply,
}

impl Format {
    pub fn ext(self) -> &'static str {
        match self {
            Format::Glb => "glb",
            Format::Obj => "obj",
            Format::Ply => "ply",
        }
    }
}

/// Everything that decides an item's outputs (hashed) plus where they go.
#[derive(Clone, Debug, Serialize)]
pub struct BatchOptions {
    #[serde(skip)]
    pub out: PathBuf,
    pub mode: Mode,
    /// Geometry weights (feedforward): a .safetensors file or `random:CONFIG[:SEED]`.
    pub weights: Option<String>,
    /// Texture weights: vertex colours from the RGB views (either mode).
    pub texture_weights: Option<String>,
    /// Config for weight files without `dimer_config` metadata.
    pub config: Option<String>,
    /// Extraction grid of the network (its config's `grid_res` when `None`).
    pub grid_res: Option<usize>,
    pub fit: FitOptions,
    /// Colours as a baked texture or per vertex.
    pub colors: Colors,
    /// Side of the baked texture in texels.
    pub texture_res: u32,
    pub formats: Vec<Format>,
    /// Floater removal: components below this fraction of the largest one's area go (0: off).
    pub min_component: f64,
    /// Decimation to at most this many triangles (`mesh::decimate`) after floater removal and
    /// before colouring, so atlas, texture and vertex colours are made for the decimated mesh.
    /// Left out of the hashed options when unset, so earlier batches stay finished.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_triangles: Option<usize>,
    /// Side of a preview tile.
    pub preview_tile: usize,
    #[serde(skip)]
    pub shard: Shard,
    /// Redo finished items.
    #[serde(skip)]
    pub force: bool,
}

/// An item's row in the summary.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Row {
    pub id: String,
    /// `ok` or `failed`.
    pub status: String,
    pub kind: String,
    /// Finished by an earlier run (verified by its hash) and skipped.
    pub reused: bool,
    pub reason: Option<String>,
    pub seconds: f64,
    pub vertices: usize,
    pub triangles: usize,
    pub hash: String,
    pub run: String,
    #[serde(skip)]
    pub thumb: Option<Image>,
}

/// What a batch did.
#[derive(Debug, Default)]
pub struct BatchSummary {
    pub rows: Vec<Row>,
    pub computed: usize,
    pub reused: usize,
    pub failed: usize,
    /// Seconds per stage, summed over the items computed in this run.
    pub stages: BTreeMap<String, f64>,
    pub wall: f64,
}

/// Progress after each item: (the row, items finished so far, items in the shard).
pub type Progress<'a> = &'a (dyn Fn(&Row, usize, usize) + Sync);

struct Model {
    geometry: Option<Weights>,
    texture: Option<Weights>,
}

/// A decoded item on its way to the GPU.
struct Prepared {
    index: usize,
    hash: String,
    decode_s: f64,
    input: std::result::Result<Decoded, String>,
    files: Vec<PathBuf>,
}

enum Done {
    Reused(usize, serde_json::Value),
    Computed(Box<Computed>),
    Failed {
        index: usize,
        hash: String,
        reason: String,
        stages: BTreeMap<String, f64>,
        warnings: Vec<String>,
        device: String,
    },
}

struct Computed {
    index: usize,
    hash: String,
    mesh: Mesh,
    preview: Image,
    thumb: Image,
    stages: BTreeMap<String, f64>,
    warnings: Vec<String>,
    floaters: FloaterReport,
    decimation: Option<DecimateReport>,
    files: Vec<PathBuf>,
    /// `--devices` index and name of the device that made it.
    device: String,
}

/// Runs the items of `shard` (the caller filters nothing; `opts.shard` does).
pub fn run_batch(ctx: &Context, all: &[Item], opts: &BatchOptions, progress: Progress) -> Result<BatchSummary> {
    run_batch_on(std::slice::from_ref(ctx), all, opts, progress)
}

/// [`run_batch`] over several devices: one GPU thread per context, each with its own copy of
/// the weights, takes the next decoded item when it is free, so the items split by speed. The
/// outputs do not depend on which device made them (the same device twice is allowed: two
/// streams of work on one GPU); `report.json` records the device.
pub fn run_batch_on(ctxs: &[Context], all: &[Item], opts: &BatchOptions, progress: Progress) -> Result<BatchSummary> {
    if ctxs.is_empty() {
        return Err(Error::invalid("batch", "no device to run on"));
    }
    if opts.formats.is_empty() {
        return Err(Error::invalid("batch", "no output format"));
    }
    if opts.preview_tile < 16 {
        return Err(Error::invalid("batch", "preview tile must be at least 16 pixels"));
    }
    let items: Vec<&Item> = all.iter().filter(|it| opts.shard.contains(&it.id)).collect();
    let layout = Layout::prepare(&opts.out, &opts.shard.tag())?;
    let models = ctxs.iter().map(|ctx| load_model(ctx, opts)).collect::<Result<Vec<Model>>>()?;
    let base_options = options_fingerprint(opts)?;
    let run_id = format!("{}-{}", std::process::id(), unix_now());
    let t0 = Instant::now();

    let summary = std::thread::scope(|s| -> Result<BatchSummary> {
        let (to_gpu, from_reader) = sync_channel::<Prepared>(2 * ctxs.len());
        let (to_writer, from_gpu) = sync_channel::<Done>(2 * ctxs.len());
        let layout_r = layout.clone();
        let items_r = items.clone();
        let base_r = base_options.clone();
        let force = opts.force;
        let to_writer_r = to_writer.clone();
        s.spawn(move || reader(&items_r, &layout_r, &base_r, force, to_gpu, to_writer_r));
        let writer = s.spawn(|| writer(&items, &layout, opts, &run_id, from_gpu, progress));
        // The receiver goes when the last GPU thread ends, so the reader never waits on a
        // batch that stopped (a lost device).
        let from_reader = Arc::new(Mutex::new(from_reader));
        let gpus: Vec<_> = ctxs
            .iter()
            .zip(&models)
            .enumerate()
            .map(|(device, (ctx, model))| {
                let (rx, tx, items, layout) = (from_reader.clone(), to_writer.clone(), &items, &layout);
                s.spawn(move || gpu_loop(Gpu { device, ctx, model }, items, layout, opts, rx, tx))
            })
            .collect();
        drop((to_writer, from_reader));
        let mut gpu_result = Ok(());
        for g in gpus {
            let r = g.join().map_err(|_| Error::invalid("batch", "a GPU thread panicked"))?;
            gpu_result = gpu_result.and(r);
        }
        let summary = writer.join().map_err(|_| Error::invalid("batch", "the writer thread panicked"))??;
        gpu_result?;
        Ok(BatchSummary { wall: t0.elapsed().as_secs_f64(), ..summary })
    })?;
    // Empty staging and work folders go (remove_dir fails, harmlessly, on a non-empty one).
    for d in [layout.staging.clone(), opts.out.join(".staging"), opts.out.join(".work")] {
        let _ = std::fs::remove_dir(d);
    }
    Ok(summary)
}

fn unix_now() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0)
}

fn load_model(ctx: &Context, opts: &BatchOptions) -> Result<Model> {
    let geometry = match (opts.mode, &opts.weights) {
        (Mode::Feedforward | Mode::FeedforwardFit, Some(w)) => Some(load_weights(ctx, w, opts.config.as_deref())?),
        (Mode::Feedforward | Mode::FeedforwardFit, None) => {
            return Err(Error::invalid(
                "batch",
                "--mode feedforward and feedforward+fit need geometry weights (`dimer batch` defaults to \
                 model::shipped_model()); --mode fit needs none",
            ))
        }
        (Mode::Fit, _) => None,
    };
    let texture = match &opts.texture_weights {
        Some(w) => Some(load_weights(ctx, w, opts.config.as_deref())?),
        None => None,
    };
    if let (Some(g), Some(t)) = (&geometry, &texture) {
        if g.config != t.config {
            return Err(Error::invalid(
                "batch",
                format!("texture weights are config `{}`, geometry weights `{}`", t.config.name, g.config.name),
            ));
        }
    }
    // The first item compiles the kernels; a plan lets a helper compile the later stages' ahead
    // (`Context::prefetch_plan`). Feed-forward only: a fit's kernels depend on its schedule.
    if let (Mode::Feedforward, Some(g)) = (opts.mode, &geometry) {
        let tex = if texture.is_some() { "-rgb" } else { "" };
        ctx.prefetch_plan(&format!("batch-{}{tex}", g.config.name));
    }
    Ok(Model { geometry, texture })
}

/// The canonical JSON of the options plus a hash of any weight files they name.
fn options_fingerprint(opts: &BatchOptions) -> Result<String> {
    let mut v = serde_json::to_value(opts).map_err(|e| Error::invalid("batch", e.to_string()))?;
    for key in ["weights", "texture_weights"] {
        if let Some(spec) = v[key].as_str() {
            let p = Path::new(spec);
            if p.is_file() {
                let h = item_hash(&[p.to_path_buf()], "")?;
                v[format!("{key}_hash")] = json!(h);
            }
        }
    }
    v["dimer"] = json!(env!("CARGO_PKG_VERSION"));
    Ok(v.to_string())
}

fn reader(
    items: &[&Item],
    layout: &Layout,
    base: &str,
    force: bool,
    to_gpu: SyncSender<Prepared>,
    to_writer: SyncSender<Done>,
) {
    for (index, it) in items.iter().enumerate() {
        let t = Instant::now();
        let item_opts =
            format!("{base}|{}|{}", it.source.kind().name(), serde_json::to_string(&it.options).unwrap_or_default());
        let files = it.source.files();
        let hash =
            files.as_ref().map_err(|e| e.to_string()).and_then(|f| item_hash(f, &item_opts).map_err(|e| e.to_string()));
        let (hash, input) = match hash {
            Ok(h) => {
                if !force {
                    if let Some(report) = finished(layout, &it.id, &h) {
                        if to_writer.send(Done::Reused(index, report)).is_err() {
                            return;
                        }
                        continue;
                    }
                }
                let d = read_item(&it.source, &it.options).map_err(|e| e.to_string());
                (h, d)
            }
            // Unreadable inputs: the item fails with that reason; its hash is the options'.
            Err(e) => (item_hash(&[], &item_opts).unwrap_or_default(), Err(e)),
        };
        let files = files.unwrap_or_default();
        let p = Prepared { index, hash, decode_s: t.elapsed().as_secs_f64(), input, files };
        if to_gpu.send(p).is_err() {
            return;
        }
    }
}

/// One device of the batch: its index in `--devices`, its context and its copy of the weights.
struct Gpu<'a> {
    device: usize,
    ctx: &'a Context,
    model: &'a Model,
}

fn gpu_loop(
    gpu: Gpu,
    items: &[&Item],
    layout: &Layout,
    opts: &BatchOptions,
    from_reader: Arc<Mutex<Receiver<Prepared>>>,
    to_writer: SyncSender<Done>,
) -> Result<()> {
    let Gpu { device, ctx, model } = gpu;
    let device_name = format!("{device}: {}", ctx.info().name);
    let failed = |index, hash, reason, stages, warnings| Done::Failed {
        index,
        hash,
        reason,
        stages,
        warnings,
        device: device_name.clone(),
    };
    loop {
        // Held only while waiting for the next item; a poisoned lock means another GPU thread
        // panicked, which its join reports.
        let next = match from_reader.lock() {
            Ok(rx) => rx.recv(),
            Err(_) => break,
        };
        let Ok(p) = next else { break };
        let mut stages = BTreeMap::from([("decode".to_string(), p.decode_s)]);
        let done = match p.input {
            Err(reason) => failed(p.index, p.hash, reason, stages, Vec::new()),
            Ok(d) => {
                let it = items[p.index];
                let work = layout.work_dir(&it.id, &p.hash);
                let mut warnings = d.warnings.clone();
                let before = ctx.validation_messages().len();
                match compute(ctx, &d, opts, model, &work, &mut stages, &mut warnings) {
                    Ok(Outputs { mesh, floaters, decimation, preview, thumb }) => {
                        let _ = std::fs::remove_dir_all(&work);
                        let msgs = ctx.validation_messages();
                        warnings
                            .extend(msgs[before.min(msgs.len())..].iter().map(|m| format!("Vulkan validation: {m}")));
                        Done::Computed(Box::new(Computed {
                            index: p.index,
                            hash: p.hash,
                            mesh,
                            preview,
                            thumb,
                            stages,
                            warnings,
                            floaters,
                            decimation,
                            files: p.files,
                            device: device_name.clone(),
                        }))
                    }
                    Err(e) => {
                        // A failed fit is redone from the start on the next run.
                        let _ = std::fs::remove_dir_all(&work);
                        if matches!(e, Error::Gpu(crate::gpu::GpuError::DeviceLost)) {
                            return Err(e);
                        }
                        failed(p.index, p.hash, e.to_string(), stages, warnings)
                    }
                }
            }
        };
        if to_writer.send(done).is_err() {
            break;
        }
    }
    Ok(())
}

/// An item's GPU results: the mesh (exported frame), what floater removal and decimation did,
/// the preview sheet and the thumbnail.
struct Outputs {
    mesh: Mesh,
    floaters: FloaterReport,
    decimation: Option<DecimateReport>,
    preview: Image,
    thumb: Image,
}

fn timed<T>(stages: &mut BTreeMap<String, f64>, name: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
    let t = Instant::now();
    let r = f();
    *stages.entry(name.to_string()).or_default() += t.elapsed().as_secs_f64();
    r
}

/// The GPU part of an item: mesh (triplane frame), colours, floaters, preview.
fn compute(
    ctx: &Context,
    d: &Decoded,
    opts: &BatchOptions,
    model: &Model,
    work: &Path,
    stages: &mut BTreeMap<String, f64>,
    warnings: &mut Vec<String>,
) -> Result<Outputs> {
    let cams: Vec<CameraInput> = d.views.views.iter().map(|v| CameraInput::Camera(v.camera)).collect();
    let fo = FitOptions { w_depth: if d.views.has_depth() { opts.fit.w_depth } else { 0.0 }, ..opts.fit.clone() };
    let network = || {
        let w = model.geometry.as_ref().expect("load_model checked");
        let normals = clean_normal_images(&d.views);
        let ro = ReconstructOptions { encoding: NormalEncoding::Clean, grid_res: opts.grid_res, masks: None };
        reconstruct_geometry(ctx, w, &normals, &cams, &ro)
    };
    let mut mesh = match opts.mode {
        Mode::Fit => timed(stages, "fit", || Ok(fit(ctx, &d.views, &fo, work, &mut |_, _, _| {})?.mesh))?,
        Mode::FeedforwardFit => {
            let w = model.geometry.as_ref().expect("load_model checked");
            let init = timed(stages, "network", || {
                let geo = network()?;
                network_init(w, &geo, &fo)
            })?;
            timed(stages, "fit", || Ok(fit_from(ctx, &d.views, &fo, Some(&init), work, &mut |_, _, _| {})?.mesh))?
        }
        Mode::Feedforward => {
            let geo = timed(stages, "network", network)?;
            let mut m = geo.mesh;
            let s = 1.0 / d.views.frame_scale;
            for p in m.positions.iter_mut() {
                *p = p.map(|x| x * s);
            }
            m
        }
    };
    if mesh.triangles.is_empty() {
        return Err(Error::invalid("batch", "the reconstruction has no surface (no sign change on the grid)"));
    }
    let t = Instant::now();
    let floaters = remove_floaters(&mut mesh, opts.min_component);
    stages.insert("floaters".into(), t.elapsed().as_secs_f64());
    let decimation = match opts.max_triangles {
        Some(n) => {
            let (m, r) = timed(stages, "decimate", || decimate(&mesh, n))?;
            if r.sloppy {
                warnings.push(format!(
                    "decimation to {n} triangles needed vertex clustering: components may have merged or opened"
                ));
            }
            mesh = m;
            Some(r)
        }
        None => None,
    };
    match (&model.texture, &d.rgb) {
        (Some(w), Some(rgb)) if opts.colors == Colors::Texture => {
            let (m, charts) =
                timed(stages, "colours", || bake(ctx, w, rgb, &cams, &mesh, d.views.frame_scale, opts.texture_res))?;
            warnings.extend((charts > 20_000).then(|| format!("{charts} UV charts: a noisy surface wastes the atlas")));
            mesh = m;
        }
        (Some(w), Some(rgb)) => {
            // The texture branch is queried in the views' frame.
            let mut q = mesh.clone();
            for p in q.positions.iter_mut() {
                *p = p.map(|x| x * d.views.frame_scale);
            }
            let col = timed(stages, "colours", || {
                let mut st = Vec::new();
                vertex_colors(ctx, w, rgb, &cams, &q, &mut st)
            })?;
            mesh.colors = Some(
                col.iter().map(|c| [srgb_to_linear(c[0]), srgb_to_linear(c[1]), srgb_to_linear(c[2]), 1.0]).collect(),
            );
        }
        (Some(_), None) => warnings.push("texture weights given but the item has no RGB: no colours".into()),
        (None, Some(_)) => warnings.push("RGB given but no --texture-weights: no colours".into()),
        (None, None) => {}
    }
    let (preview, thumb) = timed(stages, "preview", || preview(ctx, d, &mesh, opts.preview_tile))?;
    mesh.from_triplane_frame();
    Ok(Outputs { mesh, floaters, decimation, preview, thumb })
}

/// `mesh` (normalised triplane frame) unwrapped into a `res`² atlas with two maps baked from
/// the texture model, queried at each covered texel's surface point (in the views' frame,
/// × `frame_scale`): the base colour (sRGB, as the texture head gives it) and the material
/// head's metallic and roughness as glTF's metallic-roughness texture (G = roughness,
/// B = metallic, linear; R = 1, unused), the material's factors then 1. Seams are dilated alike
/// (`atlas::bake_maps`). Returns the mesh and the number of charts.
pub fn bake(
    ctx: &Context,
    w: &Weights,
    rgb: &[Image],
    cams: &[CameraInput],
    mesh: &Mesh,
    frame_scale: f32,
    res: u32,
) -> Result<(Mesh, usize)> {
    if !(16..=8192).contains(&res) {
        return Err(Error::invalid("batch", format!("texture size {res} is outside 16..=8192")));
    }
    let (mut m, mut maps, charts) = atlas::bake_maps(mesh, res, |pts| {
        let q: Vec<[f32; 3]> = pts.iter().map(|p| p.map(|x| x * frame_scale)).collect();
        let (col, mr) = texture_fields(ctx, w, rgb, cams, &q, &mut Vec::new())?;
        if mr.len() != col.len() {
            return Err(Error::invalid("batch", format!("{} material values for {} colours", mr.len(), col.len())));
        }
        Ok(vec![col, mr.iter().map(|m| [1.0, m[1], m[0]]).collect()])
    })?;
    let metallic_roughness = maps.pop();
    let base = maps.pop();
    m.colors = None;
    m.materials = vec![Material {
        name: "baked".into(),
        base_color: [1.0; 4],
        base_color_texture: base,
        metallic: 1.0,
        roughness: 1.0,
        metallic_roughness_texture: metallic_roughness,
    }];
    m.triangle_material.clear();
    Ok((m, charts))
}

/// The network's SDF on the fit's first grid, the start of `feedforward+fit`.
///
/// Frames: the network is given the views' own cameras, so its triplane (and `geo.sdf`, over
/// [−grid_scale/2, grid_scale/2]³) lives in the views' frame, the normalised object scaled by
/// `frame_scale`, which is where `fit` works too (both divide by `frame_scale` at the end). The
/// two grids differ in resolution and possibly in extent (`grid_scale` vs the fit's `scale`):
/// with equal extents the network's grid is resampled trilinearly (`train::fit::resample`),
/// otherwise the SDF head is queried at the fit's grid vertices.
pub fn network_init(w: &Weights, geo: &Geometry, fo: &FitOptions) -> Result<Tensor> {
    let g0 = fo.stages.first().ok_or_else(|| Error::invalid("batch", "no fit stages"))?.grid;
    let sdf = if (w.config.grid_scale - fo.scale).abs() <= 1e-6 {
        resample(geo.sdf.ctx(), &geo.sdf, geo.grid_res as u32, g0)?
    } else {
        PackedHead::new(w, Head::Sdf)?.query_grid(&geo.planes, g0 as usize, fo.scale)?
    };
    let v = sdf.to_vec_f32()?;
    if !(v.iter().any(|&x| x < 0.0) && v.iter().any(|&x| x > 0.0)) {
        return Err(Error::invalid("batch", "the network's SDF has no surface inside the fit's grid"));
    }
    Ok(sdf)
}

fn report_base(it: &Item, hash: &str, run: &str, files: &[PathBuf]) -> serde_json::Value {
    json!({
        "id": it.id,
        "kind": it.source.kind().name(),
        "hash": hash,
        "run": run,
        "finished_unix": unix_now(),
        "inputs": files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>(),
        "overrides": it.options,
    })
}

fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    let mut text = serde_json::to_vec_pretty(v).map_err(|e| Error::format(path, e.to_string()))?;
    text.push(b'\n');
    crate::io::write_file(path, &text)
}

/// Writes and commits one computed item; returns its row.
fn write_item(it: &Item, c: Computed, layout: &Layout, opts: &BatchOptions, run: &str) -> Result<Row> {
    let dir = layout.stage(&it.id)?;
    let t = Instant::now();
    let mut sizes = serde_json::Map::new();
    for f in &opts.formats {
        let p = dir.join(format!("mesh.{}", f.ext()));
        c.mesh.save(&p)?;
    }
    image::save_png(dir.join("preview.png"), &c.preview, PngDepth::Eight)?;
    image::save_png(dir.join("thumb.png"), &c.thumb, PngDepth::Eight)?;
    let mut stages = c.stages;
    stages.insert("write".into(), t.elapsed().as_secs_f64());
    let mut outputs = Vec::new();
    for e in std::fs::read_dir(&dir).map_err(|e| Error::io(&dir, e))? {
        let e = e.map_err(|e| Error::io(&dir, e))?;
        let name = e.file_name().to_string_lossy().into_owned();
        sizes.insert(name.clone(), json!(e.metadata().map(|m| m.len()).unwrap_or(0)));
        outputs.push(name);
    }
    outputs.sort();
    let total: f64 = stages.values().sum();
    let mut r = report_base(it, &c.hash, run, &c.files);
    let extra = json!({
        "status": "ok",
        "mode": opts.mode,
        "weights": opts.weights,
        "texture_weights": opts.texture_weights,
        "device": c.device,
        "seconds": stages,
        "seconds_total": total,
        "vertices": c.mesh.positions.len(),
        "triangles": c.mesh.triangles.len(),
        "bounds": c.mesh.bounds(),
        "frame": "Y-up, azimuth-0 camera on -Z (DiMeR's OBJ frame); normalised object frame, 1 unit = 1 m",
        "floaters": c.floaters,
        "decimation": c.decimation,
        "warnings": c.warnings,
        "outputs": outputs.iter().cloned().chain(["report.json".to_string()]).collect::<Vec<_>>(),
        "bytes": sizes,
    });
    merge(&mut r, extra);
    write_json(&dir.join("report.json"), &r)?;
    layout.commit(&it.id)?;
    Ok(Row {
        id: it.id.clone(),
        status: "ok".into(),
        kind: it.source.kind().name().into(),
        reused: false,
        reason: None,
        seconds: total,
        vertices: c.mesh.positions.len(),
        triangles: c.mesh.triangles.len(),
        hash: c.hash,
        run: run.into(),
        thumb: Some(c.thumb),
    })
}

fn merge(a: &mut serde_json::Value, b: serde_json::Value) {
    if let (Some(a), serde_json::Value::Object(b)) = (a.as_object_mut(), b) {
        a.extend(b);
    }
}

struct Failure<'a> {
    reason: &'a str,
    device: &'a str,
    hash: &'a str,
    stages: &'a BTreeMap<String, f64>,
    warnings: &'a [String],
}

fn write_failure(it: &Item, f: &Failure, layout: &Layout, opts: &BatchOptions, run: &str) -> Result<Row> {
    let dir = layout.stage(&it.id)?;
    let mut r = report_base(it, f.hash, run, &it.source.files().unwrap_or_default());
    merge(
        &mut r,
        json!({"status": "failed", "reason": f.reason, "mode": opts.mode, "device": f.device, "seconds": f.stages, "warnings": f.warnings,
               "outputs": ["report.json"]}),
    );
    write_json(&dir.join("report.json"), &r)?;
    layout.commit(&it.id)?;
    Ok(Row {
        id: it.id.clone(),
        status: "failed".into(),
        kind: it.source.kind().name().into(),
        reused: false,
        reason: Some(f.reason.to_string()),
        seconds: f.stages.values().sum(),
        vertices: 0,
        triangles: 0,
        hash: f.hash.into(),
        run: run.into(),
        thumb: None,
    })
}

fn reused_row(it: &Item, r: &serde_json::Value, layout: &Layout) -> Row {
    let thumb = image::load(layout.item_dir(&it.id).join("thumb.png")).ok().map(|t| t.to_rgb());
    Row {
        id: it.id.clone(),
        status: "ok".into(),
        kind: it.source.kind().name().into(),
        reused: true,
        reason: None,
        seconds: r["seconds_total"].as_f64().unwrap_or(0.0),
        vertices: r["vertices"].as_u64().unwrap_or(0) as usize,
        triangles: r["triangles"].as_u64().unwrap_or(0) as usize,
        hash: r["hash"].as_str().unwrap_or_default().into(),
        run: r["run"].as_str().unwrap_or_default().into(),
        thumb,
    }
}

fn writer(
    items: &[&Item],
    layout: &Layout,
    opts: &BatchOptions,
    run: &str,
    from_gpu: Receiver<Done>,
    progress: Progress,
) -> Result<BatchSummary> {
    let mut rows: Vec<Option<Row>> = vec![None; items.len()];
    let mut summary = BatchSummary::default();
    let mut last_write = Instant::now() - Duration::from_secs(10);
    let mut finished_n = 0;
    for done in from_gpu {
        let (index, row) = match done {
            Done::Reused(index, r) => {
                summary.reused += 1;
                (index, reused_row(items[index], &r, layout))
            }
            Done::Computed(c) => {
                let index = c.index;
                let (stages, device) = (c.stages.clone(), c.device.clone());
                let it = items[index];
                let tw = Instant::now();
                let written = write_item(it, *c, layout, opts, run);
                *summary.stages.entry("write".into()).or_default() += tw.elapsed().as_secs_f64();
                let row = match written {
                    Ok(row) => {
                        summary.computed += 1;
                        row
                    }
                    Err(e) => {
                        summary.failed += 1;
                        let reason = format!("writing the outputs: {e}");
                        let f = Failure { reason: &reason, device: &device, hash: "", stages: &stages, warnings: &[] };
                        write_failure(it, &f, layout, opts, run)?
                    }
                };
                for (k, v) in &stages {
                    *summary.stages.entry(k.clone()).or_default() += v;
                }
                (index, row)
            }
            Done::Failed { index, hash, reason, stages, warnings, device } => {
                summary.failed += 1;
                let f = Failure { reason: &reason, device: &device, hash: &hash, stages: &stages, warnings: &warnings };
                (index, write_failure(items[index], &f, layout, opts, run)?)
            }
        };
        finished_n += 1;
        progress(&row, finished_n, items.len());
        rows[index] = Some(row);
        if last_write.elapsed() >= Duration::from_secs(1) {
            write_summaries(layout, &opts.shard, &rows)?;
            last_write = Instant::now();
        }
    }
    write_summaries(layout, &opts.shard, &rows)?;
    summary.rows = rows.into_iter().flatten().collect();
    Ok(summary)
}

/// Rewrites `summary{TAG}.jsonl`, `.csv` and `contact_sheet{TAG}.png` from the rows so far.
fn write_summaries(layout: &Layout, shard: &Shard, rows: &[Option<Row>]) -> Result<()> {
    let tag = shard.tag();
    let done: Vec<&Row> = rows.iter().flatten().collect();
    let mut jsonl = String::new();
    let mut csv = String::from("id,status,kind,reused,seconds,vertices,triangles,hash,run,reason\n");
    for r in &done {
        jsonl += &serde_json::to_string(r).map_err(|e| Error::invalid("batch", e.to_string()))?;
        jsonl.push('\n');
        let reason = r.reason.as_deref().unwrap_or("").replace(['\n', '\r'], " ").replace('"', "'");
        csv += &format!(
            "{},{},{},{},{:.3},{},{},{},{},\"{}\"\n",
            r.id, r.status, r.kind, r.reused, r.seconds, r.vertices, r.triangles, r.hash, r.run, reason
        );
    }
    crate::io::write_file(layout.out.join(format!("summary{tag}.jsonl")), jsonl.as_bytes())?;
    crate::io::write_file(layout.out.join(format!("summary{tag}.csv")), csv.as_bytes())?;
    let thumbs: Vec<Option<&Image>> = done.iter().map(|r| r.thumb.as_ref()).collect();
    let failed: Vec<bool> = done.iter().map(|r| r.status != "ok").collect();
    let sheet = contact_sheet(&thumbs, &failed, 10);
    image::save_png(layout.out.join(format!("contact_sheet{tag}.png")), &sheet, PngDepth::Eight)
}
