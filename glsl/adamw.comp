#version 460
// One AdamW step, in place (PyTorch's torch.optim.AdamW semantics):
//   p -= lr·wd·p;  m = β1·m + (1−β1)·g;  v = β2·v + (1−β2)·g²
//   p -= lr · (m / (1−β1^t)) / (sqrt(v / (1−β2^t)) + eps)
// The host passes the bias corrections c1 = 1−β1^t and c2 = 1−β2^t.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf param;
    F32Buf grad;
    F32Buf m;
    F32Buf v;
    uint n;
    float lr;
    float beta1;
    float beta2;
    float eps;
    float weight_decay;
    float c1;
    float c2;
} p;

void main() {
    uint i = linear_id(WG);
    if (i >= p.n) return;
    float g = p.grad.v[i];
    float w = p.param.v[i] * (1.0 - p.lr * p.weight_decay);
    float m = p.beta1 * p.m.v[i] + (1.0 - p.beta1) * g;
    float v = p.beta2 * p.v.v[i] + (1.0 - p.beta2) * g * g;
    p.m.v[i] = m;
    p.v.v[i] = v;
    p.param.v[i] = w - p.lr * (m / p.c1) / (sqrt(v / p.c2) + p.eps);
}
