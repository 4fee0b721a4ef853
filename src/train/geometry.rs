//! The training step of both branches (paper §3.2, §3.3). Geometry: K normal maps + cameras →
//! encoder → triplane → SDF head on the (N+1)³ grid, L_g = w_sdf·L_sdf + w_eik·L_eik (random
//! points) + the rendered terms of the grid's DMC mesh (training split) in each supervision view:
//! L_nor + L_dep + L_mask, and L_spec + L_diff, the light maps under a random environment and
//! roughness against the GT mesh's. Texture: K RGB views → encoder → triplane → RGB head at the
//! GT surface's rasterised points, L_t = MSE + LPIPS against the GT albedo (on the GT
//! geometry: the texture branch learns colour, not shape). Backward through the whole network,
//! global-norm clipping, AdamW on a warm-up + cosine schedule. A `Trainer` checkpoints into
//! `ckpt-STEP/` folders (weights, optimizer moments, `state.json` with the step and the RNG
//! state) and moves the `latest` pointer last, each file written atomically, so a run killed at
//! any moment resumes from the last complete checkpoint.

use super::losses::{eikonal_loss, image_loss, light_maps_of, rendered_view_losses};
use super::optim::{clip_grad_norm, AdamW, Schedule};
use super::parallel::DataParallel;
pub use super::sample::Branch;
use super::{named_grads, watch};
use crate::autodiff::Tape;
use crate::eval::lpips::Lpips;
use crate::geometry::flexicubes::{extract, Method};
use crate::model::heads::{Head, PackedHead};
use crate::model::safetensors::{self, LoadDtype, LoadOptions, SaveDtype};
use crate::model::{triplane, vit, Weights};
use crate::ops::adamw::Hyper;
use crate::ops::axpy::{axpby, scale};
use crate::ops::binary::{add, add_scalar, mul, mul_scalar};
use crate::ops::layout::reshape;
use crate::ops::reduce::mse;
use crate::render::antialias::coverage;
use crate::render::camera::Camera;
use crate::render::diff::{render_geometry, Surface};
use crate::render::interpolate::interpolate_raster;
use crate::render::losses::ViewTargets;
use crate::render::pbr::EnvMap;
use crate::render::raster::raster;
use crate::seeded::SplitMix64;
use crate::tensor::Tensor;
use crate::{Context, Error, Result};
use std::path::{Path, PathBuf};

/// One supervision view: its camera, the GT normals / depth / mask and the GT albedo [r, r, 3]
/// composited over white.
pub struct SupView {
    pub camera: Camera,
    pub targets: ViewTargets,
    pub albedo: Tensor,
}

/// One training object: K input maps [K, S, S, 3] in [0, 1] (normal maps for the geometry
/// branch, RGB for the texture branch; S = the config's `input_res`), their camera embeddings
/// [K, 16], the GT SDF on the (N+1)³ grid with vertex (i/N − 0.5)·scale, [(N+1)³] in grid
/// order, the supervision views and the GT surface (for L_spec / L_diff and the texture branch).
pub struct GeometrySample {
    pub images: Tensor,
    pub cameras: Tensor,
    pub sdf: Tensor,
    pub grid_n: usize,
    pub grid_scale: f32,
    pub views: Vec<SupView>,
    pub gt: Option<Surface>,
}

/// Loss weights and sampling of the step. Weights missing from an older `train.json` read as 0
/// (that run had no such term).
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
    #[serde(default)]
    pub w_normal: f32,
    #[serde(default)]
    pub w_depth: f32,
    #[serde(default)]
    pub w_mask: f32,
    #[serde(default)]
    pub w_spec: f32,
    #[serde(default)]
    pub w_diff: f32,
    /// Supervision views that also get L_spec + L_diff (each under its own environment and
    /// roughness).
    #[serde(default)]
    pub pbr_views: usize,
    /// Weight of LPIPS inside the image losses (L_spec, L_diff, L_t: MSE + w·LPIPS).
    #[serde(default)]
    pub w_lpips: f32,
}

