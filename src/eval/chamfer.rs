//! Chamfer distance in the two published forms, and the alignment applied before scoring.
//!
//! * `cd_l2_mean` = (mean_p min_g ‖p−g‖ + mean_g min_p ‖g−p‖) / 2 — non-squared, the mean of the
//!   two directions (SyncDreamer / OmniObject3D style); the headline number of our reports.
//! * `cd_sq_sum`  = mean_p min_g ‖p−g‖² + mean_g min_p ‖g−p‖² — squared and summed, as kaolin's
//!   `chamfer_distance` and pytorch3d's `chamfer_distance` defaults.
//!
//! Nearest neighbours are exact and computed on the GPU (`nn`); the means are taken in f64.

use super::fscore::{fscore_from, FScore};
use super::nn::{Nearest, PointGrid};
use crate::{Context, Error, Result};

/// How the prediction is brought to the ground truth before scoring (`--align none|rescale|icp`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Align {
    /// Score the coordinates as given.
    None,
    /// Recentre and rescale both point sets independently into the DiMeR box: AABB centre at
    /// the origin, longest AABB side spanning [-1, 1] (`Mesh::normalize`'s rule).
    Rescale,
    /// `Rescale`, then rigid point-to-point ICP of the prediction onto the ground truth
    /// (`ICP_ITERS` iterations, closed-form Horn/Kabsch step, GPU nearest neighbours).
    Icp,
}

/// ICP iterations of `Align::Icp`.
pub const ICP_ITERS: usize = 10;

impl Align {
    pub fn name(self) -> &'static str {
        match self {
            Align::None => "none",
            Align::Rescale => "rescale",
            Align::Icp => "icp",
        }
    }
    /// One line for reports: exactly what was done.
    pub fn describe(self) -> String {
        match self {
            Align::None => "none (coordinates as given)".into(),
            Align::Rescale => "rescale (each set: AABB centre to origin, longest side to [-1,1])".into(),
            Align::Icp => {
                format!("icp (rescale, then {ICP_ITERS} iterations of rigid point-to-point ICP, prediction onto GT)")
            }
        }
    }
}

/// Geometry metrics of one prediction/ground-truth pair.
#[derive(Clone, Debug)]
pub struct GeometryScores {
    pub cd_l2_mean: f64,
    pub cd_sq_sum: f64,
    /// mean_p min_g ‖p−g‖ (accuracy) and mean_g min_p ‖g−p‖ (completeness).
    pub pred_to_gt: f64,
    pub gt_to_pred: f64,
    pub fscore: FScore,
    /// Final mean squared pred→gt distance of ICP, when it ran.
    pub icp_rms: Option<f64>,
}

/// Both Chamfer forms from the two nearest-neighbour passes.
pub fn chamfer_from(p2g: &Nearest, g2p: &Nearest) -> (f64, f64, f64, f64) {
    let mean = |v: &[f32], sq: bool| -> f64 {
        v.iter().map(|&d| if sq { d as f64 } else { (d as f64).sqrt() }).sum::<f64>() / v.len().max(1) as f64
    };
    let (a, b) = (mean(&p2g.dist2, false), mean(&g2p.dist2, false));
    let sq = mean(&p2g.dist2, true) + mean(&g2p.dist2, true);
    ((a + b) / 2.0, sq, a, b)
}

/// Recentres and rescales a point set into the DiMeR box (in place); returns the AABB centre c
/// and the scale s of the map p ↦ (p − c)·s (identity for an empty set).
pub fn normalize_points(points: &mut [[f32; 3]]) -> ([f64; 3], f64) {
    if points.is_empty() {
        return ([0.0; 3], 1.0);
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points.iter() {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k] as f64);
            hi[k] = hi[k].max(p[k] as f64);
        }
    }
    let c = [0, 1, 2].map(|k| 0.5 * (lo[k] + hi[k]));
    let ext = (0..3).map(|k| hi[k] - lo[k]).fold(0.0f64, f64::max);
    let s = if ext > 0.0 { 2.0 / ext } else { 1.0 };
    for p in points.iter_mut() {
        for k in 0..3 {
            p[k] = ((p[k] as f64 - c[k]) * s) as f32;
        }
    }
    (c, s)
}

