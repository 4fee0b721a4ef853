//! `dimer fit`: a mesh from a few views by optimisation, with no learned weights. A dense SDF
//! grid is optimised through DMC (FlexiCubes without weights, training split) and the
//! differentiable renderer (`render::diff`) with Adam against the views' normals, depth and
//! masks (the geometry branch's L_nor, L_dep, L_mask, paper §3.2) plus the eikonal regulariser.
//!
//! Schedule: coarse to fine (`Stage`: grid cubes per side, iterations, render size); the first
//! grid is the signed distance of the views' depth hull (space carving with the depth maps; the
//! visual hull of the masks when there is no depth), computed on at most a 64-cube grid
//! and trilinearly resampled; each later stage starts from the previous grid resampled
//! trilinearly onto the finer one. [`fit_from`] starts from a given first grid instead (e.g. the
//! network's SDF, `dimer batch --mode feedforward+fit`). The learning rate is `lr` at 64 cubes and scales with the
//! cell size, decaying ×10 over each stage. Checkpoints (the grid, Adam's moments, stage and step) are written atomically to
//! the work folder and a rerun resumes from them.
//!
//! Frames: the fit runs in the views' frame (triplane, Z-up, scaled by `frame_scale` when the
//! views were rendered with `--frame fit`); the result is scaled back by 1/`frame_scale`.

use super::fit_views::FitViews;
use super::losses::rendered_view_losses;
use crate::autodiff::Tape;
use crate::eval::baselines::{carved_field, visual_hull, Mask};
use crate::geometry::flexicubes::{extract, Method};
use crate::geometry::losses::{eikonal_loss, Eikonal};
use crate::geometry::sdf_grid::{sdf_grid, Grid};
use crate::mesh::Mesh;
use crate::ops::adamw::{adamw_update, Hyper};
use crate::ops::axpy::axpby;
use crate::render::camera::Camera;
use crate::render::diff::Surface;
use crate::render::losses::ViewTargets;
use crate::tensor::{DType, Tensor};
use crate::{Context, Error, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// One stage of the schedule.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stage {
    /// Cubes per side of the SDF grid.
    pub grid: u32,
    pub iterations: u32,
    /// Render size (divides the views' size).
    pub res: u32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FitOptions {
    pub stages: Vec<Stage>,
    pub lr: f32,
    pub w_normal: f32,
    pub w_depth: f32,
    pub w_mask: f32,
    pub w_eikonal: f32,
    pub eikonal_points: usize,
    /// Side of the cube the grid spans, centred at the origin (2 = [−1, 1]; a little more gives
    /// DMC room at the border).
    pub scale: f32,
    pub checkpoint_every: u32,
    pub seed: u32,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            stages: vec![Stage { grid: 64, iterations: 120, res: 256 }, Stage { grid: 128, iterations: 80, res: 256 }],
            lr: 2e-3,
            w_normal: 1.0,
            w_depth: 1.0,
            w_mask: 1.0,
            w_eikonal: 0.01,
            eikonal_points: 50_000,
            scale: 2.1,
            checkpoint_every: 50,
            seed: 0,
        }
    }
}

/// One logged step.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct FitStep {
    pub step: u32,
    pub stage: u32,
    pub loss: f32,
    pub normal: f32,
    pub depth: f32,
    pub mask: f32,
    pub eikonal: f32,
    pub triangles: u32,
}

/// The saved state (`state.json` + `sdf.bin` in the work folder).
#[derive(Serialize, Deserialize)]
struct State {
    options: FitOptions,
    stage: u32,
    /// Steps done in this stage.
    done: u32,
    log: Vec<FitStep>,
    /// FNV-1a of the initial grid's values (`fit_from`), `None` for the hull: a resume with
    /// another start is refused. Absent in older states (read as the hull).
    #[serde(default)]
    init: Option<String>,
}

pub struct FitResult {
    /// In the normalised frame of the views (triplane, Z-up), scaled back by 1/frame_scale.
    pub mesh: Mesh,
    pub log: Vec<FitStep>,
    /// The fraction of the surface area no view sees (at the last stage's render size).
    pub unseen_area: f32,
}

/// Progress reports: (steps done, steps in all, the last step).
pub type Progress<'a> = &'a mut dyn FnMut(u32, u32, &FitStep);