impl Default for GeometryOpts {
    /// The paper's equal weights; 200K eikonal points; light maps in one view.
    fn default() -> Self {
        GeometryOpts {
            w_sdf: 1.0,
            w_eik: 1.0,
            eik_points: 200_000,
            eik_h: 1e-2,
            clip: 1.0,
            w_normal: 1.0,
            w_depth: 1.0,
            w_mask: 1.0,
            w_spec: 1.0,
            w_diff: 1.0,
            pbr_views: 1,
            w_lpips: 1.0,
        }
    }
}

impl GeometryOpts {
    fn rendered(&self) -> bool {
        [self.w_normal, self.w_depth, self.w_mask, self.w_spec, self.w_diff].iter().any(|&w| w != 0.0)
    }
}

/// What the step needs besides weights and samples: environment maps for L_spec / L_diff and
/// the LPIPS network (without it the image losses are MSE only).
#[derive(Default)]
pub struct Extras {
    pub envs: Vec<EnvMap>,
    pub lpips: Option<Lpips>,
}

/// The loss terms of one step (unweighted; the mean over the batch).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Parts {
    pub l_sdf: f32,
    pub l_eik: f32,
    #[serde(default)]
    pub l_normal: f32,
    #[serde(default)]
    pub l_depth: f32,
    #[serde(default)]
    pub l_mask: f32,
    #[serde(default)]
    pub l_spec: f32,
    #[serde(default)]
    pub l_diff: f32,
    #[serde(default)]
    pub l_rgb: f32,
    /// Triangles of the extracted mesh, the mean over the batch (0: no surface yet, rendered
    /// terms skipped).
    #[serde(default)]
    pub faces: f32,
}

impl Parts {
    /// self += k·o.
    pub fn add_scaled(&mut self, o: &Parts, k: f32) {
        self.l_sdf += k * o.l_sdf;
        self.l_eik += k * o.l_eik;
        self.l_normal += k * o.l_normal;
        self.l_depth += k * o.l_depth;
        self.l_mask += k * o.l_mask;
        self.l_spec += k * o.l_spec;
        self.l_diff += k * o.l_diff;
        self.l_rgb += k * o.l_rgb;
        self.faces += k * o.faces;
    }
}

/// What one step did.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StepLog {
    pub step: u32,
    pub loss: f32,
    #[serde(flatten)]
    pub parts: Parts,
    pub grad_norm: f32,
    pub lr: f32,
}

/// The light-map draw of one supervision view: environment index and roughness.
pub type PbrDraw = (usize, f32);

/// Σ wᵢ·tᵢ of taped [1] tensors (none: an error naming the step).
fn weighted_sum(terms: &[(f32, Tensor)]) -> Result<Tensor> {
    let mut it = terms.iter().filter(|(w, _)| *w != 0.0);
    let (w0, t0) = it.next().ok_or_else(|| Error::invalid("train", "every loss weight is zero"))?;
    let mut total = scale(t0, *w0)?;
    for (w, t) in it {
        total = axpby(1.0, &total, *w, t)?;
    }
    Ok(total)
}

/// The geometry losses of `w` on one sample: (L_g as a taped [1] tensor, its terms). `points`
/// are the eikonal points, `pbr` the light-map draws (at most `o.pbr_views` are used).
pub fn geometry_loss(
    w: &Weights,
    s: &GeometrySample,
    points: &[[f32; 3]],
    o: &GeometryOpts,
    extras: &Extras,
    pbr: &[PbrDraw],
) -> Result<(Tensor, Parts)> {
    let context = vit::encode(w, &s.images, &s.cameras)?;
    geometry_loss_from_context(w, &context, s, points, o, extras, pbr)
}