/// Best rigid transform (R, t) minimising Σ‖R·a_i + t − b_i‖² (Horn's quaternion method; the
/// 4×4 eigenproblem is solved with cyclic Jacobi rotations in f64).
pub fn rigid_fit(a: &[[f32; 3]], b: &[[f32; 3]]) -> ([[f64; 3]; 3], [f64; 3]) {
    let n = a.len().max(1) as f64;
    let mut ca = [0.0; 3];
    let mut cb = [0.0; 3];
    for (p, q) in a.iter().zip(b) {
        for k in 0..3 {
            ca[k] += p[k] as f64 / n;
            cb[k] += q[k] as f64 / n;
        }
    }
    let mut s = [[0.0f64; 3]; 3];
    for (p, q) in a.iter().zip(b) {
        for i in 0..3 {
            for j in 0..3 {
                s[i][j] += (p[i] as f64 - ca[i]) * (q[j] as f64 - cb[j]);
            }
        }
    }
    let (sxx, sxy, sxz) = (s[0][0], s[0][1], s[0][2]);
    let (syx, syy, syz) = (s[1][0], s[1][1], s[1][2]);
    let (szx, szy, szz) = (s[2][0], s[2][1], s[2][2]);
    let mut m = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ];
    let mut v = [[0.0f64; 4]; 4];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _sweep in 0..50 {
        let off: f64 = (0..4)
            .flat_map(|i| (0..4).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| m[i][j] * m[i][j])
            .sum();
        if off < 1e-30 {
            break;
        }
        for p in 0..4 {
            for q in p + 1..4 {
                if m[p][q].abs() < 1e-300 {
                    continue;
                }
                let theta = (m[q][q] - m[p][p]) / (2.0 * m[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let sn = t * c;
                for k in 0..4 {
                    let (mkp, mkq) = (m[k][p], m[k][q]);
                    m[k][p] = c * mkp - sn * mkq;
                    m[k][q] = sn * mkp + c * mkq;
                }
                for k in 0..4 {
                    let (mpk, mqk) = (m[p][k], m[q][k]);
                    m[p][k] = c * mpk - sn * mqk;
                    m[q][k] = sn * mpk + c * mqk;
                }
                for row in v.iter_mut() {
                    let (vp, vq) = (row[p], row[q]);
                    row[p] = c * vp - sn * vq;
                    row[q] = sn * vp + c * vq;
                }
            }
        }
    }
    let best = (0..4).max_by(|&i, &j| m[i][i].total_cmp(&m[j][j])).unwrap();
    let (w, x, y, z) = (v[0][best], v[1][best], v[2][best], v[3][best]);
    let r = [
        [w * w + x * x - y * y - z * z, 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), w * w - x * x + y * y - z * z, 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), w * w - x * x - y * y + z * z],
    ];
    let t = [0, 1, 2].map(|i| cb[i] - (r[i][0] * ca[0] + r[i][1] * ca[1] + r[i][2] * ca[2]));
    (r, t)
}

/// Applies (R, t) to the points in place.
pub fn transform(points: &mut [[f32; 3]], r: &[[f64; 3]; 3], t: &[f64; 3]) {
    for p in points.iter_mut() {
        let q = [p[0] as f64, p[1] as f64, p[2] as f64];
        *p = [0, 1, 2].map(|i| (r[i][0] * q[0] + r[i][1] * q[1] + r[i][2] * q[2] + t[i]) as f32);
    }
}

/// Rigid point-to-point ICP of `pred` onto the ground truth held in `gt_grid`; returns the final
/// mean squared pred→gt distance.
pub fn icp(pred: &mut [[f32; 3]], gt: &[[f32; 3]], gt_grid: &PointGrid, iters: usize) -> Result<f64> {
    Ok(icp_motion(pred, gt, gt_grid, iters)?.0)
}

/// `icp`, also returning the accumulated rigid motion (R, t) it applied: pred_out = R·pred_in + t
/// (up to the f32 rounding of the in-place steps).
pub fn icp_motion(
    pred: &mut [[f32; 3]],
    gt: &[[f32; 3]],
    gt_grid: &PointGrid,
    iters: usize,
) -> Result<(f64, [[f64; 3]; 3], [f64; 3])> {
    let mut last = f64::INFINITY;
    let mut rc = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let mut tc = [0.0f64; 3];
    for _ in 0..iters {
        let nn = gt_grid.query(pred)?;
        let matched: Vec<[f32; 3]> = nn.index.iter().map(|&j| gt[j as usize]).collect();
        let (r, t) = rigid_fit(pred, &matched);
        transform(pred, &r, &t);
        // (R, t) ∘ (rc, tc): x ↦ R·(rc·x + tc) + t.
        let mut rn = [[0.0f64; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                rn[i][j] = (0..3).map(|k| r[i][k] * rc[k][j]).sum();
            }
        }
        tc = [0, 1, 2].map(|i| (0..3).map(|k| r[i][k] * tc[k]).sum::<f64>() + t[i]);
        rc = rn;
        last = nn.dist2.iter().map(|&d| d as f64).sum::<f64>() / nn.dist2.len().max(1) as f64;
    }
    let nn = gt_grid.query(pred)?;
    let fin = nn.dist2.iter().map(|&d| d as f64).sum::<f64>() / nn.dist2.len().max(1) as f64;
    Ok((fin.min(last), rc, tc))
}

