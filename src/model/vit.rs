//! The normal/RGB encoder: DINO ViT-B/16 with camera adaLN (§2.1).
//!
//! images [K, S, S, 3] in [0, 1] (S = `input_res`) + cameras [K, 16] → context tokens
//! [1, K·T, d] with T = (S/patch)² + 1 (CLS first in every view).
//!
//! * pixel' = 2x − 1 (DINO's 0.5/0.5 normalisation);
//! * patch embedding = a GEMM over unfolded 16×16 patches (feature order c, ky, kx as the conv
//!   weight [d, 3, p, p] is stored), token order row-major over the patch grid;
//! * position embeddings resized from pos_grid² to P² on the CPU with PyTorch's bicubic
//!   `scale_factor=(P+0.1)/pos_grid` rule (`resize_pos_embed`);
//! * per layer: h = x + Attn(LN_b(x)·(1+scale_msa) + shift_msa),
//!   y = h + MLP(LN_a(h)·(1+scale_mlp) + shift_mlp), chunks (shift_msa, scale_msa, shift_mlp,
//!   scale_mlp) of SiLU(c)·Wᵀ + b, c = camera_embedder(camera);
//! * final LayerNorm over every token.

use super::{Config, Weights};
use crate::ops::gemm::{linear, linear_act, matmul, Act};
use crate::ops::layer_norm::layer_norm;
use crate::ops::layout::{concat, permute, reshape, slice};
use crate::ops::modulate::modulate;
use crate::ops::unary::{silu, unary, Unary};
use crate::ops::{attention::attention, binary};
use crate::tensor::Tensor;
use crate::{Context, Error, Result};

const OP: &str = "encoder";

/// PyTorch `F.interpolate(mode='bicubic', align_corners=False, scale_factor=(P+0.1)/g)` of a
/// [g, g, d] grid (row-major, channels last) to [P, P, d], in f64: src = (dst + 0.5)·g/(P+0.1)
/// − 0.5 (not clamped), taps floor(src)−1 … floor(src)+2 clamped to the border, A = −0.75.
/// With P == g the embeddings are returned unchanged (DINO's shortcut).
pub fn resize_pos_embed(grid: &[f64], g: usize, d: usize, p: usize) -> Result<Vec<f64>> {
    resize_pos_embed_with(grid, g, d, p, -0.75)
}

/// `resize_pos_embed` with the cubic coefficient `a` as a parameter (PyTorch: −0.75).
pub fn resize_pos_embed_with(grid: &[f64], g: usize, d: usize, p: usize, a: f64) -> Result<Vec<f64>> {
    if grid.len() != g * g * d || g == 0 || p == 0 {
        return Err(Error::invalid(
            "resize_pos_embed",
            format!("{} values for a {g}×{g}×{d} grid resized to {p}×{p}", grid.len()),
        ));
    }
    if p == g {
        return Ok(grid.to_vec());
    }
    let scale = g as f64 / (p as f64 + 0.1);

    let cc1 = |x: f64| ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0;
    let cc2 = |x: f64| ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a;
    // (first tap, 4 weights) per output coordinate, shared by rows and columns.
    let taps: Vec<(isize, [f64; 4])> = (0..p)
        .map(|o| {
            let src = scale * (o as f64 + 0.5) - 0.5;
            let f = src.floor();
            let t = src - f;
            (f as isize - 1, [cc2(t + 1.0), cc1(t), cc1(1.0 - t), cc2(2.0 - t)])
        })
        .collect();
    let clamp = |i: isize| i.clamp(0, g as isize - 1) as usize;
    let mut out = vec![0.0; p * p * d];
    for (oy, (fy, wy)) in taps.iter().enumerate() {
        for (ox, (fx, wx)) in taps.iter().enumerate() {
            let o = &mut out[(oy * p + ox) * d..(oy * p + ox + 1) * d];
            for (ky, &wyk) in wy.iter().enumerate() {
                let iy = clamp(fy + ky as isize);
                for (kx, &wxk) in wx.iter().enumerate() {
                    let ix = clamp(fx + kx as isize);
                    let w = wyk * wxk;
                    let src = &grid[(iy * g + ix) * d..(iy * g + ix + 1) * d];
                    for (oc, &s) in o.iter_mut().zip(src) {
                        *oc += w * s;
                    }
                }
            }
        }
    }
    Ok(out)
}

