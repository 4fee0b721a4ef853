//! `dimer dataset MESH_DIR... --out DATA [--procedural N]`: training objects (views + GT SDF)
//! from mesh folders and from procedural shapes.

use crate::gpu::{Context, ContextOptions};
use crate::train::data::{build, mesh_files, BuildOptions, Outcome};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Folders of mesh files (OBJ, GLB/glTF, PLY), or single mesh files.
    pub inputs: Vec<PathBuf>,
    /// Also this many procedural shapes (seeded compositions of primitives with holes),
    /// generated into OUT/_procedural first.
    #[arg(long, default_value_t = 0)]
    pub procedural: usize,
    /// First seed of the procedural shapes (shape i uses seed + i).
    #[arg(long, default_value_t = 0)]
    pub procedural_seed: u64,
    /// Output folder (one sub-folder per object; rerunning resumes).
    #[arg(long)]
    pub out: PathBuf,
    /// Views per object (random cameras, seeded by the object's name).
    #[arg(long, default_value_t = 8)]
    pub views: usize,
    /// Resolution of the rendered views.
    #[arg(long, default_value_t = 128)]
    pub res: u32,
    /// SDF grid cubes per side.
    #[arg(long, default_value_t = 32)]
    pub grid: u32,
    /// SDF grid extent: vertices span [−scale/2, scale/2]³.
    #[arg(long, default_value_t = 2.1)]
    pub grid_scale: f32,
}

pub fn run(opts: ContextOptions, a: Args) -> anyhow::Result<()> {
    let mut meshes = Vec::new();
    for p in &a.inputs {
        if p.is_dir() {
            meshes.extend(mesh_files(p)?);
        } else {
            meshes.push(p.clone());
        }
    }
    let ctx = Context::with_options(opts)?;
    if a.procedural > 0 {
        let dir = a.out.join("_procedural");
        std::fs::create_dir_all(&dir)?;
        for i in 0..a.procedural as u64 {
            let seed = a.procedural_seed + i;
            let p = dir.join(format!("shape_{seed:06}.obj"));
            if !p.is_file() {
                match crate::train::procedural::Shape::random(seed).mesh(&ctx, 96) {
                    Ok(m) => m.save(&p)?,
                    Err(e) => {
                        eprintln!("dimer dataset: procedural shape {seed} skipped: {e}");
                        continue;
                    }
                }
            }
            meshes.push(p);
        }
    }
    if meshes.is_empty() {
        anyhow::bail!("no mesh files in {:?} and no --procedural shapes", a.inputs);
    }
    let o = BuildOptions { views: a.views, res: a.res, grid: a.grid, grid_scale: a.grid_scale };
    let bar = indicatif::ProgressBar::new(meshes.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} objects ({elapsed}, eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message("dataset");
    let report = build(&ctx, &meshes, &a.out, &o, &mut |done, _, _| bar.set_position(done as u64))?;
    bar.finish_and_clear();
    let (mut built, mut kept, mut failed) = (0, 0, 0);
    for (m, r) in &report {
        match r {
            Outcome::Built => built += 1,
            Outcome::Kept => kept += 1,
            Outcome::Failed(e) => {
                failed += 1;
                eprintln!("dimer dataset: FAILED {}: {e}", m.display());
            }
        }
    }
    let msgs = ctx.validation_messages();
    if !msgs.is_empty() {
        anyhow::bail!("{} Vulkan validation message(s):\n{}", msgs.len(), msgs.join("\n"));
    }
    println!("{built} built, {kept} already complete, {failed} failed; objects in {}", a.out.display());
    if failed > 0 && built + kept == 0 {
        anyhow::bail!("every mesh failed");
    }
    Ok(())
}
