//! dimer: a Vulkan-native implementation of DiMeR, the disentangled feed-forward mesh
//! reconstruction model. `gpu` is the only module with `unsafe` and `ash`; kernels live in
//! `glsl/` and are called through `ops`; `autodiff` records ops for reverse mode.
//!
//! Section numbers (`§4.3`) in the docs refer to `docs/architecture.md` (the model as the official
//! code implements it), and `§2.N` in `eval` to `docs/metrics.md` (the metric definitions).
#![deny(unsafe_code)]

pub mod autodiff;
pub mod batch;
pub mod cli;
pub mod error;
pub mod eval;
pub mod geometry;
#[allow(unsafe_code)]
pub mod gpu;
pub mod io;
pub mod mesh;
pub mod model;
pub mod ops;
pub mod render;
pub mod roofline;
pub mod seeded;
pub mod tensor;
pub mod train;

pub use autodiff::{Grads, Tape};
pub use error::{Error, Result};
pub use gpu::{Context, ContextOptions};
pub use tensor::{DType, Shape, Tensor};
