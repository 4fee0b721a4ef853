//! Input preprocessing of the encoder (§4.3): PyTorch-exact bilinear resizing, and the official
//! demo's preprocessing of local (Lotus/Kiss3DGen) normal maps into render-frame world normals.

use crate::io::image::Image;
use crate::render::camera::Camera;
use crate::{Error, Result};
use glam::{Mat3, Vec3};

/// PyTorch `F.interpolate(mode='bilinear', align_corners=False, antialias=False)` of every channel:
/// src = (dst + 0.5)·in/out − 0.5, negative src clamped to 0, upper tap clamped to the border.
pub fn resize_bilinear(img: &Image, w: usize, h: usize) -> Image {
    if img.width == w && img.height == h {
        return img.clone();
    }
    let coord = |o: usize, n_in: usize, n_out: usize| -> (usize, usize, f32) {
        let s = ((o as f32 + 0.5) * (n_in as f32 / n_out as f32) - 0.5).max(0.0);
        let i0 = (s.floor() as usize).min(n_in - 1);
        let i1 = (i0 + 1).min(n_in - 1);
        (i0, i1, s - i0 as f32)
    };
    let c = img.channels;
    let mut data = Vec::with_capacity(w * h * c);
    for oy in 0..h {
        let (y0, y1, ly) = coord(oy, img.height, h);
        for ox in 0..w {
            let (x0, x1, lx) = coord(ox, img.width, w);
            let (a, b, cc, d) = (img.pixel(x0, y0), img.pixel(x1, y0), img.pixel(x0, y1), img.pixel(x1, y1));
            for ch in 0..c {
                let top = (1.0 - lx) * a[ch] + lx * b[ch];
                let bot = (1.0 - lx) * cc[ch] + lx * d[ch];
                data.push((1.0 - ly) * top + ly * bot);
            }
        }
    }
    Image { width: w, height: h, channels: c, data }
}

/// How the normal maps given to `reconstruct_geometry` are encoded (§4.3). On the command line
/// (`--encoding`): `clean`, `demo` (or `demo-exact`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum NormalEncoding {
    /// World normals in the render frame, (n + 1)/2, white background: what `dimer render`
    /// writes as `view_NN_normal_world.png`. Only resized to `input_res`.
    Clean,
    /// The official demo's preprocessing of the Lotus/Kiss3DGen *local* maps ((n_l + 1)/2,
    /// `view_NN_normal_local.png`), exactly as `DiMeR_reconstruct` does it, [0,1] values
    /// rotated without decoding: G = F·R_id·R_i⁻¹·L, G /= ‖G‖, G = G·fg + (1 − fg), pad 50 px
    /// (scaled by H/512 for other sizes) with 1.0, bilinear resize to `input_res`, clamp [0, 1].
    #[value(name = "demo", alias = "demo-exact")]
    DemoExact,
}

/// The per-view matrix of the demo's local→global rotation, F·R_id·R_i⁻¹ with F = diag(−1,1,1),
/// R_id = [[0,0,1],[0,1,0],[−1,0,0]] and R_i the demo's "blender" w2c. §4.3 establishes that this
/// product maps a decoded local normal n_l = diag(−1,1,1)·R_w2c·n to the render-frame world
/// normal P·n (P: (x,y,z) ↦ (y,z,x)) for the demo cameras; we use that closed form,
/// M = P·R_c2w·diag(−1,1,1), which is the same matrix for any camera looking at the origin.
pub fn demo_rotation(cam: &Camera) -> Mat3 {
    let p = Mat3::from_cols(Vec3::new(0.0, 0.0, 1.0), Vec3::new(1.0, 0.0, 0.0), Vec3::new(0.0, 1.0, 0.0));
    let f = Mat3::from_diagonal(Vec3::new(-1.0, 1.0, 1.0));
    p * Mat3::from_mat4(cam.c2w) * f
}

/// The demo's preprocessing of one local normal map L ([0,1]-encoded) with its foreground mask
/// (same size, [0, 1]) → the encoder input at `res`².
pub fn demo_preprocess(local: &Image, mask: &[f32], cam: &Camera, res: usize) -> Result<Image> {
    let (w, h) = (local.width, local.height);
    if local.channels != 3 {
        return Err(Error::invalid(
            "demo normal preprocessing",
            format!("the normal map has {} channels, expected 3", local.channels),
        ));
    }
    if mask.len() != w * h {
        return Err(Error::invalid(
            "demo normal preprocessing",
            format!("mask has {} values for a {w}×{h} map", mask.len()),
        ));
    }
    let m = demo_rotation(cam);
    let pad = ((50.0 * h as f64 / 512.0).round() as usize).max(if h >= 11 { 1 } else { 0 });
    let (pw, ph) = (w + 2 * pad, h + 2 * pad);
    let mut padded = vec![1.0f32; pw * ph * 3];
    for y in 0..h {
        for x in 0..w {
            let p = local.pixel(x, y);
            let l = Vec3::new(p[0], p[1], p[2]);
            let g = m * l;
            let len = g.length();
            let g = if len > 0.0 { g / len } else { g };
            let fg = mask[y * w + x];
            let o = ((y + pad) * pw + x + pad) * 3;
            for ch in 0..3 {
                padded[o + ch] = g[ch] * fg + (1.0 - fg);
            }
        }
    }
    let mut out = resize_bilinear(&Image { width: pw, height: ph, channels: 3, data: padded }, res, res);
    for v in &mut out.data {
        *v = v.clamp(0.0, 1.0);
    }
    Ok(out)
}
