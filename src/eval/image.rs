//! Image metrics: PSNR (host, f64) and SSIM (GPU, `glsl/ssim.comp`) on `io::image::Image`s
//! (f32 in [0, 1], interleaved, row 0 at the top).
//!
//! PSNR = 10·log10(1 / MSE) over all pixels and channels (data range 1); identical images give
//! +∞. SSIM follows scikit-image `structural_similarity(im1, im2, gaussian_weights=True,
//! sigma=1.5, use_sample_covariance=False, data_range=1, channel_axis=2)`: 11×11 Gaussian window
//! (truncate 3.5), K1 = 0.01, K2 = 0.03, the SSIM map cropped by 5 pixels on every side and
//! averaged, per channel, then the channel means averaged.

use crate::gpu::{grid_1d, push_block, Args, Shader};
use crate::io::image::Image;
use crate::tensor::{DType, Tensor};
use crate::{Context, Error, Result};

fn same_size(op: &'static str, a: &Image, b: &Image) -> Result<()> {
    if (a.width, a.height, a.channels) != (b.width, b.height, b.channels) {
        return Err(Error::invalid(
            op,
            format!(
                "image sizes differ: {}x{}x{} vs {}x{}x{}",
                a.width, a.height, a.channels, b.width, b.height, b.channels
            ),
        ));
    }
    Ok(())
}

/// PSNR in dB for data range 1 (+∞ for identical images).
pub fn psnr(a: &Image, b: &Image) -> Result<f64> {
    same_size("eval::psnr", a, b)?;
    let mse = a.data.iter().zip(&b.data).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum::<f64>()
        / a.data.len().max(1) as f64;
    Ok(if mse == 0.0 { f64::INFINITY } else { 10.0 * (1.0 / mse).log10() })
}

push_block! {
    /// Mirrors `Push` in glsl/ssim.comp (checked at launch).
    struct SsimPush { a: u64, b: u64, tmp: u64, outp: u64, w: u32, h: u32, c: u32, c1: f32, c2: f32, g: [f32; 11] }
}

const SSIM_R: usize = 5;
const WG: u32 = 256;

/// scipy.ndimage's 1-D Gaussian (sigma 1.5, radius 5), normalised in f64.
fn gaussian_taps() -> [f32; 11] {
    let sigma = 1.5f64;
    let w: Vec<f64> =
        (-(SSIM_R as i64)..=SSIM_R as i64).map(|x| (-0.5 * (x * x) as f64 / (sigma * sigma)).exp()).collect();
    let s: f64 = w.iter().sum();
    let mut out = [0f32; 11];
    for (o, v) in out.iter_mut().zip(&w) {
        *o = (v / s) as f32;
    }
    out
}

/// Mean SSIM (scikit-image convention above), computed on the GPU. Images must be at least
/// 11×11 and the same size; all channels are used.
pub fn ssim(ctx: &Context, a: &Image, b: &Image) -> Result<f64> {
    same_size("eval::ssim", a, b)?;
    let (w, h, c) = (a.width, a.height, a.channels);
    if w < 2 * SSIM_R + 1 || h < 2 * SSIM_R + 1 {
        return Err(Error::invalid("eval::ssim", format!("{w}x{h} is smaller than the 11x11 window")));
    }
    let n = w * h * c;
    let ta = Tensor::from_f32(ctx, &a.planar(), n)?;
    let tb = Tensor::from_f32(ctx, &b.planar(), n)?;
    let tmp = Tensor::empty(ctx, 5 * n, DType::F32)?;
    let (wc, hc) = (w - 2 * SSIM_R, h - 2 * SSIM_R);
    let nc = wc * hc * c;
    let out = Tensor::empty(ctx, nc, DType::F32)?;
    let base = SsimPush {
        w: w as u32,
        h: h as u32,
        c: c as u32,
        c1: (0.01f32).powi(2),
        c2: (0.03f32).powi(2),
        g: gaussian_taps(),
        ..Default::default()
    };
    // Horizontal pass: the five windowed moments of a and b into tmp.
    let mut args = Args::new();
    let push = SsimPush { a: args.read(&ta), b: args.read(&tb), tmp: args.write(&tmp), ..base };
    ctx.launch(Shader::SsimH, &push, args.spec(&[WG]), grid_1d(n as u64, WG))?;
    // Vertical pass: the SSIM map over the valid window centres.
    let mut args = Args::new();
    let push = SsimPush { tmp: args.read(&tmp), outp: args.write(&out), ..base };
    ctx.launch(Shader::SsimV, &push, args.spec(&[WG]), grid_1d(nc as u64, WG))?;
    let map = out.to_vec_f32()?;
    let per = wc * hc;
    let mean: f64 =
        (0..c).map(|ch| map[ch * per..(ch + 1) * per].iter().map(|&v| v as f64).sum::<f64>() / per as f64).sum::<f64>()
            / c as f64;
    Ok(mean)
}

/// PSNR and SSIM averaged over several views (e.g. the 8 evaluation views); each view is also
/// returned. PSNR of identical views is +∞ and makes the mean +∞ — reported as such.
pub fn image_metrics(ctx: &Context, preds: &[Image], gts: &[Image]) -> Result<Vec<(f64, f64)>> {
    if preds.len() != gts.len() {
        return Err(Error::invalid(
            "eval::image_metrics",
            format!("{} predicted views for {} GT views", preds.len(), gts.len()),
        ));
    }
    preds.iter().zip(gts).map(|(p, g)| Ok((psnr(p, g)?, ssim(ctx, p, g)?))).collect()
}