/// Runs (or resumes, from `work`) the fit of `views`, starting from the views' hull.
pub fn fit(ctx: &Context, views: &FitViews, opts: &FitOptions, work: &Path, progress: Progress) -> Result<FitResult> {
    fit_from(ctx, views, opts, None, work, progress)
}

/// [`fit`], starting from `init` when given: the SDF on the first stage's grid
/// (`(stages[0].grid + 1)³` values, negative inside, layout of `geometry::sdf_grid`) over
/// [−scale/2, scale/2]³ **in the views' frame** (the normalised object scaled by
/// `views.frame_scale`, where the cameras are). Resuming checks that `init` is the one the
/// state was started from.
pub fn fit_from(
    ctx: &Context,
    views: &FitViews,
    opts: &FitOptions,
    init: Option<&Tensor>,
    work: &Path,
    progress: Progress,
) -> Result<FitResult> {
    check_options(views, opts)?;
    let g = opts.stages[0].grid;
    let init = match init {
        Some(t) => Some(check_init(t, g)?),
        None => None,
    };
    let init_id = init.as_ref().map(|(_, id)| id.clone());
    std::fs::create_dir_all(work).map_err(|e| Error::io(work, e))?;
    let total: u32 = opts.stages.iter().map(|s| s.iterations).sum();
    let (mut state, mut sdf, mut moments) = match load_state(ctx, work, opts, &init_id)? {
        Some(s) => s,
        None => {
            let sdf = match init {
                // A copy: the fit updates its grid in place.
                Some((v, _)) => Tensor::from_f32(ctx, &v, v.len())?,
                None => hull_sdf(ctx, views, g, opts.scale)?,
            };
            (State { options: opts.clone(), stage: 0, done: 0, log: Vec::new(), init: init_id }, sdf, None)
        }
    };
    let cams: Vec<_> = views.views.iter().map(|v| v.camera).collect();
    while (state.stage as usize) < opts.stages.len() {
        let st = opts.stages[state.stage as usize];
        let targets = views.targets(ctx, st.res)?;
        let n = sdf.numel();
        let (m, v) = match moments.take() {
            Some(mv) => mv,
            None => (Tensor::zeros(ctx, n, DType::F32)?, Tensor::zeros(ctx, n, DType::F32)?),
        };
        while state.done < st.iterations {
            let rec = step(&sdf, &m, &v, &cams, &targets, st, opts, &state)?;
            state.done += 1;
            state.log.push(rec);
            let finished: u32 =
                opts.stages[..state.stage as usize].iter().map(|s| s.iterations).sum::<u32>() + state.done;
            progress(finished, total, &rec);
            if state.done % opts.checkpoint_every.max(1) == 0 || state.done == st.iterations {
                save_state(work, &state, &sdf, &m, &v)?;
            }
        }
        state.stage += 1;
        state.done = 0;
        if let Some(next) = opts.stages.get(state.stage as usize) {
            sdf = resample(ctx, &sdf, st.grid, next.grid)?;
            let n = sdf.numel();
            moments = Some((Tensor::zeros(ctx, n, DType::F32)?, Tensor::zeros(ctx, n, DType::F32)?));
            let (m, v) = moments.as_ref().expect("set above");
            save_state(work, &state, &sdf, m, v)?;
        }
    }
    let last = opts.stages.last().expect("checked: at least one stage");
    let ext = extract(&sdf, last.grid as usize, opts.scale, Method::Dmc)?;
    let mut mesh = ext.to_mesh()?;
    let unseen = unseen_fraction(&ext.vertices, &ext.faces, &mesh, &cams, last.res)?;
    let s = 1.0 / views.frame_scale;
    for p in mesh.positions.iter_mut() {
        *p = p.map(|x| x * s);
    }
    Ok(FitResult { mesh, log: state.log, unseen_area: unseen })
}

