#version 460
//! variant view_losses PASS_FWD
//! variant view_losses_bwd PASS_BWD
// Per-pixel terms of DiMeR's rendered geometry losses (src/render/losses.rs), one invocation per
// pixel: out[0, i] = M_gt (1 - N.N_gt), out[1, i] = M_gt |D - D_gt|, out[2, i] = (M - M_gt)^2.
// bwd: d N = -g0 M_gt N_gt, d D = g1 M_gt sign(D - D_gt), d M = 2 g2 (M - M_gt).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf normal;     // [P, 3]
    F32Buf depth;      // [P]
    F32Buf mask;       // [P]
    F32Buf gt;         // [P, 5]: normal (3), depth, mask
    F32Buf gy;         // [3, P] (bwd)
    F32Buf dst;        // [3, P] terms (fwd); d normal [P, 3] (bwd)
    F32Buf ddepth;     // [P] (bwd)
    F32Buf dmask;      // [P] (bwd)
    uint npix;
} p;

void main() {
    uint i = linear_id(WG);
    if (i >= p.npix) return;
    vec3 n = vec3(p.normal.v[3 * i], p.normal.v[3 * i + 1], p.normal.v[3 * i + 2]);
    vec3 ng = vec3(p.gt.v[5 * i], p.gt.v[5 * i + 1], p.gt.v[5 * i + 2]);
    float dg = p.gt.v[5 * i + 3], mg = p.gt.v[5 * i + 4];
    float d = p.depth.v[i], m = p.mask.v[i];
    uint P = p.npix;
#if defined(PASS_FWD)
    p.dst.v[i] = mg * (1.0 - dot(n, ng));
    p.dst.v[P + i] = mg * abs(d - dg);
    p.dst.v[2 * P + i] = (m - mg) * (m - mg);
#else
    float g0 = p.gy.v[i], g1 = p.gy.v[P + i], g2 = p.gy.v[2 * P + i];
    vec3 gn = -g0 * mg * ng;
    p.dst.v[3 * i] = gn.x;
    p.dst.v[3 * i + 1] = gn.y;
    p.dst.v[3 * i + 2] = gn.z;
    p.ddepth.v[i] = g1 * mg * sign(d - dg);
    p.dmask.v[i] = 2.0 * g2 * (m - mg);
#endif
}
