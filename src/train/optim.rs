//! AdamW with its state keyed by parameter name (so it can be saved and resumed), weight decay
//! only on weight matrices (none on norms and biases), gradient clipping by global norm, and a
//! warm-up + cosine learning-rate schedule. The update itself is `ops::adamw::adamw_update`.

use crate::model::safetensors::{read_f32, write_tensors, FileDtype, WriteEntry};
use crate::model::Config;
use crate::ops::adamw::{adamw_update, Hyper};
use crate::ops::axpy::scale;
use crate::ops::reduce::sum_all;
use crate::tensor::{DType, Tensor};
use crate::{Context, Error, Result};
use std::collections::BTreeMap;
use std::path::Path;

/// Whether a parameter takes weight decay: weight matrices do; biases, norm scales and
/// position / class embeddings do not (the usual AdamW practice).
pub fn decays(name: &str) -> bool {
    let n = name.to_ascii_lowercase();
    !(n.ends_with(".bias")
        || n.contains("norm")
        || n.contains("pos_embed")
        || n.contains("position_embeddings")
        || n.contains("cls_token"))
}

/// AdamW over named parameters. Moments are created (zero) on a parameter's first step.
pub struct AdamW {
    pub hyper: Hyper,
    step: u32,
    moments: BTreeMap<String, (Tensor, Tensor)>,
}

impl AdamW {
    pub fn new(hyper: Hyper) -> Self {
        AdamW { hyper, step: 0, moments: BTreeMap::new() }
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u32 {
        self.step
    }

    /// One step at learning rate `lr` over `(name, parameter, gradient)`: parameters are updated
    /// in place. Names must be unique.
    pub fn step(&mut self, params: &[(&str, &Tensor, &Tensor)], lr: f32) -> Result<()> {
        self.step += 1;
        for &(name, p, g) in params {
            let (m, v) = match self.moments.get(name) {
                Some(s) => s.clone(),
                None => {
                    let m = Tensor::zeros(p.ctx(), p.shape().clone(), DType::F32)?;
                    let v = Tensor::zeros(p.ctx(), p.shape().clone(), DType::F32)?;
                    self.moments.insert(name.to_string(), (m.clone(), v.clone()));
                    (m, v)
                }
            };
            if m.dims() != p.dims() {
                return Err(Error::invalid(
                    "adamw",
                    format!("`{name}`: parameter {:?} but saved moments {:?}", p.dims(), m.dims()),
                ));
            }
            let wd = if decays(name) { self.hyper.weight_decay } else { 0.0 };
            let h = Hyper { lr, weight_decay: wd, ..self.hyper };
            adamw_update(p, g, &m, &v, &h, self.step)?;
        }
        Ok(())
    }

    /// Writes the step count and both moments of every parameter (`m.NAME`, `v.NAME`, f32) to a
    /// safetensors file, atomically; the step travels as a one-element tensor `step`.
    pub fn save(&self, path: &Path, config: &Config) -> Result<()> {
        let mut entries = vec![WriteEntry { name: "step".into(), shape: vec![1], dtype: FileDtype::F32 }];
        let mut tensors: Vec<&Tensor> = Vec::new();
        for (name, (m, v)) in &self.moments {
            for (k, t) in [("m", m), ("v", v)] {
                entries.push(WriteEntry {
                    name: format!("{k}.{name}"),
                    shape: t.dims().to_vec(),
                    dtype: FileDtype::F32,
                });
                tensors.push(t);
            }
        }
        let step = self.step;
        write_tensors(path, config, &entries, |i, buf| {
            let vals = if i == 0 { vec![step as f32] } else { tensors[i - 1].to_vec_f32()? };
            vals.iter().for_each(|v| buf.extend_from_slice(&v.to_le_bytes()));
            Ok(())
        })
    }

    /// Reads what `save` wrote. Steps up to 2^24 are exact in the f32 `step` entry.
    pub fn load(ctx: &Context, path: &Path, hyper: Hyper) -> Result<AdamW> {
        let host = read_f32(path)?;
        let step = match host.get("step") {
            Some((_, v)) if v.len() == 1 && v[0] >= 0.0 && v[0].fract() == 0.0 => v[0] as u32,
            _ => return Err(Error::format(path, "no valid `step` entry (not an optimizer state file?)")),
        };
        let mut moments = BTreeMap::new();
        for (key, (shape, m)) in &host {
            let Some(name) = key.strip_prefix("m.") else { continue };
            let Some((vshape, v)) = host.get(&format!("v.{name}")) else {
                return Err(Error::format(path, format!("`{key}` has no matching `v.{name}`")));
            };
            if vshape != shape {
                return Err(Error::format(path, format!("`{key}` is {shape:?} but `v.{name}` is {vshape:?}")));
            }
            moments.insert(
                name.to_string(),
                (Tensor::from_f32(ctx, m, shape.clone())?, Tensor::from_f32(ctx, v, shape.clone())?),
            );
        }
        Ok(AdamW { hyper, step, moments })
    }
}

/// Rescales the gradients (each replaced by a scaled copy) so that their global L2 norm is at
/// most `max_norm` (0: no clipping); returns the norm before clipping. A non-finite norm is an error
/// naming the first non-finite gradient.
pub fn clip_grad_norm(grads: &mut [(String, Tensor)], max_norm: f32) -> Result<f32> {
    if grads.is_empty() {
        return Ok(0.0);
    }
    // One read-back for all the squared norms (a read-back per tensor is a GPU round trip each).
    let sums: Vec<Tensor> =
        grads.iter().map(|(_, g)| sum_all(&crate::ops::binary::mul(g, g)?)).collect::<Result<_>>()?;
    let refs: Vec<&Tensor> = sums.iter().collect();
    let squares = crate::ops::layout::concat(&refs, 0)?.to_vec_f32()?;
    let mut total = 0.0f64;
    for ((name, _), &sq) in grads.iter().zip(&squares) {
        if !sq.is_finite() {
            return Err(Error::invalid("clip_grad_norm", format!("gradient of `{name}` is not finite")));
        }
        total += sq as f64;
    }
    let norm = total.sqrt() as f32;
    if max_norm > 0.0 && norm > max_norm {
        let s = max_norm / norm;
        for (_, g) in grads.iter_mut() {
            *g = scale(g, s)?;
        }
    }
    Ok(norm)
}

/// Linear warm-up over `warmup` steps to `lr`, then cosine decay to `lr · min_ratio` at `total`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Schedule {
    pub lr: f32,
    pub warmup: u32,
    pub total: u32,
    pub min_ratio: f32,
}

