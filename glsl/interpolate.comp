#version 460
// Attribute interpolation over a raster (nvdiffrast `interpolate`): out[pixel, c] =
// u*attr[v0, c] + v*attr[v1, c] + (1-u-v)*attr[v2, c] for the pixel's triangle, 0 where empty.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf attr;    // [V, C]
    U32Buf tris;    // [T, 3]
    U32Buf ids;     // [P] triangle + 1, 0 = empty
    Vec4Buf bary;   // [P] (u, v, z, dist)
    F32Buf out_;    // [P, C]
    uint npix;
    uint channels;  // C
} p;

void main() {
    uint i = linear_id(WG);
    if (i >= p.npix) return;
    uint id = p.ids.v[i];
    if (id == 0u) {
        for (uint c = 0u; c < p.channels; ++c) p.out_.v[i * p.channels + c] = 0.0;
        return;
    }
    uint t = id - 1u;
    vec4 b = p.bary.v[i];
    float w = 1.0 - b.x - b.y;
    uint v0 = p.tris.v[3 * t], v1 = p.tris.v[3 * t + 1], v2 = p.tris.v[3 * t + 2];
    for (uint c = 0u; c < p.channels; ++c) {
        p.out_.v[i * p.channels + c] = b.x * p.attr.v[v0 * p.channels + c] + b.y * p.attr.v[v1 * p.channels + c] + w * p.attr.v[v2 * p.channels + c];
    }
}