/// The position embeddings for this config's input size, [1, P²+1, d] (CLS entry first, kept).
/// The bicubic resize is linear in the grid, so it runs as one matrix product with the
/// interpolation matrix (`resize_pos_embed` of the identity, in f64): differentiable, so the
/// stored embeddings train.
pub fn position_embeddings(w: &Weights) -> Result<Tensor> {
    let c = &w.config;
    let (g, d, p) = (c.pos_grid, c.enc_dim, c.patches_per_side());
    let t = w.get("encoder.model.embeddings.position_embeddings")?;
    if t.numel() != (g * g + 1) * d {
        return Err(Error::Shape {
            op: OP,
            expected: format!("position embeddings [1, {}, {d}]", g * g + 1),
            got: t.dims().to_vec(),
        });
    }
    if p == g {
        return reshape(t, [1, p * p + 1, d]);
    }
    let n = g * g;
    let mut eye = vec![0.0f64; n * n];
    for i in 0..n {
        eye[i * n + i] = 1.0;
    }
    let r = resize_pos_embed(&eye, g, n, p)?; // [P², g²]
    let mut m = vec![0.0f32; (p * p + 1) * (n + 1)];
    m[0] = 1.0;
    for o in 0..p * p {
        for i in 0..n {
            m[(o + 1) * (n + 1) + i + 1] = r[o * n + i] as f32;
        }
    }
    let mt = Tensor::from_f32(t.ctx(), &m, [p * p + 1, n + 1])?;
    reshape(&matmul(&mt, &reshape(t, [n + 1, d])?)?, [1, p * p + 1, d])
}

/// Unfolds images [K, S, S, 3] into patch rows [K·P², 3·p·p] (order c, ky, kx).
pub fn patchify(images: &Tensor, patch: usize) -> Result<Tensor> {
    let (k, s, s2, ch) = images.shape().dims4(OP)?;
    if s != s2 || ch != 3 || s % patch != 0 {
        return Err(Error::Shape {
            op: OP,
            expected: format!("images [K, S, S, 3] with S a multiple of {patch}"),
            got: images.dims().to_vec(),
        });
    }
    let p = s / patch;
    // [K·P, p, P, p, 3] → [K·P, P, 3, p, p] (ky, kx inner).
    let x = reshape(images, [k * p, patch, p, patch, 3])?;
    let x = permute(&x, &[0, 2, 4, 1, 3])?;
    reshape(&x, [k * p * p, 3 * patch * patch])
}

/// Patch embedding + CLS + position embeddings: images [K, S, S, 3] in [0,1] → [K, T, d].
pub fn embed(w: &Weights, images: &Tensor, pos: &Tensor) -> Result<Tensor> {
    let c = &w.config;
    let (k, s, _, _) = images.shape().dims4(OP)?;
    if s != c.input_res {
        return Err(Error::Shape {
            op: OP,
            expected: format!("images [K, {0}, {0}, 3] (config `{1}`)", c.input_res, c.name),
            got: images.dims().to_vec(),
        });
    }
    let d = c.enc_dim;
    let p = c.patches_per_side();
    let x = unary(Unary::Affine(2.0, -1.0), images)?;
    let rows = patchify(&x, c.patch)?;
    let pw =
        reshape(w.get("encoder.model.embeddings.patch_embeddings.projection.weight")?, [d, 3 * c.patch * c.patch])?;
    let pb = w.get("encoder.model.embeddings.patch_embeddings.projection.bias")?;
    let tok = reshape(&linear(&rows, &pw, Some(pb))?, [k, p * p, d])?;
    let cls = crate::ops::layout::broadcast_to(w.get("encoder.model.embeddings.cls_token")?, [k, 1, d])?;
    let tok = concat(&[&cls, &tok], 1)?;
    binary::add(&tok, pos)
}

/// Camera conditioning c = Linear(SiLU(Linear(cam))): cameras [K, 16] → [K, d].
pub fn camera_embedding(w: &Weights, cameras: &Tensor) -> Result<Tensor> {
    let h = linear_act(
        cameras,
        w.get("encoder.camera_embedder.0.weight")?,
        Some(w.get("encoder.camera_embedder.0.bias")?),
        Act::Silu,
    )?;
    linear(&h, w.get("encoder.camera_embedder.2.weight")?, Some(w.get("encoder.camera_embedder.2.bias")?))
}

/// Multi-head split: [B, N, H·D] → [B, H, N, D].
pub(crate) fn heads(x: &Tensor, h: usize) -> Result<Tensor> {
    let (b, n, c) = x.shape().dims3("heads")?;
    permute(&reshape(x, [b, n, h, c / h])?, &[0, 2, 1, 3])
}

/// Inverse of `heads`: [B, H, N, D] → [B, N, H·D].
pub(crate) fn merge_heads(x: &Tensor) -> Result<Tensor> {
    let (b, h, n, dh) = x.shape().dims4("merge_heads")?;
    reshape(&permute(x, &[0, 2, 1, 3])?, [b, n, h * dh])
}

