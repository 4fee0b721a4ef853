#version 460
//! variant probe_s1 S1
//! variant probe_rd READ_ONLY
//! variant probe_uni UNI
//! variant probe_uni4 UNI4
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_basic : require
#include "common.glsl"
layout(constant_id = 0) const uint WG = 64;
layout(local_size_x_id = 0) in;
layout(push_constant, scalar) uniform Push { F32Buf x; F32Buf y; uint n; } p;
void main() {
    uint i = linear_id(WG);
#if defined(S1)
    if (i < p.n) p.y.v[i] = 2.0 * p.x.v[i];
#elif defined(READ_ONLY)
    if (16*i+15 < p.n) { Vec4Buf a = Vec4Buf(p.x); vec4 s = vec4(0); for (uint k=0;k<4;k++) s += a.v[4*i+k]; if (s.x == 12345.0) p.y.v[i] = s.y; }
#elif defined(UNI)
    // each work group reads 32*WG consecutive values with uniform addresses; lane l keeps bits of its 32.
    uint g = gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x;
    uint base = g * 32u * WG; if (base + 32u * WG > p.n) return;
    uint l = gl_LocalInvocationID.x;
    uint bits = 0u;
    for (uint k = 0u; k < 32u * WG; k++) {
        float v = p.x.v[base + k];
        if ((k >> 5) == l && v < 0.0) bits |= 1u << (k & 31u);
    }
    if (bits == 12345u) p.y.v[g * WG + l] = 1.0;
#else
    uint g = gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x;
    uint base = g * 8u * WG; if (4u * (base + 8u * WG) > p.n) return;
    uint l = gl_LocalInvocationID.x;
    Vec4Buf a = Vec4Buf(p.x);
    uint bits = 0u;
    for (uint k = 0u; k < 8u * WG; k++) {
        vec4 v = a.v[base + k];
        if ((k >> 3) == l) { bits |= (v.x < 0.0 ? 1u : 0u) | (v.y < 0.0 ? 2u : 0u); }
    }
    if (bits == 12345u) p.y.v[g * WG + l] = 1.0;
#endif
}
