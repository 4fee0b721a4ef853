//! `dimer sdf MESH --res 192 --out X.sdf`: the ground-truth SDF grid of a mesh, cached to disk.

use crate::geometry::{Grid, Precision, SdfCache, SdfMesh};
use crate::gpu::{Context, ContextOptions};
use crate::mesh::Mesh;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// The mesh (.obj; glTF/PLY as the mesh loaders support them).
    pub mesh: PathBuf,
    /// Cubes per side N; the file holds (N+1)³ values.
    #[arg(long, default_value_t = 192)]
    pub res: u32,
    /// Grid scale: vertices span [−scale/2, scale/2]³.
    #[arg(long, default_value_t = 2.1)]
    pub scale: f32,
    /// Output .sdf file (written atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// Store f16 values instead of f32.
    #[arg(long)]
    pub f16: bool,
    /// Normalise the mesh as DiMeR's training data is (AABB centre at the origin, longest side
    /// spanning [−1, 1]). This is the default; the flag is accepted for explicitness.
    #[arg(long, overrides_with = "no_normalize")]
    pub normalize: bool,
    /// Keep the file's coordinates instead of normalising.
    #[arg(long)]
    pub no_normalize: bool,
    /// Convert from the OBJ frame (Y-up) to DiMeR's triplane frame (Z-up) before sampling.
    #[arg(long)]
    pub triplane_frame: bool,
}

pub fn run(opts: ContextOptions, a: Args) -> anyhow::Result<()> {
    let mut mesh = Mesh::load(&a.mesh)?;
    if a.triplane_frame {
        mesh.to_triplane_frame();
    }
    if !a.no_normalize {
        mesh.normalize();
    }
    let grid = Grid::new(a.res, a.scale);
    let ctx = Context::with_options(opts)?;
    let t0 = Instant::now();
    let bvh = SdfMesh::new(&ctx, "dimer sdf", &mesh)?;
    let t_bvh = t0.elapsed().as_secs_f64();
    // A progress bar on a terminal (indicatif hides it when stderr is not one).
    let bar = indicatif::ProgressBar::new(1);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {percent}% ({elapsed}, eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message(format!("sdf {}³", a.res + 1));
    let sdf = bvh
        .grid_with_progress(&grid, false, &mut |done, total| {
            bar.set_length(total);
            bar.set_position(done);
        })?
        .0;
    bar.finish_and_clear();
    let precision = if a.f16 { Precision::F16 } else { Precision::F32 };
    let cache = SdfCache::from_tensor(&sdf, &mesh, &grid, precision)?;
    let t_all = t0.elapsed().as_secs_f64();
    cache.save(&a.out)?;
    let inside = cache.values.iter().filter(|&&v| v < 0.0).count();
    let corner = cache.values[0];
    println!(
        "{}: {} vertices, {} triangles{} → {}³ grid ({} values, {:.1}% inside) in {:.2} s (BVH {:.3} s, {} nodes, depth {})",
        a.mesh.display(),
        mesh.positions.len(),
        mesh.triangles.len(),
        if a.no_normalize { "" } else { ", normalised" },
        a.res + 1,
        cache.values.len(),
        100.0 * inside as f64 / cache.values.len() as f64,
        t_all,
        t_bvh,
        bvh.num_nodes,
        bvh.depth
    );
    println!("wrote {} ({:?}, mesh hash {:016x})", a.out.display(), precision, cache.mesh_hash);
    if corner <= 0.0 {
        eprintln!("dimer: warning: the SDF at grid corner (0,0,0) is {corner}, not > 0: the mesh may not fit the grid");
    }
    let msgs = ctx.validation_messages();
    if !msgs.is_empty() {
        anyhow::bail!("{} validation message(s):\n{}", msgs.len(), msgs.join("\n"));
    }
    Ok(())
}
