//! One module per GLSL family (`glsl/<family>.comp`), each with its forward ops and, right
//! under them, their `Backward` rules.

pub mod adamw;
pub mod attention;
pub mod axpy;
pub mod binary;
pub mod cast;
pub mod gemm;
pub mod layer_norm;
pub mod layout;
pub mod modulate;
pub mod reduce;
pub mod scan;
pub mod scatter;
pub mod softmax;
mod strided;
pub mod unary;
