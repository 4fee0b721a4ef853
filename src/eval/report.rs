//! `dimer eval`: score predicted meshes against ground truth and write the report (a table on
//! stdout, `eval.json` and `eval.csv`). Every report states the alignment, the point count, the
//! seed, τ and both Chamfer conventions. A pair that fails (unreadable mesh, empty surface) is
//! reported with its error and the rest continue.
//!
//! Optional 2-D metrics: two folders of rendered views (PNG, matched by file name) give PSNR,
//! SSIM and LPIPS per view and their means; LPIPS is reported as unavailable, with the reason,
//! when its weights are missing.

use super::chamfer::{score_points_aligned, Align, GeometryScores};
use super::image::{psnr, ssim};
use super::lpips::{Backbone, Lpips};
use super::sample::sample_surface;
use super::sheet::{write_sheet, SheetInfo, SheetOpts, SHEET_VIEWS};
use crate::io::image::load as load_png;
use crate::mesh::Mesh;
use crate::{Context, Error, Result};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub align: Align,
    pub points: usize,
    pub seed: u64,
    pub tau: f64,
    /// Write `<dir>/<name>_sheet.png` for every scored pair (`sheet` module), `res`² per view.
    pub sheet: Option<SheetSpec>,
}

#[derive(Clone, Debug)]
pub struct SheetSpec {
    pub dir: PathBuf,
    pub res: u32,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            align: Align::Rescale,
            points: super::sample::DEFAULT_POINTS,
            seed: 0,
            tau: super::fscore::DEFAULT_TAU,
            sheet: None,
        }
    }
}

/// One scored (or failed) pair.
#[derive(Clone, Debug)]
pub struct PairResult {
    pub name: String,
    pub pred: PathBuf,
    pub gt: PathBuf,
    pub scores: std::result::Result<GeometryScores, String>,
    /// The side-by-side PNG, when one was asked for and the pair was scored.
    pub sheet: Option<std::result::Result<SheetInfo, String>>,
}

/// Loads, samples (pred with `seed`, GT with `seed + 1`) and scores one pair.
pub fn evaluate_pair(ctx: &Context, pred: &Path, gt: &Path, o: &EvalOptions) -> Result<GeometryScores> {
    Ok(evaluate_pair_with_sheet(ctx, "pair", pred, gt, &EvalOptions { sheet: None, ..o.clone() })?.0)
}

/// `evaluate_pair`, then (when `o.sheet` is set) the pair's sheet `<dir>/<name>_sheet.png`. A
/// sheet that cannot be made is reported in the second value, not as a scoring failure.
pub fn evaluate_pair_with_sheet(
    ctx: &Context,
    name: &str,
    pred: &Path,
    gt: &Path,
    o: &EvalOptions,
) -> Result<(GeometryScores, Option<std::result::Result<SheetInfo, String>>)> {
    let pm = Mesh::load(pred)?;
    let gm = Mesh::load(gt)?;
    let ps = sample_surface(&pm, o.points, o.seed, false, &pred.display().to_string())?;
    let gs = sample_surface(&gm, o.points, o.seed.wrapping_add(1), false, &gt.display().to_string())?;
    let scored = score_points_aligned(ctx, &ps.points, &gs.points, o.align, o.tau)?;
    let sheet = o.sheet.as_ref().map(|sp| {
        std::fs::create_dir_all(&sp.dir)
            .map_err(|source| Error::io(&sp.dir, source))
            .and_then(|_| {
                write_sheet(
                    ctx,
                    &sp.dir.join(format!("{name}_sheet.png")),
                    &pm,
                    &gm,
                    &scored,
                    SheetOpts { align: o.align, tau: o.tau, res: sp.res },
                )
            })
            .map_err(|e| e.to_string())
    });
    Ok((scored.scores, sheet))
}

const MESH_EXT: &[&str] = &["obj", "glb", "gltf", "ply"];

fn mesh_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|source| Error::io(dir, source))?;
    let mut v: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && p.extension()
                    .map(|e| MESH_EXT.contains(&e.to_string_lossy().to_lowercase().as_str()))
                    .unwrap_or(false)
        })
        .collect();
    v.sort();
    Ok(v)
}

fn stem(p: &Path) -> String {
    p.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default()
}

/// One pair to score: (name, predicted file, ground-truth file, why it cannot be scored).
pub type Pair = (String, PathBuf, PathBuf, Option<String>);

