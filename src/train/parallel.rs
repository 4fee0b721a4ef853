//! Data-parallel training over a [`Collective`]: rank r of W takes draws r·B..(r+1)·B of a
//! global batch of W·B, the gradients are averaged over the ranks before clipping (so every
//! rank takes the same AdamW step and keeps identical weights), and the logged losses are the
//! global means. Only rank 0 writes the run folder; on `--resume` every rank reads rank 0's
//! checkpoint. W ranks × batch B take the step of one rank × batch W·B, up to the order of the
//! gradient sums.
//!
//! [`Launch::resolve`] turns `--world/--rank/--rendezvous/--collective` and the launchers'
//! environment (`DIMER_*`, Open MPI's `OMPI_COMM_WORLD_*`, Slurm's `SLURM_*`) into a world,
//! and [`Launch::open`] into the collective.

use super::collective::{Collective, Single, TcpRing};
use super::data::Dataset;
use super::geometry::Trainer;
use super::run::RunConfig;
use crate::model::Weights;
use crate::seeded::Fnv1a;
use crate::tensor::{DType, Tensor};
use crate::{Error, Result};
use std::path::Path;
use std::time::Duration;

/// The collective a trainer averages its gradients over, and the gradient layout the ranks last
/// agreed on (checked once, and again whenever it changes, so that a rank with other parameters
/// fails with their names instead of summing unrelated numbers).
pub struct DataParallel {
    c: Box<dyn Collective>,
    layout: Option<u64>,
}

impl Default for DataParallel {
    /// One process.
    fn default() -> Self {
        DataParallel::new(Box::new(Single))
    }
}

fn fnv(bytes: &[u8]) -> u64 {
    let mut h = Fnv1a::default();
    h.update(bytes);
    h.finish()
}

impl DataParallel {
    pub fn new(c: Box<dyn Collective>) -> Self {
        DataParallel { c, layout: None }
    }

    pub fn rank(&self) -> usize {
        self.c.rank()
    }

    pub fn world(&self) -> usize {
        self.c.world()
    }

    /// Rank 0: the one that writes logs, checkpoints and the model.
    pub fn is_root(&self) -> bool {
        self.c.rank() == 0
    }

    /// Replaces every gradient by its mean over the ranks (`grads` in the same name order on
    /// every rank, as `named_grads` gives them): one read-back of all of them, the all-reduce,
    /// a division by the world size, one upload per tensor. Nothing happens for one rank.
    pub fn all_reduce_grads(&mut self, grads: &mut [(String, Tensor)]) -> Result<()> {
        let world = self.world();
        if world == 1 || grads.is_empty() {
            return Ok(());
        }
        let mut layout = String::new();
        for (n, g) in grads.iter() {
            g.expect_dtype("all_reduce_grads", DType::F32)?;
            layout.push_str(&format!("{n} {:?}\n", g.dims()));
        }
        let h = fnv(layout.as_bytes());
        if self.layout != Some(h) {
            self.agree("gradient layout (name and shape per line)", &layout)?;
            self.layout = Some(h);
        }
        let flat: Vec<Tensor> =
            grads.iter().map(|(_, g)| crate::ops::layout::reshape(g, [g.numel()])).collect::<Result<_>>()?;
        let refs: Vec<&Tensor> = flat.iter().collect();
        let mut host = crate::ops::layout::concat(&refs, 0)?.to_vec_f32()?;
        self.c.all_reduce_sum(&mut host)?;
        let w = world as f32;
        host.iter_mut().for_each(|x| *x /= w);
        let mut at = 0;
        for (_, g) in grads.iter_mut() {
            let n = g.numel();
            *g = Tensor::from_f32(g.ctx(), &host[at..at + n], g.dims().to_vec())?;
            at += n;
        }
        Ok(())
    }

    /// The mean of `values` over the ranks (the same on every rank); `values` itself for one rank.
    pub fn mean<const N: usize>(&mut self, mut values: [f32; N]) -> Result<[f32; N]> {
        if self.world() > 1 {
            self.c.all_reduce_sum(&mut values)?;
            let w = self.world() as f32;
            values.iter_mut().for_each(|v| *v /= w);
        }
        Ok(values)
    }

    /// Whether `flag` is set on any rank (a stop signal that reached only some of them).
    pub fn any(&mut self, flag: bool) -> Result<bool> {
        let mut v = [flag as u8 as f32];
        self.c.all_reduce_sum(&mut v)?;
        Ok(v[0] > 0.0)
    }

