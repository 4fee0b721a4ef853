//! `dimer render MESH --views SET --res N --out DIR`: ground-truth renders of a mesh file.
//!
//! Transform applied to the file's vertices (documented in cameras.json too):
//! 1. unless `--no-normalize`: DiMeR's normalisation, p ← (p − c)·s with c the AABB centre and
//!    s = 2 / (longest AABB side), so the mesh spans [−1, 1] along its longest axis;
//! 2. always: the file is read as DiMeR's exported OBJ/GLB frame (Y-up, the azimuth-0 camera on
//!    −Z, §2.6) and converted to the triplane frame (Z-up) by `Mesh::to_triplane_frame`:
//!    (x, y, z)_file ↦ (−z, x, y)_triplane. The cameras of the view set live in that frame;
//! 3. with `--frame fit` (default `box`: nothing): p ← p·s about the origin, s ≤ 1 the largest
//!    factor for which the bounding sphere about the origin fits every view with a 5 % margin
//!    (`render::gt::fit_scale`), recorded as `frame_scale`. zero123++ / Kiss3DGen images show the
//!    whole object, which the zero123pp cameras (radius 4, fov 30°) cut for a normalised one.

use crate::gpu::{Context, ContextOptions};
use crate::mesh::Mesh;
use crate::render::camera::ViewSet;
use crate::render::gt::{fit_scale, render_view, write_views, Frame, GtOptions, Provenance};
use crate::render::raster::{GpuMesh, NormalMode};
use anyhow::anyhow;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Mesh file (.obj; more formats as the mesh loaders grow).
    pub mesh: PathBuf,
    /// View set: demo4, zero123pp, eval8 or random:N[:SEED].
    #[arg(long, default_value = "zero123pp")]
    pub views: String,
    /// Output resolution (square).
    #[arg(long, default_value_t = 512)]
    pub res: u32,
    /// Output folder (created).
    #[arg(long)]
    pub out: PathBuf,
    /// Keep the file's scale and position (skip DiMeR's [-1, 1] normalisation).
    #[arg(long)]
    pub no_normalize: bool,
    /// Supersampling per axis for antialiasing (ss² samples a pixel, 1..=8).
    #[arg(long, default_value_t = 2)]
    pub ss: u32,
    /// Shading normals: vertex (interpolated; the file's or area-weighted) or face (flat).
    #[arg(long, value_enum, default_value = "vertex")]
    pub normals: NormalMode,
    /// Framing: box (as normalised; views may cut the object) or fit (scaled down about the
    /// origin until every view shows it whole; the factor goes to cameras.json as frame_scale).
    #[arg(long, value_enum, default_value = "box")]
    pub frame: Frame,
    /// Base-colour texture (PNG/JPEG, sRGB) applied to every material, replacing the mesh's.
    #[arg(long)]
    pub texture: Option<PathBuf>,
}

pub fn run(opts: ContextOptions, a: Args) -> anyhow::Result<()> {
    let set = ViewSet::parse(&a.views).ok_or_else(|| {
        anyhow!("--views `{}`: expected demo4, zero123pp, eval8 or random:N[:SEED] with N > 0", a.views)
    })?;
    let normals = a.normals;
    if a.res == 0 || a.res.saturating_mul(a.ss) > crate::render::raster::MAX_RES {
        return Err(anyhow!(
            "--res {} with --ss {}: res·ss must be in 1..={}",
            a.res,
            a.ss,
            crate::render::raster::MAX_RES
        ));
    }
    if a.ss == 0 || a.ss > 8 {
        return Err(anyhow!("--ss {}: expected 1..=8", a.ss));
    }
    let mut mesh = Mesh::load(&a.mesh)?;
    if mesh.triangles.is_empty() {
        return Err(anyhow!("{}: the mesh has no triangles", a.mesh.display()));
    }
    if let Some(t) = &a.texture {
        let tex = crate::mesh::texture::load(t)?;
        if mesh.materials.is_empty() {
            mesh.materials.push(Default::default());
        }
        for m in &mut mesh.materials {
            m.base_color_texture = Some(tex.clone());
        }
    }
    let (center, scale) = if a.no_normalize {
        (None, None)
    } else {
        let (c, s) = mesh.normalize();
        (Some(c), Some(s))
    };
    mesh.to_triplane_frame();
    let cams = set.cameras();
    let frame_scale = match a.frame {
        Frame::Box => None,
        Frame::Fit => {
            let s = fit_scale(&cams, &mesh.positions)?;
            for p in &mut mesh.positions {
                *p = p.map(|v| v * s);
            }
            Some(s)
        }
    };
    let transform = format!(
        "{}file frame = DiMeR's exported OBJ frame (Y-up, azimuth-0 camera on -Z) -> triplane frame (Z-up): (x, y, z) -> (-z, x, y){}",
        if a.no_normalize { "" } else { "p <- (p - normalize_center) * normalize_scale (AABB centre, longest side to [-1, 1]); then " },
        if frame_scale.is_some() {
            "; then p <- p * frame_scale (--frame fit: the bounding sphere about the origin inside every view, 5% margin)"
        } else {
            ""
        }
    );
    let ctx = Context::with_options(opts)?;
    let gpu = GpuMesh::upload(&ctx, &mesh, normals)?;
    let gt = GtOptions { res: a.res, ss: a.ss, ..Default::default() };
    let bar = indicatif::ProgressBar::new(cams.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} views ({elapsed})")
            .map_err(|e| anyhow!("progress template: {e}"))?
            .progress_chars("=> "),
    );
    bar.set_message("rendering");
    let t0 = std::time::Instant::now();
    let mut views = Vec::with_capacity(cams.len());
    for c in &cams {
        views.push(render_view(&gpu, c, &gt)?);
        bar.inc(1);
    }
    let render_s = t0.elapsed().as_secs_f64();
    bar.set_message("writing");
    let prov = Provenance {
        mesh: a.mesh.display().to_string(),
        transform,
        normalize_center: center,
        normalize_scale: scale,
        frame_scale,
    };
    let files = write_views(&a.out, &views, &gt, &prov)?;
    bar.finish_and_clear();
    let msgs = ctx.validation_messages();
    if !msgs.is_empty() {
        return Err(anyhow!("{} Vulkan validation message(s):\n{}", msgs.len(), msgs.join("\n")));
    }
    println!(
        "rendered {} views of {} ({} triangles) at {}² (ss {}) in {:.2} s; wrote {} files to {}",
        views.len(),
        a.mesh.display(),
        mesh.triangles.len(),
        a.res,
        a.ss,
        render_s,
        files.len(),
        a.out.display()
    );
    Ok(())
}
