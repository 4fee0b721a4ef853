//! The weight set: tensors by their official state-dict name (`lrm_generator.` stripped), and
//! the key list with shapes that a config implies (§7.2). A loader checks a file against
//! `expected_keys`; the model code takes tensors with `Weights::get`.

use super::Config;
use crate::gpu::Context;
use crate::seeded::SplitMix64;
use crate::tensor::Tensor;
use crate::{Error, Result};
use std::collections::BTreeMap;

/// Every parameter name and shape of one DiMeR model (geometry or texture: the same tree).
pub fn expected_keys(c: &Config) -> Vec<(String, Vec<usize>)> {
    let mut k: Vec<(String, Vec<usize>)> = Vec::new();
    let mut add = |name: String, shape: &[usize]| k.push((name, shape.to_vec()));
    let (d, t) = (c.enc_dim, c.tf_dim);
    let e = "encoder.model";
    add(format!("{e}.embeddings.cls_token"), &[1, 1, d]);
    add(format!("{e}.embeddings.position_embeddings"), &[1, c.pos_grid * c.pos_grid + 1, d]);
    add(format!("{e}.embeddings.patch_embeddings.projection.weight"), &[d, 3, c.patch, c.patch]);
    add(format!("{e}.embeddings.patch_embeddings.projection.bias"), &[d]);
    for i in 0..c.enc_layers {
        let l = format!("{e}.encoder.layer.{i}");
        for qkv in ["query", "key", "value"] {
            add(format!("{l}.attention.attention.{qkv}.weight"), &[d, d]);
            add(format!("{l}.attention.attention.{qkv}.bias"), &[d]);
        }
        add(format!("{l}.attention.output.dense.weight"), &[d, d]);
        add(format!("{l}.attention.output.dense.bias"), &[d]);
        add(format!("{l}.intermediate.dense.weight"), &[c.enc_mlp, d]);
        add(format!("{l}.intermediate.dense.bias"), &[c.enc_mlp]);
        add(format!("{l}.output.dense.weight"), &[d, c.enc_mlp]);
        add(format!("{l}.output.dense.bias"), &[d]);
        for ln in ["layernorm_before", "layernorm_after"] {
            add(format!("{l}.{ln}.weight"), &[d]);
            add(format!("{l}.{ln}.bias"), &[d]);
        }
        add(format!("{l}.adaLN_modulation.1.weight"), &[4 * d, d]);
        add(format!("{l}.adaLN_modulation.1.bias"), &[4 * d]);
    }
    add(format!("{e}.layernorm.weight"), &[d]);
    add(format!("{e}.layernorm.bias"), &[d]);
    add("encoder.camera_embedder.0.weight".into(), &[d, c.camera_dim]);
    add("encoder.camera_embedder.0.bias".into(), &[d]);
    add("encoder.camera_embedder.2.weight".into(), &[d, d]);
    add("encoder.camera_embedder.2.bias".into(), &[d]);
    add("transformer.pos_embed".into(), &[1, c.triplane_tokens(), t]);
    for j in 0..c.tf_layers {
        let l = format!("transformer.layers.{j}");
        for n in ["norm1", "norm2", "norm3"] {
            add(format!("{l}.{n}.weight"), &[t]);
            add(format!("{l}.{n}.bias"), &[t]);
        }
        add(format!("{l}.cross_attn.q_proj_weight"), &[t, t]);
        add(format!("{l}.cross_attn.k_proj_weight"), &[t, d]);
        add(format!("{l}.cross_attn.v_proj_weight"), &[t, d]);
        add(format!("{l}.cross_attn.out_proj.weight"), &[t, t]);
        add(format!("{l}.self_attn.in_proj_weight"), &[3 * t, t]);
        add(format!("{l}.self_attn.out_proj.weight"), &[t, t]);
        add(format!("{l}.mlp.0.weight"), &[c.tf_mlp, t]);
        add(format!("{l}.mlp.0.bias"), &[c.tf_mlp]);
        add(format!("{l}.mlp.3.weight"), &[t, c.tf_mlp]);
        add(format!("{l}.mlp.3.bias"), &[t]);
    }
    add("transformer.norm.weight".into(), &[t]);
    add("transformer.norm.bias".into(), &[t]);
    add("transformer.deconv.weight".into(), &[t, c.triplane_dim, 2, 2]);
    add("transformer.deconv.bias".into(), &[c.triplane_dim]);
    for (head, out) in [("net_sdf", 1usize), ("net_rgb", 3), ("net_material", 2)] {
        let h = c.mlp_hidden;
        let p = format!("synthesizer.decoder.{head}");
        add(format!("{p}.0.weight"), &[h, 3 * c.triplane_dim]);
        add(format!("{p}.0.bias"), &[h]);
        add(format!("{p}.2.weight"), &[h, h]);
        add(format!("{p}.2.bias"), &[h]);
        add(format!("{p}.4.weight"), &[h, h]);
        add(format!("{p}.4.bias"), &[h]);
        add(format!("{p}.6.weight"), &[out, h]);
        add(format!("{p}.6.bias"), &[out]);
    }
    k
}

