//! `dimer batch MANIFEST|DIR --out DIR [--mode fit|feedforward|feedforward+fit] [--weights W]
//! [--colors texture|vertex] [--texture-res N] [--shard I/N] [--devices 0,1]
//! [--format glb,obj,ply] [--max-triangles N] [--resume|--force]`: argument parsing and printing around
//! `batch::run_batch_on` (docs/batch.md).

use crate::batch::{discover, run_batch_on, BatchOptions, Colors, Format, Mode, Row, Shard};
use crate::gpu::{Context, ContextOptions};
use crate::train::fit::FitOptions;
use anyhow::{anyhow, bail};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// A manifest (.jsonl or .csv: id, inputs, kind, overrides) or a folder with one sub-folder per item.
    pub input: PathBuf,
    /// Output folder: items/ID/ per item, summary.jsonl / .csv, contact_sheet.png.
    #[arg(long)]
    pub out: PathBuf,
    /// fit: `dimer fit` per item (no weights); feedforward: the network (--weights, default the
    /// shipped model); feedforward+fit: the network's SDF refined by the fit.
    #[arg(long, value_enum, default_value = "fit")]
    pub mode: Mode,
    /// Geometry model for feedforward: a .safetensors file or random:tiny|small|official[:SEED]
    /// (default: the shipped model, `DIMER_MODEL` overrides).
    #[arg(long)]
    pub weights: Option<String>,
    /// Texture model: per-vertex colours from the items' RGB views (either mode).
    #[arg(long)]
    pub texture_weights: Option<String>,
    /// Model config for weight files without `dimer_config` metadata.
    #[arg(long)]
    pub config: Option<String>,
    /// Network extraction grid, cubes per side (default: the config's grid_res).
    #[arg(long)]
    pub grid_res: Option<usize>,
    /// Fit stages GRID:ITERATIONS:RES, comma-separated (as `dimer fit`).
    #[arg(long, default_value = "64:120:256,128:80:256")]
    pub stages: String,
    /// Fit learning rate at a 64-cube grid.
    #[arg(long, default_value_t = 2e-3)]
    pub lr: f32,
    /// Fit eikonal sample points per step.
    #[arg(long, default_value_t = 50_000)]
    pub eik_points: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u32,
    /// Colours from --texture-weights: a baked base-colour texture in a UV atlas, or per vertex.
    #[arg(long, value_enum, default_value = "texture")]
    pub colors: Colors,
    /// Side of the baked texture in texels (--colors texture).
    #[arg(long, default_value_t = 1024)]
    pub texture_res: u32,
    /// Output formats, comma-separated.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "glb")]
    pub format: Vec<Format>,
    /// Floater removal: drop components with less than this fraction of the largest one's area (0: keep all).
    #[arg(long, default_value_t = 0.05)]
    pub min_component: f64,
    /// Decimate each mesh to at most N triangles (quadric edge collapse, before colouring).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    pub max_triangles: Option<u64>,
    /// Side of a preview tile in pixels.
    #[arg(long, default_value_t = 128)]
    pub preview_tile: usize,
    /// This process's part of the items, I/N (0-based). Default: from SLURM_ARRAY_TASK_ID /
    /// SLURM_ARRAY_TASK_COUNT or JOB_COMPLETION_INDEX / DIMER_SHARD_COUNT, else all items.
    #[arg(long)]
    pub shard: Option<String>,
    /// Vulkan devices to split the items over, comma-separated indices or name substrings (as
    /// `dimer info` lists them; one may repeat). Default: the one `--device` / DIMER_DEVICE picks.
    #[arg(long, value_delimiter = ',')]
    pub devices: Vec<String>,
    /// Continue an earlier batch in OUT (an error if OUT holds none). Finished items are skipped
    /// on any rerun over the same OUT; this only checks that there is something to resume.
    #[arg(long, conflicts_with = "force")]
    pub resume: bool,
    /// Redo finished items.
    #[arg(long)]
    pub force: bool,
}

