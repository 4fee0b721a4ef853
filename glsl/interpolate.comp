#version 460
//! variant interpolate PASS_FWD
//! variant interpolate_bwd PASS_BWD FIXED_ATOMICS
//! variant interpolate_bwd_native PASS_BWD NATIVE_FLOAT_ATOMICS
//! variant interpolate_bwd_cas PASS_BWD CAS_ATOMICS
// Attribute interpolation over a raster (nvdiffrast `interpolate`, src/render/interpolate.rs):
// out[pixel, c] = u*attr[v0, c] + v*attr[v1, c] + (1-u-v)*attr[v2, c] for the pixel's
// triangle, 0 where empty.
// bwd: d attr[v_k, c] += lambda_k * gy[pixel, c] (scatter_add into acc, when acc != 0) and
//      d bary[pixel] = (sum_c gy (a0 - a2), sum_c gy (a1 - a2), 0, 0) (when gbary != 0; zero on
//      empty pixels).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#if defined(NATIVE_FLOAT_ATOMICS)
#extension GL_EXT_shader_atomic_float : require
#endif
#if defined(FIXED_ATOMICS)
#extension GL_EXT_shader_atomic_int64 : require
#endif
#include "atomics.glsl"

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf attr;    // [V, C]
    U32Buf tris;    // [T, 3]
    U32Buf ids;     // [P] triangle + 1, 0 = empty
    Vec4Buf bary;   // [P] (u, v, z, dist)
    F32Buf out_;    // [P, C]
    F32Buf gy;      // [P, C] (bwd)
    F32Buf acc;     // [V, C] scatter target or 0 (bwd)
    Vec4Buf gbary;  // [P] or 0 (bwd)
    uint npix;
    uint channels;  // C
} p;

void main() {
    uint i = linear_id(WG);
    if (i >= p.npix) return;
    uint id = p.ids.v[i];
    uint C = p.channels;
#if defined(PASS_FWD)
    if (id == 0u) {
        for (uint c = 0u; c < C; ++c) p.out_.v[i * C + c] = 0.0;
        return;
    }
#else
    bool want_bary = uint64_t(p.gbary) != 0ul;
    if (id == 0u) {
        if (want_bary) p.gbary.v[i] = vec4(0.0);
        return;
    }
#endif
    uint t = id - 1u;
    vec4 b = p.bary.v[i];
    float w = 1.0 - b.x - b.y;
    uint v0 = p.tris.v[3 * t], v1 = p.tris.v[3 * t + 1], v2 = p.tris.v[3 * t + 2];
#if defined(PASS_FWD)
    for (uint c = 0u; c < C; ++c) {
        p.out_.v[i * C + c] = b.x * p.attr.v[v0 * C + c] + b.y * p.attr.v[v1 * C + c] + w * p.attr.v[v2 * C + c];
    }
#else
    uint64_t acc = uint64_t(p.acc);
    vec2 gb = vec2(0.0);
    for (uint c = 0u; c < C; ++c) {
        float g = p.gy.v[i * C + c];
        if (g == 0.0) continue;
        if (acc != 0ul) {
            scatter_add(acc, v0 * C + c, b.x * g);
            scatter_add(acc, v1 * C + c, b.y * g);
            scatter_add(acc, v2 * C + c, w * g);
        }
        float a2 = p.attr.v[v2 * C + c];
        gb += g * vec2(p.attr.v[v0 * C + c] - a2, p.attr.v[v1 * C + c] - a2);
    }
    if (want_bary) p.gbary.v[i] = vec4(gb, 0.0, 0.0);
#endif
}
