#version 460
//! variant conv2d_f32 CONV
//! variant conv2d_bwd_f32 CONV_BWD
//! variant maxpool2d_f32 POOL
//! variant maxpool2d_bwd_f32 POOL_BWD
//! variant lpips_head_f32 HEAD
//! variant lpips_head_bwd_f32 HEAD_BWD
//! variant lpips_prep_f32 PREP
//! variant lpips_prep_bwd_f32 PREP_BWD
// Small CNN kernels for LPIPS (src/eval/lpips.rs, backward in src/eval/lpips/loss.rs), one
// image, channel-major [C][H][W] f32. Every backward pass gathers (one invocation owns the
// gradient elements it writes, summed in a fixed order): no atomics, bit-identical reruns.
// CONV: direct convolution, square kernel k, stride, zero padding, weights [OC][IC][k][k], bias
//       [OC], optional fused ReLU. Each invocation computes 4 consecutive output channels of one
//       output pixel (the input values are loaded once for the 4).
// CONV_BWD: dx [IC][IH][IW] = Σ_{o,ky,kx} w[o][c][ky][kx]·gz[o][oy][ox] over the outputs whose
//       window covers the input pixel, gz = dy masked by the fused ReLU (y > 0, y the forward
//       output; no mask when relu = 0). 4 consecutive input channels of one pixel per invocation.
// POOL: max-pool k×k, stride s, no padding (floor), as torch MaxPool2d / flax max_pool VALID.
// POOL_BWD: dx[c][iy][ix] = Σ dy over the windows whose argmax is this element; the argmax is the
//       first element (row-major in the window) equal to the forward output y, torch's rule.
// HEAD: the LPIPS layer term per pixel: Σ_c w_c (a_c/(‖a‖+1e-10) − b_c/(‖b‖+1e-10))².
// HEAD_BWD: dx = scale·∂HEAD/∂a + dy (dy optional: the gradient reaching a from deeper layers).
//       With u = a/(n+ε), n = ‖a‖, r_c = 2w_c(u_c − v_c): ∂/∂a_j = r_j/(n+ε) − a_j·(r·a)/(n(n+ε)²)
//       (the second term is dropped at n = 0, its limit).
// PREP: x [H][W][3] in [0,1] → y [3][H][W] = ((2x − 1) − shift)/scale (the LPIPS input layer).
// PREP_BWD: dx [H][W][3] = dy[c][h][w]·2/scale_c·g, g = x[0] (the loss's upstream gradient).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(constant_id = 0) const uint WG = 64;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf x;     // HEAD*: features a; PREP_BWD: upstream gradient [1]
    F32Buf wt;    // HEAD*: features b
    F32Buf bias;  // HEAD*: linear weights [C]
    F32Buf y;     // forward output (CONV_BWD: the ReLU mask; POOL_BWD: the maxima)
    F32Buf dy;    // gradient at the forward output (HEAD_BWD: optional addend, 0 = none)
    F32Buf dx;    // gradient at the forward input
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
    float scale;  // HEAD_BWD: 1 / pixels (the spatial mean)
} p;

const float SHIFT[3] = float[3](-0.030, -0.088, -0.188);
const float SCALE[3] = float[3](0.458, 0.448, 0.450);

