//! A geometry training run over a dataset folder (`dimer train`): the run folder holds
//! `train.json` (the run's settings, written first), `log.jsonl` (one `StepLog` per line),
//! `loss.png` (the curves, redrawn at each checkpoint), `model.safetensors` (the weights at the
//! end, for `dimer reconstruct --weights`) and the checkpoints of
//! [`Trainer::save`](super::geometry::Trainer::save). Which object and which views a step uses
//! is a function of (seed, step) alone, and the trainer's own RNG travels in the checkpoint, so
//! a resumed run repeats an uninterrupted one exactly.

use super::data::{Dataset, Object};
use super::geometry::{Extras, GeometryOpts, GeometrySample, Parts, StepLog, Trainer};
use super::optim::Schedule;
use super::parallel::DataParallel;
use super::sample::{draw as draw_sample, Branch, DrawOptions, Source};
use crate::model::Weights;
use crate::ops::adamw::Hyper;
use crate::seeded::SplitMix64;
use crate::tensor::Tensor;
use crate::{Context, Error, Result};
use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

/// The settings of a run (`train.json`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunConfig {
    /// Model config name or file (as `--config` takes it).
    pub config: String,
    #[serde(default)]
    pub branch: Branch,
    /// How samples are drawn (views, supervision, camera noise, scale / shift augmentation).
    #[serde(default)]
    pub draw: DrawOptions,
    /// Objects per step (gradient accumulation).
    #[serde(default = "one")]
    pub batch: usize,
    pub steps: u32,
    pub checkpoint_every: u32,
    pub seed: u64,
    pub hyper: Hyper,
    pub schedule: Schedule,
    pub geometry: GeometryOpts,
    /// Environment maps (`.hdr` / `.exr`) for L_spec / L_diff.
    #[serde(default)]
    pub envs: Vec<std::path::PathBuf>,
    /// The LPIPS network of the image losses (PRM: VGG; AlexNet is ~20× cheaper).
    #[serde(default = "vgg")]
    pub lpips: crate::eval::lpips::Backbone,
    /// Cube side of the environment maps' level 0 (PRM: 512; smaller is faster on a CPU).
    #[serde(default = "env_res")]
    pub env_res: u32,
    /// Held-out objects validated at each checkpoint.
    #[serde(default = "sixteen")]
    pub val_objects: usize,
    /// Data-parallel processes; `batch` is per process (the global batch is world × batch).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub world: usize,
}

fn vgg() -> crate::eval::lpips::Backbone {
    crate::eval::lpips::Backbone::Vgg
}

fn env_res() -> u32 {
    128
}

fn sixteen() -> usize {
    16
}

fn one() -> usize {
    1
}

fn is_one(n: &usize) -> bool {
    *n == 1
}

