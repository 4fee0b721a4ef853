//! Extraction benchmark: DMC (inference and training split) and MC on the GPU at 128³, 192³ and
//! 256³, against scikit-image `marching_cubes` (Lewiner) on the same grid in the same run
//! (tools/ref_marching_cubes.py). Field: a torus with a low-frequency ripple. Both sides report
//! the fastest of 7 runs, ours after 1.5 s of warm-up runs (the machine this runs on in CI is shared
//! and noisy).
//! Run: `cargo bench --bench extract` (DIMER_BENCH_RES=128,192 to choose sizes).

mod common;

use common::best_of;
use dimer::geometry::flexicubes::{extract, Method};
use dimer::{Context, Tensor};
use std::time::Instant;

const SCALE: f32 = 2.1;

fn field(res: usize) -> Vec<f32> {
    let r = res + 1;
    let mut v = Vec::with_capacity(r * r * r);
    let pos = |i: usize| (i as f64 / res as f64 - 0.5) * SCALE as f64;
    for ix in 0..r {
        for iy in 0..r {
            for iz in 0..r {
                let (x, y, z) = (pos(ix), pos(iy), pos(iz));
                let q = (x * x + y * y).sqrt() - 0.6;
                let ripple = 0.04 * (7.0 * x).sin() * (5.0 * y).cos() * (6.0 * z).sin();
                v.push(((q * q + z * z).sqrt() - 0.3 + ripple) as f32);
            }
        }
    }
    v
}

fn main() -> anyhow::Result<()> {
    let ctx = Context::new()?;
    println!("device: {} ({})", ctx.info().name, ctx.caps().driver);
    let sizes: Vec<usize> = std::env::var("DIMER_BENCH_RES")
        .unwrap_or_else(|_| "128,192,256".into())
        .split(',')
        .map(|s| s.trim().parse().expect("DIMER_BENCH_RES: comma-separated sizes"))
        .collect();
    let dir = std::env::temp_dir().join(format!("dimer-bench-extract-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    for res in sizes {
        let sdf = field(res);
        let path = dir.join(format!("sdf{res}.f32"));
        std::fs::write(&path, sdf.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>())?;
        let t = Tensor::from_f32(&ctx, &sdf, [sdf.len()])?;
        ctx.sync()?;
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tools/ref_marching_cubes.py");
        let sk = std::process::Command::new("python3")
            .args([script, path.to_str().unwrap(), &res.to_string(), &SCALE.to_string(), "--repeat", "7"])
            .output();
        let sk_time = match &sk {
            Ok(o) if o.status.success() => {
                let line = String::from_utf8_lossy(&o.stdout).to_string();
                let secs: f64 = line
                    .split("\"seconds\": ")
                    .nth(1)
                    .and_then(|s| s.split(['}', ',']).next())
                    .and_then(|s| s.trim().parse().ok())
                    .unwrap_or(f64::NAN);
                println!("{res}³ skimage marching_cubes (lewiner): {:.1} ms  {}", secs * 1e3, line.trim());
                Some(secs)
            }
            Ok(o) => {
                println!(
                    "{res}³ skimage unavailable: {}",
                    String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or("")
                );
                None
            }
            Err(e) => {
                println!("{res}³ python3 unavailable: {e}");
                None
            }
        };
        for method in [Method::Dmc, Method::DmcTraining, Method::Mc] {
            // Warm-up: repeated runs for at least 1.5 s (pipelines compiled, buffers allocated
            // once, and this VM's CPUs clocked up: the first ~1 s of runs is up to 2× slower).
            let t0 = Instant::now();
            let (mut nv, mut nf) = (0, 0);
            while nv == 0 || t0.elapsed().as_secs_f64() < 1.5 {
                let warm = extract(&t, res, SCALE, method)?;
                (nv, nf) = (warm.num_vertices().max(1), warm.num_faces());
                drop(warm);
                ctx.sync()?;
            }
            ctx.reset_peak_memory();
            let base = ctx.memory_stats().live;
            let secs = best_of(7, || {
                let e = extract(&t, res, SCALE, method).expect("extract");
                ctx.sync().expect("sync");
                drop(e);
            });
            let peak = ctx.memory_stats().peak;
            let ratio =
                sk_time.map(|s| format!("{:.2}× vs skimage", s / secs)).unwrap_or_else(|| "no reference".into());
            println!(
                "{res}³ {method:?}: {:.1} ms, V {nv} F {nf}, {ratio}, peak GPU memory {:.1} MiB ({:.1} MiB above the SDF)",
                secs * 1e3,
                peak as f64 / (1 << 20) as f64,
                (peak - base) as f64 / (1 << 20) as f64
            );
        }
    }
    if let Some(r) = ctx.profile_report() {
        println!("{r}");
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