/// `geometry_loss` from the encoder's output `context` [1, K·T, d] on (triplane decoder, SDF
/// head, extraction and rendering).
pub fn geometry_loss_from_context(
    w: &Weights,
    context: &Tensor,
    s: &GeometrySample,
    points: &[[f32; 3]],
    o: &GeometryOpts,
    extras: &Extras,
    pbr: &[PbrDraw],
) -> Result<(Tensor, Parts)> {
    let planes = triplane::planes(w, context)?;
    let head = PackedHead::new(w, Head::Sdf)?;
    let m = (s.grid_n + 1).pow(3);
    s.sdf.expect_shape("geometry_loss", &[m])?;
    let pred = reshape(&head.query_grid(&planes, s.grid_n, s.grid_scale)?, [m])?;
    let l_sdf = mse(&pred, &s.sdf)?;
    let mut parts = Parts { l_sdf: l_sdf.item()?, ..Default::default() };
    let mut terms = vec![(o.w_sdf, l_sdf)];
    if o.w_eik != 0.0 && !points.is_empty() {
        let l_eik = eikonal_loss(&head, &planes, points, o.eik_h)?;
        parts.l_eik = l_eik.item()?;
        terms.push((o.w_eik, l_eik));
    }
    if o.rendered() && !s.views.is_empty() {
        let ext = extract(&pred, s.grid_n, s.grid_scale, Method::DmcTraining)?;
        parts.faces = ext.num_faces() as f32;
        // No surface yet (no sign change in the grid): the 3-D terms alone pull one in.
        if ext.num_faces() > 0 {
            let surf = Surface::new(&ext.vertices, &ext.faces)?;
            let views: Vec<(&Camera, &ViewTargets)> = s.views.iter().map(|v| (&v.camera, &v.targets)).collect();
            let r = rendered_view_losses(&surf, &views, [o.w_normal, o.w_depth, o.w_mask])?;
            [parts.l_normal, parts.l_depth, parts.l_mask] = r.parts;
            terms.push((1.0, r.total));
            let n_pbr = o.pbr_views.min(s.views.len()).min(pbr.len());
            if (o.w_spec != 0.0 || o.w_diff != 0.0) && n_pbr > 0 && !extras.envs.is_empty() {
                let gt = s.gt.as_ref().ok_or_else(|| Error::invalid("train", "L_spec / L_diff need the GT surface"))?;
                let k = 1.0 / n_pbr as f32;
                for (i, &(e, rough)) in pbr.iter().take(n_pbr).enumerate() {
                    let env = &extras.envs[e % extras.envs.len()];
                    let v = &s.views[i];
                    let truth = light_maps_of(env, gt, &render_geometry(gt, &v.camera, v.targets.res)?, rough)?;
                    let p = light_maps_of(env, &surf, &r.renders[i], rough)?;
                    let lp = extras.lpips.as_ref();
                    let spec = image_loss(lp, &p.specular, &truth.specular.detach(), o.w_lpips)?;
                    let diff = image_loss(lp, &p.diffuse, &truth.diffuse.detach(), o.w_lpips)?;
                    parts.l_spec += k * spec.item()?;
                    parts.l_diff += k * diff.item()?;
                    terms.push((k * o.w_spec, spec));
                    terms.push((k * o.w_diff, diff));
                }
            }
        }
    }
    Ok((weighted_sum(&terms)?, parts))
}

