//! Shared by the benches: this process's CPU time, best-of timing, and seeded inputs.
#![allow(dead_code)]

use std::time::Instant;

/// CPU seconds (user + system, all threads) this process has used, from /proc/self/stat (Linux;
/// 0 elsewhere). On lavapipe the GPU is the CPU, so this is the cost independent of how busy the
/// machine is.
pub fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else { return 0.0 };
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = stat.rsplit_once(')').map_or("", |r| r.1);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let get = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0);
    (get(11) + get(12)) / 100.0 // USER_HZ
}

/// The shortest wall time of `k` runs of `f`, in seconds.
pub fn best_of(k: usize, mut f: impl FnMut()) -> f64 {
    (0..k)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

/// The shortest wall time of `reps` runs of `f`, each timed up to `ctx.sync()` and its output
/// dropped after (no warm-up: callers run one first, outside whatever else they measure).
pub fn best_synced<T>(ctx: &dimer::Context, reps: usize, f: &dyn Fn() -> dimer::Result<T>) -> dimer::Result<f64> {
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t = Instant::now();
        let y = f()?;
        ctx.sync()?;
        best = best.min(t.elapsed().as_secs_f64());
        drop(y);
    }
    Ok(best)
}

/// `n` values uniform in [−1, 1) from the crate's seeded generator.
pub fn random(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = dimer::seeded::SplitMix64::new(seed);
    (0..n).map(|_| (rng.uniform() * 2.0 - 1.0) as f32).collect()
}
