//! The geometry branch's training step: K normal maps + cameras → encoder → triplane → SDF head,
//! L_g = w_sdf·L_sdf + w_eik·L_eik (paper §3.2; the rendered terms come with the differentiable
//! rasterizer), backward through the whole network, global-norm clipping, AdamW on a warm-up +
//! cosine schedule. A `Trainer` checkpoints into `ckpt-STEP/` folders (weights, optimizer
//! moments, `state.json` with the step and the RNG state) and moves the `latest` pointer last,
//! each file written atomically, so a run killed at any moment resumes from the last complete
//! checkpoint.

use super::losses::{eikonal_loss, sdf_grid_loss};
use super::optim::{clip_grad_norm, AdamW, Schedule};
use super::parallel::DataParallel;
use super::{named_grads, watch};
use crate::autodiff::Tape;
use crate::model::heads::{Head, PackedHead};
use crate::model::safetensors::{self, LoadDtype, LoadOptions, SaveDtype};
use crate::model::{triplane, vit, Weights};
use crate::ops::adamw::Hyper;
use crate::ops::axpy::axpby;
use crate::seeded::SplitMix64;
use crate::tensor::Tensor;
use crate::{Context, Error, Result};
use std::path::{Path, PathBuf};

/// One training object: K input normal maps [K, S, S, 3] in [0, 1] (S = the config's
/// `input_res`), their camera embeddings [K, 16], and the GT SDF on the (N+1)³ grid with vertex
/// (i/N − 0.5)·scale, [(N+1)³] in grid order.
pub struct GeometrySample {
    pub normals: Tensor,
    pub cameras: Tensor,
    pub sdf: Tensor,
    pub grid_n: usize,
    pub grid_scale: f32,
}

/// Loss weights and sampling of the geometry step.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GeometryOpts {
    pub w_sdf: f32,
    pub w_eik: f32,
    /// Random points per step for L_eik (the paper uses 200K), uniform in [−1, 1]³.
    pub eik_points: usize,
    /// Central-difference step of the eikonal gradient.
    pub eik_h: f32,
    /// Global gradient-norm clip (0: none).
    pub clip: f32,
}

impl Default for GeometryOpts {
    /// The paper's equal weights; 200K eikonal points.
    fn default() -> Self {
        GeometryOpts { w_sdf: 1.0, w_eik: 1.0, eik_points: 200_000, eik_h: 1e-2, clip: 1.0 }
    }
}

/// What one step did.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StepLog {
    pub step: u32,
    pub loss: f32,
    pub l_sdf: f32,
    pub l_eik: f32,
    pub grad_norm: f32,
    pub lr: f32,
}

/// The geometry losses of `w` on one sample: (w_sdf·L_sdf + w_eik·L_eik as a taped [1] tensor,
/// L_sdf, L_eik). `points` are the eikonal points.
pub fn geometry_loss(
    w: &Weights,
    s: &GeometrySample,
    points: &[[f32; 3]],
    o: &GeometryOpts,
) -> Result<(Tensor, f32, f32)> {
    let context = vit::encode(w, &s.normals, &s.cameras)?;
    geometry_loss_from_context(w, &context, s, points, o)
}

/// `geometry_loss` from the encoder's output `context` [1, K·T, d] on (triplane decoder and SDF
/// head only).
pub fn geometry_loss_from_context(
    w: &Weights,
    context: &Tensor,
    s: &GeometrySample,
    points: &[[f32; 3]],
    o: &GeometryOpts,
) -> Result<(Tensor, f32, f32)> {
    let planes = triplane::planes(w, context)?;
    let head = PackedHead::new(w, Head::Sdf)?;
    let l_sdf = sdf_grid_loss(&head, &planes, &s.sdf, s.grid_n, s.grid_scale)?;
    let loss = if o.w_eik != 0.0 && !points.is_empty() {
        let l_eik = eikonal_loss(&head, &planes, points, o.eik_h)?;
        let e = l_eik.item()?;
        return Ok((axpby(o.w_sdf, &l_sdf, o.w_eik, &l_eik)?, l_sdf.item()?, e));
    } else {
        crate::ops::axpy::scale(&l_sdf, o.w_sdf)?
    };
    Ok((loss, l_sdf.item()?, 0.0))
}

