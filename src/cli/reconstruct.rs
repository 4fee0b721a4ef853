//! `dimer reconstruct --normals DIR --cameras cameras.json --weights W --out mesh.glb
//! [--rgb DIR --texture-weights T] [--encoding clean|demo] [--grid-res N] [--max-triangles N]`: DiMeR inference on
//! what `dimer render` writes: per view `NAME_normal_world.png` (clean encoding) or
//! `NAME_normal_local.png` + `NAME_mask.png` (demo encoding), `NAME_rgb.png`, and cameras.json
//! with a `views` array whose entries carry `name` and the 16-d `embedding`.
//!
//! Weights: `random:tiny[:SEED]`, `random:small[:SEED]`, `random:official[:SEED]` (seeded
//! `Weights::random`), or a safetensors file (`model::load_weights`).

use crate::gpu::{Context, ContextOptions};
use crate::io::image::srgb_to_linear;
use crate::io::views::{read_cameras, read_images, read_masks};
use crate::model::infer::{
    reconstruct_geometry, stage_report, vertex_colors, CameraInput, ReconstructOptions, StageTime,
};
use crate::model::preprocess::NormalEncoding;
use crate::model::{load_weights, load_weights_as, LoadDtype, Weights};
use anyhow::bail;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Folder with the normal maps (`view_NN_normal_world.png`, or `_normal_local.png` + `_mask.png` for --encoding demo).
    #[arg(long)]
    pub normals: PathBuf,
    /// Folder with the RGB views (`view_NN_rgb.png`) for the texture model.
    #[arg(long)]
    pub rgb: Option<PathBuf>,
    /// cameras.json as `dimer render` writes it.
    #[arg(long)]
    pub cameras: PathBuf,
    /// Geometry model: a .safetensors file or random:tiny|small|official[:SEED]; default: the
    /// shipped model (`DIMER_MODEL`, else assets/models/dimer-mini-geometry-v0.safetensors).
    #[arg(long)]
    pub weights: Option<String>,
    /// Texture model (same forms as --weights); with --rgb, gives per-vertex colours.
    #[arg(long)]
    pub texture_weights: Option<String>,
    /// Output mesh (.glb, .obj or .ply), exported Y-up as DiMeR's OBJ (§2.6).
    #[arg(long)]
    pub out: PathBuf,
    /// Normal-map encoding: clean ((n+1)/2 world normals) or demo (the official demo's preprocessing of local maps).
    #[arg(long, value_enum, default_value = "clean")]
    pub encoding: NormalEncoding,
    /// Extraction grid cubes per side (default: the config's grid_res).
    #[arg(long)]
    pub grid_res: Option<usize>,
    /// Model config for weight files without `dimer_config` metadata (tiny, small, official or a
    /// JSON file); must agree with the metadata when the file has it.
    #[arg(long)]
    pub config: Option<String>,
    /// f16 fast path: projection weights and their input activations in f16, f32 accumulation
    /// (needs shaderFloat16 + 16-bit storage; the default f32 path is the exact one).
    #[arg(long)]
    pub f16: bool,
    /// Decimate the mesh to at most N triangles (quadric edge collapse, before the colours).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    pub max_triangles: Option<u64>,
}

/// Weights from `spec`; with `f16` the projections are stored as f16 straight from the file
/// (`LoadDtype::F16Projections`: the official config's f32 projections alone are 1.5 GB, most of
/// lavapipe's 2 GiB heap), or an error naming the missing device feature.
fn load_model(ctx: &Context, spec: &str, config: Option<&str>, f16: bool) -> anyhow::Result<Weights> {
    if !f16 {
        return Ok(load_weights(ctx, spec, config)?);
    }
    if !ctx.caps().storage_16bit {
        bail!("--f16: device `{}` lacks shaderFloat16 / 16-bit storage (or DIMER_DISABLE_F16 is set)", ctx.info().name);
    }
    Ok(load_weights_as(ctx, spec, config, LoadDtype::F16Projections)?)
}