    /// Checks that every rank has the same `text` as rank 0 (`what` names it in the error). All
    /// ranks learn the outcome, so all of them fail together: a rank that differs says where,
    /// the others how many differ.
    pub fn agree(&mut self, what: &str, text: &str) -> Result<()> {
        if self.world() == 1 {
            return Ok(());
        }
        let mut root = text.as_bytes().to_vec();
        self.c.broadcast(&mut root)?;
        let same = root == text.as_bytes();
        let mut differ = [if same { 0.0 } else { 1.0 }];
        self.c.all_reduce_sum(&mut differ)?;
        let rank = self.rank();
        if same && differ[0] == 0.0 {
            return Ok(());
        }
        let msg = if same {
            format!("{} rank(s) have another {what} than rank 0 (their errors say where)", differ[0] as usize)
        } else {
            let root = String::from_utf8_lossy(&root);
            let (ours, theirs): (Vec<&str>, Vec<&str>) = (text.lines().collect(), root.lines().collect());
            let i = (0..ours.len().max(theirs.len())).find(|&i| ours.get(i) != theirs.get(i)).unwrap_or(0);
            let line = |v: &Vec<&str>| v.get(i).map_or("(nothing)".to_string(), |l| format!("`{l}`"));
            format!("{what} differs from rank 0's at line {}: here {}, rank 0 {}", i + 1, line(&ours), line(&theirs))
        };
        Err(Error::Collective { rank, msg })
    }

    /// The start-up check of a run: the same settings (`settings`, e.g. train.json), the same
    /// dataset objects, the same parameter names and shapes and the same weights at the same
    /// step on every rank.
    pub fn check_run(&mut self, settings: &str, objects: &[String], weights: &Weights, step: u32) -> Result<()> {
        if self.world() == 1 {
            return Ok(());
        }
        self.agree("run settings", settings)?;
        self.agree("dataset (object, views)", &objects.join("\n"))?;
        let params: String = weights.iter().map(|(n, t)| format!("{n} {:?}\n", t.dims())).collect();
        self.agree("parameter list", &params)?;
        self.check_weights(weights, step)
    }

    /// Checks that every rank holds bit-identical `weights` at `step` (the start, or a checkpoint:
    /// ranks on different kinds of device could drift apart; this says so instead of training on).
    pub fn check_weights(&mut self, weights: &Weights, step: u32) -> Result<()> {
        if self.world() == 1 {
            return Ok(());
        }
        let mut h = Fnv1a::default();
        for (n, t) in weights.iter() {
            h.update(n.as_bytes());
            for v in t.to_vec_f32()? {
                h.update(&v.to_bits().to_le_bytes());
            }
        }
        self.agree(
            "step and weights (a shared run folder, and --resume on every rank or none?)",
            &format!("step {step}, weights {:016x}", h.finish()),
        )
    }
}

/// The run settings to resume with `world` ranks: `saved` itself, or, when it was trained with
/// another world, the same global batch split over the new ranks (the draws and the eikonal
/// stream depend only on the global batch, so the run goes on as it would have). An error
/// naming `path` when the global batch does not split evenly.
pub fn reshard(saved: RunConfig, world: usize, path: &Path) -> Result<RunConfig> {
    if saved.world == world {
        return Ok(saved);
    }
    let global = saved.world * saved.batch.max(1);
    if world == 0 || global % world != 0 {
        return Err(Error::format(
            path,
            format!(
                "the run was trained with world {} × batch {} = {global} objects per step, which {world} ranks \
                 cannot split evenly (resume with a world that divides {global})",
                saved.world, saved.batch
            ),
        ));
    }
    Ok(RunConfig { world, batch: global / world, ..saved })
}

/// The start-up check of [`train`](super::run::train): `world` (the run's) is the number of
/// ranks that joined, and every rank has the same `settings` (train.json's bytes), dataset,
/// parameters, weights and step.
pub fn check_start(t: &mut Trainer, settings: &[u8], data: &Dataset, world: usize) -> Result<()> {
    if world != t.parallel.world() {
        return Err(Error::invalid(
            "train",
            format!("the run is set up for world {world} but the collective has {} ranks", t.parallel.world()),
        ));
    }
    let objects: Vec<String> = data
        .objects
        .iter()
        .map(|o| format!("{} {} {}", o.info.name, o.mesh.positions.len(), o.mesh.triangles.len()))
        .collect();
    let step = t.steps();
    t.parallel.check_run(&String::from_utf8_lossy(settings), &objects, &t.weights, step)
}

