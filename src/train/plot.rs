//! A loss-curve picture: log₁₀ of each series against the step, one colour per series, with a
//! light grid at every decade and the range printed in the file name's neighbour `log.jsonl`.

use crate::io::image::{save_png, Image, PngDepth};
use crate::Result;
use std::path::Path;

const W: usize = 800;
const H: usize = 400;
const PAD: usize = 30;
const COLOURS: [[f32; 3]; 4] = [[0.12, 0.47, 0.71], [0.84, 0.15, 0.16], [0.17, 0.63, 0.17], [0.58, 0.4, 0.74]];

/// Writes the curves of `series` (each a list of (step, value) with value > 0) to `path` (PNG,
/// atomically). Non-positive or non-finite values are skipped.
pub fn loss_curve(path: &Path, series: &[Vec<(u32, f32)>]) -> Result<()> {
    let mut px = vec![1.0f32; W * H * 3];
    let pts: Vec<(u32, f32)> = series.iter().flatten().copied().filter(|p| p.1 > 0.0 && p.1.is_finite()).collect();
    if !pts.is_empty() {
        let (s0, s1) = pts.iter().fold((u32::MAX, 0), |(a, b), p| (a.min(p.0), b.max(p.0)));
        let (l0, l1) = pts.iter().fold((f32::MAX, f32::MIN), |(a, b), p| (a.min(p.1.log10()), b.max(p.1.log10())));
        let (l0, l1) = (l0.floor(), l1.ceil().max(l0.floor() + 1.0));
        let x_of = |s: u32| PAD as f32 + (W - 2 * PAD) as f32 * (s - s0) as f32 / (s1 - s0).max(1) as f32;
        let y_of = |v: f32| (H - PAD) as f32 - (H - 2 * PAD) as f32 * (v.log10() - l0) / (l1 - l0);
        let mut put = |x: f32, y: f32, c: [f32; 3]| {
            let (x, y) = (x.round() as isize, y.round() as isize);
            if x >= 0 && y >= 0 && (x as usize) < W && (y as usize) < H {
                let i = (y as usize * W + x as usize) * 3;
                px[i..i + 3].copy_from_slice(&c);
            }
        };
        // Decade lines and the axes.
        let mut d = l0;
        while d <= l1 {
            let y = y_of(10f32.powf(d));
            for x in PAD..W - PAD {
                put(x as f32, y, [0.85; 3]);
            }
            d += 1.0;
        }
        for x in PAD..W - PAD {
            put(x as f32, (H - PAD) as f32, [0.0; 3]);
        }
        for y in PAD..H - PAD {
            put(PAD as f32, y as f32, [0.0; 3]);
        }
        for (k, s) in series.iter().enumerate() {
            let c = COLOURS[k % COLOURS.len()];
            let good: Vec<&(u32, f32)> = s.iter().filter(|p| p.1 > 0.0 && p.1.is_finite()).collect();
            for w in good.windows(2) {
                let (x0, y0, x1, y1) = (x_of(w[0].0), y_of(w[0].1), x_of(w[1].0), y_of(w[1].1));
                let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
                for t in 0..=n {
                    let f = t as f32 / n as f32;
                    put(x0 + f * (x1 - x0), y0 + f * (y1 - y0), c);
                }
            }
            if good.len() == 1 {
                put(x_of(good[0].0), y_of(good[0].1), c);
            }
        }
    }
    save_png(path, &Image::new(W, H, 3, px)?, PngDepth::Eight)
}