// The first output index o ≥ 0 with o·s ≤ i + pad ≤ o·s + k − 1, and one past the last (< n).
ivec2 covering(int i, int pad, int k, int s, int n) {
    int q = i + pad;
    int lo = q - k + 1 <= 0 ? 0 : (q - k + s) / s;  // ceil((q − k + 1)/s), at least 0
    int hi = min(n, q / s + 1);
    return ivec2(lo, hi);
}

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
#elif defined(CONV_BWD)
    uint ipix = p.ih * p.iw;
    uint groups = (p.ic + 3u) / 4u;
    if (t >= groups * ipix) return;
    uint c0 = (t / ipix) * 4u;
    uint pix = t % ipix;
    int iy = int(pix / p.iw), ix = int(pix % p.iw);
    int K = int(p.k), S = int(p.stride), P = int(p.pad);
    ivec2 ry = covering(iy, P, K, S, int(p.oh));
    ivec2 rx = covering(ix, P, K, S, int(p.ow));
    uint ksz = p.k * p.k;
    uint c1 = min(c0 + 1u, p.ic - 1u), c2 = min(c0 + 2u, p.ic - 1u), c3 = min(c0 + 3u, p.ic - 1u);
    uint opix = p.oh * p.ow;
    vec4 acc = vec4(0.0);
    for (uint o = 0u; o < p.oc; ++o) {
        uint wo = o * p.ic * ksz;
        uint yo = o * opix;
        for (int oy = ry.x; oy < ry.y; ++oy) {
            int ky = iy + P - oy * S;
            for (int ox = rx.x; ox < rx.y; ++ox) {
                int kx = ix + P - ox * S;
                uint yi = yo + uint(oy) * p.ow + uint(ox);
                float g = p.dy.v[yi];
                if (p.relu != 0u && !(p.y.v[yi] > 0.0)) g = 0.0;
                uint wi = wo + uint(ky * K + kx);
                acc += g * vec4(p.wt.v[wi + c0 * ksz], p.wt.v[wi + c1 * ksz],
                                p.wt.v[wi + c2 * ksz], p.wt.v[wi + c3 * ksz]);
            }
        }
    }
    for (uint j = 0u; j < 4u; ++j) {
        uint c = c0 + j;
        if (c >= p.ic) break;
        p.dx.v[c * ipix + pix] = acc[j];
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
#elif defined(POOL_BWD)
    uint ipix = p.ih * p.iw;
    if (t >= p.ic * ipix) return;
    uint c = t / ipix, pix = t % ipix;
    int iy = int(pix / p.iw), ix = int(pix % p.iw);
    int K = int(p.k), S = int(p.stride);
    ivec2 ry = covering(iy, 0, K, S, int(p.oh));
    ivec2 rx = covering(ix, 0, K, S, int(p.ow));
    uint xb = c * ipix;
    float v = p.x.v[t];
    float acc = 0.0;
    for (int oy = ry.x; oy < ry.y; ++oy) {
        for (int ox = rx.x; ox < rx.y; ++ox) {
            uint yi = (c * p.oh + uint(oy)) * p.ow + uint(ox);
            float m = p.y.v[yi];
            if (v != m) continue;
            // The first maximal element of the window, row-major.
            int first = -1;
            for (int ky = 0; ky < K && first < 0; ++ky)
                for (int kx = 0; kx < K; ++kx)
                    if (p.x.v[xb + uint(oy * S + ky) * p.iw + uint(ox * S + kx)] == m) { first = ky * K + kx; break; }
            if (first == (iy - oy * S) * K + (ix - ox * S)) acc += p.dy.v[yi];
        }
    }
    p.dx.v[t] = acc;
#elif defined(HEAD)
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
#elif defined(HEAD_BWD)
    uint npix = p.ih * p.iw;
    if (t >= npix) return;
    float na = 0.0, nb = 0.0;
    for (uint c = 0u; c < p.ic; ++c) {
        float a = p.x.v[c * npix + t], b = p.wt.v[c * npix + t];
        na += a * a; nb += b * b;
    }
    float n = sqrt(na);
    float ia = 1.0 / (n + 1e-10), ib = 1.0 / (sqrt(nb) + 1e-10);
    float ra = 0.0;  // r·a
    for (uint c = 0u; c < p.ic; ++c) {
        float a = p.x.v[c * npix + t];
        float r = 2.0 * p.bias.v[c] * (a * ia - p.wt.v[c * npix + t] * ib);
        ra += r * a;
    }
    float k2 = n > 0.0 ? ra * ia * ia / n : 0.0;
    bool add = uint64_t(p.dy) != 0ul;
    for (uint c = 0u; c < p.ic; ++c) {
        uint i = c * npix + t;
        float a = p.x.v[i];
        float r = 2.0 * p.bias.v[c] * (a * ia - p.wt.v[i] * ib);
        float g = p.scale * (r * ia - a * k2);
        if (add) g += p.dy.v[i];
        p.dx.v[i] = g;
    }
#elif defined(PREP)
    uint npix = p.ih * p.iw;
    if (t >= 3u * npix) return;
    uint c = t / npix, pix = t % npix;
    p.y.v[t] = ((p.x.v[pix * 3u + c] * 2.0 - 1.0) - SHIFT[c]) / SCALE[c];
#else
    uint npix = p.ih * p.iw;
    if (t >= 3u * npix) return;
    uint pix = t / 3u, c = t % 3u;
    p.dx.v[t] = p.dy.v[c * npix + pix] * (2.0 / SCALE[c]) * p.x.v[0];
#endif
}
