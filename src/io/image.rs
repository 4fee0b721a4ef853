//! The host image type and its codecs: PNG (8- and 16-bit, grey, grey+alpha, RGB, RGBA) and JPEG
//! read through the `image` crate, PNG written by it, float EXR read and written by the `exr`
//! crate, and the sRGB transfer functions.
//!
//! **Layout.** `Image::data` is `[height, width, channels]` f32, interleaved, row-major, row 0
//! at the top: channel `c` of pixel (x, y) is `data[(y·width + x)·channels + c]`.
//!
//! **Values.** PNG/JPEG samples are scaled to [0, 1] (8-bit /255, 16-bit /65535) and are what
//! the file stores: colour stays sRGB-encoded, so decode with `srgb_to_linear` where linear
//! light is wanted. EXR channels are the file's floats (linear by convention). Writing PNG clamps
//! to [0, 1] and rounds to the nearest step.
//!
//! **sRGB.** The exact IEC 61966-2-1 curves: `c ≤ 0.04045 ? c/12.92 : ((c+0.055)/1.055)^2.4` and
//! its inverse, plus 8-bit table and rounding versions.

use crate::{Error, Result};
use std::path::Path;
use std::sync::OnceLock;

/// A host image: `channels` f32 values per pixel, `[height, width, channels]` interleaved, row 0
/// at the top (see the module docs for the value conventions).
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub data: Vec<f32>,
}

/// Sample depth of a written PNG.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PngDepth {
    Eight,
    Sixteen,
}

impl Image {
    /// Checks that `data` holds `width·height·channels` values and that `channels` ≥ 1.
    pub fn new(width: usize, height: usize, channels: usize, data: Vec<f32>) -> Result<Image> {
        if channels == 0 || Some(data.len()) != width.checked_mul(height).and_then(|n| n.checked_mul(channels)) {
            return Err(Error::invalid(
                "Image",
                format!("{} values for a {width}×{height}×{channels} image", data.len()),
            ));
        }
        Ok(Image { width, height, channels, data })
    }

    /// 8-bit samples scaled by 1/255.
    pub fn from_u8(width: usize, height: usize, channels: usize, data: &[u8]) -> Result<Image> {
        Image::new(width, height, channels, data.iter().map(|&v| v as f32 / 255.0).collect())
    }

    /// 16-bit samples scaled by 1/65535.
    pub fn from_u16(width: usize, height: usize, channels: usize, data: &[u16]) -> Result<Image> {
        Image::new(width, height, channels, data.iter().map(|&v| v as f32 / 65535.0).collect())
    }

    /// The value of channel `c` at (x, y).
    pub fn at(&self, x: usize, y: usize, c: usize) -> f32 {
        self.data[(y * self.width + x) * self.channels + c]
    }

    /// The `channels` values of pixel (x, y).
    pub fn pixel(&self, x: usize, y: usize) -> &[f32] {
        let i = (y * self.width + x) * self.channels;
        &self.data[i..i + self.channels]
    }