pub fn run(opts: ContextOptions, a: Args) -> anyhow::Result<()> {
    let encoding = a.encoding;
    if a.rgb.is_some() != a.texture_weights.is_some() {
        bail!("--rgb and --texture-weights go together (the texture model colours the mesh from the RGB views)");
    }
    let views = read_cameras(&a.cameras)?;
    let (normals, masks) = match encoding {
        NormalEncoding::Clean => (read_images(&a.normals, &views, "normal_world")?, None),
        NormalEncoding::DemoExact => {
            let n = read_images(&a.normals, &views, "normal_local")?;
            let masks = read_masks(&a.normals, &views, &n)?;
            (n, Some(masks))
        }
    };
    let rgb = match &a.rgb {
        Some(dir) => Some(read_images(dir, &views, "rgb")?),
        None => None,
    };
    let ctx = Context::with_options(opts)?;
    let t0 = std::time::Instant::now();
    let weights = match &a.weights {
        Some(w) => w.clone(),
        None => {
            let path = crate::model::shipped_model()?;
            eprintln!("{}", crate::model::shipped_model_caveat(&path));
            path.display().to_string()
        }
    };
    let geo_w = load_model(&ctx, &weights, a.config.as_deref(), a.f16)?;
    let f16 = if a.f16 { "-f16" } else { "" };
    let tex = if rgb.is_some() { "-rgb" } else { "" };
    ctx.prefetch_plan(&format!("reconstruct-{}{f16}{tex}", geo_w.config.name));
    ctx.sync()?;
    let mut stages = vec![StageTime { stage: "weights", seconds: t0.elapsed().as_secs_f64(), flops: 0 }];
    let cams: Vec<CameraInput> = views.iter().map(|v| CameraInput::Embedding(v.embedding)).collect();
    let ropts = ReconstructOptions { encoding, grid_res: a.grid_res, masks };
    let geo = reconstruct_geometry(&ctx, &geo_w, &normals, &cams, &ropts)?;
    stages.extend(geo.stages.iter().cloned());
    let mut mesh = geo.mesh;
    if mesh.triangles.is_empty() {
        bail!(
            "reconstruction found no surface: the SDF of the `{}` model has no sign change on the {}³ grid ({} surface cubes)",
            geo_w.config.name,
            geo.grid_res,
            geo.num_surface_cubes
        );
    }
    if let Some(n) = a.max_triangles {
        let (m, r) = crate::mesh::decimate::decimate(&mesh, n as usize)?;
        println!(
            "decimated {} → {} triangles (relative error {:.2e})",
            r.triangles_before, r.triangles_after, r.relative_error
        );
        if r.sloppy {
            eprintln!("dimer: warning: decimation to {n} triangles needed vertex clustering: components may have merged or opened");
        }
        mesh = m;
    }
    if let (Some(rgb), Some(tw)) = (&rgb, &a.texture_weights) {
        let t = std::time::Instant::now();
        let tex_w = load_model(&ctx, tw, a.config.as_deref(), a.f16)?;
        ctx.sync()?;
        stages.push(StageTime { stage: "weights", seconds: t.elapsed().as_secs_f64(), flops: 0 });
        if tex_w.config != geo_w.config {
            bail!("texture weights are config `{}`, geometry weights `{}`", tex_w.config.name, geo_w.config.name);
        }
        let col = vertex_colors(&ctx, &tex_w, rgb, &cams, &mesh, &mut stages)?;
        mesh.colors =
            Some(col.iter().map(|c| [srgb_to_linear(c[0]), srgb_to_linear(c[1]), srgb_to_linear(c[2]), 1.0]).collect());
    }
    mesh.from_triplane_frame();
    mesh.save(&a.out)?;
    let msgs = ctx.validation_messages();
    if !msgs.is_empty() {
        bail!("{} Vulkan validation message(s):\n{}", msgs.len(), msgs.join("\n"));
    }
    print!("{}", stage_report(&stages));
    if let Some(r) = ctx.profile_report() {
        print!("{r}");
    }
    let mem = ctx.memory_stats();
    println!(
        "reconstructed {} views ({} config, grid {}³) into {} vertices, {} triangles in {:.2} s \
         (peak device memory {:.0} MiB of {:.0}); wrote {}",
        views.len(),
        geo_w.config.name,
        geo.grid_res,
        mesh.positions.len(),
        mesh.triangles.len(),
        t0.elapsed().as_secs_f64(),
        mem.peak as f64 / (1 << 20) as f64,
        mem.budget as f64 / (1 << 20) as f64,
        a.out.display()
    );
    Ok(())
}
