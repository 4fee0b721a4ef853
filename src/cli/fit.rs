//! `dimer fit VIEWS_DIR --out mesh.glb`: a mesh from a views folder by optimisation (no learned
//! weights), `train::fit`. Progress bar, loss curve, log, checkpoints and a sheet of the result
//! beside the inputs in the work folder; a rerun with the same options resumes.

use crate::gpu::{Context, ContextOptions};
use crate::train::fit::{fit, FitOptions, FitStep, Stage};
use crate::train::fit_views::FitViews;
use crate::train::plot::loss_curve;
use anyhow::{anyhow, bail};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// A views folder as `dimer render` writes it (cameras.json; NAME.exr, or NAME_normal_world.png,
    /// NAME_mask.png and optionally NAME_depth.png per view).
    pub views: PathBuf,
    /// Output mesh (GLB, OBJ or PLY), in the views' file frame (as `dimer reconstruct`).
    #[arg(long)]
    pub out: PathBuf,
    /// Work folder for checkpoints, log.jsonl and loss.png (default: OUT with `.fit` appended).
    #[arg(long)]
    pub work: Option<PathBuf>,
    /// Stages GRID:ITERATIONS:RES, comma-separated (coarse to fine).
    #[arg(long, default_value = "64:120:256,128:80:256")]
    pub stages: String,
    /// Adam's learning rate at a 64-cube grid (it scales with the cell size).
    #[arg(long, default_value_t = 2e-3)]
    pub lr: f32,
    #[arg(long, default_value_t = 1.0)]
    pub w_normal: f32,
    /// Depth weight (ignored, i.e. 0, when the views have no depth).
    #[arg(long, default_value_t = 1.0)]
    pub w_depth: f32,
    #[arg(long, default_value_t = 1.0)]
    pub w_mask: f32,
    #[arg(long, default_value_t = 0.01)]
    pub w_eik: f32,
    #[arg(long, default_value_t = 50_000)]
    pub eik_points: usize,
    /// Grid extent: the grid spans [−scale/2, scale/2]³ of the views' frame.
    #[arg(long, default_value_t = 2.1)]
    pub scale: f32,
    #[arg(long, default_value_t = 0)]
    pub seed: u32,
}

pub(super) fn parse_stages(s: &str) -> anyhow::Result<Vec<Stage>> {
    s.split(',')
        .map(|part| {
            let v: Vec<u32> = part
                .split(':')
                .map(|x| x.trim().parse::<u32>())
                .collect::<Result<_, _>>()
                .map_err(|_| anyhow!("--stages `{part}`: expected GRID:ITERATIONS:RES with positive integers"))?;
            match v[..] {
                [grid, iterations, res] => Ok(Stage { grid, iterations, res }),
                _ => bail!("--stages `{part}`: expected GRID:ITERATIONS:RES"),
            }
        })
        .collect()
}

pub fn run(opts: ContextOptions, a: Args) -> anyhow::Result<()> {
    let views = FitViews::load(&a.views)?;
    let fo = FitOptions {
        stages: parse_stages(&a.stages)?,
        lr: a.lr,
        w_normal: a.w_normal,
        w_depth: if views.has_depth() { a.w_depth } else { 0.0 },
        w_mask: a.w_mask,
        w_eikonal: a.w_eik,
        eikonal_points: a.eik_points,
        scale: a.scale,
        seed: a.seed,
        ..Default::default()
    };
    let work = a.work.clone().unwrap_or_else(|| {
        let mut p = a.out.clone().into_os_string();
        p.push(".fit");
        PathBuf::from(p)
    });
    let ctx = Context::with_options(opts)?;
    let total: u64 = fo.stages.iter().map(|s| s.iterations as u64).sum();
    let bar = indicatif::ProgressBar::new(total);
    bar.set_style(
        indicatif::ProgressStyle::with_template("fit [{bar:30}] {pos}/{len} steps ({elapsed}, eta {eta}) {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let t0 = std::time::Instant::now();
    let mut report = |done: u32, _total: u32, s: &FitStep| {
        bar.set_position(done as u64);
        bar.set_message(format!(
            "grid stage {} loss {:.4} (nor {:.4} dep {:.4} mask {:.4}) {} tris",
            s.stage, s.loss, s.normal, s.depth, s.mask, s.triangles
        ));
    };
    let r = fit(&ctx, &views, &fo, &work, &mut report)?;
    bar.finish();
    crate::train::run::write_jsonl(&work.join("log.jsonl"), &r.log)?;
    let series = |f: fn(&FitStep) -> f32| r.log.iter().map(|s| (s.step, f(s))).collect::<Vec<_>>();
    loss_curve(
        &work.join("loss.png"),
        &[series(|s| s.normal), series(|s| s.depth), series(|s| s.mask), series(|s| s.eikonal)],
    )?;
    crate::train::fit::write_fit_sheet(&ctx, &views, &r.mesh, &work.join("sheet.png"), 192)?;
    if let Some(r) = ctx.profile_report() {
        eprintln!("{r}");
    }
    let mut mesh = r.mesh.clone();
    mesh.from_triplane_frame();
    mesh.save(&a.out)?;
    println!(
        "{} vertices, {} triangles in {:.1} s; {:.1}% of the surface area is seen by no view (shaped by the \
         visual hull and the regulariser there); wrote {} (log, loss curve, sheet: {})",
        mesh.positions.len(),
        mesh.triangles.len(),
        t0.elapsed().as_secs_f64(),
        100.0 * r.unseen_area,
        a.out.display(),
        work.display()
    );
    Ok(())
}