/// One ViT layer with adaLN: x [K, T, d], cond = camera embedding [K, d].
pub fn encoder_layer(w: &Weights, i: usize, x: &Tensor, cond: &Tensor) -> Result<Tensor> {
    let c = &w.config;
    let d = c.enc_dim;
    let l = format!("encoder.model.encoder.layer.{i}");
    let g = |n: &str| w.get(&format!("{l}.{n}"));
    let m = linear(&silu(cond)?, g("adaLN_modulation.1.weight")?, Some(g("adaLN_modulation.1.bias")?))?;
    let (shift_msa, scale_msa) = (slice(&m, 1, 0, d)?, slice(&m, 1, d, d)?);
    let (shift_mlp, scale_mlp) = (slice(&m, 1, 2 * d, d)?, slice(&m, 1, 3 * d, d)?);
    let h = layer_norm(x, Some(g("layernorm_before.weight")?), Some(g("layernorm_before.bias")?), c.enc_eps)?;
    let h = modulate(&h, &scale_msa, &shift_msa)?;
    let proj = |n: &str| -> Result<Tensor> {
        heads(
            &linear(
                &h,
                g(&format!("attention.attention.{n}.weight"))?,
                Some(g(&format!("attention.attention.{n}.bias"))?),
            )?,
            c.enc_heads,
        )
    };
    let (q, k, v) = (proj("query")?, proj("key")?, proj("value")?);
    let o = merge_heads(&attention(&q, &k, &v, None)?)?;
    let o = linear(&o, g("attention.output.dense.weight")?, Some(g("attention.output.dense.bias")?))?;
    let x = binary::add(x, &o)?;
    let h = layer_norm(&x, Some(g("layernorm_after.weight")?), Some(g("layernorm_after.bias")?), c.enc_eps)?;
    let h = modulate(&h, &scale_mlp, &shift_mlp)?;
    let h = linear_act(&h, g("intermediate.dense.weight")?, Some(g("intermediate.dense.bias")?), Act::Gelu)?;
    let h = linear(&h, g("output.dense.weight")?, Some(g("output.dense.bias")?))?;
    binary::add(&x, &h)
}

/// The whole encoder: images [K, S, S, 3] in [0, 1], cameras [K, 16] → context [1, K·T, d].
pub fn encode(w: &Weights, images: &Tensor, cameras: &Tensor) -> Result<Tensor> {
    let c = &w.config;
    let (k, ..) = images.shape().dims4(OP)?;
    cameras.expect_shape(OP, &[k, c.camera_dim])?;
    let pos = position_embeddings(w)?;
    let mut x = embed(w, images, &pos)?;
    let cond = camera_embedding(w, cameras)?;
    for i in 0..c.enc_layers {
        x = encoder_layer(w, i, &x, &cond)?;
    }
    let x = layer_norm(
        &x,
        Some(w.get("encoder.model.layernorm.weight")?),
        Some(w.get("encoder.model.layernorm.bias")?),
        c.enc_eps,
    )?;
    reshape(&x, [1, k * c.tokens_per_view(), c.enc_dim])
}

/// Uploads host images (each [S, S, 3] row-major, values in [0, 1]) and cameras as tensors.
pub fn upload_inputs(
    ctx: &Context,
    images: &[Vec<f32>],
    res: usize,
    cameras: &[[f32; 16]],
) -> Result<(Tensor, Tensor)> {
    if images.is_empty() || images.len() != cameras.len() {
        return Err(Error::invalid(
            OP,
            format!("{} images and {} cameras: need the same number, at least one", images.len(), cameras.len()),
        ));
    }
    let mut all = Vec::with_capacity(images.len() * res * res * 3);
    for (i, im) in images.iter().enumerate() {
        if im.len() != res * res * 3 {
            return Err(Error::invalid(OP, format!("image {i} has {} values, expected {res}·{res}·3", im.len())));
        }
        all.extend_from_slice(im);
    }
    let cams: Vec<f32> = cameras.iter().flatten().copied().collect();
    Ok((Tensor::from_f32(ctx, &all, [images.len(), res, res, 3])?, Tensor::from_f32(ctx, &cams, [cameras.len(), 16])?))
}

/// Multiply-adds of the encoder ×2 (FLOPs), for the profile report.
pub fn flops(c: &Config, views: usize) -> u64 {
    let (t, d, m) = (c.tokens_per_view() as u64, c.enc_dim as u64, c.enc_mlp as u64);
    let k = views as u64;
    let patch = 2 * k * (t - 1) * d * 3 * (c.patch * c.patch) as u64;
    let per_layer = 2 * k * t * (4 * d * d + 2 * d * m) + 4 * k * t * t * d + 2 * k * d * 4 * d;
    patch + c.enc_layers as u64 * per_layer
}
