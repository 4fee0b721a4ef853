#version 460
//! variant conv2d_f32 CONV
//! variant maxpool2d_f32 POOL
//! variant lpips_head_f32 HEAD
// Small CNN kernels for LPIPS (src/eval/lpips.rs), one image, channel-major [C][H][W] f32.
// CONV: direct convolution, square kernel k, stride, zero padding, weights [OC][IC][k][k], bias
//       [OC], optional fused ReLU. Each invocation computes 4 consecutive output channels of one
//       output pixel (the input values are loaded once for the 4).
// POOL: max-pool k×k, stride s, no padding (floor), as torch MaxPool2d / flax max_pool VALID.
// HEAD: the LPIPS layer term per pixel: Σ_c w_c (a_c/(‖a‖+1e-10) − b_c/(‖b‖+1e-10))².
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(constant_id = 0) const uint WG = 64;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf x;     // HEAD: features a
    F32Buf wt;    // HEAD: features b
    F32Buf bias;  // HEAD: linear weights [C]
    F32Buf y;
    uint ic;      // input channels (HEAD: channels)
    uint ih;
    uint iw;
    uint oc;
    uint oh;
    uint ow;
    uint k;
    uint stride;
    uint pad;
    uint relu;
} p;

void main() {
    uint t = linear_id(WG);
#if defined(CONV)
    uint opix = p.oh * p.ow;
    uint groups = (p.oc + 3u) / 4u;
    if (t >= groups * opix) return;
    uint o0 = (t / opix) * 4u;
    uint pix = t % opix;
    int oy = int(pix / p.ow), ox = int(pix % p.ow);
    int iy0 = oy * int(p.stride) - int(p.pad), ix0 = ox * int(p.stride) - int(p.pad);
    int K = int(p.k);
    uint ksz = p.k * p.k;
    uint wstride = p.ic * ksz;         // one output channel's weights
    uint o1 = min(o0 + 1u, p.oc - 1u), o2 = min(o0 + 2u, p.oc - 1u), o3 = min(o0 + 3u, p.oc - 1u);
    vec4 acc = vec4(0.0);
    int ky0 = max(0, -iy0), ky1 = min(K, int(p.ih) - iy0);
    int kx0 = max(0, -ix0), kx1 = min(K, int(p.iw) - ix0);
    for (uint c = 0u; c < p.ic; ++c) {
        uint xb = c * p.ih * p.iw;
        uint wb = c * ksz;
        for (int ky = ky0; ky < ky1; ++ky) {
            uint xr = xb + uint(iy0 + ky) * p.iw;
            uint wr = wb + uint(ky * K);
            for (int kx = kx0; kx < kx1; ++kx) {
                float v = p.x.v[xr + uint(ix0 + kx)];
                uint wi = wr + uint(kx);
                acc += v * vec4(p.wt.v[o0 * wstride + wi], p.wt.v[o1 * wstride + wi],
                                p.wt.v[o2 * wstride + wi], p.wt.v[o3 * wstride + wi]);
            }
        }
    }
    for (uint j = 0u; j < 4u; ++j) {
        uint o = o0 + j;
        if (o >= p.oc) break;
        float r = acc[j] + p.bias.v[o];
        if (p.relu != 0u) r = max(r, 0.0);
        p.y.v[o * opix + pix] = r;
    }
#elif defined(POOL)
    uint opix = p.oh * p.ow;
    if (t >= p.ic * opix) return;
    uint c = t / opix, pix = t % opix;
    uint oy = pix / p.ow, ox = pix % p.ow;
    float m = -1.0 / 0.0;
    for (uint ky = 0u; ky < p.k; ++ky)
        for (uint kx = 0u; kx < p.k; ++kx)
            m = max(m, p.x.v[c * p.ih * p.iw + (oy * p.stride + ky) * p.iw + ox * p.stride + kx]);
    p.y.v[t] = m;
#else
    uint npix = p.ih * p.iw;
    if (t >= npix) return;
    float na = 0.0, nb = 0.0;
    for (uint c = 0u; c < p.ic; ++c) {
        float a = p.x.v[c * npix + t], b = p.wt.v[c * npix + t];
        na += a * a; nb += b * b;
    }
    float ia = 1.0 / (sqrt(na) + 1e-10), ib = 1.0 / (sqrt(nb) + 1e-10);
    float s = 0.0;
    for (uint c = 0u; c < p.ic; ++c) {
        float d = p.x.v[c * npix + t] * ia - p.wt.v[c * npix + t] * ib;
        s += p.bias.v[c] * d * d;
    }
    p.y.v[t] = s;
#endif
}
