//! LPIPS as a loss (`Lpips::loss`): forward alone and forward + backward (d/d pred through the
//! tape) for AlexNet and VGG at 512² (`DIMER_LPIPS_SIDE` changes the side), median of
//! `DIMER_LPIPS_REPS` runs (default 3) after a warm-up. Needs the LPIPS weights
//! (python3 tools/convert_lpips.py). Run: `cargo bench --bench lpips` (`DIMER_PROFILE=1`: also
//! the per-kernel table of each backbone's timed runs).

use dimer::eval::lpips::{Backbone, Lpips};
use dimer::{Context, Tape, Tensor};
use std::time::Instant;

fn env(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn median(mut t: Vec<f64>) -> f64 {
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn main() {
    let side = env("DIMER_LPIPS_SIDE", 512);
    let reps = env("DIMER_LPIPS_REPS", 3).max(1);
    let ctx = Context::new().expect("Vulkan context");
    println!("device: {}; images {side}x{side}, median of {reps}", ctx.info().name);
    let n = side * side * 3;
    let img = |k: f32| -> Vec<f32> {
        (0..n).map(|i| 0.5 + 0.4 * ((i as f32 * 0.37 + k).sin() * (i as f32 * 0.011).cos())).collect()
    };
    let pred = Tensor::from_f32(&ctx, &img(0.0), [side, side, 3]).unwrap();
    let target = Tensor::from_f32(&ctx, &img(1.0), [side, side, 3]).unwrap();
    for bb in [Backbone::Alex, Backbone::Vgg] {
        let lp = match Lpips::load(&ctx, bb) {
            Ok(l) => l,
            Err(e) => {
                println!("lpips {}: skipped ({e})", bb.name());
                continue;
            }
        };
        let fwd = || lp.loss(&pred, &target).unwrap().item().unwrap();
        let both = || {
            let tape = Tape::new();
            let p = tape.watch(&pred);
            let l = lp.loss(&p, &target).unwrap();
            let g = tape.backward(&l).unwrap();
            g.get(&p).unwrap().to_vec_f32().unwrap()[0]
        };
        both(); // warm-up: pipeline creation
        ctx.profile_reset();
        let time = |f: &dyn Fn() -> f32| {
            median(
                (0..reps)
                    .map(|_| {
                        let t = Instant::now();
                        std::hint::black_box(f());
                        t.elapsed().as_secs_f64()
                    })
                    .collect(),
            )
        };
        let (tf, tb) = (time(&fwd), time(&both));
        println!(
            "lpips {}: loss {:.5}; forward (pred + target) {:.1} ms, forward + backward {:.1} ms (backward ≈ {:.1} ms)",
            bb.name(),
            fwd(),
            tf * 1e3,
            tb * 1e3,
            (tb - tf) * 1e3
        );
        if let Some(r) = ctx.profile_report() {
            println!("{r}");
        }
    }
}