/// Ends the process's MPI session, if [`Launch::open`] started one (nothing otherwise): MPI is
/// finalised after a clean end (`error` None); after a failure the error is printed and the job
/// aborted (`MPI_Abort`), since the other ranks may be waiting for this one inside a collective
/// and would never return.
pub fn finish(error: Option<String>) {
    #[cfg(feature = "mpi")]
    super::collective_mpi::finish(error);
    #[cfg(not(feature = "mpi"))]
    let _ = error;
}

/// Which collective a multi-process run uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// [`TcpRing`]: rank 0 listens on the rendezvous address.
    Tcp,
    /// MPI (the `mpi` feature): world and rank come from the MPI launcher.
    Mpi,
}

/// What the command line asked for; `None` fields fall back to the environment.
#[derive(Clone, Debug, Default)]
pub struct LaunchArgs {
    pub world: Option<usize>,
    pub rank: Option<usize>,
    pub rendezvous: Option<String>,
    pub backend: Option<Backend>,
    pub timeout: Duration,
}

/// A resolved launch: this process's place in the world and how to reach the others.
#[derive(Clone, Debug, PartialEq)]
pub struct Launch {
    pub world: usize,
    pub rank: usize,
    pub backend: Backend,
    /// HOST:PORT of rank 0 (TCP only).
    pub rendezvous: Option<String>,
    pub timeout: Duration,
    /// Where world and rank came from (a flag, a variable or "default").
    pub world_from: String,
    pub rank_from: String,
    /// All of it in words, for messages.
    pub source: String,
}

/// Set by an MPI launcher (Open MPI, MPICH / Hydra, PMIx).
const MPI_VARS: [&str; 3] = ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_RANK"];

/// The launcher that started this process, as its (world, rank) variables: `DIMER_*`, Open MPI,
/// or a Slurm job step (srun). Not Slurm's batch shell: it has `SLURM_NTASKS` too, but no other
/// task was started there.
fn launcher(env: &dyn Fn(&str) -> Option<String>) -> Option<(&'static str, &'static str)> {
    let has = |v: &str| env(v).is_some();
    if has("DIMER_WORLD") {
        Some(("DIMER_WORLD", "DIMER_RANK"))
    } else if has("OMPI_COMM_WORLD_SIZE") {
        Some(("OMPI_COMM_WORLD_SIZE", "OMPI_COMM_WORLD_RANK"))
    } else if has("SLURM_STEP_NUM_TASKS") {
        Some(("SLURM_STEP_NUM_TASKS", "SLURM_PROCID"))
    } else if has("SLURM_NTASKS") && (has("SLURM_STEP_ID") || has("SLURM_STEPID")) {
        Some(("SLURM_NTASKS", "SLURM_PROCID"))
    } else {
        None
    }
}

/// `var` parsed as a count, when set.
fn env_usize(env: &dyn Fn(&str) -> Option<String>, var: &str) -> Result<Option<(usize, String)>> {
    let Some(s) = env(var) else { return Ok(None) };
    let n = s.trim().parse::<usize>().map_err(|_| {
        Error::invalid("train", format!("environment variable {var}={s:?} is not a non-negative integer"))
    })?;
    Ok(Some((n, var.to_string())))
}

