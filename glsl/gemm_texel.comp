#version 460
//! variant gemm_texel
//! variant gemm_texel_f16 T_F16
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_EXT_control_flow_attributes : require
#include "common.glsl"
#include "act.glsl"
#include "window.glsl"

layout(constant_id = 0) const uint WG = 32;
layout(constant_id = 1) const uint TM = 16;
layout(constant_id = 2) const uint LANES = 8;
layout(local_size_x_id = 0) in;

const uint PANEL = 64;
const uint TN = PANEL / LANES;
#if defined(T_F16)
const uint KPT = 8; // k's per texel of A
#else
const uint KPT = 4;
#endif

layout(set = 0, binding = 1) uniform samplerBuffer texels[TEXEL_SLOTS];

layout(push_constant, scalar) uniform Push {
    uint64_t bias;   // [N] f32, 0: none
    uint64_t c;      // [M, N] f32
    uint n, k;       // C's columns, the reduction length (a multiple of KPT)
    uint m;          // C's rows
    uint panels;     // N / 64
    uint a0;         // A's first texel in texels[0]
    uint act;        // ACT_* code
    float alpha;
} p;

void main() {
    uint sgs = WG / LANES;
    uint group = gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x;
    uint tile = group * sgs + gl_SubgroupID;
    uint tiles_r = (p.m + TM - 1) / TM;
    if (tile >= tiles_r * p.panels || gl_SubgroupSize != LANES) return;
    uint lane = gl_SubgroupInvocationID;
    uint i0 = (tile / p.panels) * TM;
    uint pl = tile % p.panels;

    // Each row's first texel (rows past C are clamped on load and masked on store).
    uint ao[TM];
    [[unroll]] for (uint i = 0; i < TM; i++) ao[i] = p.a0 + min(i0 + i, p.m - 1) * (p.k / KPT);

    float acc[TM * TN];
    [[unroll]] for (uint x = 0; x < TM * TN; x++) acc[x] = 0.0;
#if defined(T_F16)
    // A texel holds 8 k's of a row of A, or 4 columns of a word-row (2 k's) of Wp.
    uint KT = p.k / 8;
    uint bo = pl * (p.k / 2) * (PANEL / 4) + lane * (TN / 4);
    for (uint kt = 0; kt < KT; kt++) {
        vec2 b[4][TN];
        [[unroll]] for (uint w = 0; w < 4; w++)
            [[unroll]] for (uint q = 0; q < TN / 4; q++) {
                uvec4 t = floatBitsToUint(texelFetch(texels[1], int(bo + (4 * kt + w) * (PANEL / 4) + q)));
                [[unroll]] for (uint c = 0; c < 4; c++) b[w][4 * q + c] = unpackHalf2x16(t[c]);
            }
        [[unroll]] for (uint i = 0; i < TM; i++) {
            uvec4 t = floatBitsToUint(texelFetch(texels[0], int(ao[i] + kt)));
            vec2 a[4];
            [[unroll]] for (uint w = 0; w < 4; w++) a[w] = unpackHalf2x16(t[w]);
            [[unroll]] for (uint j = 0; j < TN; j++) {
                float s = acc[i * TN + j];
                [[unroll]] for (uint w = 0; w < 4; w++) s += a[w].x * b[w][j].x + a[w].y * b[w][j].y;
                acc[i * TN + j] = s;
            }
        }
    }
#else
    // A texel holds 4 k's of a row of A, or 4 columns of a k-row of Wp.
    uint KT = p.k / 4;
    uint bo = pl * p.k * (PANEL / 4) + lane * (TN / 4);
    for (uint kt = 0; kt < KT; kt++) {
        vec4 b[4][TN / 4];
        [[unroll]] for (uint u = 0; u < 4; u++)
            [[unroll]] for (uint q = 0; q < TN / 4; q++) b[u][q] = texelFetch(texels[1], int(bo + (4 * kt + u) * (PANEL / 4) + q));
        [[unroll]] for (uint i = 0; i < TM; i++) {
            vec4 a = texelFetch(texels[0], int(ao[i] + kt));
            [[unroll]] for (uint j = 0; j < TN; j++) {
                float s = acc[i * TN + j];
                [[unroll]] for (uint u = 0; u < 4; u++) s += a[u] * b[u][j / 4][j % 4];
                acc[i * TN + j] = s;
            }
        }
    }
#endif

    Vec4Buf C = Vec4Buf(p.c);
    F32Buf bias = F32Buf(p.bias);
    uint c = pl * PANEL + lane * TN;
    float bj[TN];
    [[unroll]] for (uint j = 0; j < TN; j++) bj[j] = p.bias != 0 ? bias.v[c + j] : 0.0;
    [[unroll]] for (uint i = 0; i < TM; i++) {
        if (i0 + i >= p.m) continue;
        uint o = ((i0 + i) * p.n + c) / 4;
        [[unroll]] for (uint q = 0; q < TN / 4; q++) {
            vec4 v = p.alpha * vec4(acc[i * TN + 4 * q], acc[i * TN + 4 * q + 1], acc[i * TN + 4 * q + 2], acc[i * TN + 4 * q + 3]);
            v += vec4(bj[4 * q], bj[4 * q + 1], bj[4 * q + 2], bj[4 * q + 3]);
            C.v[o + q] = v;
        }
    }
    if (p.act != ACT_IDENTITY) {
        uint nr = min(TM, p.m - i0);
        [[dont_unroll]] for (uint x = 0; x < nr * (TN / 4); x++) {
            uint o = ((i0 + x / (TN / 4)) * p.n + c) / 4 + x % (TN / 4);
            vec4 v = C.v[o];
            C.v[o] = vec4(act_fwd(p.act, v.x, 1.0, 0.0), act_fwd(p.act, v.y, 1.0, 0.0), act_fwd(p.act, v.z, 1.0, 0.0), act_fwd(p.act, v.w, 1.0, 0.0));
        }
    }
}