/// The fraction of the surface's area that no view sees (no pixel centre of any view lands on
/// the face): shape there comes from the visual hull and the regulariser, not from the views.
fn unseen_fraction(pos: &Tensor, faces: &Tensor, mesh: &Mesh, cams: &[Camera], res: u32) -> Result<f32> {
    let mut seen = vec![false; mesh.triangles.len()];
    for cam in cams {
        let r = crate::render::raster::raster(pos, faces, cam, res)?;
        for id in r.ids.to_vec_u32()? {
            if id > 0 {
                seen[id as usize - 1] = true;
            }
        }
    }
    let (mut all, mut hidden) = (0f64, 0f64);
    for (t, s) in mesh.triangles.iter().zip(&seen) {
        let [a, b, c] = t.map(|i| glam::Vec3::from_array(mesh.positions[i as usize]).as_dvec3());
        let area = (b - a).cross(c - a).length() * 0.5;
        all += area;
        if !s {
            hidden += area;
        }
    }
    Ok(if all > 0.0 { (hidden / all) as f32 } else { 0.0 })
}

/// Checks an initial grid (size, finite, a sign change); returns its values and fingerprint.
fn check_init(t: &Tensor, grid: u32) -> Result<(Vec<f32>, String)> {
    let n = (grid as usize + 1).pow(3);
    if t.numel() != n {
        return Err(Error::invalid(
            "fit",
            format!("the initial SDF has {} values, the first stage's {grid}-cube grid needs {n}", t.numel()),
        ));
    }
    let v = t.to_vec_f32()?;
    if v.iter().any(|x| !x.is_finite()) {
        return Err(Error::invalid("fit", "the initial SDF holds non-finite values"));
    }
    if !(v.iter().any(|&x| x < 0.0) && v.iter().any(|&x| x > 0.0)) {
        return Err(Error::invalid("fit", "the initial SDF has no surface (no sign change on the first grid)"));
    }
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in v.iter().flat_map(|x| x.to_le_bytes()) {
        h = (h ^ b as u64).wrapping_mul(0x100_0000_01b3);
    }
    Ok((v, format!("{h:016x}")))
}

fn check_options(views: &FitViews, opts: &FitOptions) -> Result<()> {
    if opts.stages.is_empty() {
        return Err(Error::invalid("fit", "no stages"));
    }
    for s in &opts.stages {
        if s.grid < 4 || s.grid > 512 || s.iterations == 0 || s.res == 0 || views.res % s.res != 0 {
            return Err(Error::invalid(
                "fit",
                format!("stage {s:?}: need grid in 4..=512, iterations > 0 and a render size dividing {}", views.res),
            ));
        }
    }
    if !(opts.lr > 0.0 && opts.scale > 0.0) {
        return Err(Error::invalid("fit", "lr and scale must be positive"));
    }
    Ok(())
}

/// The signed distance, on the first grid, of the views' hull: with depth, the **depth hull**
/// (a grid vertex is outside when any view sees it outside the mask or in front of the visible
/// surface, i.e. nearer than that pixel's depth by more than 1.5 cells: space carving, which
/// also removes the concavities some view looks into); without depth, the visual hull.
fn hull_sdf(ctx: &Context, views: &FitViews, grid: u32, scale: f32) -> Result<Tensor> {
    let cams: Vec<_> = views.views.iter().map(|v| v.camera).collect();
    let masks: Vec<Mask> = views.views.iter().map(|v| Mask { res: views.res as usize, values: &v.mask }).collect();
    let g0 = grid.min(64);
    let hull = if views.has_depth() {
        let depths: Vec<&[f32]> = views.views.iter().filter_map(|v| v.depth.as_deref()).collect();
        let field = carved_field(&cams, &masks, Some(&depths), g0 as usize, scale, 1.5 * scale / g0 as f32)?;
        let t = Tensor::from_f32(ctx, &field, field.len())?;
        extract(&t, g0 as usize, scale, Method::Dmc)?.to_mesh()?
    } else {
        visual_hull(ctx, &cams, &masks, g0 as usize, scale)?
    };
    if hull.triangles.is_empty() {
        return Err(Error::invalid(
            "fit",
            format!("{}: the masks' visual hull is empty (do the masks and cameras agree?)", views.dir.display()),
        ));
    }
    let sdf = sdf_grid(ctx, &hull, &Grid::new(g0, scale))?;
    resample(ctx, &sdf, g0, grid)
}

