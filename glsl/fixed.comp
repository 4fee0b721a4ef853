#version 460
// 64-bit fixed-point accumulator (include/atomics.glsl, 2^32 scale) → f32, one element per
// invocation (src/ops/scatter.rs).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "atomics.glsl"

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf src;   // [n] u64
    F32Buf dst;   // [n] f32
    uint n;
} p;

void main() {
    uint i = linear_id(WG);
    if (i >= p.n) return;
    p.dst.v[i] = fixed_to_f32(U64Buf(uint64_t(p.src)).v[i]);
}