/// The pairs to score: two files, or two folders matched by file stem. Unmatched files become
/// failed rows.
pub fn collect_pairs(pred: &Path, gt: &Path) -> Result<Vec<Pair>> {
    if pred.is_dir() != gt.is_dir() {
        return Err(Error::invalid(
            "eval",
            format!("{} and {} must both be files or both be folders", pred.display(), gt.display()),
        ));
    }
    if !pred.is_dir() {
        return Ok(vec![(stem(pred), pred.into(), gt.into(), None)]);
    }
    let pf = mesh_files(pred)?;
    let gf = mesh_files(gt)?;
    let mut out = Vec::new();
    for p in &pf {
        match gf.iter().find(|g| stem(g) == stem(p)) {
            Some(g) => out.push((stem(p), p.clone(), g.clone(), None)),
            None => out.push((
                stem(p),
                p.clone(),
                PathBuf::new(),
                Some(format!("no GT mesh named `{}` in {}", stem(p), gt.display())),
            )),
        }
    }
    for g in &gf {
        if !pf.iter().any(|p| stem(p) == stem(g)) {
            out.push((
                stem(g),
                PathBuf::new(),
                g.clone(),
                Some(format!("no predicted mesh named `{}` in {}", stem(g), pred.display())),
            ));
        }
    }
    if out.is_empty() {
        return Err(Error::invalid(
            "eval",
            format!("no meshes (.obj/.glb/.gltf/.ply) in {} or {}", pred.display(), gt.display()),
        ));
    }
    Ok(out)
}

pub fn evaluate_all(ctx: &Context, pred: &Path, gt: &Path, o: &EvalOptions) -> Result<Vec<PairResult>> {
    let pairs = collect_pairs(pred, gt)?;
    Ok(pairs
        .into_iter()
        .map(|(name, p, g, err)| {
            let (scores, sheet) = match err {
                Some(e) => (Err(e), None),
                None => match evaluate_pair_with_sheet(ctx, &name, &p, &g, o) {
                    Ok((s, sh)) => (Ok(s), sh),
                    Err(e) => (Err(e.to_string()), None),
                },
            };
            PairResult { name, pred: p, gt: g, scores, sheet }
        })
        .collect())
}

/// Per-view 2-D metrics of two folders of PNG renders matched by file name.
#[derive(Clone, Debug)]
pub struct ViewScores {
    pub name: String,
    pub psnr: f64,
    pub ssim: f64,
    pub lpips: Option<f64>,
}

#[derive(Clone, Debug)]
pub struct ImageReport {
    pub views: Vec<ViewScores>,
    /// Views that could not be scored, with the reason.
    pub failed: Vec<(String, String)>,
    pub lpips_backbone: Backbone,
    /// Why LPIPS is missing, when it is.
    pub lpips_unavailable: Option<String>,
}

pub fn evaluate_images(ctx: &Context, pred_dir: &Path, gt_dir: &Path, backbone: Backbone) -> Result<ImageReport> {
    let list = |d: &Path| -> Result<Vec<PathBuf>> {
        let rd = std::fs::read_dir(d).map_err(|source| Error::io(d, source))?;
        let mut v: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().map(|e| e.eq_ignore_ascii_case("png")).unwrap_or(false))
            .collect();
        v.sort();
        Ok(v)
    };
    let pv = list(pred_dir)?;
    let gv = list(gt_dir)?;
    let (lp, lpips_unavailable) = match Lpips::load(ctx, backbone) {
        Ok(l) => (Some(l), None),
        Err(e) => (None, Some(e.to_string())),
    };
    let mut views = Vec::new();
    let mut failed = Vec::new();
    for g in &gv {
        let name = g.file_name().unwrap().to_string_lossy().to_string();
        let p = pred_dir.join(&name);
        if !pv.contains(&p) {
            failed.push((name, format!("no predicted view {}", p.display())));
            continue;
        }
        let r = (|| -> Result<ViewScores> {
            let a = load_png(&p)?.to_rgb();
            let b = load_png(g)?.to_rgb();
            let l = match &lp {
                Some(l) => Some(l.distance(&a, &b)?),
                None => None,
            };
            Ok(ViewScores { name: name.clone(), psnr: psnr(&a, &b)?, ssim: ssim(ctx, &a, &b)?, lpips: l })
        })();
        match r {
            Ok(v) => views.push(v),
            Err(e) => failed.push((name, e.to_string())),
        }
    }
    Ok(ImageReport { views, failed, lpips_backbone: backbone, lpips_unavailable })
}

fn num(x: f64) -> Value {
    if x.is_finite() {
        json!(x)
    } else {
        json!(x.to_string())
    }
}