impl Launch {
    /// Resolves `a` against `env` (`std::env::var` in the binary; a map in tests):
    /// - world: `--world`, else `DIMER_WORLD`, `OMPI_COMM_WORLD_SIZE`, or in a Slurm job step
    ///   `SLURM_STEP_NUM_TASKS` (or `SLURM_NTASKS`), else 1; rank: `--rank`, `DIMER_RANK`, else
    ///   the launcher's (`OMPI_COMM_WORLD_RANK`, `SLURM_PROCID`), needed when world > 1;
    /// - backend: `--collective`, else MPI when this build has the `mpi` feature and an MPI
    ///   launcher started the process, else TCP;
    /// - rendezvous (TCP, world > 1): `--rendezvous`, `DIMER_RENDEZVOUS`, else under Slurm
    ///   `SLURM_LAUNCH_NODE_IPADDR` with port 20000 + (`SLURM_JOB_ID` mod 20000).
    pub fn resolve(a: &LaunchArgs, env: &dyn Fn(&str) -> Option<String>) -> Result<Launch> {
        let under_mpi = MPI_VARS.iter().any(|v| env(v).is_some());
        let backend = a.backend.unwrap_or(if cfg!(feature = "mpi") && under_mpi { Backend::Mpi } else { Backend::Tcp });
        let from = launcher(env);
        let (world, wsrc) = match (a.world, from) {
            (Some(w), _) => (w, "--world".to_string()),
            (None, Some((w, _))) => env_usize(env, w)?.unwrap_or((1, "default".into())),
            (None, None) => (1, "default".into()),
        };
        let rank = match (a.rank, from) {
            (Some(r), _) => Some((r, "--rank".to_string())),
            (None, _) if env("DIMER_RANK").is_some() => env_usize(env, "DIMER_RANK")?,
            (None, Some((_, r))) => env_usize(env, r)?,
            (None, None) => None,
        };
        let (rank, rsrc) = match rank {
            Some((r, s)) => (Some(r), s),
            None => (None, "default".to_string()),
        };
        if world == 0 {
            return Err(Error::invalid("train", format!("world size 0 (from {wsrc})")));
        }
        let mut source = format!("world {world} from {wsrc}");
        let rank = match rank {
            Some(r) => {
                source += &format!(", rank {r} from {rsrc}");
                r
            }
            None if world == 1 || backend == Backend::Mpi => 0,
            None => {
                return Err(Error::invalid(
                    "train",
                    format!("world {world} (from {wsrc}) but no rank: pass --rank or set DIMER_RANK"),
                ))
            }
        };
        if rank >= world && backend == Backend::Tcp {
            return Err(Error::invalid("train", format!("rank {rank} is outside world {world} ({source})")));
        }
        let mut rendezvous = a.rendezvous.clone().map(|r| (r, "--rendezvous".to_string()));
        if rendezvous.is_none() {
            rendezvous = env("DIMER_RENDEZVOUS").map(|r| (r, "DIMER_RENDEZVOUS".into()));
        }
        if rendezvous.is_none() {
            if let (Some(host), Some(job)) = (env("SLURM_LAUNCH_NODE_IPADDR"), env("SLURM_JOB_ID")) {
                let job: u64 = job.trim().parse().map_err(|_| {
                    Error::invalid("train", format!("environment variable SLURM_JOB_ID={job:?} is not a number"))
                })?;
                let port = 20000 + job % 20000;
                rendezvous = Some((format!("{host}:{port}"), "SLURM_LAUNCH_NODE_IPADDR and SLURM_JOB_ID".into()));
            }
        }
        if backend == Backend::Tcp && world > 1 {
            match &rendezvous {
                Some((r, s)) => source += &format!(", rendezvous {r} from {s}"),
                None => {
                    return Err(Error::invalid(
                        "train",
                        format!("world {world} (from {wsrc}) needs --rendezvous HOST:PORT (or DIMER_RENDEZVOUS), where rank 0 listens"),
                    ))
                }
            }
        }
        Ok(Launch {
            world,
            rank,
            backend,
            rendezvous: rendezvous.map(|r| r.0),
            timeout: a.timeout,
            world_from: wsrc,
            rank_from: rsrc,
            source,
        })
    }

    /// The collective of this launch: [`Single`] for world 1 (TCP), the TCP ring, or MPI.
    pub fn open(&self) -> Result<Box<dyn Collective>> {
        match self.backend {
            Backend::Tcp if self.world == 1 => Ok(Box::new(Single)),
            Backend::Tcp => {
                let r = self.rendezvous.as_deref().ok_or_else(|| Error::invalid("train", "no rendezvous address"))?;
                Ok(Box::new(TcpRing::connect(self.rank, self.world, r, self.timeout)?))
            }
            Backend::Mpi => self.open_mpi(),
        }
    }

    #[cfg(feature = "mpi")]
    fn open_mpi(&self) -> Result<Box<dyn Collective>> {
        let m = super::collective_mpi::Mpi::init()?;
        // World and rank given explicitly (or by DIMER_*) must match what MPI says.
        let explicit = |from: &str| from == "--world" || from == "--rank" || from.starts_with("DIMER_");
        if explicit(&self.world_from) && self.world != m.world() {
            return Err(Error::Collective {
                rank: m.rank(),
                msg: format!("MPI has {} ranks but {}", m.world(), self.source),
            });
        }
        if explicit(&self.rank_from) && self.rank != m.rank() {
            return Err(Error::Collective {
                rank: m.rank(),
                msg: format!("MPI rank is {} but {}", m.rank(), self.source),
            });
        }
        Ok(Box::new(m))
    }

