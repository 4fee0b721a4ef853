//! Ring all-reduce over loopback TCP: time per all-reduce and bandwidth, for the `tiny`
//! config's gradient (130 750 floats) and a ~1M-float one (a mini config), 2 and 3 ranks as
//! threads of this process. Bandwidth as NCCL's tests report it: "algbw" = bytes / time, "busbw"
//! = algbw · 2(W−1)/W, the bytes each rank's link carries (comparable across world sizes).
//!
//!   cargo bench --bench collective
//!   DIMER_BENCH_FLOATS=4000000 cargo bench --bench collective

use dimer::train::collective::{Collective, Rendezvous, TcpRing};
use std::time::{Duration, Instant};

/// Median seconds of `reps` all-reduces of `n` floats on a ring of `world` threads.
fn time(world: usize, n: usize, reps: usize) -> f64 {
    let rdv = Rendezvous::bind("127.0.0.1:0").unwrap();
    let addr = rdv.local_addr().unwrap().to_string();
    let timeout = Duration::from_secs(60);
    let run = |mut ring: TcpRing| {
        let mut v: Vec<f32> = (0..n).map(|i| (i % 1000) as f32 * 1e-3).collect();
        let mut t = Vec::with_capacity(reps);
        for i in 0..reps + 3 {
            let t0 = Instant::now();
            ring.all_reduce_sum(&mut v).unwrap();
            if i >= 3 {
                t.push(t0.elapsed().as_secs_f64());
            }
        }
        t.sort_by(|a, b| a.total_cmp(b));
        t[t.len() / 2]
    };
    std::thread::scope(|s| {
        let zero = s.spawn(|| run(rdv.ring(world, timeout).unwrap()));
        for r in 1..world {
            let addr = &addr;
            s.spawn(move || run(TcpRing::connect(r, world, addr, timeout).unwrap()));
        }
        zero.join().unwrap()
    })
}

fn main() {
    let extra = std::env::var("DIMER_BENCH_FLOATS").ok().and_then(|v| v.parse::<usize>().ok());
    let sizes: Vec<usize> = [130_750, 1 << 20].into_iter().chain(extra).collect();
    println!(
        "ring all-reduce over loopback TCP ({} CPU cores)",
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    for world in [2, 3] {
        for &n in &sizes {
            let t = time(world, n, 20);
            let bytes = 4.0 * n as f64;
            let alg = bytes / t / 1e9;
            let bus = alg * 2.0 * (world - 1) as f64 / world as f64;
            println!(
                "world {world}, {n:>8} floats ({:5.2} MB): {:7.3} ms per all-reduce, algbw {alg:5.2} GB/s, busbw {bus:5.2} GB/s",
                bytes / 1e6,
                t * 1e3
            );
        }
    }
}
