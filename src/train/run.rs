//! A geometry training run over a dataset folder (`dimer train`): the run folder holds
//! `train.json` (the run's settings, written first), `log.jsonl` (one `StepLog` per line),
//! `loss.png` (the curves, redrawn at each checkpoint), `model.safetensors` (the weights at the
//! end, for `dimer reconstruct --weights`) and the checkpoints of
//! [`Trainer::save`](super::geometry::Trainer::save). Which object and which views a step uses
//! is a function of (seed, step) alone, and the trainer's own RNG travels in the checkpoint, so
//! a resumed run repeats an uninterrupted one exactly.

use super::data::{Dataset, Object};
use super::geometry::{GeometryOpts, GeometrySample, StepLog, Trainer};
use super::optim::Schedule;
use super::parallel::DataParallel;
use crate::model::{vit, Weights};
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
    /// Input views per sample (drawn from the object's views).
    pub views: usize,
    /// Objects per step (gradient accumulation).
    #[serde(default = "one")]
    pub batch: usize,
    /// Camera-embedding noise amplitude at training time (uniform; the paper's "slight noise").
    #[serde(default)]
    pub camera_noise: f32,
    pub steps: u32,
    pub checkpoint_every: u32,
    pub seed: u64,
    pub hyper: Hyper,
    pub schedule: Schedule,
    pub geometry: GeometryOpts,
    /// Data-parallel processes; `batch` is per process (the global batch is world × batch).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub world: usize,
}

fn one() -> usize {
    1
}

fn is_one(n: &usize) -> bool {
    *n == 1
}

/// The object index and view indices of draw `step`, from (seed, step) only.
pub fn pick(seed: u64, step: u32, objects: usize, views_of: &dyn Fn(usize) -> usize, k: usize) -> (usize, Vec<usize>) {
    let mut rng = SplitMix64::new(seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let o = (rng.next_u64() % objects as u64) as usize;
    let n = views_of(o);
    let mut idx: Vec<usize> = (0..n).collect();
    for i in 0..k.min(n) {
        let j = i + (rng.next_u64() % (n - i) as u64) as usize;
        idx.swap(i, j);
    }
    idx.truncate(k.min(n));
    (o, idx)
}

/// The model inputs for `views` of `obj`; with `noise = Some((amplitude, seed))` every camera
/// embedding entry gets U(−amplitude, amplitude) added (DiMeR's camera noise; 0.02 in training).
fn sample(
    ctx: &Context,
    w: &Weights,
    obj: &Object,
    sdf: &Tensor,
    views: &[usize],
    noise: Option<(f32, u64)>,
) -> Result<GeometrySample> {
    let res = w.config.input_res;
    let data: Vec<Vec<f32>> = views.iter().map(|&i| obj.normals[i].data.clone()).collect();
    let mut embs: Vec<[f32; 16]> = views.iter().map(|&i| obj.embeddings[i]).collect();
    if let Some((a, seed)) = noise.filter(|n| n.0 > 0.0) {
        let mut rng = SplitMix64::new(seed);
        for e in &mut embs {
            for v in e.iter_mut() {
                *v += a * (2.0 * rng.uniform() as f32 - 1.0);
            }
        }
    }
    let (normals, cameras) = vit::upload_inputs(ctx, &data, res, &embs)?;
    Ok(GeometrySample {
        normals,
        cameras,
        sdf: sdf.clone(),
        grid_n: obj.info.grid as usize,
        grid_scale: obj.info.grid_scale,
    })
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

/// One validation point: the mean losses over the validation objects after `step`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ValLog {
    pub step: u32,
    pub objects: usize,
    pub loss: f32,
    pub l_sdf: f32,
    pub l_eik: f32,
}

/// Mean losses of the trainer's weights over (up to `max`) objects of `val`, each with its first
/// `k` views and fixed eikonal points.
fn validate(ctx: &Context, t: &Trainer, val: &Dataset, k: usize, max: usize) -> Result<ValLog> {
    let n = val.objects.len().min(max);
    let (mut loss, mut l_sdf, mut l_eik) = (0.0, 0.0, 0.0);
    for (i, o) in val.objects.iter().take(n).enumerate() {
        let views: Vec<usize> = (0..k.min(o.normals.len())).collect();
        let sdf = Tensor::from_f32(ctx, &o.sdf, [o.sdf.len()])?;
        let (l, ls, le) = t.evaluate(&sample(ctx, &t.weights, o, &sdf, &views, None)?, 1000 + i as u64)?;
        loss += l / n as f32;
        l_sdf += ls / n as f32;
        l_eik += le / n as f32;
    }
    Ok(ValLog { step: t.steps(), objects: n, loss, l_sdf, l_eik })
}

fn draw(run: &Path, log: &[StepLog], val: &[ValLog]) -> Result<()> {
    let series = vec![
        log.iter().map(|s| (s.step, s.loss)).collect(),
        log.iter().map(|s| (s.step, s.l_sdf)).collect(),
        log.iter().map(|s| (s.step, s.l_eik)).collect(),
        val.iter().map(|s| (s.step, s.l_sdf)).collect(),
    ];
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
        let t = Trainer::new(init, cfg.hyper, cfg.schedule, cfg.geometry, cfg.seed);
        (t, cfg.clone())
    };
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
            let (oi, views) = pick(cfg.seed, draw, data.objects.len(), &|o| data.objects[o].normals.len(), cfg.views);
            let noise = Some((cfg.camera_noise, cfg.seed ^ 0xCA3E_0000 ^ draw as u64));
            batch.push(sample(ctx, &trainer.weights, &data.objects[oi], &sdfs[oi], &views, noise)?);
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
            if let Some(v) = val {
                vals.push(validate(ctx, &trainer, v, cfg.views, 16)?);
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
