//! `dimer baseline VIEWS_DIR --kind sphere|hull --out mesh.glb`: the baselines a learned
//! reconstruction is reported against, from the same views' masks and cameras.

use crate::eval::baselines::{sphere, visual_hull, Mask};
use crate::gpu::{Context, ContextOptions};
use crate::io::image;
use crate::render::camera::Camera;
use anyhow::bail;
use std::path::PathBuf;

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum Kind {
    /// The sphere fitted to the masks' bounding boxes.
    Sphere,
    /// The visual hull carved from the masks, extracted with DMC.
    Hull,
}

#[derive(clap::Args)]
pub struct Args {
    /// A views folder (`cameras.json` and `NAME_mask.png` per view, as `dimer render` writes).
    pub views: PathBuf,
    #[arg(long, value_enum)]
    pub kind: Kind,
    /// Output mesh (GLB, OBJ or PLY), in the views' file frame.
    #[arg(long)]
    pub out: PathBuf,
    /// Carving grid cubes per side (hull).
    #[arg(long, default_value_t = 96)]
    pub grid: usize,
    /// Carving grid extent (hull): vertices span [−scale/2, scale/2]³.
    #[arg(long, default_value_t = 2.1)]
    pub scale: f32,
}

pub fn run(opts: ContextOptions, a: Args) -> anyhow::Result<()> {
    let file = crate::io::views::ViewsFile::read(a.views.join("cameras.json"))?;
    let entries = file.entries(&a.views.join("cameras.json"))?;
    let mut masks = Vec::new();
    for e in &entries {
        let p = a.views.join(format!("{}_mask.png", e.name));
        let m = image::load(&p)?.to_gray();
        if m.width != m.height {
            bail!("{}: mask is {}×{}, expected square", p.display(), m.width, m.height);
        }
        masks.push(m);
    }
    let cams: Vec<Camera> = entries.iter().map(|e| Camera::from_embedding(&e.embedding)).collect();
    let views: Vec<Mask> = masks.iter().map(|m| Mask { res: m.width, values: &m.data }).collect();
    let ctx = Context::with_options(opts)?;
    let mut mesh = match a.kind {
        Kind::Sphere => sphere(&cams, &views)?,
        Kind::Hull => visual_hull(&ctx, &cams, &views, a.grid, a.scale)?,
    };
    if mesh.triangles.is_empty() {
        bail!("{}: the baseline is empty (no grid vertex lies inside every mask)", a.views.display());
    }
    // Back to the normalised frame when the views were rendered with `--frame fit`.
    let k = 1.0 / file.frame_scale();
    for p in mesh.positions.iter_mut() {
        *p = p.map(|x| x * k);
    }
    mesh.from_triplane_frame();
    mesh.save(&a.out)?;
    println!("{} vertices, {} triangles; wrote {}", mesh.positions.len(), mesh.triangles.len(), a.out.display());
    Ok(())
}
