//! Kernel tests: each op against an independent f64 CPU reference, forward and backward, on
//! awkward sizes, with the Vulkan validation layer on. One module per GLSL family.

#[path = "../common/mod.rs"]
mod common;

mod axpy;
mod gemm;
mod runtime;
mod unary;