/// `n` points uniform in [−1, 1]³ from `rng`.
fn uniform_points(n: usize, rng: &mut SplitMix64) -> Vec<[f32; 3]> {
    (0..n).map(|_| [0; 3].map(|_| (2.0 * rng.uniform() - 1.0) as f32)).collect()
}

/// Everything a checkpoint restores besides tensors.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
struct State {
    step: u32,
    rng: u64,
    opts: GeometryOpts,
    schedule: Schedule,
    hyper: Hyper,
}

/// A geometry-branch training run: weights, optimizer, schedule and the eikonal RNG.
pub struct Trainer {
    pub weights: Weights,
    pub opt: AdamW,
    pub schedule: Schedule,
    pub opts: GeometryOpts,
    rng: SplitMix64,
    /// The ranks a step's gradients are averaged over (data parallel; one process by default).
    pub parallel: DataParallel,
}

impl Trainer {
    pub fn new(weights: Weights, hyper: Hyper, schedule: Schedule, opts: GeometryOpts, seed: u64) -> Trainer {
        Trainer {
            weights,
            opt: AdamW::new(hyper),
            schedule,
            opts,
            rng: SplitMix64::new(seed),
            parallel: DataParallel::default(),
        }
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u32 {
        self.opt.steps()
    }

    /// Eikonal points per sample (none when L_eik is off).
    fn eik_count(&self) -> usize {
        if self.opts.w_eik != 0.0 {
            self.opts.eik_points
        } else {
            0
        }
    }

    /// One optimisation step on `s`.
    pub fn step(&mut self, s: &GeometrySample) -> Result<StepLog> {
        self.step_batch(std::slice::from_ref(s))
    }

    /// One optimisation step on the mean loss of `batch` (gradient accumulation: one forward
    /// and backward per sample, gradients summed in sample order, then scaled by 1/B). Each
    /// sample draws its own eikonal points.
    pub fn step_batch(&mut self, batch: &[GeometrySample]) -> Result<StepLog> {
        if batch.is_empty() {
            return Err(Error::invalid("train", "empty batch"));
        }
        let inv = 1.0 / batch.len() as f32;
        let (mut value, mut l_sdf, mut l_eik) = (0.0f32, 0.0f32, 0.0f32);
        let mut acc: Vec<(String, Tensor)> = Vec::new();
        // Data parallel: this rank's samples are numbers r·B.. of a global batch of W·B, so its
        // eikonal stream skips the points of the ranks before it (and, after the batch, of those
        // after it): every rank's stream stays that of one process with batch W·B.
        let (rank, world) = (self.parallel.rank() as u64, self.parallel.world() as u64);
        let per_rank = 3 * (self.eik_count() * batch.len()) as u64;
        self.rng.skip(rank * per_rank);
        for s in batch {
            let points = uniform_points(self.eik_count(), &mut self.rng);
            let tape = Tape::new();
            let watched = watch(&tape, &self.weights)?;
            let (loss, ls, le) = geometry_loss(&watched, s, &points, &self.opts)?;
            let v = loss.item()?;
            if !v.is_finite() {
                return Err(Error::invalid("train", format!("step {}: loss is {v}", self.steps() + 1)));
            }
            let g = named_grads(&tape.backward(&loss)?, &watched);
            acc = if acc.is_empty() {
                g
            } else {
                acc.into_iter()
                    .zip(g)
                    .map(|((n, a), (m, b))| {
                        debug_assert_eq!(n, m);
                        Ok((n, crate::ops::axpy::add(&a, &b)?))
                    })
                    .collect::<Result<_>>()?
            };
            value += v * inv;
            l_sdf += ls * inv;
            l_eik += le * inv;
        }
        let mut g: Vec<(String, Tensor)> = if batch.len() == 1 {
            acc
        } else {
            acc.into_iter().map(|(n, t)| Ok((n, crate::ops::axpy::scale(&t, inv)?))).collect::<Result<_>>()?
        };
        self.rng.skip((world - 1 - rank) * per_rank);
        // Data parallel: the mean over every rank's batch (nothing happens for one process).
        self.parallel.all_reduce_grads(&mut g)?;
        let [value, l_sdf, l_eik] = self.parallel.mean([value, l_sdf, l_eik])?;
        let grad_norm = clip_grad_norm(&mut g, self.opts.clip)?;
        let lr = self.schedule.at(self.steps() + 1);
        let params: Vec<(&str, &Tensor, &Tensor)> =
            g.iter().map(|(n, gt)| Ok((n.as_str(), self.weights.get(n)?, gt))).collect::<Result<_>>()?;
        self.opt.step(&params, lr)?;
        Ok(StepLog { step: self.steps(), loss: value, l_sdf, l_eik, grad_norm, lr })
    }

    /// The losses of the current weights on `s` without a step (validation); draws eikonal points
    /// from a stream of its own, so validating does not change the training trajectory.
    pub fn evaluate(&self, s: &GeometrySample, seed: u64) -> Result<(f32, f32, f32)> {
        let points = uniform_points(self.eik_count(), &mut SplitMix64::new(seed));
        let (loss, ls, le) = geometry_loss(&self.weights, s, &points, &self.opts)?;
        Ok((loss.item()?, ls, le))
    }

    /// Writes `dir/ckpt-STEP/` (weights f32, optimizer state, state.json) and then points
    /// `dir/latest` at it; older checkpoints but the previous one are removed.
    pub fn save(&self, dir: &Path) -> Result<PathBuf> {
        let step = self.steps();
        let ck = dir.join(format!("ckpt-{step:08}"));
        std::fs::create_dir_all(&ck).map_err(|e| Error::io(&ck, e))?;
        safetensors::save(ck.join("weights.safetensors"), &self.weights, SaveDtype::F32)?;
        self.opt.save(&ck.join("optim.safetensors"), &self.weights.config)?;
        let state =
            State { step, rng: self.rng.state(), opts: self.opts, schedule: self.schedule, hyper: self.opt.hyper };
        let json = serde_json::to_vec_pretty(&state).map_err(|e| Error::invalid("train", e.to_string()))?;
        crate::io::write_file(ck.join("state.json"), &json)?;
        crate::io::write_file(dir.join("latest"), ck.file_name().unwrap().to_string_lossy().as_bytes())?;
        // Keep this checkpoint and the one before it.
        if let Ok(rd) = std::fs::read_dir(dir) {
            let mut old: Vec<PathBuf> = rd
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.is_dir() && p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("ckpt-")))
                .collect();
            old.sort();
            let keep = old.len().saturating_sub(2);
            for p in &old[..keep] {
                let _ = std::fs::remove_dir_all(p);
            }
        }
        Ok(ck)
    }

    /// Restores the run that `save` wrote into `dir` (the checkpoint `dir/latest` names).
    pub fn load(ctx: &Context, dir: &Path) -> Result<Trainer> {
        let latest = dir.join("latest");
        let name = std::fs::read_to_string(&latest).map_err(|e| Error::io(&latest, e))?;
        let ck = dir.join(name.trim());
        let sp = ck.join("state.json");
        let bytes = std::fs::read(&sp).map_err(|e| Error::io(&sp, e))?;
        let st: State = serde_json::from_slice(&bytes).map_err(|e| Error::format(&sp, e.to_string()))?;
        let weights = safetensors::load(
            ctx,
            ck.join("weights.safetensors"),
            &LoadOptions { dtype: LoadDtype::F32, config: None },
        )?;
        let opt = AdamW::load(ctx, &ck.join("optim.safetensors"), st.hyper)?;
        if opt.steps() != st.step {
            return Err(Error::format(&sp, format!("step {} but the optimizer state is at {}", st.step, opt.steps())));
        }
        Ok(Trainer {
            weights,
            opt,
            schedule: st.schedule,
            opts: st.opts,
            rng: SplitMix64::new(st.rng),
            parallel: DataParallel::default(),
        })
    }
}
