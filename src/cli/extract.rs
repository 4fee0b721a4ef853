//! `dimer extract X.sdf --method dmc|mc --out mesh.glb`: a mesh from a cached SDF grid.

use crate::geometry::flexicubes::{extract, Method};
use crate::geometry::SdfCache;
use crate::gpu::{Context, ContextOptions};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum MethodArg {
    /// Dual marching cubes (FlexiCubes with DiMeR's fixed weights, inference split).
    Dmc,
    /// Dual marching cubes with the training split (4 triangles per quad).
    DmcTraining,
    /// Classic marching cubes.
    Mc,
}

#[derive(clap::Args)]
pub struct Args {
    /// An .sdf grid written by `dimer sdf` (or the trainer's cache).
    pub sdf: PathBuf,
    #[arg(long, value_enum, default_value = "dmc")]
    pub method: MethodArg,
    /// Output mesh: .glb, .obj or .ply (written atomically). Coordinates are the grid's frame.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(opts: ContextOptions, a: Args) -> anyhow::Result<()> {
    let cache = SdfCache::load(&a.sdf)?;
    let ctx = Context::with_options(opts)?;
    let t0 = Instant::now();
    let sdf = cache.to_tensor(&ctx)?;
    let method = match a.method {
        MethodArg::Dmc => Method::Dmc,
        MethodArg::DmcTraining => Method::DmcTraining,
        MethodArg::Mc => Method::Mc,
    };
    let ex = extract(&sdf, cache.grid.res as usize, cache.grid.scale, method)?;
    let mesh = ex.to_mesh()?;
    let secs = t0.elapsed().as_secs_f64();
    if mesh.triangles.is_empty() {
        anyhow::bail!("{}: the SDF has no zero crossing inside the grid; no mesh to write", a.sdf.display());
    }
    mesh.save(&a.out)?;
    println!(
        "{}: {}³ grid → {} vertices, {} triangles ({} surface cubes) in {:.2} s → {}",
        a.sdf.display(),
        cache.grid.res,
        mesh.positions.len(),
        mesh.triangles.len(),
        ex.num_surface_cubes(),
        secs,
        a.out.display()
    );
    Ok(())
}
