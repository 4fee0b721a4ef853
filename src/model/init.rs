//! PyTorch-default initialisation of every DiMeR parameter, seeded and reproducible.
//!
//! Rules (by the module each key belongs to; fan_in as `torch.nn.init._calculate_fan_in_and_fan_out`
//! computes it: `size(1) · receptive field`, for any weight layout):
//! * `nn.Linear` / `nn.Conv2d` / `nn.ConvTranspose2d` weights: `kaiming_uniform_(a=√5)`, i.e.
//!   U(±1/√fan_in); their biases U(±1/√fan_in) with the weight's fan_in. For ConvTranspose2d the
//!   weight is `[in, out, kh, kw]`, so fan_in = out·kh·kw (PyTorch's own quirk, reproduced).
//! * LayerNorm: weight 1, bias 0.
//! * `nn.MultiheadAttention`: `xavier_uniform_` on `in_proj_weight` as a whole (self-attention)
//!   or on each of `q/k/v_proj_weight` (cross-attention, kdim ≠ embed_dim): U(±√(6/(fan_in+fan_out)));
//!   `out_proj.weight` keeps its Linear default (its bias is absent: `bias=False`).
//! * `transformer.pos_embed`: N(0, 1)/√tf_dim (§2.2).
//! * `cls_token`, `position_embeddings`: HF ViT's `trunc_normal_(std=0.02)`. HF truncates at the
//!   absolute bounds ±2 (= ±100σ), so a plain N(0, 0.02²) has the same distribution.
//! * Triplane MLP heads (`synthesizer.decoder.*`): Linear-default weights, zero biases (§2.4).
//!
//! Each tensor has its own random stream, derived from the seed and its name, so a tensor's
//! values do not depend on which other tensors exist (a `tiny` and an `official` file share no
//! structure, but two runs with one seed are identical bit for bit).

use super::safetensors::{encode_f32, write_tensors, FileDtype, WriteEntry};
use super::{expected_keys, Config, Weights};
use crate::gpu::Context;
use crate::seeded::{Fnv1a, SplitMix64};
use crate::tensor::Tensor;
use crate::{Error, Result};
use std::collections::BTreeMap;
use std::path::Path;

/// The distribution a parameter is drawn from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    /// U(−bound, bound).
    Uniform(f64),
    /// N(0, std²).
    Normal(f64),
    Const(f32),
}

fn fan_in(shape: &[usize]) -> usize {
    shape[1] * shape[2..].iter().product::<usize>()
}

/// The PyTorch-default rule for one official key. `shape` is the key's shape and `weight_shape`
/// that of the sibling `.weight` (biases take the weight's fan_in).
pub fn rule(config: &Config, name: &str, shape: &[usize], weight_shape: Option<&[usize]>) -> Result<Init> {
    let bad = || Error::invalid("init", format!("no initialisation rule for `{name}` {shape:?}"));
    let segs: Vec<&str> = name.split('.').collect();
    let last = *segs.last().ok_or_else(bad)?;
    let module = if segs.len() >= 2 { segs[segs.len() - 2] } else { "" };
    if last == "cls_token" || last == "position_embeddings" {
        return Ok(Init::Normal(0.02));
    }
    if name == "transformer.pos_embed" {
        return Ok(Init::Normal(1.0 / (config.tf_dim as f64).sqrt()));
    }
    let is_norm =
        matches!(module, "layernorm" | "layernorm_before" | "layernorm_after" | "norm" | "norm1" | "norm2" | "norm3");
    if is_norm {
        return match last {
            "weight" => Ok(Init::Const(1.0)),
            "bias" => Ok(Init::Const(0.0)),
            _ => Err(bad()),
        };
    }
    if matches!(last, "q_proj_weight" | "k_proj_weight" | "v_proj_weight" | "in_proj_weight") {
        if shape.len() != 2 {
            return Err(bad());
        }
        return Ok(Init::Uniform((6.0 / (shape[0] + shape[1]) as f64).sqrt()));
    }
    match last {
        "weight" if shape.len() >= 2 => Ok(Init::Uniform(1.0 / (fan_in(shape) as f64).sqrt())),
        "bias" if name.starts_with("synthesizer.decoder.") => Ok(Init::Const(0.0)),
        "bias" => {
            let w = weight_shape.filter(|w| w.len() >= 2).ok_or_else(bad)?;
            Ok(Init::Uniform(1.0 / (fan_in(w) as f64).sqrt()))
        }
        _ => Err(bad()),
    }
}

/// SplitMix64 stream for one tensor: the seed mixed with an FNV-1a hash of the name, advanced
/// once.
fn stream(seed: u64, name: &str) -> SplitMix64 {
    let mut h = Fnv1a::default();
    h.update(name.as_bytes());
    let mut s = SplitMix64::new(seed ^ h.finish().rotate_left(17));
    s.next_u64();
    s
}

/// Draws the values of one tensor.
pub fn sample(init: Init, n: usize, seed: u64, name: &str) -> Vec<f32> {
    let mut s = stream(seed, name);
    match init {
        Init::Const(v) => vec![v; n],
        Init::Uniform(b) => (0..n).map(|_| ((2.0 * s.uniform() - 1.0) * b) as f32).collect(),
        Init::Normal(std) => (0..n)
            .map(|_| {
                let u1 = (1.0 - s.uniform()).max(1e-300); // (0, 1]
                let u2 = s.uniform();
                ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos() * std) as f32
            })
            .collect(),
    }
}

/// Every key of `config` with its rule, in `expected_keys` order.
pub fn rules(config: &Config) -> Result<Vec<(String, Vec<usize>, Init)>> {
    let keys = expected_keys(config);
    let shapes: BTreeMap<&str, &[usize]> = keys.iter().map(|(n, s)| (n.as_str(), s.as_slice())).collect();
    keys.iter()
        .map(|(name, shape)| {
            let wname = name.strip_suffix(".bias").map(|p| format!("{p}.weight"));
            let wshape = wname.as_deref().and_then(|w| shapes.get(w).copied());
            Ok((name.clone(), shape.clone(), rule(config, name, shape, wshape)?))
        })
        .collect()
}

/// Seeded PyTorch-default weights on the device (f32).
pub fn init_weights(ctx: &Context, config: &Config, seed: u64) -> Result<Weights> {
    let mut tensors = BTreeMap::new();
    for (name, shape, init) in rules(config)? {
        let n = shape.iter().product();
        let data = sample(init, n, seed, &name);
        tensors.insert(name, Tensor::from_f32(ctx, &data, shape)?);
    }
    Weights::new(config.clone(), tensors, "<init>")
}

/// Writes seeded PyTorch-default weights straight to a safetensors file (no device; one tensor
/// in memory at a time, so `official` needs ~60 MB of RAM, not 1.5 GB). Returns the parameter count.
pub fn write_init(path: impl AsRef<Path>, config: &Config, seed: u64, dtype: FileDtype) -> Result<usize> {
    let rules = rules(config)?;
    let entries: Vec<WriteEntry> =
        rules.iter().map(|(n, s, _)| WriteEntry { name: n.clone(), shape: s.clone(), dtype }).collect();
    write_tensors(path, config, &entries, |i, buf| {
        let (name, shape, init) = &rules[i];
        let values = sample(*init, shape.iter().product(), seed, name);
        encode_f32(name, &values, dtype, buf)
    })?;
    Ok(rules.iter().map(|(_, s, _)| s.iter().product::<usize>()).sum())
}
