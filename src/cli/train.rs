//! `dimer train --data DATA --out RUN [--config tiny] [--branch geometry|texture] [--steps N]
//! [--resume]`: trains one branch on a `dimer dataset` folder (geometry: L_sdf + L_eik + L_nor +
//! L_dep + L_mask + L_spec + L_diff; texture: MSE + LPIPS of the RGB head on the GT surface);
//! data parallel with `--world N --rank R --rendezvous HOST:PORT [--collective tcp|mpi]`
//! (docs/parallel.md).

use crate::gpu::{Context, ContextOptions};
use crate::model::{load_weights, Config};
use crate::ops::adamw::Hyper;
use crate::train::collective::Collective;
use crate::train::data::Dataset;
use crate::train::geometry::GeometryOpts;
use crate::train::optim::Schedule;
use crate::train::parallel::{Backend, DataParallel, Launch, LaunchArgs};
use crate::train::run::{train, Ended, RunConfig};
use crate::train::sample::{Branch, DrawOptions};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

#[derive(clap::Args)]
pub struct Args {
    /// Dataset folder (`dimer dataset`).
    #[arg(long)]
    pub data: PathBuf,
    /// Run folder: train.json, log.jsonl, loss.png, checkpoints, model.safetensors.
    #[arg(long)]
    pub out: PathBuf,
    /// Model config: tiny, small, official or a JSON file.
    #[arg(long, default_value = "tiny")]
    pub config: String,
    /// Which network: geometry (normal maps in) or texture (RGB in).
    #[arg(long, default_value = "geometry")]
    pub branch: Branch,
    /// Initial weights: `random:CONFIG[:SEED]` or a safetensors file (default: random, seeded).
    #[arg(long)]
    pub init: Option<String>,
    /// Initial bias of the SDF head's output layer for the default random init (geometry):
    /// `mean` (the training objects' mean GT SDF on their grids), a number, or `none` (0, the
    /// PyTorch default). A zero-mean start leaves every grid vertex ≈ 0.4 off the targets, which
    /// Adam (≈ lr per step) takes hundreds of steps to shift; see README, "Training".
    #[arg(long, default_value = "mean")]
    pub sdf_bias: String,
    /// Total steps (with --resume: the new total).
    #[arg(long, default_value_t = 1000)]
    pub steps: u32,
    /// Input views per sample (random cameras, DiMeR's ranges).
    #[arg(long, default_value_t = 4)]
    pub views: usize,
    /// Supervision views per sample and their size.
    #[arg(long, default_value_t = 4)]
    pub sup_views: usize,
    #[arg(long, default_value_t = 64)]
    pub sup_res: u32,
    /// Probability that a sample is moved (scale so the longest side spans 2·U(min-scale, 1),
    /// shift up to --shift per axis).
    #[arg(long, default_value_t = 0.5)]
    pub augment: f32,
    #[arg(long, default_value_t = 0.5)]
    pub min_scale: f32,
    #[arg(long, default_value_t = 0.1)]
    pub shift: f32,
    /// Objects per step (gradient accumulation).
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Camera-embedding noise U(−a, a) at training time (DiMeR: 0.02).
    #[arg(long, default_value_t = 0.02)]
    pub camera_noise: f32,
    /// Peak learning rate (warm-up, then cosine decay to 10%).
    #[arg(long, default_value_t = 4e-4)]
    pub lr: f32,
    #[arg(long, default_value_t = 50)]
    pub warmup: u32,
    /// Eikonal points per step (the paper: 200000).
    #[arg(long, default_value_t = 20000)]
    pub eik_points: usize,
    /// Loss weights (the paper: all 1; L_eik here 0.1 by default, as its 20K points are noisier
    /// than the paper's 200K).
    #[arg(long, default_value_t = 1.0)]
    pub w_sdf: f32,
    #[arg(long, default_value_t = 0.1)]
    pub w_eik: f32,
    #[arg(long, default_value_t = 1.0)]
    pub w_normal: f32,
    #[arg(long, default_value_t = 1.0)]
    pub w_depth: f32,
    #[arg(long, default_value_t = 1.0)]
    pub w_mask: f32,
    #[arg(long, default_value_t = 1.0)]
    pub w_spec: f32,
    #[arg(long, default_value_t = 1.0)]
    pub w_diff: f32,
    /// LPIPS weight inside L_spec, L_diff and L_t, and its network (PRM: vgg; alex is ~20×
    /// cheaper on a CPU).
    #[arg(long, default_value_t = 1.0)]
    pub w_lpips: f32,
    #[arg(long, value_enum, default_value = "vgg")]
    pub lpips: crate::eval::lpips::Backbone,
    /// Supervision views that also get the light-map losses.
    #[arg(long, default_value_t = 1)]
    pub pbr_views: usize,
    /// Environment maps (.hdr/.exr) for L_spec / L_diff (default: the ones shipped in
    /// assets/envmaps).
    #[arg(long = "env")]
    pub envs: Vec<PathBuf>,
    /// Cube side of the environment maps.
    #[arg(long, default_value_t = 128)]
    pub env_res: u32,
    #[arg(long, default_value_t = 100)]
    pub checkpoint_every: u32,
    /// Held-out objects validated (losses, CD, F1, val.png) at each checkpoint (0: none).
    #[arg(long, default_value_t = 8)]
    pub val_objects: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Continue from the run folder's latest checkpoint (its train.json wins, but --steps).
    #[arg(long)]
    pub resume: bool,
    /// Data parallel: number of processes (default: DIMER_WORLD, OMPI_COMM_WORLD_SIZE,
    /// SLURM_STEP_NUM_TASKS or SLURM_NTASKS, else 1). --batch is per process.
    #[arg(long)]
    pub world: Option<usize>,
    /// This process's rank, 0..world (default: DIMER_RANK, OMPI_COMM_WORLD_RANK, SLURM_PROCID).
    #[arg(long)]
    pub rank: Option<usize>,
    /// HOST:PORT where rank 0 listens (tcp; default: DIMER_RENDEZVOUS, under Slurm
    /// SLURM_LAUNCH_NODE_IPADDR and a port from the job id).
    #[arg(long)]
    pub rendezvous: Option<String>,
    /// tcp, or mpi (a build with `--features mpi`; its default under mpirun).
    #[arg(long, value_enum)]
    pub collective: Option<CollectiveArg>,
    /// Seconds to wait for another rank (start-up and each all-reduce) before failing.
    #[arg(long, default_value_t = 600)]
    pub collective_timeout: u64,
}