pub fn run(opts: ContextOptions, a: Args) -> anyhow::Result<()> {
    let shard = match &a.shard {
        Some(s) => Shard::parse(s).map_err(|e| anyhow!("--shard: {e}"))?,
        None => Shard::from_env(|k| std::env::var(k).ok()).map_err(|e| anyhow!("{e}"))?.unwrap_or_default(),
    };
    if a.resume && !a.out.join("items").is_dir() {
        bail!("--resume: {} holds no earlier batch (no items/ folder)", a.out.display());
    }
    let items = discover(&a.input)?;
    let mut formats = a.format.clone();
    formats.sort();
    formats.dedup();
    let weights = match (&a.weights, a.mode) {
        (None, Mode::Feedforward | Mode::FeedforwardFit) => {
            let path = crate::model::shipped_model()?;
            eprintln!("{}", crate::model::shipped_model_caveat(&path));
            Some(path.display().to_string())
        }
        (w, _) => w.clone(),
    };
    let bo = BatchOptions {
        out: a.out.clone(),
        mode: a.mode,
        weights,
        texture_weights: a.texture_weights.clone(),
        config: a.config.clone(),
        grid_res: a.grid_res,
        fit: FitOptions {
            stages: super::fit::parse_stages(&a.stages)?,
            lr: a.lr,
            eikonal_points: a.eik_points,
            seed: a.seed,
            ..Default::default()
        },
        colors: a.colors,
        texture_res: a.texture_res,
        formats,
        min_component: a.min_component,
        max_triangles: a.max_triangles.map(|n| n as usize),
        preview_tile: a.preview_tile,
        shard,
        force: a.force,
    };
    let ctxs = if a.devices.is_empty() {
        vec![Context::with_options(opts)?]
    } else {
        let mut v = Vec::new();
        for d in &a.devices {
            let o = ContextOptions { device: Some(d.clone()), ..opts.clone() };
            v.push(Context::with_options(o).map_err(|e| anyhow!("--devices: device `{d}`: {e}"))?);
        }
        v
    };
    if ctxs.len() > 1 {
        let names: Vec<String> = ctxs.iter().enumerate().map(|(i, c)| format!("{i}: {}", c.info().name)).collect();
        eprintln!("splitting the items over {} devices ({})", ctxs.len(), names.join(", "));
    }
    let n = items.iter().filter(|it| shard.contains(&it.id)).count();
    let bar = indicatif::ProgressBar::new(n as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("batch [{bar:30}] {pos}/{len} items ({per_sec}, eta {eta}) {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let progress = |r: &Row, done: usize, total: usize| {
        bar.set_position(done as u64);
        bar.set_message(format!("{} {}", r.id, r.status));
        let what = match (&r.reason, r.reused) {
            (Some(reason), _) => format!("FAILED: {reason}"),
            (None, true) => "ok (finished earlier, skipped)".into(),
            (None, false) => format!("ok in {:.2} s, {} triangles", r.seconds, r.triangles),
        };
        bar.suspend(|| eprintln!("[{done}/{total}] {}: {what}", r.id));
    };
    let s = run_batch_on(&ctxs, &items, &bo, &progress)?;
    bar.finish_and_clear();
    let msgs: Vec<String> = ctxs.iter().flat_map(|c| c.validation_messages()).collect();
    if !msgs.is_empty() {
        bail!("{} Vulkan validation message(s):\n{}", msgs.len(), msgs.join("\n"));
    }
    let per_min = if s.wall > 0.0 { 60.0 * s.computed as f64 / s.wall } else { 0.0 };
    println!(
        "shard {shard}: {} items: {} computed, {} finished earlier (skipped), {} failed in {:.1} s ({per_min:.1} items/min computed); wrote {}",
        s.rows.len(),
        s.computed,
        s.reused,
        s.failed,
        s.wall,
        a.out.display()
    );
    if s.computed > 0 {
        let parts: Vec<String> =
            s.stages.iter().map(|(k, v)| format!("{k} {:.2}", v / s.computed.max(1) as f64)).collect();
        println!("seconds per item by stage: {}", parts.join(", "));
    }
    for r in s.rows.iter().filter(|r| r.status != "ok") {
        println!("FAILED {}: {}", r.id, r.reason.as_deref().unwrap_or(""));
    }
    Ok(())
}
