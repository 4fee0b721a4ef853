//! `dimer warm-up [--configs small,mini] [--grid-res 64] [--res 128]`: compiles, once per machine,
//! the kernels a first `dimer reconstruct` needs. lavapipe compiles a shader at its first
//! dispatch and keeps the result in Mesa's disk cache, so the first run of a command otherwise
//! pays tens of seconds of compilation (README, "Performance"). This renders the shipped spot cow
//! (6 zero123pp views) and reconstructs it with seeded random weights of each config, plus the
//! shipped model, in a scratch folder, by running this same binary; `tools/setup.sh` calls it.
//!
//! `dimer warm-up --plan NAME` instead compiles pipeline plan NAME's kernels (this machine's, or
//! the one shipped in `assets/pipelines/`, see `gpu::pipeline`) in this process, one at a
//! time with nothing run (`Context::compile_plan`), and prints each kernel's compile time,
//! slowest first: the per-kernel measure of a first run's cost (on a fresh
//! `MESA_SHADER_CACHE_DIR`).

use anyhow::{bail, Context as _};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// Configs to compile the network for (random weights), comma-separated.
    #[arg(long, default_value = "small,tiny")]
    configs: String,
    /// Extraction grid of the warm-up reconstructions (the specialisations depend on it little).
    #[arg(long, default_value_t = 64)]
    grid_res: usize,
    /// Input view resolution.
    #[arg(long, default_value_t = 128)]
    res: u32,
    /// Compile this pipeline plan's kernels and print their compile times instead.
    #[arg(long)]
    plan: Option<String>,
}

pub fn run(opts: crate::ContextOptions, a: Args) -> anyhow::Result<()> {
    if let Some(plan) = &a.plan {
        let ctx = crate::Context::with_options(opts)?;
        let t = Instant::now();
        let mut times = ctx.compile_plan(plan)?;
        if times.is_empty() {
            bail!("warm-up: no pipeline plan `{plan}` for this device (none learned here, none shipped for its signature)");
        }
        times.sort_by(|a, b| b.ms.total_cmp(&a.ms));
        for k in &times {
            println!("{:9.0} ms  {} {:?}", k.ms, k.variant, k.spec);
        }
        println!("warm-up: plan {plan}: {} kernels compiled in {:.1} s", times.len(), t.elapsed().as_secs_f64());
        return Ok(());
    }
    let exe = std::env::current_exe().context("cannot find the dimer binary")?;
    let mesh = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/spot/spot.obj"));
    if !mesh.is_file() {
        bail!("warm-up: the shipped mesh {} is missing", mesh.display());
    }
    let dir = std::env::temp_dir().join(format!("dimer-warm-up-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let views = dir.join("views");
    let res = a.res.to_string();
    let grid = a.grid_res.to_string();
    let t0 = Instant::now();
    let mut steps: Vec<(String, Vec<String>)> = vec![(
        "render".into(),
        strings(&["render", path(&mesh), "--views", "zero123pp", "--res", &res, "--out", path(&views)]),
    )];
    let recon = |extra: &[&str], out: &Path| -> Vec<String> {
        let cams = views.join("cameras.json");
        let mut v = strings(&["reconstruct", "--normals", path(&views), "--cameras", path(&cams), "--grid-res", &grid]);
        v.extend(strings(extra));
        v.extend(strings(&["--out", path(out)]));
        v
    };
    for c in a.configs.split(',').map(str::trim).filter(|c| !c.is_empty()) {
        let w = format!("random:{c}");
        let args =
            recon(&["--rgb", path(&views), "--weights", &w, "--texture-weights", &w], &dir.join(format!("{c}.glb")));
        steps.push((format!("reconstruct {c}"), args));
    }
    steps.push(("reconstruct (shipped model)".into(), recon(&[], &dir.join("shipped.glb"))));
    for (what, args) in &steps {
        let t = Instant::now();
        let mut cmd = Command::new(&exe);
        if let Some(d) = &opts.device {
            cmd.args(["--device", d]);
        }
        if opts.validate {
            cmd.arg("--validate");
        }
        let out = cmd.args(args).output().with_context(|| format!("warm-up: cannot run {}", exe.display()))?;
        if !out.status.success() {
            let _ = std::fs::remove_dir_all(&dir);
            bail!("warm-up: `dimer {}` failed:\n{}", args.join(" "), String::from_utf8_lossy(&out.stderr));
        }
        println!("warm-up: {what} {:.1} s", t.elapsed().as_secs_f64());
    }
    let _ = std::fs::remove_dir_all(&dir);
    println!("warm-up: done in {:.1} s; later runs find these kernels compiled", t0.elapsed().as_secs_f64());
    Ok(())
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

fn path(p: &Path) -> &str {
    p.to_str().unwrap_or_default()
}
