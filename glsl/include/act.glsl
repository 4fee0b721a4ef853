// Elementwise functions and their derivatives, by code (include/codes.glsl ACT_*), shared by
// unary.comp and gemm.comp's fused epilogue. `a`, `b` are the ACT_AFFINE coefficients.
#ifndef DIMER_ACT_GLSL
#define DIMER_ACT_GLSL
#include "codes.glsl"

// Abramowitz-Stegun 7.1.26 is only 1.5e-7 accurate; this is the W. J. Cody style rational fit
// through erfc with exp, accurate to ~1.2e-7 relative in f32 (Numerical Recipes erfc).
float erf_approx(float x) {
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

// f(x). GELU is the erf form, 0.5·x·(1 + erf(x/√2)), as PyTorch's default; sqrt needs x >= 0.
float act_fwd(uint op, float x, float a, float b) {
    switch (op) {
        case ACT_RELU: return max(x, 0.0);
        case ACT_GELU: return 0.5 * x * (1.0 + erf_approx(x * INV_SQRT2));
        case ACT_SILU: return x * sigm(x);
        case ACT_SIGMOID: return sigm(x);
        case ACT_TANH: return tanh(x);
        case ACT_AFFINE: return a * x + b;
        case ACT_SQUARE: return x * x;
        case ACT_SQRT: return sqrt(x);
        default: return x;
    }
}

// f'(x).
float act_dfdx(uint op, float x, float a) {
    switch (op) {
        case ACT_RELU: return x > 0.0 ? 1.0 : 0.0;
        case ACT_GELU: return 0.5 * (1.0 + erf_approx(x * INV_SQRT2)) + x * INV_SQRT_2PI * exp(-0.5 * x * x);
        case ACT_SILU: { float s = sigm(x); return s * (1.0 + x * (1.0 - s)); }
        case ACT_SIGMOID: { float s = sigm(x); return s * (1.0 - s); }
        case ACT_TANH: { float t = tanh(x); return 1.0 - t * t; }
        case ACT_AFFINE: return a;
        case ACT_SQUARE: return 2.0 * x;
        case ACT_SQRT: return 0.5 / sqrt(x);
        default: return 1.0;
    }
}

#endif