/// The object index of draw `draw` and the seed of its sample, from (seed, draw) only.
pub fn pick(seed: u64, draw: u32, objects: usize) -> (usize, u64) {
    let mut rng = SplitMix64::new(seed ^ (draw as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let o = (rng.next_u64() % objects as u64) as usize;
    (o, rng.next_u64())
}

/// The sample of `obj` with draw seed `seed` (moved unless `fixed`).
fn sample(
    ctx: &Context,
    w: &Weights,
    cfg: &RunConfig,
    obj: &Object,
    sdf: &Tensor,
    seed: u64,
    fixed: bool,
) -> Result<GeometrySample> {
    let src = Source { name: &obj.info.name, mesh: &obj.mesh, sdf: Some(sdf) };
    draw_sample(
        ctx,
        &src,
        &cfg.draw,
        cfg.branch,
        w.config.input_res,
        obj.info.grid as usize,
        obj.info.grid_scale,
        seed,
        !fixed,
    )
}

/// The parsable lines of a JSON-lines log (a missing file is empty; a torn last line of a killed
/// run is dropped).
fn read_jsonl<T: serde::de::DeserializeOwned>(path: &Path) -> Vec<T> {
    let Ok(text) = std::fs::read_to_string(path) else { return Vec::new() };
    text.lines().filter_map(|l| serde_json::from_str::<T>(l).ok()).collect()
}

/// Writes `items` as a JSON-lines file, atomically.
pub(crate) fn write_jsonl<T: serde::Serialize>(path: &Path, items: &[T]) -> Result<()> {
    let mut text = String::new();
    for x in items {
        text.push_str(&serde_json::to_string(x).map_err(|e| Error::invalid("train", e.to_string()))?);
        text.push('\n');
    }
    crate::io::write_file(path, text.as_bytes())
}

/// One validation point: the mean losses over the validation objects after `step` and, for
/// the geometry branch, the mean Chamfer distance and F1@0.1 of their extracted meshes
/// (`dimer eval`'s code: 32K points, `rescale` alignment).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ValLog {
    pub step: u32,
    pub objects: usize,
    pub loss: f32,
    #[serde(flatten)]
    pub parts: Parts,
    #[serde(default)]
    pub cd: f32,
    #[serde(default)]
    pub f1: f32,
}

/// Mean losses of the trainer's weights over (up to `cfg.val_objects`) objects of `val`, each
/// unmoved, with cameras and points fixed by its index; for the geometry branch also CD / F1
/// of the extracted meshes, and `sheet` (when given) shows the first four: GT | prediction.
fn validate(ctx: &Context, t: &Trainer, cfg: &RunConfig, val: &Dataset, sheet: Option<&Path>) -> Result<ValLog> {
    let n = val.objects.len().min(cfg.val_objects);
    let (mut loss, mut parts, mut cd, mut f1) = (0.0, Parts::default(), 0.0, 0.0);
    let mut tiles = Vec::new();
    for (i, o) in val.objects.iter().take(n).enumerate() {
        let sdf = Tensor::from_f32(ctx, &o.sdf, [o.sdf.len()])?;
        let s = sample(ctx, &t.weights, cfg, o, &sdf, 0x7A11_0000 + i as u64, true)?;
        let (l, p) = t.evaluate(&s, 1000 + i as u64)?;
        loss += l / n as f32;
        parts.add_scaled(&p, 1.0 / n as f32);
        if t.branch == Branch::Geometry {
            let mesh = predicted_mesh(&t.weights, &s)?;
            let (c, f) = score(ctx, &mesh, &o.mesh)?;
            cd += c / n as f32;
            f1 += f / n as f32;
            if sheet.is_some() && tiles.len() < 4 {
                tiles.push((o.mesh.clone(), mesh));
            }
        }
    }
    if let Some(path) = sheet.filter(|_| !tiles.is_empty()) {
        write_val_sheet(ctx, &tiles, path)?;
    }
    Ok(ValLog { step: t.steps(), objects: n, loss, parts, cd, f1 })
}

/// The geometry network's mesh for `s`: its SDF on the sample's grid, DMC.
fn predicted_mesh(w: &Weights, s: &GeometrySample) -> Result<crate::mesh::Mesh> {
    use crate::model::heads::{Head, PackedHead};
    let planes = crate::model::triplane::planes(w, &crate::model::vit::encode(w, &s.images, &s.cameras)?)?;
    let grid = PackedHead::new(w, Head::Sdf)?.query_grid(&planes, s.grid_n, s.grid_scale)?;
    let grid = crate::ops::layout::reshape(&grid, [grid.numel()])?;
    crate::geometry::flexicubes::extract(&grid, s.grid_n, s.grid_scale, crate::geometry::flexicubes::Method::Dmc)?
        .to_mesh()
}

/// (CD-L2 mean, F1@0.1) of `pred` against `gt` as `dimer eval` scores them (32K surface points
/// each, `rescale`); an empty prediction scores (1, 0).
fn score(ctx: &Context, pred: &crate::mesh::Mesh, gt: &crate::mesh::Mesh) -> Result<(f32, f32)> {
    use crate::eval::chamfer::{score_points, Align};
    use crate::eval::sample::sample_surface;
    if pred.triangles.is_empty() {
        return Ok((1.0, 0.0));
    }
    let p = sample_surface(pred, 32_768, 1, false, "prediction")?.points;
    let g = sample_surface(gt, 32_768, 2, false, "ground truth")?.points;
    let s = score_points(ctx, &p, &g, Align::Rescale, 0.1)?;
    Ok((s.cd_l2_mean as f32, s.fscore.f1 as f32))
}

/// One row per object: the GT mesh's and the prediction's world normals from two cameras.
fn write_val_sheet(ctx: &Context, tiles: &[(crate::mesh::Mesh, crate::mesh::Mesh)], path: &Path) -> Result<()> {
    use crate::render::camera::Camera;
    use crate::render::gt::{render_view, GtOptions, Pass};
    use crate::render::raster::{GpuMesh, NormalMode};
    let (t, gap) = (128usize, 4usize);
    let cams = [Camera::orbit(30.0, 20.0, 4.0, 30.0), Camera::orbit(210.0, -10.0, 4.0, 30.0)];
    let cols = 2 * cams.len();
    let (w, h) = (cols * (t + gap) + gap, tiles.len() * (t + gap) + gap);
    let mut px = vec![255u8; w * h * 3];
    for (row, (gt, pred)) in tiles.iter().enumerate() {
        for (m, mesh) in [gt, pred].iter().enumerate() {
            if mesh.triangles.is_empty() {
                continue;
            }
            let gpu = GpuMesh::upload(ctx, mesh, NormalMode::Vertex)?;
            for (c, cam) in cams.iter().enumerate() {
                let v = render_view(&gpu, cam, &GtOptions { res: t as u32, ss: 2, ambient: 0.25 })?;
                let rgb = v.rgb8(Pass::NormalWorld);
                let (x0, y0) = (gap + (c * 2 + m) * (t + gap), gap + row * (t + gap));
                for y in 0..t {
                    let o = ((y0 + y) * w + x0) * 3;
                    px[o..o + 3 * t].copy_from_slice(&rgb[y * t * 3..(y + 1) * t * 3]);
                }
            }
        }
    }
    let img = crate::io::image::Image::from_u8(w, h, 3, &px)?;
    crate::io::image::save_png(path, &img, crate::io::image::PngDepth::Eight)
}

fn draw(run: &Path, log: &[StepLog], val: &[ValLog]) -> Result<()> {
    let series = vec![log.iter().map(|s| (s.step, s.loss)).collect(), val.iter().map(|s| (s.step, s.loss)).collect()];
    super::plot::loss_curve(&run.join("loss.png"), &series)
}

/// How a run ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Ended {
    /// All `steps` done; `model.safetensors` written.
    Done,
    /// `stop` was raised (SIGINT / SIGTERM): a checkpoint of the last finished step was written.
    Stopped,
}

