//! The device's roofline (`dimer::roofline`): FMA throughput, streaming bandwidth by load width,
//! access rates, dispatch overhead; then numpy's streaming read (`a.sum()`) and copy bandwidth
//! and OpenBLAS GEMM on the same CPU as the reference for a CPU device. Caches the roofline for
//! the `DIMER_PROFILE=1` table, like `dimer info --bench`.
//!
//! `cargo bench --bench roofline`

use dimer::roofline::measure;
use dimer::Context;
use std::process::Command;

fn main() -> dimer::Result<()> {
    let ctx = Context::new()?;
    let t0 = std::time::Instant::now();
    let r = measure(&ctx, |pass| eprintln!("{:7.2} s: measuring {pass} ...", t0.elapsed().as_secs_f64()))?;
    print!("{}", r.report());
    if let Some(path) = r.save()? {
        println!("cached in {}", path.display());
    }
    let script = r#"
import numpy as np, time
a = np.ones(64 << 18, dtype=np.float32)  # 64 MiB
def best(f, n=5):
    t = min((lambda: (lambda t0: (f(), time.perf_counter() - t0)[1])(time.perf_counter()))() for _ in range(n))
    return t
t = best(lambda: a.sum())
print(f"numpy read (a.sum, 64 MiB): {a.nbytes / t / 1e9:.3f} GB/s")
b = np.empty_like(a)
t = best(lambda: np.copyto(b, a))
print(f"numpy copy (64 MiB): {2 * a.nbytes / t / 1e9:.3f} GB/s (read + write)")
m = np.random.rand(1024, 1024).astype(np.float32)
t = best(lambda: m @ m, 3)
print(f"numpy/OpenBLAS sgemm 1024^3: {2 * 1024**3 / t / 1e9:.2f} GFLOP/s")
"#;
    match Command::new("python3").args(["-c", script]).output() {
        Ok(out) if out.status.success() => print!("{}", String::from_utf8_lossy(&out.stdout)),
        Ok(out) => println!("numpy reference failed: {}", String::from_utf8_lossy(&out.stderr)),
        Err(e) => println!("numpy reference skipped: python3: {e}"),
    }
    let gemm = r.get("fma f32").unwrap_or(0.0);
    println!("(for scale: the f32 FMA roof is {gemm:.2} GFLOP/s on this device)");
    Ok(())
}
