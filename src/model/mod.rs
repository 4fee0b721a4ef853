//! The DiMeR networks: configuration, the weight set and its official key list
//! (../shared/design/dimer-architecture.md §2, §7).

pub mod checkpoint;
pub mod config;
pub mod init;
pub mod weights;

pub use config::Config;
pub use checkpoint::{check_header, load, save, LoadDtype, LoadOptions, SaveDtype};
pub use weights::{expected_keys, Weights};
