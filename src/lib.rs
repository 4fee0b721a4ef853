//! dimer: a Vulkan-native implementation of DiMeR, the disentangled feed-forward mesh
//! reconstruction model. `gpu` is the only module with `unsafe` and `ash`; kernels live in
//! `glsl/` and are called through `ops`; `autodiff` records ops for reverse mode.
#![deny(unsafe_code)]

pub mod autodiff;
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
pub mod seeded;
pub mod tensor;

pub use autodiff::{Grads, Tape};
pub use error::{Error, Result};
pub use gpu::{Context, ContextOptions};
pub use tensor::{DType, Shape, Tensor};
