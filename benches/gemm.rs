//! GEMM throughput: f32 and f16-storage `matmul` (and f32 `linear`, x·Wᵀ) at 1024³ and 2048³,
//! min wall time of a few runs after a warm-up, timed around `ctx.sync()`; then numpy's
//! `a @ b` on the same CPU (tools/bench_numpy.py) and the ratio.
//!
//! `cargo bench --bench gemm [-- SIZE ... MxKxN ...]`: a plain SIZE times the square products,
//! an `MxKxN` argument times `linear` ([M, K] · [N, K]ᵀ) at that shape (the model's projections,
//! e.g. the small triplane transformer's 768x256x768 and 768x1024x256), best of 5, no numpy. `DIMER_GEMM_TILE=sg_rows,sg_cols,tm,tn` overrides
//! the large-matrix tile (see src/ops/gemm.rs) for tuning.

mod common;

use common::{best_synced, cpu_seconds, random};
use dimer::ops::cast::to_f16;
use dimer::ops::gemm::{linear, matmul};
use dimer::{Context, Tensor};
use std::collections::HashMap;
use std::process::Command;

/// Best wall-clock GFLOP/s of `reps` timed runs of `f` (after one warm-up run), and GFLOP per
/// CPU-second of those runs (lavapipe runs on this process's threads; that figure does not
/// move when other processes load the machine).
fn time(ctx: &Context, n: usize, reps: usize, f: &dyn Fn() -> dimer::Result<Tensor>) -> dimer::Result<(f64, f64)> {
    drop(f()?);
    ctx.sync()?;
    let cpu0 = cpu_seconds();
    let best = best_synced(ctx, reps, f)?;
    let cpu = (cpu_seconds() - cpu0).max(0.01);
    let gflop = 2.0 * (n as f64).powi(3) / 1e9;
    Ok((gflop / best, gflop * reps as f64 / cpu))
}

fn show(what: &str, n: usize, (wall, cpu): (f64, f64)) -> f64 {
    println!("dimer {what:<28} {n}^3: {wall:7.2} GFLOP/s wall (min of runs), {cpu:6.2} GFLOP per CPU-second");
    wall
}

fn main() -> dimer::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let sizes: Vec<usize> = args.iter().filter_map(|a| a.parse().ok()).collect();
    let shapes: Vec<[usize; 3]> = args
        .iter()
        .filter_map(|a| {
            let v: Vec<usize> = a.split('x').map(|d| d.parse().ok()).collect::<Option<_>>()?;
            <[usize; 3]>::try_from(v).ok()
        })
        .collect();
    let sizes = if sizes.is_empty() && shapes.is_empty() { vec![1024, 2048] } else { sizes };
    let ctx = Context::new()?;
    println!("device: {} ({}), subgroup {}", ctx.info().name, ctx.caps().driver, ctx.caps().subgroup_size);
    if let Ok(t) = std::env::var("DIMER_GEMM_TILE") {
        println!("tile override DIMER_GEMM_TILE={t}");
    }
    let f16 = ctx.caps().storage_16bit;
    if !f16 {
        println!("f16: skipped, the device lacks 16-bit storage");
    }
    for &[m, k, n] in &shapes {
        let x = Tensor::from_f32(&ctx, &random(m * k, 1), [m, k])?;
        let w = Tensor::from_f32(&ctx, &random(n * k, 2), [n, k])?;
        drop(linear(&x, &w, None)?);
        ctx.sync()?;
        let cpu0 = cpu_seconds();
        let best = best_synced(&ctx, 5, &|| linear(&x, &w, None))?;
        let cores = (cpu_seconds() - cpu0) / (5.0 * best);
        let g = 2.0 * (m * k * n) as f64 / best / 1e9;
        println!(
            "dimer linear f32 {m}x{k}x{n} (x [M, K] . W [N, K]t): {:8.3} ms, {g:7.2} GFLOP/s, ~{cores:.1} cores busy",
            best * 1e3
        );
    }
    if sizes.is_empty() {
        return Ok(());
    }
    let mut ours: HashMap<usize, (f64, f64)> = HashMap::new();
    for &n in &sizes {
        let reps = if n <= 1024 { 3 } else { 2 };
        let a = Tensor::from_f32(&ctx, &random(n * n, 1), [n, n])?;
        let b = Tensor::from_f32(&ctx, &random(n * n, 2), [n, n])?;
        let g = show("matmul f32", n, time(&ctx, n, reps, &|| matmul(&a, &b))?);
        let gl = show("linear f32 (x.Wt)", n, time(&ctx, n, reps, &|| linear(&a, &b, None))?);
        ours.insert(n, (g, gl));
        if f16 {
            let (ah, bh) = (to_f16(&a)?, to_f16(&b)?);
            show("matmul f16 (f32 acc, f32 C)", n, time(&ctx, n, reps, &|| matmul(&ah, &bh))?);
            show("linear f16 (x.Wt, --f16's)", n, time(&ctx, n, reps, &|| linear(&ah, &bh, None))?);
        }
    }
    let args: Vec<String> = sizes.iter().map(|s| s.to_string()).collect();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tools/bench_numpy.py");
    match Command::new("python3").arg(script).args(&args).output() {
        Ok(out) if out.status.success() => {
            for line in String::from_utf8_lossy(&out.stdout).lines() {
                println!("{line}");
                let parts: Vec<&str> = line.split_whitespace().collect();
                if let ["numpy", n, g] = parts[..] {
                    if let (Ok(n), Ok(g)) = (n.parse::<usize>(), g.parse::<f64>()) {
                        if let Some((mm, lin)) = ours.get(&n) {
                            println!("ratio f32 {n}^3 dimer/numpy: matmul {:.4}x, linear {:.4}x", mm / g, lin / g);
                        }
                    }
                }
            }
        }
        Ok(out) => println!(
            "numpy comparison unavailable (python3 exited with {}): {}{}",
            out.status,
            String::from_utf8_lossy(&out.stdout).trim(),
            String::from_utf8_lossy(&out.stderr).trim()
        ),
        Err(e) => println!("numpy comparison unavailable: cannot run python3 ({e})"),
    }
    Ok(())
}