/// The texture loss L_t of `w` on one sample: per supervision view, the RGB head at the GT
/// surface's rasterised points (background white), MSE + w_lpips·LPIPS against the GT albedo,
/// averaged over the views.
pub fn texture_loss(w: &Weights, s: &GeometrySample, o: &GeometryOpts, extras: &Extras) -> Result<(Tensor, Parts)> {
    let gt = s.gt.as_ref().ok_or_else(|| Error::invalid("train", "the texture loss needs the GT surface"))?;
    if s.views.is_empty() {
        return Err(Error::invalid("train", "the texture loss needs at least one supervision view"));
    }
    let planes = triplane::planes(w, &vit::encode(w, &s.images, &s.cameras)?)?;
    let head = PackedHead::new(w, Head::Rgb)?;
    let k = 1.0 / s.views.len() as f32;
    let mut terms = Vec::with_capacity(s.views.len());
    let mut l_rgb = 0.0;
    for v in &s.views {
        let r = v.targets.res as usize;
        let ras = raster(&gt.positions, &gt.triangles, &v.camera, r as u32)?;
        let points = reshape(&interpolate_raster(&ras, &gt.positions)?, [r * r, 3])?;
        let rgb = reshape(&head.query(&planes, &points)?, [r, r, 3])?;
        let cover = coverage(&ras)?;
        // rgb·m + (1 − m): the surface's colour over white.
        let pred = add(&mul(&rgb, &cover)?, &add_scalar(&mul_scalar(&cover, -1.0)?, 1.0)?)?;
        let l = image_loss(extras.lpips.as_ref(), &pred, &v.albedo, o.w_lpips)?;
        l_rgb += k * l.item()?;
        terms.push((k, l));
    }
    Ok((weighted_sum(&terms)?, Parts { l_rgb, ..Default::default() }))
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
    #[serde(default)]
    branch: Branch,
}