/// Trains from `init` (or, with `resume`, from the run folder's latest checkpoint, with its
/// `train.json`; `cfg.steps` may extend the run) and returns the whole log. `progress(log)` after
/// each step. When `stop` becomes true the run checkpoints after the current step and returns.
/// With `parallel` over several ranks (`cfg.world` of them) each takes its share of every
/// step's draws, and only rank 0 writes the run folder ([`super::parallel`]).
#[allow(clippy::too_many_arguments)]
pub fn train(
    ctx: &Context,
    data: &Dataset,
    init: Weights,
    run: &Path,
    cfg: &RunConfig,
    resume: bool,
    val: Option<&Dataset>,
    stop: &AtomicBool,
    progress: &mut dyn FnMut(&StepLog),
    parallel: DataParallel,
) -> Result<(Vec<StepLog>, Ended)> {
    let root = parallel.is_root();
    if root {
        std::fs::create_dir_all(run).map_err(|e| Error::io(run, e))?;
    }
    let cfg_path = run.join("train.json");
    let (mut trainer, cfg) = if resume && run.join("latest").is_file() {
        let bytes = std::fs::read(&cfg_path).map_err(|e| Error::io(&cfg_path, e))?;
        let saved: RunConfig = serde_json::from_slice(&bytes).map_err(|e| Error::format(&cfg_path, e.to_string()))?;
        let t = Trainer::load(ctx, run)?;
        (t, RunConfig { steps: cfg.steps, ..super::parallel::reshard(saved, cfg.world, &cfg_path)? })
    } else {
        let t = Trainer::new(init, cfg.hyper, cfg.schedule, cfg.geometry, cfg.seed).with_branch(cfg.branch);
        (t, cfg.clone())
    };
    trainer.extras = extras(ctx, &cfg)?;
    let json = serde_json::to_vec_pretty(&cfg).map_err(|e| Error::invalid("train", e.to_string()))?;
    // Data parallel: every rank has the same settings, data and weights, or none starts.
    trainer.parallel = parallel;
    super::parallel::check_start(&mut trainer, &json, data, cfg.world)?;
    if root {
        crate::io::write_file(&cfg_path, &json)?;
    }
    // The log up to the checkpoint (a killed run may have logged steps past it).
    let log_path = run.join("log.jsonl");
    let upto = trainer.steps();
    let mut log: Vec<StepLog> = read_jsonl::<StepLog>(&log_path).into_iter().filter(|s| s.step <= upto).collect();
    let mut file = if root {
        write_jsonl(&log_path, &log)?;
        Some(std::fs::OpenOptions::new().append(true).open(&log_path).map_err(|e| Error::io(&log_path, e))?)
    } else {
        None
    };
    let val_path = run.join("val.jsonl");
    let mut vals: Vec<ValLog> = read_jsonl::<ValLog>(&val_path).into_iter().filter(|v| v.step <= upto).collect();
    let sdfs: Vec<Tensor> =
        data.objects.iter().map(|o| Tensor::from_f32(ctx, &o.sdf, [o.sdf.len()])).collect::<Result<_>>()?;
    while trainer.steps() < cfg.steps {
        let step = trainer.steps() + 1;
        let b = cfg.batch.max(1);
        let mut batch = Vec::with_capacity(b);
        for j in 0..b {
            // Rank r's share of the global batch of world × b draws.
            let draw = (step - 1) * (cfg.world * b) as u32 + (trainer.parallel.rank() * b + j) as u32 + 1;
            let (oi, seed) = pick(cfg.seed, draw, data.objects.len());
            batch.push(sample(ctx, &trainer.weights, &cfg, &data.objects[oi], &sdfs[oi], seed, false)?);
        }
        let l = trainer.step_batch(&batch)?;
        if let Some(file) = file.as_mut() {
            let line = serde_json::to_string(&l).map_err(|e| Error::invalid("train", e.to_string()))?;
            writeln!(file, "{line}").map_err(|e| Error::io(&log_path, e))?;
        }
        log.push(l);
        progress(&l);
        // A signal that reached any rank stops them all at this step.
        let stopping = trainer.parallel.any(stop.load(Ordering::SeqCst))?;
        let checkpoint = cfg.checkpoint_every > 0 && step % cfg.checkpoint_every == 0 || step == cfg.steps || stopping;
        if checkpoint {
            trainer.parallel.check_weights(&trainer.weights, step)?;
        }
        if let Some(file) = file.as_mut().filter(|_| checkpoint) {
            file.sync_data().map_err(|e| Error::io(&log_path, e))?;
            trainer.save(run)?;
            if let Some(v) = val.filter(|_| cfg.val_objects > 0) {
                vals.push(validate(ctx, &trainer, &cfg, v, Some(&run.join("val.png")))?);
                write_jsonl(&val_path, &vals)?;
            }
            draw(run, &log, &vals)?;
        }
        if stopping && step < cfg.steps {
            return Ok((log, Ended::Stopped));
        }
    }
    if root {
        crate::model::safetensors::save(
            run.join("model.safetensors"),
            &trainer.weights,
            crate::model::safetensors::SaveDtype::F32,
        )?;
    }
    Ok((log, Ended::Done))
}