/// A model's tensors on the device, by official name, with the config they belong to.
pub struct Weights {
    pub config: Config,
    tensors: BTreeMap<String, Tensor>,
}

impl Weights {
    /// Wraps tensors after checking them against `expected_keys(config)`: every name present,
    /// nothing unexpected, every shape right. The error lists all problems at once.
    pub fn new(config: Config, tensors: BTreeMap<String, Tensor>, source: &str) -> Result<Weights> {
        let expected = expected_keys(&config);
        let mut problems = Vec::new();
        for (name, shape) in &expected {
            match tensors.get(name) {
                None => problems.push(format!("missing `{name}` {shape:?}")),
                Some(t) if t.dims() != &shape[..] => {
                    problems.push(format!("`{name}` has shape {:?}, expected {shape:?}", t.dims()))
                }
                Some(_) => {}
            }
        }
        let known: std::collections::HashSet<&str> = expected.iter().map(|(n, _)| n.as_str()).collect();
        for name in tensors.keys() {
            if !known.contains(name.as_str()) {
                problems.push(format!("unexpected `{name}`"));
            }
        }
        if !problems.is_empty() {
            return Err(Error::format(
                source,
                format!(
                    "weights do not match the `{}` config ({} problems):\n  {}",
                    config.name,
                    problems.len(),
                    problems.join("\n  ")
                ),
            ));
        }
        Ok(Weights { config, tensors })
    }

    /// Seeded random weights with small normal values (N(0, 0.02²), LayerNorm weights 1, biases
    /// 0): enough for shape and parity tests. PyTorch-default initialisation lives in the
    /// `init-weights` code.
    pub fn random(ctx: &Context, config: Config, seed: u64) -> Result<Weights> {
        // One SplitMix64 stream, two draws per normal value (Box–Muller); `skip` puts each
        // thread's part at its place in the stream, so the tensors fill in parallel with the
        // values a sequential pass would draw.
        let s0 = seed.wrapping_mul(0x9E3779B97F4A7C15) ^ 0xD1B54A32D192ED03;
        let normal = |g: &mut SplitMix64| {
            let (u1, u2) = (g.uniform().max(1e-300), g.uniform());
            ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos() * 0.02) as f32
        };
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(16);
        let mut tensors = BTreeMap::new();
        let mut drawn = 0u64; // normal values drawn before this tensor
        for (name, shape) in expected_keys(&config) {
            let n: usize = shape.iter().product();
            let is_norm = name.contains("norm") && !name.contains("proj");
            let data: Vec<f32> = if name.ends_with(".bias") {
                vec![0.0; n]
            } else if is_norm && name.ends_with(".weight") {
                vec![1.0; n]
            } else {
                let mut v = vec![0f32; n];
                let per = n.div_ceil(threads).max(1 << 14);
                let first = drawn;
                std::thread::scope(|sc| {
                    for (c, part) in v.chunks_mut(per).enumerate() {
                        let normal = &normal;
                        sc.spawn(move || {
                            let mut g = SplitMix64::new(s0);
                            g.skip(2 * (first + (c * per) as u64));
                            part.iter_mut().for_each(|x| *x = normal(&mut g));
                        });
                    }
                });
                drawn += n as u64;
                v
            };
            tensors.insert(name, Tensor::from_f32(ctx, &data, shape)?);
        }
        Weights::new(config, tensors, "<random>")
    }

    /// Replaces the tensor called `name` by one of the same shape (f32), e.g. an initial value
    /// chosen from the data (`dimer train --sdf-bias`).
    pub fn replace(&mut self, name: &str, values: &[f32]) -> Result<()> {
        let old = self.get(name)?;
        if old.numel() != values.len() {
            return Err(Error::invalid(
                "weights",
                format!("`{name}` has {} values, {} given", old.numel(), values.len()),
            ));
        }
        let t = Tensor::from_f32(old.ctx(), values, old.dims().to_vec())?;
        self.tensors.insert(name.to_string(), t);
        Ok(())
    }

    /// The tensor called `name`, or an error naming it.
    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.tensors.get(name).ok_or_else(|| Error::invalid("weights", format!("no tensor `{name}`")))
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(|s| s.as_str())
    }

    pub fn iter(&self) -> impl Iterator<Item = (&str, &Tensor)> {
        self.tensors.iter().map(|(k, v)| (k.as_str(), v))
    }

    /// The f16 fast path: every 2-D projection matrix the transformer GEMMs read (`linear`) is
    /// stored as f16, so those GEMMs run with f16 operands and f32 accumulation; LayerNorm and
    /// embedding parameters, biases, the ConvTranspose and the triplane MLP heads (read by the
    /// fused shader) stay f32. Forward only.
    pub fn with_f16_projections(&self) -> Result<Weights> {
        let mut tensors = BTreeMap::new();
        for (name, t) in &self.tensors {
            let projection =
                super::safetensors::is_f16_projection(name, t.dims()) && t.dtype() == crate::tensor::DType::F32;
            let t = if projection { crate::ops::cast::to_f16(&t.detach())? } else { t.clone() };
            tensors.insert(name.clone(), t);
        }
        Ok(Weights { config: self.config.clone(), tensors })
    }

    /// Total parameter count.
    pub fn num_params(&self) -> usize {
        self.tensors.values().map(|t| t.numel()).sum()
    }
}

