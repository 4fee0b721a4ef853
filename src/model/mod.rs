//! The DiMeR networks: configuration, the weight set and its official key list
//! (docs/architecture.md §2, §7).

pub mod config;
pub mod heads;
pub mod infer;
pub mod init;
pub mod preprocess;
pub mod safetensors;
pub mod triplane;
pub mod vit;
pub mod weights;

pub use self::safetensors::{check_header, load, save, FileDtype, LoadDtype, LoadOptions, SaveDtype};
pub use config::Config;
pub use weights::{expected_keys, load_weights, load_weights_as, shipped_model, shipped_model_caveat, Weights};