/// A training run of one branch: weights, optimizer, schedule and the step's RNG (eikonal
/// points, light-map draws).
pub struct Trainer {
    pub weights: Weights,
    pub opt: AdamW,
    pub schedule: Schedule,
    pub opts: GeometryOpts,
    pub branch: Branch,
    /// Environment maps and LPIPS (not part of the checkpoint: the run's config names them).
    pub extras: Extras,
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
            branch: Branch::Geometry,
            extras: Extras::default(),
            rng: SplitMix64::new(seed),
            parallel: DataParallel::default(),
        }
    }

    pub fn with_branch(mut self, branch: Branch) -> Trainer {
        self.branch = branch;
        self
    }

    pub fn with_extras(mut self, extras: Extras) -> Trainer {
        self.extras = extras;
        self
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u32 {
        self.opt.steps()
    }

    /// Eikonal points per sample (none when L_eik is off or for the texture branch).
    fn eik_count(&self) -> usize {
        if self.opts.w_eik != 0.0 && self.branch == Branch::Geometry {
            self.opts.eik_points
        } else {
            0
        }
    }

    /// How many numbers `loss` draws from the step's stream per sample (eikonal points: 3 each;
    /// light maps: an environment and a roughness per view).
    fn draws_per_sample(&self) -> u64 {
        match self.branch {
            Branch::Geometry => 3 * self.eik_count() as u64 + 2 * self.opts.pbr_views as u64,
            Branch::Texture => 0,
        }
    }

    /// The loss of `w` on `s` with this sample's draws from `rng`.
    fn loss(&self, w: &Weights, s: &GeometrySample, rng: &mut SplitMix64) -> Result<(Tensor, Parts)> {
        match self.branch {
            Branch::Geometry => {
                let points = uniform_points(self.eik_count(), rng);
                let pbr: Vec<PbrDraw> =
                    (0..self.opts.pbr_views).map(|_| ((rng.next_u64() >> 32) as usize, rng.uniform() as f32)).collect();
                geometry_loss(w, s, &points, &self.opts, &self.extras, &pbr)
            }
            Branch::Texture => texture_loss(w, s, &self.opts, &self.extras),
        }
    }

    /// One optimisation step on `s`.
    pub fn step(&mut self, s: &GeometrySample) -> Result<StepLog> {
        self.step_batch(std::slice::from_ref(s))
    }

    /// One optimisation step on the mean loss of `batch` (gradient accumulation: one forward
    /// and backward per sample, gradients summed in sample order, then scaled by 1/B). Each
    /// sample draws its own eikonal points and light maps.
    pub fn step_batch(&mut self, batch: &[GeometrySample]) -> Result<StepLog> {
        if batch.is_empty() {
            return Err(Error::invalid("train", "empty batch"));
        }
        let inv = 1.0 / batch.len() as f32;
        let mut value = 0.0f32;
        let mut parts = Parts::default();
        let mut acc: Vec<(String, Tensor)> = Vec::new();
        // Data parallel: this rank's samples are numbers r·B.. of a global batch of W·B, so its
        // stream skips the draws of the ranks before it (and, after the batch, of those after
        // it): every rank's stream stays that of one process with batch W·B.
        let (rank, world) = (self.parallel.rank() as u64, self.parallel.world() as u64);
        let per_rank = self.draws_per_sample() * batch.len() as u64;
        self.rng.skip(rank * per_rank);
        for s in batch {
            let mut rng = self.rng.clone();
            let tape = Tape::new();
            let watched = watch(&tape, &self.weights)?;
            let (loss, p) = self.loss(&watched, s, &mut rng)?;
            self.rng = rng;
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
            parts.add_scaled(&p, inv);
        }
        let mut g: Vec<(String, Tensor)> = if batch.len() == 1 {
            acc
        } else {
            acc.into_iter().map(|(n, t)| Ok((n, crate::ops::axpy::scale(&t, inv)?))).collect::<Result<_>>()?
        };
        self.rng.skip((world - 1 - rank) * per_rank);
        // Data parallel: the mean over every rank's batch (nothing happens for one process).
        self.parallel.all_reduce_grads(&mut g)?;
        let p = &parts;
        let [value, l_sdf, l_eik, l_normal, l_depth, l_mask, l_spec, l_diff, l_rgb, faces] = self
            .parallel
            .mean([value, p.l_sdf, p.l_eik, p.l_normal, p.l_depth, p.l_mask, p.l_spec, p.l_diff, p.l_rgb, p.faces])?;
        let parts = Parts { l_sdf, l_eik, l_normal, l_depth, l_mask, l_spec, l_diff, l_rgb, faces };
        let grad_norm = clip_grad_norm(&mut g, self.opts.clip)?;
        let lr = self.schedule.at(self.steps() + 1);
        let params: Vec<(&str, &Tensor, &Tensor)> =
            g.iter().map(|(n, gt)| Ok((n.as_str(), self.weights.get(n)?, gt))).collect::<Result<_>>()?;
        self.opt.step(&params, lr)?;
        Ok(StepLog { step: self.steps(), loss: value, parts, grad_norm, lr })
    }

    /// The losses of the current weights on `s` without a step (validation); draws eikonal points
    /// and light maps from a stream of its own, so validating does not change the training
    /// trajectory.
    pub fn evaluate(&self, s: &GeometrySample, seed: u64) -> Result<(f32, Parts)> {
        let (loss, p) = self.loss(&self.weights, s, &mut SplitMix64::new(seed))?;
        Ok((loss.item()?, p))
    }

    /// Writes `dir/ckpt-STEP/` (weights f32, optimizer state, state.json) and then points
    /// `dir/latest` at it; older checkpoints but the previous one are removed.
    pub fn save(&self, dir: &Path) -> Result<PathBuf> {
        let step = self.steps();
        let ck = dir.join(format!("ckpt-{step:08}"));
        std::fs::create_dir_all(&ck).map_err(|e| Error::io(&ck, e))?;
        safetensors::save(ck.join("weights.safetensors"), &self.weights, SaveDtype::F32)?;
        self.opt.save(&ck.join("optim.safetensors"), &self.weights.config)?;
        let state = State {
            step,
            rng: self.rng.state(),
            opts: self.opts,
            schedule: self.schedule,
            hyper: self.opt.hyper,
            branch: self.branch,
        };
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
            branch: st.branch,
            extras: Extras::default(),
            rng: SplitMix64::new(st.rng),
            parallel: DataParallel::default(),
        })
    }
}
