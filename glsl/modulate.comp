#version 460
//! variant modulate_fwd PASS_FWD
//! variant modulate_bwd PASS_BWD
// adaLN modulate, elementwise over x [B, N, C] with scale, shift [B, C] broadcast over N.
// fwd: y = x·(1 + scale) + shift.  bwd: dx = dy·(1 + scale) (x holds dy; shift unused).
// dscale and dshift are column sums over N, done by reduce_cols.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf x;      // fwd: x; bwd: dy
    F32Buf scale;
    F32Buf shift;  // fwd only
    F32Buf y;      // fwd: y; bwd: dx
    uint n;        // B·N·C
    uint nc;       // N·C
    uint cols;     // C
} p;

void main() {
    uint i = linear_id(WG);
    if (i >= p.n) return;
    uint bc = (i / p.nc) * p.cols + i % p.cols;
#if defined(PASS_FWD)
    p.y.v[i] = p.x.v[i] * (1.0 + p.scale.v[bc]) + p.shift.v[bc];
#else
    p.y.v[i] = p.x.v[i] * (1.0 + p.scale.v[bc]);
#endif
}