/// The transforms `score_points` applied before scoring: the GT goes through
/// g ↦ (g − gt_center)·gt_scale, the prediction through p ↦ R·((p − pred_center)·pred_scale) + t
/// (identity for `Align::None`; R, t the ICP motion, identity unless `Align::Icp`).
#[derive(Clone, Debug, PartialEq)]
pub struct Alignment {
    pub pred_center: [f64; 3],
    pub pred_scale: f64,
    pub gt_center: [f64; 3],
    pub gt_scale: f64,
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
}

impl Alignment {
    pub fn identity() -> Alignment {
        Alignment {
            pred_center: [0.0; 3],
            pred_scale: 1.0,
            gt_center: [0.0; 3],
            gt_scale: 1.0,
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.0; 3],
        }
    }
    /// A predicted point (file coordinates) in the scoring frame.
    pub fn pred(&self, p: [f32; 3]) -> [f32; 3] {
        let q = [0, 1, 2].map(|k| (p[k] as f64 - self.pred_center[k]) * self.pred_scale);
        let r = &self.rotation;
        [0, 1, 2].map(|i| (r[i][0] * q[0] + r[i][1] * q[1] + r[i][2] * q[2] + self.translation[i]) as f32)
    }
    /// A ground-truth point (file coordinates) in the scoring frame.
    pub fn gt(&self, g: [f32; 3]) -> [f32; 3] {
        [0, 1, 2].map(|k| ((g[k] as f64 - self.gt_center[k]) * self.gt_scale) as f32)
    }
}

/// `score_points` with what it used kept: the alignment, and the GT points (scoring frame) on
/// the device for further nearest-neighbour queries.
pub struct Scored {
    pub scores: GeometryScores,
    pub alignment: Alignment,
    pub gt_grid: PointGrid,
}

/// Aligns (per `align`), then computes both Chamfer forms and F1@`tau`. The inputs are not
/// modified; `pred` and `gt` must be non-empty.
pub fn score_points(
    ctx: &Context,
    pred: &[[f32; 3]],
    gt: &[[f32; 3]],
    align: Align,
    tau: f64,
) -> Result<GeometryScores> {
    Ok(score_points_aligned(ctx, pred, gt, align, tau)?.scores)
}

/// `score_points`, also returning the alignment it applied and the GT grid.
pub fn score_points_aligned(
    ctx: &Context,
    pred: &[[f32; 3]],
    gt: &[[f32; 3]],
    align: Align,
    tau: f64,
) -> Result<Scored> {
    if pred.is_empty() || gt.is_empty() {
        return Err(Error::invalid(
            "eval::score_points",
            format!("empty point set ({} predicted, {} GT points)", pred.len(), gt.len()),
        ));
    }
    let mut p = pred.to_vec();
    let mut g = gt.to_vec();
    let mut alignment = Alignment::identity();
    if align != Align::None {
        (alignment.pred_center, alignment.pred_scale) = normalize_points(&mut p);
        (alignment.gt_center, alignment.gt_scale) = normalize_points(&mut g);
    }
    let icp_rms = if align == Align::Icp {
        let gt_grid = PointGrid::new(ctx, &g)?;
        let (rms, r, t) = icp_motion(&mut p, &g, &gt_grid, ICP_ITERS)?;
        alignment.rotation = r;
        alignment.translation = t;
        Some(rms)
    } else {
        None
    };
    // Both sets in one cell geometry (the host search shares each cell's candidates).
    let (pred_grid, gt_grid) = PointGrid::pair(ctx, &p, &g)?;
    let p2g = pred_grid.query_self_against(&gt_grid)?;
    let g2p = gt_grid.query_self_against(&pred_grid)?;
    let (cd_l2_mean, cd_sq_sum, pred_to_gt, gt_to_pred) = chamfer_from(&p2g, &g2p);
    let scores =
        GeometryScores { cd_l2_mean, cd_sq_sum, pred_to_gt, gt_to_pred, fscore: fscore_from(&p2g, &g2p, tau), icp_rms };
    Ok(Scored { scores, alignment, gt_grid })
}
