#version 460
// Fused triplane sampling + MLP head (§2.3, §2.4), one invocation per query point.
// planes [3, C, R, R] (xy, xz, zy; bilinear, align_corners=False, zero padding) → 3C features
// (never stored: layer 0 is accumulated channel by channel) → Lin(3C,H) ReLU Lin(H,H) ReLU
// Lin(H,H) ReLU Lin(H,K) → output transform.
// Points: mode grid_n == 0 reads points [M, 3]; grid_n = N > 0 generates the (N+1)³ grid vertex
// (i/N − 0.5)·scale for flat index ix·(N+1)² + iy·(N+1) + iz.
// params: W0 [H, 3C], b0 [H], W1 [H, H], b1, W2 [H, H], b2, W3 [K, H], b3 [K], back to back.
// transform: 0 raw (net_sdf), 1 sigmoid·1.002 − 0.001 (net_rgb), 2 sigmoid, channel 1 then
// r·(1 − 0.0016) + 0.0016 (net_material: metallic, roughness).
// C, H and K are specialization constants so the per-invocation arrays stay in registers and
// the loops have constant trip counts (≤ 3·C·H + 2·H² + K·H iterations: under lavapipe's 65535).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "codes.glsl"

layout(constant_id = 0) const uint WG = 64;
layout(constant_id = 1) const uint C = 8;
layout(constant_id = 2) const uint H = 16;
layout(constant_id = 3) const uint K = 1;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf planes;
    F32Buf points;
    F32Buf params;
    F32Buf dst;
    uint m;
    uint res;
    uint grid_n;
    float grid_scale;
    uint transform;
} p;

float sigmoid(float x) {
    return 1.0 / (1.0 + exp(-x));
}

void main() {
    uint i = linear_id(WG);
    if (i >= p.m) return;
    vec3 pt;
    if (p.grid_n == 0) {
        pt = vec3(p.points.v[3 * i], p.points.v[3 * i + 1], p.points.v[3 * i + 2]);
    } else {
        uint n1 = p.grid_n + 1;
        uint ix = i / (n1 * n1);
        uint iy = (i / n1) % n1;
        uint iz = i % n1;
        float fn = float(p.grid_n);
        pt = (vec3(float(ix) / fn, float(iy) / fn, float(iz) / fn) - 0.5) * p.grid_scale;
    }
    const uint F = 3 * C;
    const uint OFF_B0 = H * F;
    const uint OFF_W1 = OFF_B0 + H;
    const uint OFF_B1 = OFF_W1 + H * H;
    const uint OFF_W2 = OFF_B1 + H;
    const uint OFF_B2 = OFF_W2 + H * H;
    const uint OFF_W3 = OFF_B2 + H;
    const uint OFF_B3 = OFF_W3 + K * H;

    float h0[H];
    for (uint j = 0; j < H; ++j) h0[j] = p.params.v[OFF_B0 + j];

    int r = int(p.res);
    float fr = float(p.res);
    uint plane_size = p.res * p.res;
    for (uint pl = 0; pl < 3; ++pl) {
        vec2 g = pl == 0 ? pt.xy : (pl == 1 ? pt.xz : pt.zy);
        float ixf = ((g.x + 1.0) * fr - 1.0) * 0.5;
        float iyf = ((g.y + 1.0) * fr - 1.0) * 0.5;
        float x0f = floor(ixf);
        float y0f = floor(iyf);
        int x0 = int(x0f);
        int y0 = int(y0f);
        int x1 = x0 + 1;
        int y1 = y0 + 1;
        float wx1 = ixf - x0f, wx0 = 1.0 - wx1;
        float wy1 = iyf - y0f, wy0 = 1.0 - wy1;
        bool vx0 = x0 >= 0 && x0 < r, vx1 = x1 >= 0 && x1 < r;
        bool vy0 = y0 >= 0 && y0 < r, vy1 = y1 >= 0 && y1 < r;
        float w00 = (vx0 && vy0) ? wx0 * wy0 : 0.0;
        float w10 = (vx1 && vy0) ? wx1 * wy0 : 0.0;
        float w01 = (vx0 && vy1) ? wx0 * wy1 : 0.0;
        float w11 = (vx1 && vy1) ? wx1 * wy1 : 0.0;
        uint cx0 = uint(clamp(x0, 0, r - 1)), cx1 = uint(clamp(x1, 0, r - 1));
        uint cy0 = uint(clamp(y0, 0, r - 1)), cy1 = uint(clamp(y1, 0, r - 1));
        uint o00 = cy0 * p.res + cx0, o10 = cy0 * p.res + cx1;
        uint o01 = cy1 * p.res + cx0, o11 = cy1 * p.res + cx1;
        for (uint c = 0; c < C; ++c) {
            uint base = (pl * C + c) * plane_size;
            float f = w00 * p.planes.v[base + o00] + w10 * p.planes.v[base + o10]
                    + w01 * p.planes.v[base + o01] + w11 * p.planes.v[base + o11];
            uint col = pl * C + c;
            for (uint j = 0; j < H; ++j) h0[j] += p.params.v[j * F + col] * f;
        }
    }
    float h1[H];
    for (uint j = 0; j < H; ++j) {
        float s = p.params.v[OFF_B1 + j];
        for (uint k = 0; k < H; ++k) s += p.params.v[OFF_W1 + j * H + k] * max(h0[k], 0.0);
        h1[j] = s;
    }
    for (uint j = 0; j < H; ++j) {
        float s = p.params.v[OFF_B2 + j];
        for (uint k = 0; k < H; ++k) s += p.params.v[OFF_W2 + j * H + k] * max(h1[k], 0.0);
        h0[j] = s;
    }
    for (uint o = 0; o < K; ++o) {
        float s = p.params.v[OFF_B3 + o];
        for (uint k = 0; k < H; ++k) s += p.params.v[OFF_W3 + o * H + k] * max(h0[k], 0.0);
        if (p.transform == HEAD_RGB) {
            s = sigmoid(s) * 1.002 - 0.001;
        } else if (p.transform == HEAD_MATERIAL) {
            s = sigmoid(s);
            if (o == 1) s = s * (1.0 - 0.0016) + 0.0016;
        }
        p.dst.v[i * K + o] = s;
    }
}