/// Writes the table to stdout and `eval.json` / `eval.csv` into `out` (created if needed).
pub fn write_report(out: &Path, o: &EvalOptions, pairs: &[PairResult], images: Option<&ImageReport>) -> Result<String> {
    let mut table = String::new();
    table += &format!("alignment: {}\n", o.align.describe());
    table += &format!(
        "sampling: {} area-weighted points per mesh, SplitMix64 seed {} (pred) / {} (GT); F1 threshold tau = {}\n",
        o.points,
        o.seed,
        o.seed.wrapping_add(1),
        o.tau
    );
    table +=
        "CD-L2 = (mean |p-g| + mean |g-p|)/2 (non-squared); CD-sq = mean |p-g|^2 + mean |g-p|^2 (kaolin/pytorch3d)\n";
    table += &format!(
        "{:<24} {:>10} {:>10} {:>10} {:>10} {:>8} {:>8} {:>8}\n",
        "name", "CD-L2", "CD-sq", "pred->gt", "gt->pred", "F1", "prec", "recall"
    );
    let mut csv = String::from(
        "name,pred,gt,align,points,tau,cd_l2_mean,cd_sq_sum,pred_to_gt,gt_to_pred,f1,precision,recall,icp_rms,error\n",
    );
    let mut rows = Vec::new();
    for p in pairs {
        match &p.scores {
            Ok(s) => {
                table += &format!(
                    "{:<24} {:>10.6} {:>10.6} {:>10.6} {:>10.6} {:>8.4} {:>8.4} {:>8.4}\n",
                    p.name,
                    s.cd_l2_mean,
                    s.cd_sq_sum,
                    s.pred_to_gt,
                    s.gt_to_pred,
                    s.fscore.f1,
                    s.fscore.precision,
                    s.fscore.recall
                );
                csv += &format!(
                    "{},{},{},{},{},{},{},{},{},{},{},{},{},{},\n",
                    p.name,
                    p.pred.display(),
                    p.gt.display(),
                    o.align.name(),
                    o.points,
                    o.tau,
                    s.cd_l2_mean,
                    s.cd_sq_sum,
                    s.pred_to_gt,
                    s.gt_to_pred,
                    s.fscore.f1,
                    s.fscore.precision,
                    s.fscore.recall,
                    s.icp_rms.map(|v| v.to_string()).unwrap_or_default()
                );
                rows.push(json!({
                    "name": p.name, "pred": p.pred.display().to_string(), "gt": p.gt.display().to_string(),
                    "cd_l2_mean": s.cd_l2_mean, "cd_sq_sum": s.cd_sq_sum, "pred_to_gt": s.pred_to_gt, "gt_to_pred": s.gt_to_pred,
                    "f1": s.fscore.f1, "precision": s.fscore.precision, "recall": s.fscore.recall, "icp_rms": s.icp_rms,
                }));
            }
            Err(e) => {
                table += &format!("{:<24} FAILED: {e}\n", p.name);
                csv += &format!(
                    "{},{},{},{},{},{},,,,,,,,,\"{}\"\n",
                    p.name,
                    p.pred.display(),
                    p.gt.display(),
                    o.align.name(),
                    o.points,
                    o.tau,
                    e.replace('"', "'")
                );
                rows.push(json!({ "name": p.name, "pred": p.pred.display().to_string(), "gt": p.gt.display().to_string(), "error": e }));
            }
        }
    }
    let ok: Vec<&GeometryScores> = pairs.iter().filter_map(|p| p.scores.as_ref().ok()).collect();
    let mean = |f: fn(&GeometryScores) -> f64| ok.iter().map(|s| f(s)).sum::<f64>() / ok.len().max(1) as f64;
    if ok.len() > 1 {
        table += &format!(
            "{:<24} {:>10.6} {:>10.6} {:>10.6} {:>10.6} {:>8.4} {:>8.4} {:>8.4}\n",
            format!("mean of {}", ok.len()),
            mean(|s| s.cd_l2_mean),
            mean(|s| s.cd_sq_sum),
            mean(|s| s.pred_to_gt),
            mean(|s| s.gt_to_pred),
            mean(|s| s.fscore.f1),
            mean(|s| s.fscore.precision),
            mean(|s| s.fscore.recall)
        );
    }
    let mut sheet_json = Value::Null;
    if let Some(sp) = &o.sheet {
        let views = SHEET_VIEWS.iter().map(|&i| format!("{}", 45 * i)).collect::<Vec<_>>().join("/");
        let legend = format!(
            "top row GT (lit), bottom row prediction coloured by per-vertex distance to the nearest GT sample, \
             viridis over [0, tau = {}] (purple 0 -> yellow >= tau); eval8 views azimuth {views} (elevation 20), {}^2 each",
            o.tau, sp.res
        );
        table += &format!("\nsheets: {legend}\n");
        for p in pairs {
            match &p.sheet {
                Some(Ok(si)) => {
                    table += &format!(
                        "  {:<22} {} (max vertex distance {:.4}, {:.1}% of vertices beyond tau)\n",
                        p.name,
                        si.path.display(),
                        si.max_vertex_distance,
                        100.0 * si.over_tau
                    )
                }
                Some(Err(e)) => table += &format!("  {:<22} sheet FAILED: {e}\n", p.name),
                None => {}
            }
        }
        sheet_json = json!({
            "description": legend, "colormap": "viridis", "range": [0.0, o.tau], "res": sp.res,
            "views": SHEET_VIEWS.iter().map(|&i| json!({"set": "eval8", "index": i, "azimuth": 45 * i, "elevation": 20})).collect::<Vec<_>>(),
        });
    }
    for (row, p) in rows.iter_mut().zip(pairs) {
        match &p.sheet {
            Some(Ok(si)) => {
                row["sheet"] = json!(si.path.display().to_string());
                row["sheet_max_vertex_distance"] = json!(si.max_vertex_distance);
                row["sheet_over_tau"] = json!(si.over_tau);
            }
            Some(Err(e)) => row["sheet_error"] = json!(e),
            None => {}
        }
    }
    let mut img_json = Value::Null;
    if let Some(ir) = images {
        table += &format!(
            "\nimage metrics ({} views; PSNR on [0,1], SSIM 11x11 Gaussian as scikit-image, LPIPS v0.1 {}):\n",
            ir.views.len(),
            ir.lpips_backbone.name()
        );
        for v in &ir.views {
            let l = v.lpips.map(|l| format!("{l:.5}")).unwrap_or_else(|| "n/a".into());
            table += &format!("  {:<20} PSNR {:>8.3}  SSIM {:.5}  LPIPS {}\n", v.name, v.psnr, v.ssim, l);
        }
        for (n, e) in &ir.failed {
            table += &format!("  {n:<20} FAILED: {e}\n");
        }
        let k = ir.views.len().max(1) as f64;
        let mp = ir.views.iter().map(|v| v.psnr).sum::<f64>() / k;
        let ms = ir.views.iter().map(|v| v.ssim).sum::<f64>() / k;
        let ml = if ir.lpips_unavailable.is_none() {
            Some(ir.views.iter().filter_map(|v| v.lpips).sum::<f64>() / k)
        } else {
            None
        };
        table += &format!(
            "  mean: PSNR {mp:.3}  SSIM {ms:.5}  LPIPS {}\n",
            ml.map(|l| format!("{l:.5}")).unwrap_or_else(|| "unavailable".into())
        );
        if let Some(why) = &ir.lpips_unavailable {
            table += &format!("  LPIPS unavailable: {why}\n");
        }
        img_json = json!({
            "lpips_backbone": ir.lpips_backbone.name(),
            "lpips_unavailable": ir.lpips_unavailable,
            "views": ir.views.iter().map(|v| json!({"name": v.name, "psnr": num(v.psnr), "ssim": v.ssim, "lpips": v.lpips})).collect::<Vec<_>>(),
            "failed": ir.failed.iter().map(|(n, e)| json!({"name": n, "error": e})).collect::<Vec<_>>(),
            "mean": {"psnr": num(mp), "ssim": ms, "lpips": ml},
        });
    }
    let doc = json!({
        "alignment": o.align.name(),
        "alignment_description": o.align.describe(),
        "points": o.points,
        "seed_pred": o.seed,
        "seed_gt": o.seed.wrapping_add(1),
        "tau": o.tau,
        "cd_l2_mean_definition": "(mean_p min_g |p-g| + mean_g min_p |g-p|) / 2",
        "cd_sq_sum_definition": "mean_p min_g |p-g|^2 + mean_g min_p |g-p|^2 (kaolin / pytorch3d)",
        "fscore_definition": "precision = frac(pred within tau of GT), recall = frac(GT within tau of pred), F1 = 2PR/(P+R)",
        "pairs": rows,
        "sheet": sheet_json,
        "images": img_json,
    });
    std::fs::create_dir_all(out).map_err(|source| Error::io(out, source))?;
    let jp = out.join("eval.json");
    let json = serde_json::to_string_pretty(&doc).map_err(|e| Error::format(&jp, format!("JSON: {e}")))?;
    crate::io::write_file(&jp, json.as_bytes())?;
    crate::io::write_file(out.join("eval.csv"), csv.as_bytes())?;
    Ok(table)
}
