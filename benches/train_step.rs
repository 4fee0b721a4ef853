//! Training throughput of the geometry branch: one `Trainer::step` (forward, backward through
//! the whole network, global-norm clipping, AdamW) on one object with 4 input views, the GT SDF
//! on the config's (grid_res+1)³ grid and `dimer train`'s loss weights (w_eik 0.1), at 20000
//! eikonal points (`dimer train`'s default) and 200000 (the paper's); steps/s and samples/s
//! (one object per step, so the same number) from the best of a few warm steps, and CPU seconds
//! per step (lavapipe runs on this process's threads, so that figure does not move when other
//! processes load the machine). Then the same step in JAX on the CPU
//! (`tools/jax_geometry_loss.py --bench`: jit'd float32 value_and_grad + clip + AdamW on the same
//! weights and inputs), measured in the same run, and the ratio.
//!
//!   cargo bench --bench train_step                       (tiny and assets/configs/mini.json)
//!   cargo bench --bench train_step -- tiny               (configs by name or JSON file)
//!   DIMER_BENCH_POINTS=20000 DIMER_BENCH_REPEAT=5 cargo bench --bench train_step
//!   DIMER_PROFILE=1 cargo bench --bench train_step     (adds our per-kernel table)

mod common;

use common::{best_of, cpu_seconds, random};
use dimer::model::{Config, SaveDtype, Weights};
use dimer::ops::adamw::Hyper;
use dimer::render::camera::ViewSet;
use dimer::train::geometry::{GeometryOpts, GeometrySample, Trainer};
use dimer::train::optim::Schedule;
use dimer::{Context, Tensor};
use safetensors::tensor::{Dtype, TensorView};
use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

const VIEWS: usize = 4;
const W_EIK: f32 = 0.1; // dimer train's default

