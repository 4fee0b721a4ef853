// Operation codes shared by the shaders and the Rust side: build.rs reads every
// `#define NAME VALUEu` line below into `dimer::gpu::codes::NAME` (u32), so the host and the
// kernels take their codes from this one table. One value per line, unsigned, nothing else.
#ifndef DIMER_CODES_GLSL
#define DIMER_CODES_GLSL

// Uniform windows (include/window.glsl): slots of binding 0 in set 0 and floats per window.
#define WINDOW_SLOTS 15u
#define WINDOW_FLOATS 16384u
// Uniform texel buffers (RGBA32F views of whole buffers): slots of binding 1 in set 0.
#define TEXEL_SLOTS 2u
// gemm_window.comp's `mode`, for K split into chunks: write C = act(alpha·AB + bias); the first
// chunk's C = alpha·AB; a middle chunk's C += alpha·AB; the last chunk's C = act(C + alpha·AB + bias).
#define GEMM_WRITE 0u
#define GEMM_FIRST 1u
#define GEMM_ADD 2u
#define GEMM_LAST 3u

// Elementwise functions (include/act.glsl): unary.comp's `op`, gemm.comp's fused `act`.
#define ACT_IDENTITY 0u
#define ACT_RELU 1u
#define ACT_GELU 2u
#define ACT_SILU 3u
#define ACT_SIGMOID 4u
#define ACT_TANH 5u
#define ACT_AFFINE 6u
#define ACT_SQUARE 7u
#define ACT_SQRT 8u

// binary.comp's `op` (the scalar forms take `s` for the second operand).
#define BIN_ADD 0u
#define BIN_SUB 1u
#define BIN_MUL 2u
#define BIN_DIV 3u
#define BIN_ADD_SCALAR 4u
#define BIN_MUL_SCALAR 5u

// reduce.comp's `op` in the segment pass; the column pass and the backward have their own.
#define SEG_SUM 0u
#define SEG_MAX 1u
#define SEG_SQDIFF 2u
#define COLS_SUM 0u
#define COLS_SUM_PRODUCT 1u
#define RBWD_BROADCAST 0u
#define RBWD_ARGMAX 1u
#define RBWD_SQDIFF 2u

// triplane_mlp.comp's output `transform`.
#define HEAD_RAW 0u
#define HEAD_RGB 1u
#define HEAD_MATERIAL 2u

#endif
