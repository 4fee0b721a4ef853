#version 460
//! variant probe_s1 S1
//! variant probe_rd READ_ONLY
//! variant probe_u64 U64
//! variant probe_u64v2 U64V2
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_basic : require
#include "common.glsl"
layout(buffer_reference, std430, buffer_reference_align = 8) buffer U64Buf { uint64_t v[]; };
layout(buffer_reference, std430, buffer_reference_align = 16) buffer U64V2Buf { u64vec2 v[]; };
layout(constant_id = 0) const uint WG = 64;
layout(local_size_x_id = 0) in;
layout(push_constant, scalar) uniform Push { F32Buf x; F32Buf y; uint n; } p;
void main() {
    uint i = linear_id(WG);
#if defined(S1)
    if (i < p.n) p.y.v[i] = 2.0 * p.x.v[i];
#elif defined(READ_ONLY)
    if (16*i+15 < p.n) { Vec4Buf a = Vec4Buf(p.x); vec4 s = vec4(0); for (uint k=0;k<4;k++) s += a.v[4*i+k]; if (s.x == 12345.0) p.y.v[i] = s.y; }
#elif defined(U64)
    if (16*i+15 < p.n) { U64Buf a = U64Buf(p.x); uint s = 0u; for (uint k=0;k<8;k++) { uint64_t v = a.v[8*i+k]; s += uint(v) + uint(v >> 32); } if (s == 12345u) p.y.v[i] = 1.0; }
#else
    if (16*i+15 < p.n) { U64V2Buf a = U64V2Buf(p.x); uint s = 0u; for (uint k=0;k<4;k++) { u64vec2 v = a.v[4*i+k]; s += uint(v.x) + uint(v.y >> 32); } if (s == 12345u) p.y.v[i] = 1.0; }
#endif
}