/// The environment maps and LPIPS network a run's losses need: envs when L_spec / L_diff are on,
/// LPIPS (`cfg.lpips`) when its weight is not zero and the weights are installed
/// (`tools/setup.sh`); without them the image losses are MSE only, with a warning.
fn extras(ctx: &Context, cfg: &RunConfig) -> Result<Extras> {
    let g = &cfg.geometry;
    let pbr = cfg.branch == Branch::Geometry && (g.w_spec != 0.0 || g.w_diff != 0.0) && g.pbr_views > 0;
    let mut envs = Vec::new();
    if pbr {
        if cfg.envs.is_empty() {
            return Err(Error::invalid(
                "train",
                "L_spec / L_diff need environment maps (--env FILE.hdr ...), or set their weights to 0",
            ));
        }
        let o = crate::render::pbr::EnvOptions { res: cfg.env_res, ..Default::default() };
        for p in &cfg.envs {
            envs.push(crate::render::pbr::EnvMap::load(ctx, p, &o)?);
        }
    }
    let images = pbr || cfg.branch == Branch::Texture;
    let lpips = if images && g.w_lpips != 0.0 {
        match crate::eval::lpips::Lpips::load(ctx, cfg.lpips) {
            Ok(l) => Some(l),
            Err(e) => {
                eprintln!("dimer train: warning: LPIPS unavailable ({e}); the image losses are MSE only");
                None
            }
        }
    } else {
        None
    };
    Ok(Extras { envs, lpips })
}
