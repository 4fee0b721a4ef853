#version 460
//! variant softmax_fwd PASS_FWD
//! variant softmax_bwd PASS_BWD
// Softmax over the last dimension of a [rows, cols] tensor, one work group per row (rows spill
// into gl_WorkGroupID.y past 65535). Work-group size WG is a power of two.
// fwd: y = exp(x - max) / Σ exp(x - max).
// bwd: dx = y · (dy - Σ dy·y).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf x;    // fwd: x; bwd: y
    F32Buf dy;   // bwd only
    F32Buf y;    // fwd: y; bwd: dx
    uint rows;
    uint cols;
} p;

shared float red[256];

// Tree reductions over the work group; every invocation gets the result.
float wg_sum(float v) {
    uint t = gl_LocalInvocationID.x;
    red[t] = v;
    barrier();
    for (uint h = WG / 2; h > 0; h >>= 1) {
        if (t < h) red[t] += red[t + h];
        barrier();
    }
    float r = red[0];
    barrier();
    return r;
}

float wg_max(float v) {
    uint t = gl_LocalInvocationID.x;
    red[t] = v;
    barrier();
    for (uint h = WG / 2; h > 0; h >>= 1) {
        if (t < h) red[t] = max(red[t], red[t + h]);
        barrier();
    }
    float r = red[0];
    barrier();
    return r;
}

void main() {
    uint row = gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x;
    if (row >= p.rows) return; // uniform over the work group
    uint t = gl_LocalInvocationID.x;
    uint base = row * p.cols;
#if defined(PASS_FWD)
    float m = -1.0 / 0.0;
    for (uint j = t; j < p.cols; j += WG) m = max(m, p.x.v[base + j]);
    m = wg_max(m);
    float s = 0.0;
    for (uint j = t; j < p.cols; j += WG) s += exp(p.x.v[base + j] - m);
    s = wg_sum(s);
    float inv = 1.0 / s;
    for (uint j = t; j < p.cols; j += WG) p.y.v[base + j] = exp(p.x.v[base + j] - m) * inv;
#else
    float s = 0.0;
    for (uint j = t; j < p.cols; j += WG) s += p.dy.v[base + j] * p.x.v[base + j];
    s = wg_sum(s);
    for (uint j = t; j < p.cols; j += WG) p.y.v[base + j] = p.x.v[base + j] * (p.dy.v[base + j] - s);
#endif
}
