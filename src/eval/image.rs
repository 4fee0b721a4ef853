//! Image metrics: PSNR (host, f64) and SSIM (GPU, `glsl/ssim.comp`), plus the PNG reader the
//! 2-D metrics use. Images are f32 in [0, 1], interleaved (row 0 at the top).
//!
//! PSNR = 10·log10(1 / MSE) over all pixels and channels (data range 1); identical images give
//! +∞. SSIM follows scikit-image `structural_similarity(im1, im2, gaussian_weights=True,
//! sigma=1.5, use_sample_covariance=False, data_range=1, channel_axis=2)`: 11×11 Gaussian window
//! (truncate 3.5), K1 = 0.01, K2 = 0.03, the SSIM map cropped by 5 pixels on every side and
//! averaged, per channel, then the channel means averaged.

use crate::gpu::{grid_1d, Kernel, Shader};
use crate::tensor::{DType, Tensor};
use crate::{Context, Error, Result};
use std::path::Path;

/// An f32 image in [0, 1], `channels` values per pixel, interleaved.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub data: Vec<f32>,
}

impl Image {
    pub fn new(width: usize, height: usize, channels: usize, data: Vec<f32>) -> Result<Image> {
        if data.len() != width * height * channels {
            return Err(Error::invalid(
                "eval::Image",
                format!("{} values for {width}x{height}x{channels}", data.len()),
            ));
        }
        Ok(Image { width, height, channels, data })
    }

    /// The value of channel `c` at (x, y).
    pub fn at(&self, x: usize, y: usize, c: usize) -> f32 {
        self.data[(y * self.width + x) * self.channels + c]
    }

    /// RGB view: grey is replicated; alpha, when present, composites over a white background
    /// (DiMeR renders on white).
    pub fn to_rgb(&self) -> Image {
        let n = self.width * self.height;
        let mut out = Vec::with_capacity(3 * n);
        for i in 0..n {
            let px = &self.data[i * self.channels..(i + 1) * self.channels];
            let (rgb, a) = match self.channels {
                1 => ([px[0]; 3], 1.0),
                2 => ([px[0]; 3], px[1]),
                3 => ([px[0], px[1], px[2]], 1.0),
                _ => ([px[0], px[1], px[2]], px[3]),
            };
            for v in rgb {
                out.push(v * a + (1.0 - a));
            }
        }
        Image { width: self.width, height: self.height, channels: 3, data: out }
    }

    /// Channel-major copy [C][H][W].
    pub fn planar(&self) -> Vec<f32> {
        let n = self.width * self.height;
        let mut out = vec![0f32; n * self.channels];
        for i in 0..n {
            for c in 0..self.channels {
                out[c * n + i] = self.data[i * self.channels + c];
            }
        }
        out
    }
}

/// Reads an 8- or 16-bit PNG (grey, grey+alpha, RGB, RGBA or palette) as [0, 1] floats.
pub fn load_png(path: &Path) -> Result<Image> {
    let fmt = |msg: String| Error::format(path, msg);
    let file = std::fs::File::open(path).map_err(|source| Error::io(path, source))?;
    let mut dec = png::Decoder::new(std::io::BufReader::new(file));
    dec.set_transformations(png::Transformations::EXPAND);
    let mut reader = dec.read_info().map_err(|e| fmt(format!("not a readable PNG: {e}")))?;
    let size = reader.output_buffer_size().ok_or_else(|| fmt("PNG too large".into()))?;
    let mut buf = vec![0u8; size];
    let info = reader.next_frame(&mut buf).map_err(|e| fmt(format!("PNG decode failed: {e}")))?;
    let channels = match info.color_type {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => return Err(fmt("palette PNG was not expanded".into())),
    };
    let (w, h) = (info.width as usize, info.height as usize);
    let n = w * h * channels;
    let data: Vec<f32> = match info.bit_depth {
        png::BitDepth::Sixteen => {
            (0..n).map(|i| u16::from_be_bytes([buf[2 * i], buf[2 * i + 1]]) as f32 / 65535.0).collect()
        }
        png::BitDepth::Eight => buf[..n].iter().map(|&v| v as f32 / 255.0).collect(),
        d => return Err(fmt(format!("unexpected bit depth {d:?} after expansion"))),
    };
    Image::new(w, h, channels, data)
}

/// Writes an 8-bit PNG (values clamped to [0, 1]).
pub fn save_png(path: &Path, img: &Image) -> Result<()> {
    let io = |source| Error::io(path, source);
    let file = std::fs::File::create(path).map_err(io)?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), img.width as u32, img.height as u32);
    enc.set_color(match img.channels {
        1 => png::ColorType::Grayscale,
        2 => png::ColorType::GrayscaleAlpha,
        3 => png::ColorType::Rgb,
        _ => png::ColorType::Rgba,
    });
    enc.set_depth(png::BitDepth::Eight);
    let bytes: Vec<u8> = img.data.iter().map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
    let fmt = |e: png::EncodingError| Error::format(path, format!("PNG encode failed: {e}"));
    let mut w = enc.write_header().map_err(fmt)?;
    w.write_image_data(&bytes).map_err(fmt)
}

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

/// Mirrors `Push` in glsl/ssim.comp.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SsimPush {
    a: u64,
    b: u64,
    tmp: u64,
    out: u64,
    w: u32,
    h: u32,
    c: u32,
    c1: f32,
    c2: f32,
    g: [f32; 11],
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
    let push = SsimPush {
        a: ta.addr(),
        b: tb.addr(),
        tmp: tmp.addr(),
        out: out.addr(),
        w: w as u32,
        h: h as u32,
        c: c as u32,
        c1: (0.01f32).powi(2),
        c2: (0.03f32).powi(2),
        g: gaussian_taps(),
    };
    ctx.dispatch(&Kernel {
        shader: Shader::SsimH,
        spec: &[WG],
        push: bytemuck::bytes_of(&push),
        groups: grid_1d(n as u64, WG),
        reads: &[ta.buffer(), tb.buffer()],
        writes: &[tmp.buffer()],
        flops: 0,
    })?;
    ctx.dispatch(&Kernel {
        shader: Shader::SsimV,
        spec: &[WG],
        push: bytemuck::bytes_of(&push),
        groups: grid_1d(nc as u64, WG),
        reads: &[tmp.buffer()],
        writes: &[out.buffer()],
        flops: 0,
    })?;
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
