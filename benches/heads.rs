//! The fused triplane sample + MLP heads (`model::heads`, glsl/triplane_mlp.comp): the SDF head on
//! the (N+1)³ grid and the RGB head at M points, for the subgroup-tiled kernel and the
//! one-point-per-invocation one; the first call of each (pipeline creation, lavapipe's JIT) is
//! timed apart from the warm calls. References in the same run: our GEMM at the heads' layer-0
//! shape ([M, 3C] · [3C, H]), and numpy/OpenBLAS running the same MLP (features → 3 ReLU layers →
//! out) as matmuls on the same CPU (sampling excluded, so numpy's figure flatters it).
//!
//! `cargo bench --bench heads [-- CONFIG GRID_N POINTS]` (default: small 64 196000).

mod common;

use common::{best_of, random};
use dimer::model::heads::{Head, HeadKernel, PackedHead};
use dimer::model::{Config, Weights};
use dimer::ops::gemm::linear;
use dimer::{Context, Tensor};
use std::process::Command;
use std::time::Instant;

fn main() -> dimer::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with('-')).collect();
    let name = args.first().map_or("small", |s| s.as_str());
    let config =
        Config::by_name(name).ok_or_else(|| dimer::Error::invalid("bench", format!("unknown config {name}")))?;
    let n: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(64);
    let m: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(196_000);
    let ctx = Context::new()?;
    println!("device: {} ({}), subgroup {}", ctx.info().name, ctx.caps().driver, ctx.caps().subgroup_size);
    let (c, h, r) = (config.triplane_dim, config.mlp_hidden, config.plane_res());
    println!("config {}: C {c}, H {h}, planes 3 x {c} x {r}²; grid {}³, {m} points", config.name, n + 1);
    let w = Weights::random(&ctx, config.clone(), 1)?;
    let planes = Tensor::from_f32(&ctx, &random(3 * c * r * r, 2), [3, c, r, r])?;
    let pts = Tensor::from_f32(&ctx, &random(3 * m, 3), [m, 3])?;
    let f = 3 * c;
    let flops_per = |k: usize| (2 * (f * h + 2 * h * h + h * k) + 8 * f) as f64;
    let grid_pts = (n + 1).pow(3);
    let mut rates = Vec::new();
    let only = std::env::var("DIMER_BENCH_KERNEL").ok();
    for kernel in [HeadKernel::Texel, HeadKernel::Subgroup, HeadKernel::SubgroupBuffers, HeadKernel::Point] {
        if only.as_ref().is_some_and(|k| !format!("{kernel:?}").eq_ignore_ascii_case(k)) {
            continue;
        }
        let mut sdf = PackedHead::new(&w, Head::Sdf)?;
        let mut rgb = PackedHead::new(&w, Head::Rgb)?;
        sdf.kernel = kernel;
        rgb.kernel = kernel;
        let t = Instant::now();
        sdf.query_grid(&planes, 2, 2.0)?.to_vec_f32()?;
        rgb.query(&planes, &Tensor::from_f32(&ctx, &random(30, 4), [10, 3])?)?.to_vec_f32()?;
        let first = t.elapsed().as_secs_f64();
        let tg = best_of(2, || drop(sdf.query_grid(&planes, n, 2.1).and_then(|y| y.to_vec_f32()).unwrap()));
        let tp = best_of(2, || drop(rgb.query(&planes, &pts).and_then(|y| y.to_vec_f32()).unwrap()));
        let (gg, gp) = (grid_pts as f64 * flops_per(1) / tg / 1e9, m as f64 * flops_per(3) / tp / 1e9);
        println!(
            "{kernel:?}: first calls (pipeline creation) {first:.2} s; sdf grid {tg:.3} s ({gg:.2} GFLOP/s); rgb at {m} points {tp:.3} s ({gp:.2} GFLOP/s)"
        );
        rates.push((kernel, gg, gp));
    }
    // Our GEMM at the layer-0 shape.
    let x = Tensor::from_f32(&ctx, &random(grid_pts * f, 5), [grid_pts, f])?;
    let w0 = Tensor::from_f32(&ctx, &random(h * f, 6), [h, f])?;
    drop(linear(&x, &w0, None)?.to_vec_f32()?);
    let tl = best_of(2, || drop(linear(&x, &w0, None).and_then(|y| y.to_vec_f32()).unwrap()));
    let gemm = 2.0 * (grid_pts * f * h) as f64 / tl / 1e9;
    println!("our gemm [{grid_pts}, {f}] x [{f}, {h}]: {gemm:.2} GFLOP/s");
    for (k, gg, gp) in &rates {
        println!("ratio {k:?} / our gemm: sdf grid {:.2}x, rgb points {:.2}x", gg / gemm, gp / gemm);
    }
    let script = format!(
        r#"
import numpy as np, time
m, f, h = {grid_pts}, {f}, {h}
x = np.random.rand(m, f).astype(np.float32)
ws = [np.random.rand(f, h).astype(np.float32), np.random.rand(h, h).astype(np.float32), np.random.rand(h, h).astype(np.float32), np.random.rand(h, 1).astype(np.float32)]
def mlp():
    y = x
    for w in ws[:3]:
        y = np.maximum(y @ w, 0)
    return y @ ws[3]
best = min((lambda t0: (mlp(), time.perf_counter() - t0)[1])(time.perf_counter()) for _ in range(3))
print(f"numpy mlp (sdf grid, sampling excluded): {{best:.3f}} s, {{m * 2 * (f*h + 2*h*h + h) / best / 1e9:.2f}} GFLOP/s")
"#
    );
    match Command::new("python3").args(["-c", &script]).output() {
        Ok(out) if out.status.success() => print!("{}", String::from_utf8_lossy(&out.stdout)),
        Ok(out) => println!("numpy reference failed: {}", String::from_utf8_lossy(&out.stderr)),
        Err(e) => println!("numpy reference skipped: python3: {e}"),
    }
    Ok(())
}