/// The grid of `from` cubes per side resampled trilinearly onto `to` cubes (same extent).
pub fn resample(ctx: &Context, sdf: &Tensor, from: u32, to: u32) -> Result<Tensor> {
    if from == to {
        return Ok(sdf.clone());
    }
    let v = sdf.to_vec_f32()?;
    let (a, b) = (from as usize + 1, to as usize + 1);
    let at = |i: usize, j: usize, k: usize| v[(i * a + j) * a + k];
    let mut out = Vec::with_capacity(b * b * b);
    let coord = |i: usize| {
        let u = i as f64 * from as f64 / to as f64;
        let i0 = (u.floor() as usize).min(from as usize - 1);
        (i0, (u - i0 as f64) as f32)
    };
    for i in 0..b {
        let (i0, fi) = coord(i);
        for j in 0..b {
            let (j0, fj) = coord(j);
            for k in 0..b {
                let (k0, fk) = coord(k);
                let mut s = 0.0;
                for (di, wi) in [(0, 1.0 - fi), (1, fi)] {
                    for (dj, wj) in [(0, 1.0 - fj), (1, fj)] {
                        for (dk, wk) in [(0, 1.0 - fk), (1, fk)] {
                            s += wi * wj * wk * at(i0 + di, j0 + dj, k0 + dk);
                        }
                    }
                }
                out.push(s);
            }
        }
    }
    Tensor::from_f32(ctx, &out, out.len())
}

#[allow(clippy::too_many_arguments)]
fn step(
    sdf: &Tensor,
    m: &Tensor,
    v: &Tensor,
    cams: &[Camera],
    targets: &[ViewTargets],
    st: Stage,
    opts: &FitOptions,
    state: &State,
) -> Result<FitStep> {
    let tape = Tape::new();
    let s = tape.watch(sdf);
    let ext = extract(&s, st.grid as usize, opts.scale, Method::DmcTraining)?;
    if ext.num_faces() == 0 {
        return Err(Error::invalid("fit", "the surface vanished (no sign change left in the grid)"));
    }
    let surf = Surface::new(&ext.vertices, &ext.faces)?;
    let views: Vec<(&Camera, &ViewTargets)> = cams.iter().zip(targets).collect();
    let r = rendered_view_losses(&surf, &views, [opts.w_normal, opts.w_depth, opts.w_mask])?;
    let step_no = state.log.len() as u32;
    let eik = eikonal_loss(
        &s,
        st.grid as usize,
        opts.scale,
        Eikonal { points: opts.eikonal_points, seed: opts.seed ^ step_no.wrapping_mul(0x9E37_79B9), h: None },
    )?;
    let loss = axpby(1.0, &r.total, opts.w_eikonal, &eik)?;
    let grads = tape.backward(&loss)?;
    let g = grads.get(&s).ok_or_else(|| Error::invalid("fit", "no gradient reached the SDF grid"))?;
    // `lr` at 64 cubes, scaled with the cell size, decaying ×10 over each stage.
    let decay = 0.1f32.powf(state.done as f32 / st.iterations as f32);
    let h = Hyper { lr: opts.lr * 64.0 / st.grid as f32 * decay, weight_decay: 0.0, ..Default::default() };
    adamw_update(sdf, g, m, v, &h, state.done + 1)?;
    let p = r.parts;
    Ok(FitStep {
        step: step_no,
        stage: state.stage,
        loss: loss.item()?,
        normal: p[0],
        depth: p[1],
        mask: p[2],
        eikonal: eik.item()?,
        triangles: ext.num_faces() as u32,
    })
}

fn state_paths(work: &Path) -> (PathBuf, PathBuf) {
    (work.join("state.json"), work.join("sdf.bin"))
}

fn save_state(work: &Path, state: &State, sdf: &Tensor, m: &Tensor, v: &Tensor) -> Result<()> {
    let (js, bin) = state_paths(work);
    let mut bytes = Vec::with_capacity(12 * sdf.numel());
    for t in [sdf, m, v] {
        bytes.extend(t.to_vec_f32()?.iter().flat_map(|x| x.to_le_bytes()));
    }
    crate::io::write_file(&bin, &bytes)?;
    let text = serde_json::to_vec_pretty(state).map_err(|e| Error::format(&js, e.to_string()))?;
    crate::io::write_file(&js, &text)
}

type Loaded = (State, Tensor, Option<(Tensor, Tensor)>);

