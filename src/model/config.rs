//! Model sizes. `official` is DiMeR's (`DiMeR_default.yaml`, §7.3); `small` and `tiny` keep the
//! structure with smaller widths, depths and resolutions for lavapipe and tests. The config
//! travels with the weights (safetensors metadata key `dimer_config`, JSON).

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Config {
    pub name: String,
    /// Input image side (512 official); must be a multiple of `patch`.
    pub input_res: usize,
    pub patch: usize,
    /// Side of the pretrained position-embedding grid (14 for DINO ViT-B/16 at 224²).
    pub pos_grid: usize,
    pub enc_dim: usize,
    pub enc_layers: usize,
    pub enc_heads: usize,
    pub enc_mlp: usize,
    /// LayerNorm eps in the encoder (1e-12, HF ViT).
    pub enc_eps: f32,
    pub camera_dim: usize,
    pub tf_dim: usize,
    pub tf_layers: usize,
    pub tf_heads: usize,
    pub tf_mlp: usize,
    /// Triplane token grid side (32 official); planes come out at twice this (ConvTranspose 2×2/s2).
    pub triplane_low_res: usize,
    pub triplane_dim: usize,
    pub mlp_hidden: usize,
    /// Cubes per side of the extraction grid (192 official) and its extent (2.1 → [-1.05, 1.05]).
    pub grid_res: usize,
    pub grid_scale: f32,
}

impl Config {
    pub fn official() -> Config {
        Config {
            name: "official".into(),
            input_res: 512,
            patch: 16,
            pos_grid: 14,
            enc_dim: 768,
            enc_layers: 12,
            enc_heads: 12,
            enc_mlp: 3072,
            enc_eps: 1e-12,
            camera_dim: 16,
            tf_dim: 1024,
            tf_layers: 16,
            tf_heads: 16,
            tf_mlp: 4096,
            triplane_low_res: 32,
            triplane_dim: 80,
            mlp_hidden: 64,
            grid_res: 192,
            grid_scale: 2.1,
        }
    }

    /// A quarter-width model at 128² input, for lavapipe runs of the whole pipeline.
    pub fn small() -> Config {
        Config {
            name: "small".into(),
            input_res: 128,
            patch: 16,
            pos_grid: 14,
            enc_dim: 192,
            enc_layers: 4,
            enc_heads: 3,
            enc_mlp: 768,
            enc_eps: 1e-12,
            camera_dim: 16,
            tf_dim: 256,
            tf_layers: 4,
            tf_heads: 4,
            tf_mlp: 1024,
            triplane_low_res: 16,
            triplane_dim: 32,
            mlp_hidden: 32,
            grid_res: 64,
            grid_scale: 2.1,
        }
    }

    /// The smallest model with every structural feature (for tests and parity checks).
    pub fn tiny() -> Config {
        Config {
            name: "tiny".into(),
            input_res: 64,
            patch: 16,
            pos_grid: 3,
            enc_dim: 32,
            enc_layers: 2,
            enc_heads: 2,
            enc_mlp: 64,
            enc_eps: 1e-12,
            camera_dim: 16,
            tf_dim: 48,
            tf_layers: 2,
            tf_heads: 4,
            tf_mlp: 192,
            triplane_low_res: 4,
            triplane_dim: 8,
            mlp_hidden: 16,
            grid_res: 32,
            grid_scale: 2.1,
        }
    }

    /// A config by name (tiny, small, official) or from a JSON file holding one.
    pub fn resolve(spec: &str) -> crate::Result<Config> {
        if let Some(c) = Config::by_name(spec) {
            return Ok(c);
        }
        let path = std::path::Path::new(spec);
        if path.is_file() {
            let text = std::fs::read_to_string(path).map_err(|e| crate::Error::io(path, e))?;
            return serde_json::from_str(&text)
                .map_err(|e| crate::Error::format(path, format!("not a model config: {e}")));
        }
        Err(crate::Error::invalid(
            "config",
            format!("unknown config `{spec}`: use tiny, small, official or a JSON config file"),
        ))
    }

    pub fn by_name(name: &str) -> Option<Config> {
        match name {
            "official" => Some(Self::official()),
            "small" => Some(Self::small()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// Patches per side of the input (32 official).
    pub fn patches_per_side(&self) -> usize {
        self.input_res / self.patch
    }
    /// Tokens per view, CLS included (1025 official).
    pub fn tokens_per_view(&self) -> usize {
        self.patches_per_side().pow(2) + 1
    }
    /// Learned triplane queries (3·32² = 3072 official).
    pub fn triplane_tokens(&self) -> usize {
        3 * self.triplane_low_res.pow(2)
    }
    /// Plane side after the 2×2 transposed convolution (64 official).
    pub fn plane_res(&self) -> usize {
        2 * self.triplane_low_res
    }
}