    #[cfg(not(feature = "mpi"))]
    fn open_mpi(&self) -> Result<Box<dyn Collective>> {
        Err(Error::invalid(
            "train",
            "--collective mpi: this dimer was built without the `mpi` feature (cargo build --release --features mpi; \
             docs/parallel.md)",
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn resolve(a: LaunchArgs, vars: &[(&str, &str)]) -> Result<Launch> {
        let m: HashMap<String, String> = vars.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        Launch::resolve(&a, &|k| m.get(k).cloned())
    }

    #[test]
    fn resuming_with_another_world_keeps_the_global_batch() {
        let saved: RunConfig = serde_json::from_str(
            r#"{"config":"tiny","views":3,"batch":2,"steps":4,"checkpoint_every":2,"seed":0,
            "hyper":{"lr":0.001,"beta1":0.9,"beta2":0.95,"eps":1e-8,"weight_decay":0.01},
            "schedule":{"lr":0.001,"warmup":2,"total":4,"min_ratio":0.1},
            "geometry":{"w_sdf":1.0,"w_eik":0.1,"eik_points":500,"eik_h":0.01,"clip":1.0},"world":2}"#,
        )
        .unwrap();
        let p = Path::new("run/train.json");
        let one = reshard(saved.clone(), 1, p).unwrap();
        assert_eq!((one.world, one.batch), (1, 4));
        let four = reshard(saved.clone(), 4, p).unwrap();
        assert_eq!((four.world, four.batch), (4, 1));
        assert_eq!(reshard(saved.clone(), 2, p).unwrap(), saved);
        let e = reshard(saved, 3, p).unwrap_err().to_string();
        assert!(e.contains("run/train.json") && e.contains("world 2 × batch 2"), "{e}");
    }

    #[test]
    fn launch_defaults_to_one_process() {
        let l = resolve(LaunchArgs::default(), &[]).unwrap();
        assert_eq!((l.world, l.rank, l.backend), (1, 0, Backend::Tcp));
    }

    #[test]
    fn launch_reads_flags_then_dimer_then_mpi_then_slurm() {
        let a = LaunchArgs { world: Some(2), rank: Some(1), rendezvous: Some("h:1".into()), ..Default::default() };
        let l = resolve(a, &[("DIMER_WORLD", "4"), ("DIMER_RANK", "3")]).unwrap();
        assert_eq!((l.world, l.rank, l.rendezvous.as_deref()), (2, 1, Some("h:1")));
        let l = resolve(
            LaunchArgs { backend: Some(Backend::Tcp), ..Default::default() },
            &[("OMPI_COMM_WORLD_SIZE", "3"), ("OMPI_COMM_WORLD_RANK", "2"), ("DIMER_RENDEZVOUS", "a:9")],
        )
        .unwrap();
        assert_eq!((l.world, l.rank, l.rendezvous.as_deref()), (3, 2, Some("a:9")));
        let l = resolve(
            LaunchArgs::default(),
            &[
                ("SLURM_NTASKS", "8"),
                ("SLURM_STEP_ID", "0"),
                ("SLURM_PROCID", "5"),
                ("SLURM_LAUNCH_NODE_IPADDR", "10.1.2.3"),
                ("SLURM_JOB_ID", "123456"),
            ],
        )
        .unwrap();
        assert_eq!((l.world, l.rank, l.rendezvous.as_deref()), (8, 5, Some("10.1.2.3:23456")));
        assert!(l.source.contains("SLURM_NTASKS") && l.source.contains("SLURM_PROCID"), "{}", l.source);
        // Slurm's batch shell (no job step) is one process, whatever SLURM_NTASKS says.
        let l = resolve(LaunchArgs::default(), &[("SLURM_NTASKS", "8"), ("SLURM_PROCID", "0")]).unwrap();
        assert_eq!((l.world, l.rank), (1, 0));
    }

    #[test]
    fn launch_refuses_what_cannot_form_a_world() {
        let e = |a: LaunchArgs, v: &[(&str, &str)]| resolve(a, v).unwrap_err().to_string();
        assert!(
            e(LaunchArgs { world: Some(2), ..Default::default() }, &[("DIMER_RENDEZVOUS", "h:1")]).contains("no rank")
        );
        assert!(e(LaunchArgs { world: Some(2), rank: Some(0), ..Default::default() }, &[]).contains("--rendezvous"));
        let r = LaunchArgs { world: Some(2), rank: Some(2), rendezvous: Some("h:1".into()), ..Default::default() };
        assert!(e(r, &[]).contains("outside world 2"));
        assert!(e(LaunchArgs::default(), &[("DIMER_WORLD", "two")]).contains("DIMER_WORLD"));
        assert!(e(LaunchArgs::default(), &[("OMPI_COMM_WORLD_SIZE", "2")]).contains("no rank"));
        assert!(e(LaunchArgs { world: Some(0), ..Default::default() }, &[]).contains("world size 0"));
    }
}