fn load_state(ctx: &Context, work: &Path, opts: &FitOptions, init: &Option<String>) -> Result<Option<Loaded>> {
    let (js, bin) = state_paths(work);
    if !js.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&js).map_err(|e| Error::io(&js, e))?;
    let state: State = serde_json::from_str(&text).map_err(|e| Error::format(&js, format!("not a fit state: {e}")))?;
    if &state.options != opts {
        return Err(Error::format(
            &js,
            "was written with other fit options: resume with the same options or use a new --work folder",
        ));
    }
    if &state.init != init {
        let name = |i: &Option<String>| i.as_ref().map_or("the views' hull".to_string(), |h| format!("grid {h}"));
        return Err(Error::format(
            &js,
            format!(
                "was started from {}, this fit starts from {}: use a new --work folder",
                name(&state.init),
                name(init)
            ),
        ));
    }
    let g = opts.stages.get(state.stage as usize).map_or(opts.stages.last().expect("checked").grid, |s| s.grid);
    let n = (g as usize + 1).pow(3);
    let bytes = std::fs::read(&bin).map_err(|e| Error::io(&bin, e))?;
    if bytes.len() != 12 * n {
        return Err(Error::format(&bin, format!("{} bytes, expected {} for a {g}-cube grid", bytes.len(), 12 * n)));
    }
    let f: Vec<f32> = bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    if f.iter().any(|x| !x.is_finite()) {
        return Err(Error::format(&bin, "holds non-finite values"));
    }
    let t = |k: usize| Tensor::from_f32(ctx, &f[k * n..(k + 1) * n], n);
    Ok(Some((state, t(0)?, Some((t(1)?, t(2)?)))))
}

/// The picture of a fit: one row per view, the input normal map, the fitted mesh's normal map
/// from the same camera, and the masks compared (grey both, red input only, blue fit only),
/// each `tile` pixels (normals in the render frame encoded (n+1)/2, white background, as
/// `dimer render` writes them). `mesh` is the fit's result (divided by `frame_scale`).
pub fn write_fit_sheet(ctx: &Context, views: &FitViews, mesh: &Mesh, path: &Path, tile: u32) -> Result<()> {
    use crate::render::camera::triplane_to_render;
    use crate::render::gt::{render_view, GtOptions, Pass};
    use crate::render::raster::{GpuMesh, NormalMode};
    let mut m = mesh.clone();
    for p in m.positions.iter_mut() {
        *p = p.map(|x| x * views.frame_scale);
    }
    let gpu = GpuMesh::upload(ctx, &m, NormalMode::Vertex)?;
    let (t, gap) = (tile as usize, 4usize);
    let cols = 3;
    let (w, h) = (cols * (t + gap) + gap, views.views.len() * (t + gap) + gap);
    let mut px = vec![255u8; w * h * 3];
    let src = views.res as usize;
    for (row, v) in views.views.iter().enumerate() {
        let r = render_view(&gpu, &v.camera, &GtOptions { res: tile, ss: 2, ambient: 0.25 })?;
        let fit_n = r.rgb8(Pass::NormalWorld);
        let y0 = gap + row * (t + gap);
        for y in 0..t {
            for x in 0..t {
                let i = (y * src / t) * src + x * src / t;
                let mi = v.mask[i];
                let n = (triplane_to_render(glam::Vec3::from_array(v.normals[i])) + glam::Vec3::ONE) * 0.5;
                let c = n * mi + glam::Vec3::splat(1.0 - mi);
                let input = [c.x, c.y, c.z].map(crate::io::image::to_u8);
                let j = y * t + x;
                let fitted = [fit_n[3 * j], fit_n[3 * j + 1], fit_n[3 * j + 2]];
                let mf = r.mask(j);
                let cmp = match (mi >= 0.5, mf >= 0.5) {
                    (true, true) => [150, 150, 150],
                    (true, false) => [220, 40, 40],
                    (false, true) => [40, 90, 220],
                    (false, false) => [255, 255, 255],
                };
                for (col, rgb) in [input, fitted, cmp].iter().enumerate() {
                    let o = ((y0 + y) * w + gap + col * (t + gap) + x) * 3;
                    px[o..o + 3].copy_from_slice(rgb);
                }
            }
        }
    }
    let img = crate::io::image::Image::from_u8(w, h, 3, &px)?;
    crate::io::image::save_png(path, &img, crate::io::image::PngDepth::Eight)
}
