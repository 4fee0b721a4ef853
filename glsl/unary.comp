#version 460
//! variant unary_fwd_f32 PASS_FWD
//! variant unary_bwd_f32 PASS_BWD
// Elementwise activations. fwd: y = f(x). bwd: dx = dy * f'(x) (reads x, not y).
// OP (push constant): 0 relu, 1 gelu (erf form), 2 silu, 3 sigmoid, 4 tanh, 5 scale (y = a*x + b),
// 6 square, 7 sqrt (x >= 0).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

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

float erf_approx(float x) {
    // Abramowitz-Stegun 7.1.26 is only 1.5e-7 accurate; use the W. J. Cody style rational fit
    // through erfc with exp, accurate to ~1.2e-7 relative in f32 (Numerical Recipes erfc).
    float z = abs(x);
    float t = 1.0 / (1.0 + 0.5 * z);
    float r = t * exp(-z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418 +
              t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587 +
              t * (-0.82215223 + t * 0.17087277)))))))));
    return x >= 0.0 ? 1.0 - r : r - 1.0;
}

const float INV_SQRT2 = 0.70710678118654752;
const float INV_SQRT_2PI = 0.39894228040143268;

float sigm(float x) { return 1.0 / (1.0 + exp(-x)); }

float f(float x) {
    switch (p.op) {
        case 0: return max(x, 0.0);
        case 1: return 0.5 * x * (1.0 + erf_approx(x * INV_SQRT2));
        case 2: return x * sigm(x);
        case 3: return sigm(x);
        case 4: return tanh(x);
        case 5: return p.a * x + p.b;
        case 6: return x * x;
        default: return sqrt(x);
    }
}

float df(float x) {
    switch (p.op) {
        case 0: return x > 0.0 ? 1.0 : 0.0;
        case 1: return 0.5 * (1.0 + erf_approx(x * INV_SQRT2)) + x * INV_SQRT_2PI * exp(-0.5 * x * x);
        case 2: { float s = sigm(x); return s * (1.0 + x * (1.0 - s)); }
        case 3: { float s = sigm(x); return s * (1.0 - s); }
        case 4: { float t = tanh(x); return 1.0 - t * t; }
        case 5: return p.a;
        case 6: return 2.0 * x;
        default: return 0.5 / sqrt(x);
    }
}

void main() {
    uint i = linear_id(WG);
    if (i >= p.n) return;
    float x = p.x.v[i];
#if defined(PASS_FWD)
    p.y.v[i] = f(x);
#else
    p.y.v[i] = p.dy.v[i] * df(x);
#endif
}