    /// RGB view: grey is replicated; alpha, when present, composites over a white background
    /// (DiMeR renders on white). Channels past the fourth are dropped.
    pub fn to_rgb(&self) -> Image {
        let n = self.width * self.height;
        let mut out = Vec::with_capacity(3 * n);
        for px in self.data.chunks_exact(self.channels) {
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

    /// One channel: grey as is (alpha ignored), colour as Rec. 709 luma of `to_rgb`.
    pub fn to_gray(&self) -> Image {
        let data = match self.channels {
            1 | 2 => self.data.chunks_exact(self.channels).map(|p| p[0]).collect(),
            _ => self.to_rgb().data.chunks_exact(3).map(|p| 0.2126 * p[0] + 0.7152 * p[1] + 0.0722 * p[2]).collect(),
        };
        Image { width: self.width, height: self.height, channels: 1, data }
    }

    /// Channel-major copy `[channels, height, width]`.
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

    /// 8-bit samples: clamped to [0, 1], rounded to nearest (`to_u8`).
    pub fn to_u8(&self) -> Vec<u8> {
        self.data.iter().map(|&v| to_u8(v)).collect()
    }

    /// 16-bit samples: clamped to [0, 1], rounded to nearest.
    pub fn to_u16(&self) -> Vec<u16> {
        self.data.iter().map(|&v| (v.clamp(0.0, 1.0) * 65535.0 + 0.5) as u16).collect()
    }

    /// 8-bit RGBA: grey replicated, alpha kept as stored (255 when absent), not composited.
    pub fn to_rgba8(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.width * self.height * 4);
        for px in self.data.chunks_exact(self.channels) {
            let rgba = match self.channels {
                1 => [px[0], px[0], px[0], 1.0],
                2 => [px[0], px[0], px[0], px[1]],
                3 => [px[0], px[1], px[2], 1.0],
                _ => [px[0], px[1], px[2], px[3]],
            };
            out.extend(rgba.map(to_u8));
        }
        out
    }
}

/// Decodes PNG or JPEG bytes (format sniffed from the content). `path` names the source (the
/// file, or the container holding it) in errors.
pub fn decode(bytes: &[u8], path: &Path) -> Result<Image> {
    use image::DynamicImage as D;
    let img =
        image::load_from_memory(bytes).map_err(|e| Error::format(path, format!("cannot decode the image: {e}")))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == 0 || h == 0 {
        return Err(Error::format(path, "the image has no pixels"));
    }
    let u16s = |c: usize, v: &[u16]| Image::from_u16(w, h, c, v);
    let r = match &img {
        D::ImageLuma8(b) => Image::from_u8(w, h, 1, b.as_raw()),
        D::ImageLumaA8(b) => Image::from_u8(w, h, 2, b.as_raw()),
        D::ImageRgb8(b) => Image::from_u8(w, h, 3, b.as_raw()),
        D::ImageRgba8(b) => Image::from_u8(w, h, 4, b.as_raw()),
        D::ImageLuma16(b) => u16s(1, b.as_raw()),
        D::ImageLumaA16(b) => u16s(2, b.as_raw()),
        D::ImageRgb16(b) => u16s(3, b.as_raw()),
        D::ImageRgba16(b) => u16s(4, b.as_raw()),
        D::ImageRgb32F(b) => Image::new(w, h, 3, b.as_raw().clone()),
        other => Image::new(w, h, 4, other.to_rgba32f().into_raw()),
    };
    r.map_err(|e| Error::format(path, e.to_string()))
}

/// Reads and decodes a PNG or JPEG file; a missing file is an `Error::Io` naming it.
pub fn load(path: impl AsRef<Path>) -> Result<Image> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode(&bytes, path)
}

/// Encodes `img` (1 to 4 channels: grey, grey+alpha, RGB, RGBA) as PNG; `path` names the
/// destination in errors.
pub fn encode_png(img: &Image, depth: PngDepth, path: &Path) -> Result<Vec<u8>> {
    use image::{ExtendedColorType as C, ImageEncoder};
    let color = match (img.channels, depth) {
        (1, PngDepth::Eight) => C::L8,
        (2, PngDepth::Eight) => C::La8,
        (3, PngDepth::Eight) => C::Rgb8,
        (4, PngDepth::Eight) => C::Rgba8,
        (1, PngDepth::Sixteen) => C::L16,
        (2, PngDepth::Sixteen) => C::La16,
        (3, PngDepth::Sixteen) => C::Rgb16,
        (4, PngDepth::Sixteen) => C::Rgba16,
        (c, _) => return Err(Error::format(path, format!("unsupported channel count {c} for PNG (1 to 4)"))),
    };
    let (w, h) = (u32::try_from(img.width), u32::try_from(img.height));
    let (Ok(w), Ok(h)) = (w, h) else {
        return Err(Error::format(path, format!("{}×{} is too large for PNG", img.width, img.height)));
    };
    let u16s;
    let u8s;
    let raw: &[u8] = match depth {
        PngDepth::Eight => {
            u8s = img.to_u8();
            &u8s
        }
        PngDepth::Sixteen => {
            u16s = img.to_u16();
            bytemuck::cast_slice(&u16s)
        }
    };
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(raw, w, h, color)
        .map_err(|e| Error::format(path, format!("cannot encode PNG: {e}")))?;
    Ok(out)
}

