#version 460
//! variant unary_fwd_f32 PASS_FWD
//! variant unary_bwd_f32 PASS_BWD
// Elementwise activations (src/ops/unary.rs). fwd: y = f(x). bwd: dx = dy * f'(x) (reads x,
// not y). `op` is an ACT_* code of include/codes.glsl; the functions are include/act.glsl.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "act.glsl"

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf x;
    F32Buf dy;   // bwd only
    F32Buf y;    // fwd: y; bwd: dx
    uint n;
    uint op;
    float a;
    float b;
} p;

void main() {
    uint i = linear_id(WG);
    if (i >= p.n) return;
    float x = p.x.v[i];
#if defined(PASS_FWD)
    p.y.v[i] = act_fwd(p.op, x, p.a, p.b);
#else
    p.y.v[i] = p.dy.v[i] * act_dfdx(p.op, x, p.a);
#endif
}
