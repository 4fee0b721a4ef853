//! The DiMeR networks: configuration, the weight set and its official key list
//! (../shared/design/dimer-architecture.md §2, §7).

pub mod config;
pub mod weights;

pub use config::Config;
pub use weights::{expected_keys, Weights};
pub mod heads;
pub mod pipeline;
pub mod triplane;
pub mod vit;