/// A sphere's SDF on the (n+1)³ grid (vertex (i/n − 0.5)·scale, flat ix·(n+1)² + iy·(n+1) + iz).
fn sphere_sdf(n: usize, scale: f32) -> Vec<f32> {
    let mut sdf = Vec::with_capacity((n + 1).pow(3));
    for ix in 0..=n {
        for iy in 0..=n {
            for iz in 0..=n {
                let p = [ix, iy, iz].map(|i| (i as f32 / n as f32 - 0.5) * scale);
                sdf.push((p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() - 0.6);
            }
        }
    }
    sdf
}

/// One object: random normal maps, 4 random cameras, the sphere on the config's grid.
fn sample(ctx: &Context, c: &Config) -> dimer::Result<GeometrySample> {
    let s = c.input_res;
    let normals: Vec<f32> = random(VIEWS * s * s * 3, 7).iter().map(|v| 0.5 + 0.5 * v).collect();
    let cams: Vec<f32> = ViewSet::Random { n: VIEWS, seed: 3 }.cameras().iter().flat_map(|v| v.embedding()).collect();
    let n = c.grid_res;
    Ok(GeometrySample {
        images: Tensor::from_f32(ctx, &normals, [VIEWS, s, s, 3])?,
        cameras: Tensor::from_f32(ctx, &cams, [VIEWS, 16])?,
        sdf: Tensor::from_f32(ctx, &sphere_sdf(n, c.grid_scale), [(n + 1).pow(3)])?,
        grid_n: n,
        grid_scale: c.grid_scale,
        views: Vec::new(),
        gt: None,
    })
}

fn trainer(w: Weights, points: usize) -> Trainer {
    // dimer train's defaults.
    let hyper = Hyper { lr: 4e-4, beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.01 };
    let schedule = Schedule { lr: 4e-4, warmup: 50, total: 1000, min_ratio: 0.1 };
    let opts = GeometryOpts { eik_points: points, w_eik: W_EIK, ..Default::default() };
    Trainer::new(w, hyper, schedule, opts, 0)
}

/// The sample file of tools/jax_geometry_loss.py (its docstring), with `points` eikonal points.
fn write_sample(path: &Path, s: &GeometrySample, points: usize, o: &GeometryOpts) -> dimer::Result<()> {
    let pts: Vec<f32> = random(points * 3, 11);
    let data = [s.images.to_vec_f32()?, s.cameras.to_vec_f32()?, s.sdf.to_vec_f32()?, pts];
    let shapes = [s.images.dims().to_vec(), s.cameras.dims().to_vec(), s.sdf.dims().to_vec(), vec![points, 3]];
    let bytes: Vec<&[u8]> = data.iter().map(|d| bytemuck::cast_slice(d)).collect();
    let views: Vec<(&str, TensorView)> = ["normals", "cameras", "sdf", "points"]
        .into_iter()
        .zip(shapes.into_iter().zip(&bytes))
        .map(|(n, (shape, b))| (n, TensorView::new(Dtype::F32, shape, b).expect("tensor view")))
        .collect();
    let meta = serde_json::json!({
        "grid_n": s.grid_n, "grid_scale": s.grid_scale, "eik_h": o.eik_h, "w_sdf": o.w_sdf, "w_eik": o.w_eik,
    });
    safetensors::serialize_to_file(views, Some(HashMap::from([("dimer_sample".into(), meta.to_string())])), path)
        .map_err(|e| dimer::Error::invalid("train_step bench", e.to_string()))
}

/// JAX's best step time and CPU seconds per step, or why there are none.
fn jax_step(dir: &Path, reps: usize) -> Result<(f64, f64, String), String> {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tools/jax_geometry_loss.py");
    let w = dir.join("weights.safetensors");
    let s = dir.join("sample.safetensors");
    let out = Command::new("python3")
        .arg(script)
        .args(["--weights", w.to_str().unwrap(), "--sample", s.to_str().unwrap(), "--bench"])
        .args(["--repeat", &reps.to_string()])
        .output()
        .map_err(|e| format!("cannot run python3 ({e})"))?;
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    if !out.status.success() {
        return Err(format!("exit {}: {}{}", out.status, text.trim(), String::from_utf8_lossy(&out.stderr).trim()));
    }
    let line = text.lines().last().unwrap_or("");
    let v: serde_json::Value = serde_json::from_str(line).map_err(|e| format!("{e}: {line}"))?;
    let step = v["step_s"].as_f64().ok_or(format!("no step_s in {line}"))?;
    let cpu = v["cpu_s_per_step"].as_f64().unwrap_or(0.0);
    let about = format!(
        "JAX {} on {} CPUs, first call {:.1} s",
        v["jax"],
        v["cpus"],
        v["first_call_s"].as_f64().unwrap_or(0.0)
    );
    Ok((step, cpu, about))
}

/// (best wall seconds, CPU seconds per step) of `reps` warm steps, or the error of a step that
/// does not fit the device (e.g. its memory budget), so that the other cases still run.
fn time_ours(
    ctx: &Context,
    t: &mut Trainer,
    s: &GeometrySample,
    reps: usize,
) -> dimer::Result<Result<(f64, f64), dimer::Error>> {
    if let Err(e) = t.step(s) {
        return Ok(Err(e)); // the warm-up: pipelines compiled, buffers allocated
    }
    ctx.profile_reset();
    let cpu0 = cpu_seconds();
    let mut fails = None;
    let best = best_of(reps, || {
        if let Err(e) = t.step(s) {
            fails.get_or_insert(e);
        }
    });
    if let Some(e) = fails {
        return Ok(Err(e));
    }
    let cpu = (cpu_seconds() - cpu0) / reps as f64;
    if let Some(table) = ctx.profile_report() {
        println!("DIMER_PROFILE, {reps} steps:\n{table}");
    }
    Ok(Ok((best, cpu)))
}

fn main() -> dimer::Result<()> {
    let specs: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with('-')).collect();
    let specs = if specs.is_empty() {
        vec!["tiny".to_string(), concat!(env!("CARGO_MANIFEST_DIR"), "/assets/configs/mini.json").to_string()]
    } else {
        specs
    };
    let points: Vec<usize> = match std::env::var("DIMER_BENCH_POINTS") {
        Ok(v) => v.split(',').filter_map(|p| p.trim().parse().ok()).collect(),
        Err(_) => vec![20_000, 200_000],
    };
    let reps: usize = std::env::var("DIMER_BENCH_REPEAT").ok().and_then(|v| v.parse().ok()).unwrap_or(3);
    let ctx = Context::new()?;
    println!(
        "device: {} ({}); {VIEWS} views, w_eik {W_EIK}, best of {reps} warm steps; {} CPUs shared with whatever else runs",
        ctx.info().name,
        ctx.caps().driver,
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    for spec in &specs {
        let c = Config::resolve(spec)?;
        let s = sample(&ctx, &c)?;
        for &p in &points {
            let w = Weights::random(&ctx, c.clone(), 0)?;
            let dir =
                std::env::temp_dir().join(format!("dimer-bench-train-step-{}-{p}-{}", c.name, std::process::id()));
            std::fs::create_dir_all(&dir).map_err(|e| dimer::Error::io(&dir, e))?;
            dimer::model::save(dir.join("weights.safetensors"), &w, SaveDtype::F32)?;
            let mut t = trainer(w, p);
            write_sample(&dir.join("sample.safetensors"), &s, p, &t.opts)?;
            let ours = time_ours(&ctx, &mut t, &s, reps)?;
            let queries = (c.grid_res + 1).pow(3) + 6 * p;
            match &ours {
                Ok((best, cpu)) => println!(
                    "dimer {:<5} {p:>6} eikonal points ({queries} head queries): {:8.1} ms/step = {:6.2} steps/s = {:6.2} samples/s, {:6.2} CPU-s/step",
                    c.name,
                    best * 1e3,
                    1.0 / best,
                    1.0 / best,
                    cpu
                ),
                Err(e) => println!("dimer {:<5} {p:>6} eikonal points: cannot step ({e})", c.name),
            }
            match jax_step(&dir, reps) {
                Ok((j, jcpu, about)) => println!(
                    "jax   {:<5} {p:>6} eikonal points: {:8.1} ms/step = {:6.2} steps/s, {:6.2} CPU-s/step ({about}){}",
                    c.name,
                    j * 1e3,
                    1.0 / j,
                    jcpu,
                    ours.as_ref().map_or(String::new(), |(b, _)| format!("; dimer/jax speed {:.2}x", j / b))
                ),
                Err(why) => println!("jax   {:<5} {p:>6}: unavailable ({why})", c.name),
            }
            let _ = std::fs::remove_dir_all(&dir);
        }
    }
    Ok(())
}
