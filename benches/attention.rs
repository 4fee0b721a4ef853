//! Attention throughput at DiMeR's head size (D = 64: 768/12 in the ViT, 1024/16 in the
//! triplane transformer), forward and backward, against our own GEMM per flop and numpy
//! running the same softmax(q·kᵀ/√D)·v (OpenBLAS matmuls + numpy exp) in the same run.
//!
//!   cargo bench --bench attention [-- HEADS N]      (default 4 heads × 1024 tokens)
//!
//! The target: attention within 2× of the GEMM's GFLOP/s. Flops counted as 4·N²·D per
//! head forward (two matmuls), 8·N²·D + 2·N²·D backward (recomputed scores, four matmuls).

mod common;

use common::{best_synced, random};
use dimer::ops::attention::{attention_bwd, attention_fwd};
use dimer::ops::gemm::matmul;
use dimer::{Context, Tensor};
use std::process::Command;
use std::time::Instant;

/// [`best_synced`] after one warm-up run.
fn best<T>(ctx: &Context, reps: usize, f: &dyn Fn() -> dimer::Result<T>) -> dimer::Result<f64> {
    drop(f()?);
    ctx.sync()?;
    best_synced(ctx, reps, f)
}

fn main() -> dimer::Result<()> {
    let args: Vec<usize> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
    let (h, n, d) = (args.first().copied().unwrap_or(4), args.get(1).copied().unwrap_or(1024), 64);
    let ctx = Context::new()?;
    println!("device: {}; attention B=1 H={h} N={n} D={d}", ctx.info().name);
    let q = Tensor::from_f32(&ctx, &random(h * n * d, 1), [1, h, n, d])?;
    let k = Tensor::from_f32(&ctx, &random(h * n * d, 2), [1, h, n, d])?;
    let v = Tensor::from_f32(&ctx, &random(h * n * d, 3), [1, h, n, d])?;
    let fwd_flop = 4.0 * (h * n * n * d) as f64;
    let t0 = Instant::now();
    drop(attention_fwd(&q, &k, &v, None)?);
    ctx.sync()?;
    println!(
        "first forward call (pipeline creation, compiled unless Mesa's cache has it): {:.2} s",
        t0.elapsed().as_secs_f64()
    );
    let t_fwd = best_synced(&ctx, 3, &|| attention_fwd(&q, &k, &v, None))?;
    let fwd = fwd_flop / t_fwd / 1e9;
    println!("dimer attention forward:  {:8.1} ms  {fwd:6.2} GFLOP/s", t_fwd * 1e3);
    let (o, lse) = attention_fwd(&q, &k, &v, None)?;
    let dout = Tensor::from_f32(&ctx, &random(h * n * d, 4), [1, h, n, d])?;
    let t_bwd = best(&ctx, 2, &|| attention_bwd(&q, &k, &v, &o, &lse, &dout, None, true, true))?;
    let bwd = 10.0 * (h * n * n * d) as f64 / t_bwd / 1e9;
    println!("dimer attention backward: {:8.1} ms  {bwd:6.2} GFLOP/s", t_bwd * 1e3);
    // Our GEMM at a comparable size, same run.
    let m = 1024;
    let a = Tensor::from_f32(&ctx, &random(m * m, 5), [m, m])?;
    let b = Tensor::from_f32(&ctx, &random(m * m, 6), [m, m])?;
    let t_g = best(&ctx, 3, &|| matmul(&a, &b))?;
    let gemm = 2.0 * (m as f64).powi(3) / t_g / 1e9;
    println!("dimer GEMM f32 1024^3:    {:8.1} ms  {gemm:6.2} GFLOP/s", t_g * 1e3);
    println!("attention / GEMM per flop: forward {:.2}x, backward {:.2}x (target >= 0.5x)", fwd / gemm, bwd / gemm);
    let py = format!(
        "import numpy as np, time\n\
         h, n, d = {h}, {n}, {d}\n\
         r = np.random.default_rng(0)\n\
         q, k, v = (r.uniform(-1, 1, (h, n, d)).astype(np.float32) for _ in range(3))\n\
         def f():\n\
         \x20   s = q @ k.transpose(0, 2, 1) / np.sqrt(d)\n\
         \x20   s = np.exp(s - s.max(-1, keepdims=True))\n\
         \x20   return (s / s.sum(-1, keepdims=True)) @ v\n\
         f()\n\
         t = min((lambda t0: (f(), time.perf_counter() - t0)[1])(time.perf_counter()) for _ in range(3))\n\
         print(t)\n"
    );
    match Command::new("python3").args(["-c", &py]).output() {
        Ok(o) if o.status.success() => {
            let t: f64 = String::from_utf8_lossy(&o.stdout).trim().parse().unwrap_or(f64::NAN);
            println!(
                "numpy attention (OpenBLAS, materialised scores): {:8.1} ms  {:6.2} GFLOP/s; dimer forward / numpy {:.3}x",
                t * 1e3,
                fwd_flop / t / 1e9,
                t / t_fwd
            );
        }
        Ok(o) => println!("numpy reference failed: {}", String::from_utf8_lossy(&o.stderr)),
        Err(e) => println!("numpy reference unavailable: {e}"),
    }
    Ok(())
}
