//! The triplane transformer (§2.2): learned queries [1, 3R², t] attend to the encoder context,
//! 16 pre-norm blocks (cross-attention → self-attention → MLP, LayerNorm eps 1e-5, no attention
//! biases), final LayerNorm eps 1e-6, then ConvTranspose 2×2/s2 t → C per plane:
//! planes [3, C, 2R, 2R] with out[p, o, 2i+a, 2j+b] = bias[o] + Σ_c x[p·R²+i·R+j, c]·W[c, o, a, b].

use super::vit::{heads, merge_heads};
use super::{Config, Weights};
use crate::ops::attention::attention;
use crate::ops::binary;
use crate::ops::gemm::{linear, linear_act, matmul, Act};
use crate::ops::layer_norm::layer_norm;
use crate::ops::layout::{copy, permute, reshape, slice};
use crate::tensor::Tensor;
use crate::{Error, Result};

const OP: &str = "triplane transformer";
/// PyTorch's default LayerNorm eps, used by the blocks (their `eps` argument is ignored).
pub const BLOCK_EPS: f32 = 1e-5;
pub const FINAL_EPS: f32 = 1e-6;

/// One `BasicTransformerBlock`: x [1, N, t], context [1, L, d] → [1, N, t].
pub fn block(w: &Weights, j: usize, x: &Tensor, context: &Tensor) -> Result<Tensor> {
    let c = &w.config;
    let (t, nh) = (c.tf_dim, c.tf_heads);
    let l = format!("transformer.layers.{j}");
    let g = |n: &str| w.get(&format!("{l}.{n}"));
    let norm = |x: &Tensor, n: &str| {
        layer_norm(x, Some(g(&format!("{n}.weight"))?), Some(g(&format!("{n}.bias"))?), BLOCK_EPS)
    };
    let (_, n, _) = x.shape().dims3(OP)?;
    // Cross-attention (q t→t, k/v d→t, out t→t; no biases).
    let h = norm(x, "norm1")?;
    let q = heads(&linear(&h, g("cross_attn.q_proj_weight")?, None)?, nh)?;
    let k = heads(&linear(context, g("cross_attn.k_proj_weight")?, None)?, nh)?;
    let v = heads(&linear(context, g("cross_attn.v_proj_weight")?, None)?, nh)?;
    let o = linear(&merge_heads(&attention(&q, &k, &v, None)?)?, g("cross_attn.out_proj.weight")?, None)?;
    let x = binary::add(x, &o)?;
    // Self-attention, packed in_proj rows [0:t] q, [t:2t] k, [2t:3t] v.
    let h = norm(&x, "norm2")?;
    let qkv = linear(&h, g("self_attn.in_proj_weight")?, None)?; // [1, N, 3t]
    let qkv = permute(&reshape(&qkv, [n, 3, nh, t / nh])?, &[1, 2, 0, 3])?; // [3, H, N, Dh]
    let part = |i: usize| slice(&qkv, 0, i, 1);
    let o = merge_heads(&attention(&part(0)?, &part(1)?, &part(2)?, None)?)?;
    let o = linear(&o, g("self_attn.out_proj.weight")?, None)?;
    let x = binary::add(&x, &o)?;
    // MLP.
    let h = norm(&x, "norm3")?;
    let h = linear_act(&h, g("mlp.0.weight")?, Some(g("mlp.0.bias")?), Act::Gelu)?;
    let h = linear(&h, g("mlp.3.weight")?, Some(g("mlp.3.bias")?))?;
    binary::add(&x, &h)
}

/// ConvTranspose2d(t, C, 2, stride 2) of the token grid as one GEMM plus a scatter:
/// tokens [3R², t] (or [1, 3R², t]) → planes [3, C, 2R, 2R].
pub fn deconv(w: &Weights, tokens: &Tensor) -> Result<Tensor> {
    let c = &w.config;
    let (r, t, ch) = (c.triplane_low_res, c.tf_dim, c.triplane_dim);
    if tokens.numel() != 3 * r * r * t {
        return Err(Error::Shape {
            op: "deconv",
            expected: format!("[3·{r}², {t}] tokens"),
            got: tokens.dims().to_vec(),
        });
    }
    let x = reshape(tokens, [3 * r * r, t])?;
    let wt = reshape(w.get("transformer.deconv.weight")?, [t, ch * 4])?; // columns (o, a, b)
    let y = matmul(&x, &wt)?; // [3R², 4C]
                              // [p, i, j, o, a, b] → [p, o, i, a, j, b].
    let y = permute(&reshape(&y, [3, r, r, ch, 2, 2])?, &[0, 3, 1, 4, 2, 5])?;
    let y = reshape(&y, [3, ch, 2 * r, 2 * r])?;
    let b = reshape(w.get("transformer.deconv.bias")?, [1, ch, 1, 1])?;
    binary::add(&y, &b)
}

/// Tokens after the blocks and the final norm: context [1, L, d] → [1, 3R², t].
pub fn tokens(w: &Weights, context: &Tensor) -> Result<Tensor> {
    let c = &w.config;
    let (_, _, d) = context.shape().dims3(OP)?;
    if d != c.enc_dim {
        return Err(Error::Shape {
            op: OP,
            expected: format!("context [1, L, {}]", c.enc_dim),
            got: context.dims().to_vec(),
        });
    }
    let mut x = copy(w.get("transformer.pos_embed")?)?;
    for j in 0..c.tf_layers {
        x = block(w, j, &x, context)?;
    }
    layer_norm(&x, Some(w.get("transformer.norm.weight")?), Some(w.get("transformer.norm.bias")?), FINAL_EPS)
}

/// The whole decoder: context [1, L, d] → planes [3, C, 2R, 2R].
pub fn planes(w: &Weights, context: &Tensor) -> Result<Tensor> {
    deconv(w, &tokens(w, context)?)
}

/// FLOPs of the transformer + deconv for `context_len` context tokens.
pub fn flops(c: &Config, context_len: usize) -> u64 {
    let (n, l, t, d, m) =
        (c.triplane_tokens() as u64, context_len as u64, c.tf_dim as u64, c.enc_dim as u64, c.tf_mlp as u64);
    let cross = 2 * n * t * t * 2 + 2 * l * d * t * 2 + 4 * n * l * t;
    let selfa = 2 * n * t * 3 * t + 2 * n * t * t + 4 * n * n * t;
    let mlp = 4 * n * t * m;
    c.tf_layers as u64 * (cross + selfa + mlp) + 2 * n * t * 4 * c.triplane_dim as u64
}