/// The SDF head's output bias (`net_sdf.6`: Lin(H, 1)).
const SDF_OUT_BIAS: &str = "synthesizer.decoder.net_sdf.6.bias";

/// `--sdf-bias`: `none` → None, `mean` → the mean over the objects' GT grids, else the number.
fn sdf_bias(spec: &str, data: &Dataset) -> anyhow::Result<Option<f32>> {
    Ok(match spec {
        "none" => None,
        "mean" => {
            let n: usize = data.objects.iter().map(|o| o.sdf.len()).sum();
            let sum: f64 = data.objects.iter().flat_map(|o| &o.sdf).map(|&v| v as f64).sum();
            (n > 0).then(|| (sum / n as f64) as f32)
        }
        v => match v.parse::<f32>() {
            Ok(b) if b.is_finite() => Some(b),
            _ => anyhow::bail!("--sdf-bias {v:?}: expected `mean`, `none` or a finite number"),
        },
    })
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum CollectiveArg {
    Tcp,
    Mpi,
}

pub fn run(opts: ContextOptions, a: Args) -> anyhow::Result<()> {
    let config = Config::resolve(&a.config)?;
    let launch = Launch::resolve(
        &LaunchArgs {
            world: a.world,
            rank: a.rank,
            rendezvous: a.rendezvous.clone(),
            backend: a.collective.map(|c| match c {
                CollectiveArg::Tcp => Backend::Tcp,
                CollectiveArg::Mpi => Backend::Mpi,
            }),
            timeout: std::time::Duration::from_secs(a.collective_timeout.max(1)),
        },
        &|k| std::env::var(k).ok(),
    )?;
    let ctx = Context::with_options(opts)?;
    let t_load = std::time::Instant::now();
    let data = Dataset::load(&a.data, "train")?;
    let collective = launch.open()?;
    let outcome = train_rank(&ctx, &a, config, &data, collective, &launch, t_load);
    // MPI ends here: finalised after a clean end or a stop (every rank gets here), aborted after
    // an error, which may have struck this rank alone while the others wait for it inside a
    // collective (MPI_Finalize would wait for them in turn).
    crate::train::parallel::finish(outcome.as_ref().err().map(|e| format!("{e:#}")));
    match outcome? {
        Some(interrupted) => anyhow::bail!("{interrupted}"),
        None => Ok(()),
    }
}

/// This rank's part of `run` after the collective is open: `Some(message)` when a signal
/// stopped the run.
fn train_rank(
    ctx: &Context,
    a: &Args,
    config: Config,
    data: &Dataset,
    collective: Box<dyn Collective>,
    launch: &Launch,
    t_load: std::time::Instant,
) -> anyhow::Result<Option<String>> {
    let (rank, world) = (collective.rank(), collective.world());
    if world > 1 {
        eprintln!("dimer train: rank {rank} of {world} ({:?}; {})", launch.backend, launch.source);
    }
    if rank == 0 {
        eprintln!("dimer train: {} objects loaded in {:.1} s", data.objects.len(), t_load.elapsed().as_secs_f64());
    }
    let init = match &a.init {
        Some(spec) => load_weights(ctx, spec, Some(&a.config))?,
        None => {
            let mut w = crate::model::Weights::random(ctx, config.clone(), a.seed)?;
            // (With --resume the checkpoint's weights win; nothing to initialise.)
            let bias = if a.resume { None } else { sdf_bias(&a.sdf_bias, data)? };
            if let (Branch::Geometry, Some(b)) = (a.branch, bias) {
                w.replace(SDF_OUT_BIAS, &[b])?;
                if rank == 0 {
                    eprintln!("dimer train: SDF head output bias initialised to {b:.4} (--sdf-bias {})", a.sdf_bias);
                }
            }
            w
        }
    };
    let envs = if a.envs.is_empty() { shipped_envs() } else { a.envs.clone() };
    let cfg = RunConfig {
        config: a.config.clone(),
        branch: a.branch,
        draw: DrawOptions {
            views: a.views,
            sup_views: a.sup_views,
            sup_res: a.sup_res,
            camera_noise: a.camera_noise,
            augment: a.augment,
            min_scale: a.min_scale,
            shift: a.shift,
        },
        batch: a.batch,
        steps: a.steps,
        checkpoint_every: a.checkpoint_every,
        seed: a.seed,
        hyper: Hyper { lr: a.lr, beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.01 },
        schedule: Schedule { lr: a.lr, warmup: a.warmup, total: a.steps, min_ratio: 0.1 },
        geometry: GeometryOpts {
            w_sdf: a.w_sdf,
            w_eik: a.w_eik,
            eik_points: a.eik_points,
            w_normal: a.w_normal,
            w_depth: a.w_depth,
            w_mask: a.w_mask,
            w_spec: a.w_spec,
            w_diff: a.w_diff,
            w_lpips: a.w_lpips,
            pbr_views: a.pbr_views,
            ..Default::default()
        },
        envs,
        env_res: a.env_res,
        lpips: a.lpips,
        val_objects: a.val_objects,
        world,
    };
    // Rank 0 shows progress and validates; the others only train.
    let bar = if rank == 0 { indicatif::ProgressBar::new(a.steps as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} steps ({per_sec}, eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    // SIGINT / SIGTERM: finish the step, checkpoint, stop (a second signal exits at once).
    static STOP: AtomicBool = AtomicBool::new(false);
    let _ = ctrlc::set_handler(|| {
        if STOP.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
    });
    let t0 = std::time::Instant::now();
    // Held-out objects, when the dataset has any: validation losses at each checkpoint (a bad
    // held-out object is an error, not a silently skipped validation).
    let val = match rank {
        0 => Some(Dataset::load_any(&a.data, "val")?).filter(|v| !v.objects.is_empty()),
        _ => None,
    };
    let progress = &mut |l: &crate::train::geometry::StepLog| {
        bar.set_position(l.step as u64);
        let p = &l.parts;
        bar.set_message(match a.branch {
            Branch::Geometry => format!(
                "loss {:.3e} (sdf {:.2e} eik {:.2e} nor {:.2e} dep {:.2e} mask {:.2e} spec {:.2e} diff {:.2e})",
                l.loss, p.l_sdf, p.l_eik, p.l_normal, p.l_depth, p.l_mask, p.l_spec, p.l_diff
            ),
            Branch::Texture => format!("loss {:.3e}", l.loss),
        });
    };
    let parallel = DataParallel::new(collective);
    let (log, ended) = train(ctx, data, init, &a.out, &cfg, a.resume, val.as_ref(), &STOP, progress, parallel)?;
    bar.finish_and_clear();
    let msgs = ctx.validation_messages();
    if !msgs.is_empty() {
        anyhow::bail!("{} Vulkan validation message(s):\n{}", msgs.len(), msgs.join("\n"));
    }
    if ended == Ended::Stopped {
        let step = log.last().map_or(0, |l| l.step);
        let by = if rank == 0 { "" } else { " by rank 0" };
        return Ok(Some(format!(
            "interrupted after step {step}: checkpoint written{by} to {}; `--resume` continues",
            a.out.display()
        )));
    }
    if let (0, Some(f), Some(l)) = (rank, log.first(), log.last()) {
        println!(
            "{} objects, steps {}..{}: loss {:.4e} -> {:.4e} in {:.1} s; wrote {}",
            data.objects.len(),
            f.step,
            l.step,
            f.loss,
            l.loss,
            t0.elapsed().as_secs_f64(),
            a.out.join("model.safetensors").display()
        );
    }
    Ok(None)
}

/// The environment maps shipped in `assets/envmaps` (CC0, Poly Haven), found beside the
/// executable's source tree or the working folder.
fn shipped_envs() -> Vec<PathBuf> {
    let dirs = [PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/envmaps"), PathBuf::from("assets/envmaps")];
    for d in dirs {
        if let Ok(rd) = std::fs::read_dir(&d) {
            let mut v: Vec<PathBuf> = rd
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|e| e == "hdr" || e == "exr"))
                .collect();
            if !v.is_empty() {
                v.sort();
                return v;
            }
        }
    }
    Vec::new()
}