/// The geometry model this checkout ships: `DIMER_MODEL` when set, else
/// `assets/models/dimer-mini-geometry-v0.safetensors` of the source tree the binary was built
/// from. Its quality is in assets/models/README.md (on real scans it is still worse than the
/// visual hull), so callers say which file they use.
pub fn shipped_model() -> Result<std::path::PathBuf> {
    const OP: &str = "shipped_model";
    if let Some(p) = std::env::var_os("DIMER_MODEL") {
        let p = std::path::PathBuf::from(p);
        if !p.is_file() {
            return Err(Error::invalid(OP, format!("DIMER_MODEL={}: no such file", p.display())));
        }
        return Ok(p);
    }
    let p = std::path::PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/assets/models/dimer-mini-geometry-v0.safetensors"
    ));
    if !p.is_file() {
        return Err(Error::invalid(
            OP,
            format!(
                "no --weights given and the shipped model {} is missing (set DIMER_MODEL or pass --weights)",
                p.display()
            ),
        ));
    }
    Ok(p)
}

/// The line callers print when they fall back to [`shipped_model`].
pub fn shipped_model_caveat(path: &std::path::Path) -> String {
    format!(
        "using the shipped geometry model {} (mini, v0: see assets/models/README.md for how good it is; \
         on real scans it is still worse than the visual hull)",
        path.display()
    )
}

/// Weights from a spec: `random:CONFIG[:SEED]` (seeded `Weights::random` of the config named
/// tiny, small or official; seed 0 by default) or a safetensors file, checked name by name
/// against its config and loaded as f32. `config` (a name or a JSON file, `Config::resolve`)
/// is needed for files without `dimer_config` metadata and must agree with it otherwise.
pub fn load_weights(ctx: &Context, spec: &str, config: Option<&str>) -> Result<Weights> {
    load_weights_as(ctx, spec, config, super::LoadDtype::F32)
}

/// [`load_weights`] with the storage of a file's tensors chosen by `dtype`
/// (`LoadDtype::F16Projections`: the f16 fast path without an f32 copy of the projections;
/// random weights are made in f32 and converted).
pub fn load_weights_as(ctx: &Context, spec: &str, config: Option<&str>, dtype: super::LoadDtype) -> Result<Weights> {
    const OP: &str = "load_weights";
    if let Some(rest) = spec.strip_prefix("random:") {
        let mut it = rest.split(':');
        let name = it.next().unwrap_or("");
        let config = Config::by_name(name).ok_or_else(|| {
            Error::invalid(OP, format!("weights `{spec}`: unknown config `{name}` (tiny, small or official)"))
        })?;
        let seed = match it.next() {
            None => 0,
            Some(s) => {
                s.parse().map_err(|_| Error::invalid(OP, format!("weights `{spec}`: seed `{s}` is not an integer")))?
            }
        };
        if it.next().is_some() {
            return Err(Error::invalid(OP, format!("weights `{spec}`: expected random:CONFIG[:SEED]")));
        }
        let w = Weights::random(ctx, config, seed)?;
        return match dtype {
            super::LoadDtype::F16Projections => w.with_f16_projections(),
            super::LoadDtype::F16 => Err(Error::invalid(
                OP,
                format!("weights `{spec}`: random weights are made in f32 (or with f16 projections), not all-f16"),
            )),
            super::LoadDtype::Keep | super::LoadDtype::F32 => Ok(w),
        };
    }
    let config = config.map(Config::resolve).transpose()?;
    let opts = super::LoadOptions { dtype, config };
    super::load(ctx, spec, &opts)
}