impl Schedule {
    /// The learning rate of step `t` (1-based).
    pub fn at(&self, t: u32) -> f32 {
        if self.warmup > 0 && t <= self.warmup {
            return self.lr * t as f32 / self.warmup as f32;
        }
        let span = self.total.saturating_sub(self.warmup).max(1) as f32;
        let x = ((t.saturating_sub(self.warmup)) as f32 / span).min(1.0);
        let lo = self.lr * self.min_ratio;
        lo + (self.lr - lo) * 0.5 * (1.0 + (std::f32::consts::PI * x).cos())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_warms_up_then_decays_to_the_floor() {
        let s = Schedule { lr: 1.0, warmup: 10, total: 110, min_ratio: 0.1 };
        assert!((s.at(5) - 0.5).abs() < 1e-6);
        assert!((s.at(10) - 1.0).abs() < 1e-6);
        assert!((s.at(60) - 0.55).abs() < 1e-5, "{}", s.at(60));
        assert!((s.at(110) - 0.1).abs() < 1e-6);
        assert!((s.at(500) - 0.1).abs() < 1e-6);
    }

    #[test]
    fn decay_skips_norms_biases_and_embeddings() {
        assert!(decays("encoder.model.encoder.layer.0.attention.attention.query.weight"));
        assert!(!decays("encoder.model.encoder.layer.0.attention.attention.query.bias"));
        assert!(!decays("encoder.model.layernorm.weight"));
        assert!(!decays("transformer.pos_embed"));
        assert!(!decays("encoder.model.embeddings.cls_token"));
    }
}
