//! `dimer init-weights`: seeded PyTorch-default weights for tests, benchmarks and training.

use crate::model::safetensors::FileDtype;
use crate::model::{init, Config};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Model size: tiny, small, official, or a JSON file holding a config.
    #[arg(long, default_value = "tiny")]
    config: String,
    /// Random seed (same seed, same bytes).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output safetensors file (written atomically).
    #[arg(long)]
    out: PathBuf,
    /// Store F16 instead of F32.
    #[arg(long)]
    f16: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let config = Config::resolve(&a.config)?;
    let dtype = if a.f16 { FileDtype::F16 } else { FileDtype::F32 };
    let params = init::write_init(&a.out, &config, a.seed, dtype)?;
    println!(
        "wrote {} ({} config, {} tensors, {params} parameters, {dtype:?}, seed {})",
        a.out.display(),
        config.name,
        crate::model::expected_keys(&config).len(),
        a.seed
    );
    Ok(())
}
