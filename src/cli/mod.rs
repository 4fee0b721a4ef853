//! The `dimer` command line: one file per subcommand.

use clap::{Parser, Subcommand};

mod baseline;
mod batch;
mod dataset;
mod eval;
mod extract;
mod fit;
mod info;
mod init_weights;
mod reconstruct;
mod render;
mod sdf;
mod train;
mod warm_up;

#[derive(Parser)]
#[command(name = "dimer", version, about = "Vulkan-native DiMeR: feed-forward mesh reconstruction")]
struct Cli {
    /// Vulkan device: an index or a name substring (overrides DIMER_DEVICE).
    #[arg(long, global = true)]
    device: Option<String>,
    /// Enable the Khronos validation layer (same as DIMER_VALIDATE=1).
    #[arg(long, global = true)]
    validate: bool,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// List Vulkan devices, the chosen one, and the limits and features dimer uses.
    Info(info::Args),
    /// Ground-truth renders (normals, depth, mask, RGB) of a mesh from a view set.
    Render(render::Args),
    /// Score predicted meshes (and optionally renders) against ground truth: CD, F1, PSNR, SSIM, LPIPS.
    Eval(eval::Args),
    /// Normal-map metrics (mean/median angular error, % within 11.25/22.5/30 degrees).
    EvalNormals(eval::NormalsArgs),
    /// Ground-truth SDF of a mesh at the (N+1)³ DiMeR grid vertices, saved as a .sdf cache file.
    Sdf(sdf::Args),
    /// Extract a mesh (dual or classic marching cubes) from an .sdf grid.
    Extract(extract::Args),
    /// Seeded PyTorch-default random weights (safetensors, config in the metadata).
    InitWeights(init_weights::Args),
    /// Baseline meshes from a views folder's masks: the fitted sphere or the visual hull.
    Baseline(baseline::Args),
    /// A mesh from a views folder (normals, masks, depth) by optimisation through DMC and the
    /// differentiable renderer, without learned weights.
    Fit(fit::Args),
    /// Training objects (views and GT SDF grids) from folders of meshes; resumable.
    Dataset(dataset::Args),
    /// Train the geometry branch on a `dimer dataset` folder; checkpoints, resume, loss curve.
    Train(train::Args),
    /// Mesh from normal maps (+ vertex colours from RGB views) with DiMeR: what `dimer render` writes in, a mesh out.
    Reconstruct(reconstruct::Args),
    /// Many items (views folders, zero123++ grids, Kiss3DGen bundles) to finished meshes:
    /// resumable, shardable, one report and preview per item.
    Batch(batch::Args),
    /// Compile, once per machine, the kernels a first `dimer reconstruct` needs (lavapipe keeps
    /// compiled shaders in Mesa's disk cache); `tools/setup.sh` runs it.
    WarmUp(warm_up::Args),
}

/// Entry point of the binary; returns the process exit code.
pub fn run() -> i32 {
    let cli = Cli::parse();
    let opts = crate::ContextOptions { device: cli.device, validate: cli.validate, ..Default::default() };
    let r = match cli.cmd {
        Cmd::Info(a) => info::run(opts, a),
        Cmd::Render(a) => render::run(opts, a),
        Cmd::Eval(a) => eval::run(opts, a),
        Cmd::EvalNormals(a) => eval::run_normals(a),
        Cmd::Sdf(a) => sdf::run(opts, a),
        Cmd::Extract(a) => extract::run(opts, a),
        Cmd::InitWeights(a) => init_weights::run(a),
        Cmd::Reconstruct(a) => reconstruct::run(opts, a),
        Cmd::WarmUp(a) => warm_up::run(opts, a),
        Cmd::Dataset(a) => dataset::run(opts, a),
        Cmd::Baseline(a) => baseline::run(opts, a),
        Cmd::Fit(a) => fit::run(opts, a),
        Cmd::Train(a) => train::run(opts, a),
        Cmd::Batch(a) => batch::run(opts, a),
    };
    match r {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("dimer: error: {e:#}");
            1
        }
    }
}