/// Writes `img` as a PNG file, atomically (`io::write_atomic`).
pub fn save_png(path: impl AsRef<Path>, img: &Image, depth: PngDepth) -> Result<()> {
    let path = path.as_ref();
    let bytes = encode_png(img, depth, path)?;
    super::fs::write_file(path, &bytes)
}

/// Writes `img` as a one-layer float32 EXR (lossless compression), atomically: channel `k` is
/// named `names[k]` (`R`, `G`, `B`, `A`, or any `layer.channel` name).
pub fn save_exr(path: impl AsRef<Path>, img: &Image, names: &[&str]) -> Result<()> {
    use exr::prelude::{
        AnyChannel, AnyChannels, Encoding, FlatSamples, Image as ExrImage, Layer, LayerAttributes, SmallVec,
        WritableImage,
    };
    let path = path.as_ref();
    if names.len() != img.channels {
        return Err(Error::format(path, format!("{} channel names for {} channels", names.len(), img.channels)));
    }
    let (n, c) = (img.width * img.height, img.channels);
    let chans = names
        .iter()
        .enumerate()
        .map(|(k, name)| AnyChannel::new(*name, FlatSamples::F32((0..n).map(|i| img.data[i * c + k]).collect())))
        .collect();
    let layer = Layer::new(
        (img.width, img.height),
        LayerAttributes::named("dimer"),
        Encoding::FAST_LOSSLESS,
        AnyChannels::sort(SmallVec::from_vec(chans)),
    );
    let mut buf = std::io::Cursor::new(Vec::new());
    ExrImage::from_layer(layer)
        .write()
        .to_buffered(&mut buf)
        .map_err(|e| Error::format(path, format!("cannot encode EXR: {e}")))?;
    super::fs::write_file(path, buf.get_ref())
}

/// Reads the first layer of an EXR file as f32: the image (channels in the file's order, which
/// is sorted by name) and the channel names.
pub fn load_exr(path: impl AsRef<Path>) -> Result<(Image, Vec<String>)> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    use exr::prelude::{ReadChannels, ReadLayers};
    let img = exr::prelude::read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_buffered(std::io::Cursor::new(bytes))
        .map_err(|e| Error::format(path, format!("cannot decode EXR: {e}")))?;
    let layer = img.layer_data;
    let (w, h) = (layer.size.width(), layer.size.height());
    let list = &layer.channel_data.list;
    if list.is_empty() || w == 0 || h == 0 {
        return Err(Error::format(path, "the EXR layer has no channels or no pixels"));
    }
    let c = list.len();
    let mut data = vec![0f32; w * h * c];
    for (k, ch) in list.iter().enumerate() {
        for (i, v) in ch.sample_data.values_as_f32().enumerate().take(w * h) {
            data[i * c + k] = v;
        }
    }
    let names = list.iter().map(|ch| ch.name.to_string()).collect();
    Ok((Image::new(w, h, c, data).map_err(|e| Error::format(path, e.to_string()))?, names))
}

/// sRGB-encoded value in [0,1] → linear.
pub fn srgb_to_linear(c: f32) -> f32 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// Linear value → sRGB-encoded in [0,1] (clamped).
pub fn linear_to_srgb(c: f32) -> f32 {
    let c = c.clamp(0.0, 1.0);
    if c <= 0.0031308 {
        c * 12.92
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    }
}

/// 8-bit sRGB → linear, through a table.
pub fn srgb8_to_linear(b: u8) -> f32 {
    static LUT: OnceLock<[f32; 256]> = OnceLock::new();
    LUT.get_or_init(|| std::array::from_fn(|i| srgb_to_linear(i as f32 / 255.0)))[b as usize]
}

