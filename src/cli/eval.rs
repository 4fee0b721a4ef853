//! `dimer eval` (meshes, and optionally rendered views) and `dimer eval-normals`.

use crate::eval::chamfer::Align;
use crate::eval::lpips::Backbone;
use crate::eval::normals::{evaluate, NormalStats};
use crate::eval::report::{evaluate_all, evaluate_images, write_report, EvalOptions, SheetSpec};
use crate::io::image::load as load_png;
use crate::{Context, ContextOptions};
use anyhow::{bail, Context as _};

use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Predicted mesh, or a folder of meshes matched to --gt by file name.
    #[arg(long)]
    pred: PathBuf,
    /// Ground-truth mesh or folder.
    #[arg(long)]
    gt: PathBuf,
    /// Alignment before scoring: none, rescale (both into the DiMeR box) or icp (rescale + ICP).
    #[arg(long, value_enum, default_value = "rescale")]
    align: Align,
    /// Surface points sampled per mesh.
    #[arg(long, default_value_t = 32000)]
    points: usize,
    /// Sampling seed (the GT uses seed + 1).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// F-score threshold in DiMeR-box units.
    #[arg(long, default_value_t = 0.1)]
    tau: f64,
    /// Folder of predicted renders (PNG) for PSNR/SSIM/LPIPS, matched by name to --gt-views.
    #[arg(long, requires = "gt_views")]
    pred_views: Option<PathBuf>,
    /// Folder of ground-truth renders (PNG).
    #[arg(long, requires = "pred_views")]
    gt_views: Option<PathBuf>,
    /// LPIPS backbone: alex or vgg.
    #[arg(long, value_enum, default_value = "alex")]
    lpips: Backbone,
    /// Where eval.json, eval.csv and the sheets go.
    #[arg(long, default_value = "eval-out")]
    out: PathBuf,
    /// Side of one view in the side-by-side PNG `<out>/<name>_sheet.png`.
    #[arg(long, default_value_t = crate::eval::sheet::DEFAULT_SHEET_RES)]
    sheet_res: u32,
    /// Skip the side-by-side PNGs.
    #[arg(long)]
    no_sheet: bool,
}

pub fn run(opts: ContextOptions, a: Args) -> anyhow::Result<()> {
    let align = a.align;
    if a.points == 0 {
        bail!("--points must be at least 1");
    }
    let backbone = a.lpips;
    if !a.no_sheet && (a.sheet_res == 0 || a.sheet_res > 2048) {
        bail!("--sheet-res {}: expected 1..=2048", a.sheet_res);
    }
    let ctx = Context::with_options(opts)?;
    let sheet = if a.no_sheet { None } else { Some(SheetSpec { dir: a.out.clone(), res: a.sheet_res }) };
    let o = EvalOptions { align, points: a.points, seed: a.seed, tau: a.tau, sheet };
    let pairs = evaluate_all(&ctx, &a.pred, &a.gt, &o)?;
    let images = match (&a.pred_views, &a.gt_views) {
        (Some(p), Some(g)) => Some(evaluate_images(&ctx, p, g, backbone)?),
        _ => None,
    };
    let table = write_report(&a.out, &o, &pairs, images.as_ref())?;
    print!("{table}");
    println!("wrote {} and {}", a.out.join("eval.json").display(), a.out.join("eval.csv").display());
    let msgs = ctx.validation_messages();
    if !msgs.is_empty() {
        bail!("{} Vulkan validation message(s):\n{}", msgs.len(), msgs.join("\n"));
    }
    if pairs.iter().all(|p| p.scores.is_err()) {
        bail!("no pair could be scored");
    }
    if let Some(e) = pairs.iter().find_map(|p| p.sheet.as_ref().and_then(|s| s.as_ref().err())) {
        bail!("a sheet could not be written: {e}");
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct NormalsArgs {
    /// Folder of predicted normal maps (PNG, n encoded as (n+1)/2).
    #[arg(long)]
    pred: PathBuf,
    /// Folder of ground-truth normal maps, matched by file name.
    #[arg(long)]
    gt: PathBuf,
    /// Optional folder of foreground masks (same names; > 0.5 is foreground).
    #[arg(long)]
    mask: Option<PathBuf>,
    /// Optional JSON output file.
    #[arg(long)]
    json: Option<PathBuf>,
}

fn row(name: &str, s: &NormalStats) -> String {
    format!(
        "{name:<12} {:>9.4} {:>9.4} {:>9.4} {:>9.3} {:>9.3} {:>9.3}",
        s.mean, s.median, s.rmse, s.within_11_25, s.within_22_5, s.within_30
    )
}

pub fn run_normals(a: NormalsArgs) -> anyhow::Result<()> {
    let mut names: Vec<String> = std::fs::read_dir(&a.gt)
        .with_context(|| format!("{}", a.gt.display()))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.to_lowercase().ends_with(".png"))
        .collect();
    names.sort();
    let mut pairs = Vec::new();
    let mut used = Vec::new();
    for n in &names {
        let p = a.pred.join(n);
        if !p.exists() {
            eprintln!("dimer: warning: {}: no predicted normal map, skipped", p.display());
            continue;
        }
        let load = || -> crate::Result<_> {
            let m = match &a.mask {
                Some(d) => Some(load_png(d.join(n))?),
                None => None,
            };
            Ok((load_png(&p)?, load_png(a.gt.join(n))?, m))
        };
        match load() {
            Ok(t) => {
                pairs.push(t);
                used.push(n.clone());
            }
            Err(e) => eprintln!("dimer: warning: {e}; skipped"),
        }
    }
    if pairs.is_empty() {
        bail!("no normal-map pairs to score in {} and {}", a.pred.display(), a.gt.display());
    }
    let r = evaluate(&pairs)?;
    println!(
        "{} images, {} foreground pixels; angular error in degrees, within-thresholds in %",
        r.images, r.pooled.pixels
    );
    println!(
        "{:<12} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "pooling", "mean", "median", "rmse", "<11.25", "<22.5", "<30"
    );
    println!("{}", row("pixels", &r.pooled));
    println!("{}", row("per-image", &r.per_image));
    if let Some(j) = &a.json {
        let st = |s: &NormalStats| {
            serde_json::json!({"mean": s.mean, "median": s.median, "rmse": s.rmse, "within_11_25": s.within_11_25,
                "within_22_5": s.within_22_5, "within_30": s.within_30, "pixels": s.pixels})
        };
        let doc = serde_json::json!({
            "pooled_all_pixels": st(&r.pooled),
            "per_image_mean": st(&r.per_image),
            "images": used.iter().zip(&r.each).map(|(n, s)| serde_json::json!({"name": n, "stats": st(s)})).collect::<Vec<_>>(),
        });
        crate::io::write_file(j, serde_json::to_string_pretty(&doc)?.as_bytes())?;
    }
    Ok(())
}
