#version 460
//! variant ssim_h PASS_H
//! variant ssim_v PASS_V
// SSIM as scikit-image structural_similarity(gaussian_weights=True, sigma=1.5,
// use_sample_covariance=False): separable 11-tap Gaussian (weights from the host, f64-normalised
// as scipy.ndimage), boundary mode 'reflect' (d c b a | a b c d).
// Planar images [C][H][W]. PASS_H filters a, b, a², b², ab along x into tmp [5][C][H][W].
// PASS_V filters tmp along y and writes the SSIM map of the cropped region (5-pixel border
// removed, as skimage's crop) into out [C][H-2R][W-2R].
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

#define R 5
layout(push_constant, scalar) uniform Push {
    F32Buf a;
    F32Buf b;
    F32Buf tmp;
    F32Buf outp;
    uint w;
    uint h;
    uint c;
    float c1;
    float c2;
    float g[2 * R + 1];
} p;

int reflect_idx(int i, int n) {
    // scipy 'reflect' for |overhang| < n
    if (i < 0) i = -i - 1;
    if (i >= n) i = 2 * n - i - 1;
    return clamp(i, 0, n - 1);
}

void main() {
    uint t = linear_id(WG);
    int W = int(p.w), H = int(p.h);
    uint plane = p.w * p.h;
#if defined(PASS_H)
    if (t >= plane * p.c) return;
    uint ch = t / plane;
    int y = int((t % plane) / p.w), x = int(t % p.w);
    uint base = ch * plane + uint(y * W);
    float s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0, s4 = 0.0;
    for (int k = -R; k <= R; ++k) {
        uint i = base + uint(reflect_idx(x + k, W));
        float wk = p.g[k + R];
        float av = p.a.v[i], bv = p.b.v[i];
        s0 += wk * av; s1 += wk * bv; s2 += wk * av * av; s3 += wk * bv * bv; s4 += wk * av * bv;
    }
    uint n = plane * p.c;
    p.tmp.v[t] = s0; p.tmp.v[n + t] = s1; p.tmp.v[2u * n + t] = s2; p.tmp.v[3u * n + t] = s3; p.tmp.v[4u * n + t] = s4;
#else
    int Wc = W - 2 * R, Hc = H - 2 * R;
    uint cplane = uint(Wc * Hc);
    if (t >= cplane * p.c) return;
    uint ch = t / cplane;
    int y = int((t % cplane) / uint(Wc)) + R, x = int(t % uint(Wc)) + R;
    uint n = plane * p.c;
    float s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0, s4 = 0.0;
    for (int k = -R; k <= R; ++k) {
        uint i = ch * plane + uint(reflect_idx(y + k, H) * W + x);
        float wk = p.g[k + R];
        s0 += wk * p.tmp.v[i]; s1 += wk * p.tmp.v[n + i]; s2 += wk * p.tmp.v[2u * n + i];
        s3 += wk * p.tmp.v[3u * n + i]; s4 += wk * p.tmp.v[4u * n + i];
    }
    float vx = s2 - s0 * s0, vy = s3 - s1 * s1, vxy = s4 - s0 * s1;
    float num = (2.0 * s0 * s1 + p.c1) * (2.0 * vxy + p.c2);
    float den = (s0 * s0 + s1 * s1 + p.c1) * (vx + vy + p.c2);
    p.outp.v[t] = num / den;
#endif
}