/// Linear → 8-bit sRGB, rounded to nearest (exact inverse of `srgb8_to_linear`).
pub fn linear_to_srgb8(c: f32) -> u8 {
    (linear_to_srgb(c) * 255.0).round() as u8
}

/// [0,1] → u8, clamped and rounded to nearest.
pub fn to_u8(c: f32) -> u8 {
    (c.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(tag: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("dimer-io-image-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn png_round_trips_at_8_and_16_bits_for_every_channel_count() {
        let d = scratch("png");
        for c in 1..=4 {
            let raw: Vec<u16> = (0..5 * 3 * c).map(|i| (i * 4099 % 65536) as u16).collect();
            let img = Image::from_u16(5, 3, c, &raw).unwrap();
            let p = d.join(format!("c{c}.png"));
            save_png(&p, &img, PngDepth::Sixteen).unwrap();
            assert_eq!(load(&p).unwrap(), img, "16-bit, {c} channels");
            let b: Vec<u8> = raw.iter().map(|&v| (v >> 8) as u8).collect();
            let img8 = Image::from_u8(5, 3, c, &b).unwrap();
            save_png(&p, &img8, PngDepth::Eight).unwrap();
            let back = load(&p).unwrap();
            assert_eq!(back.to_u8(), b, "8-bit, {c} channels");
        }
        let five = Image::new(1, 1, 5, vec![0.0; 5]).unwrap();
        let e = save_png(d.join("five.png"), &five, PngDepth::Eight).unwrap_err().to_string();
        assert!(e.contains("five.png") && e.contains("channel count 5"), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn corrupt_and_missing_files_name_the_file() {
        let d = scratch("bad");
        let p = d.join("corrupt.png");
        std::fs::write(&p, b"\x89PNG\r\n\x1a\nnot really").unwrap();
        let e = load(&p).unwrap_err().to_string();
        assert!(e.contains("corrupt.png") && e.contains("cannot decode"), "{e}");
        let e = load(d.join("absent.png")).unwrap_err().to_string();
        assert!(e.contains("absent.png"), "{e}");
        let e = load_exr(&p).unwrap_err().to_string();
        assert!(e.contains("corrupt.png") && e.contains("EXR"), "{e}");
        assert!(Image::new(2, 2, 3, vec![0.0; 11]).is_err());
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn exr_round_trips_named_float_channels() {
        let d = scratch("exr");
        let data: Vec<f32> = (0..4 * 2 * 3).map(|i| i as f32 * 0.37 - 2.0).collect();
        let img = Image::new(4, 2, 3, data).unwrap();
        let p = d.join("x.exr");
        // Written in B, G, R order; the file sorts channels by name.
        save_exr(&p, &img, &["c", "b", "a"]).unwrap();
        let (back, names) = load_exr(&p).unwrap();
        assert_eq!(names, ["a", "b", "c"]);
        assert_eq!((back.width, back.height, back.channels), (4, 2, 3));
        for i in 0..8 {
            assert_eq!(back.data[i * 3], img.data[i * 3 + 2]);
            assert_eq!(back.data[i * 3 + 2], img.data[i * 3]);
        }
        assert!(save_exr(&p, &img, &["a"]).is_err());
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn srgb_curves_are_inverse_and_views_convert() {
        for b in 0..=255u8 {
            assert_eq!(linear_to_srgb8(srgb8_to_linear(b)), b);
        }
        let rgba = Image::new(1, 1, 4, vec![0.0, 0.5, 1.0, 0.5]).unwrap();
        assert_eq!(rgba.to_rgb().data, vec![0.5, 0.75, 1.0]);
        assert_eq!(rgba.to_rgba8(), vec![0, 128, 255, 128]);
        let la = Image::new(1, 1, 2, vec![0.25, 0.0]).unwrap();
        assert_eq!(la.to_gray().data, vec![0.25]);
    }
}
