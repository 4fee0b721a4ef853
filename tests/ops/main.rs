//! Kernel tests: each op against an independent f64 CPU reference, forward and backward, on
//! awkward sizes, with the Vulkan validation layer on. One module per GLSL family.

#[path = "../common/mod.rs"]
mod common;

mod adamw;
mod attention;
mod axpy;
mod binary;
mod gemm;
mod layer_norm;
mod layout;
mod modulate;
mod reduce;
mod roofline;
mod runtime;
mod softmax;
mod train;
mod unary;
