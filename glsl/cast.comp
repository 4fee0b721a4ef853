#version 460
//! variant cast_f32_to_f16 TO_F16
//! variant cast_f16_to_f32 TO_F32
//! variant transpose_f16 TRANSPOSE_F16
// Elementwise dtype conversion between f32 and f16 (round to nearest even; out-of-range
// values become +-inf as IEEE conversion does).
// transpose_f16: x [batch, rows, cols] f16 → y [batch, cols, rows], one element per invocation
// (n = batch·rows·cols): 16-bit moves, where the layout kernel moves 32-bit words.
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_shader_16bit_storage : require
#extension GL_EXT_shader_explicit_arithmetic_types_float16 : require
#include "common.glsl"

layout(buffer_reference, std430, buffer_reference_align = 2) buffer F16Buf { float16_t v[]; };

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    uint64_t x;
    uint64_t y;
    uint n;
    uint rows; // transpose_f16
    uint cols;
} p;

void main() {
    uint i = linear_id(WG);
    if (i >= p.n) return;
#if defined(TO_F16)
    F16Buf(p.y).v[i] = float16_t(F32Buf(p.x).v[i]);
#elif defined(TRANSPOSE_F16)
    uint rc = p.rows * p.cols;
    uint z = i / rc, e = i % rc; // output element (z, c, r)
    uint c = e / p.rows, r = e % p.rows;
    F16Buf(p.y).v[i] = F16Buf(p.x).v[z * rc + r * p.cols + c];
#else
    F32Buf(p.y).v[i] = float(F16Buf(p.x).v[i]);
#endif
}
