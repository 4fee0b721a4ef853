#version 460
// y = a*x + b*y over n elements (gradient accumulation, SGD, scaled copies).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf x;
    F32Buf y_in;
    F32Buf y;
    uint n;
    float a;
    float b;
} p;

void main() {
    uint i = linear_id(WG);
    if (i >= p.n) return;
    p.y.v[i] = p.a * p.x.v[i] + p.b * p.y_in.v[i];
}
