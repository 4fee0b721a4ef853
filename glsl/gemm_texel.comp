#version 460
//! variant gemm_texel
//! variant gemm_texel_f16 T_F16
// C = act(alpha · A · Wᵀ + bias) for all of C in one dispatch, on CPU devices: A [M, K] and
// W [N, K] row-major (the `linear` layout; the host transposes a plain-layout B [K, N] first), C
// [M, N] f32. A and W are read through uniform texel buffers (set 0, binding 1: RGBA32F views of
// their whole buffers, src/gpu/memory.rs `texel_view`): on llvmpipe a texel fetch moves a lane's
// 16 bytes with one vector load, where a uniform-buffer (window) load of one float at a run-time
// offset is a per-lane load (gemm_window.comp's main cost: 24 emulated 8-lane gathers per k).
//
// gemm_texel: f32, K a multiple of 4: a texel is 4 k's of a row of A or of W.
// gemm_texel_f16: A and W f16, K a multiple of 8: a texel is 8 k's (4 u32 words of two), each
// word unpacked to two f32 and accumulated in f32, as gemm_window_f16 does.
//
// A subgroup owns TM rows × 64 columns (a "panel"): lane l owns the TN = 64 / LANES contiguous
// columns c0 + TN·l + j. Per texel of k's it fetches its TN columns' texels of W (distinct
// addresses) and the TM rows' texels of A (equal addresses across the lanes), then adds the
// TM · TN · KPT products in k order: per output the same additions, in the same order, as the
// window GEMM's one k at a time (acc starts at +0), so both kernels give identical results.
// Rows past C are clamped on load and masked on store, as are the lanes past a last, partial
// panel (N is a multiple of TN = 8, the host checks, so a lane's columns are all in or all out).
// Batches: z = gl_WorkGroupID.z, A and W `sa` / `sw` texels apart (0: shared), C M·N floats.
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_EXT_control_flow_attributes : require
#include "common.glsl"
#include "act.glsl"
#include "codes.glsl"

layout(constant_id = 0) const uint WG = 32;
layout(constant_id = 1) const uint TM = 16;
layout(constant_id = 2) const uint LANES = 8;
layout(local_size_x_id = 0) in;

const uint PANEL = 64;
const uint TN = PANEL / LANES;
#if defined(T_F16)
const uint KPT = 8; // k's per texel
#else
const uint KPT = 4;
#endif

layout(set = 0, binding = 1) uniform samplerBuffer texels[TEXEL_SLOTS]; // 0: A, 1: W

layout(push_constant, scalar) uniform Push {
    uint64_t bias;   // [N] f32, 0: none
    uint64_t c;      // [M, N] f32
    uint n, k;       // C's columns (a multiple of TN), the reduction length (a multiple of KPT)
    uint m;          // C's rows
    uint panels;     // ceil(N / 64)
    uint sa, sw;     // texels from one batch's A / W to the next (0: broadcast)
    uint act;        // ACT_* code
    float alpha;
} p;

void main() {
    uint sgs = WG / LANES;
    uint group = gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x;
    uint tile = group * sgs + gl_SubgroupID;
    uint tiles_r = (p.m + TM - 1) / TM;
    // Subgroup-uniform; there are no barriers. The host picks this kernel only where the
    // pipeline's subgroups are LANES wide (a lane's columns assume it).
    if (tile >= tiles_r * p.panels || gl_SubgroupSize != LANES) return;
    uint lane = gl_SubgroupInvocationID;
    uint i0 = (tile / p.panels) * TM;
    uint c = (tile % p.panels) * PANEL + lane * TN; // this lane's first column
    bool live = c < p.n; // lanes past a last, partial panel compute on clamped columns, store nothing
    uint KT = p.k / KPT;
    uint z = gl_WorkGroupID.z; // the batch

    // Each row's first texel in A, each column's in W.
    uint ao[TM];
    [[unroll]] for (uint i = 0; i < TM; i++) ao[i] = z * p.sa + min(i0 + i, p.m - 1) * KT;
    uint wo = z * p.sw + min(c, p.n - TN) * KT;

    float acc[TM * TN];
    [[unroll]] for (uint x = 0; x < TM * TN; x++) acc[x] = 0.0;
    for (uint kt = 0; kt < KT; kt++) {
#if defined(T_F16)
        vec2 b[TN][4]; // column j, word w: k's 8kt + 2w, 8kt + 2w + 1
        [[unroll]] for (uint j = 0; j < TN; j++) {
            uvec4 t = floatBitsToUint(texelFetch(texels[1], int(wo + j * KT + kt)));
            [[unroll]] for (uint w = 0; w < 4; w++) b[j][w] = unpackHalf2x16(t[w]);
        }
        [[unroll]] for (uint i = 0; i < TM; i++) {
            uvec4 t = floatBitsToUint(texelFetch(texels[0], int(ao[i] + kt)));
            vec2 a[4];
            [[unroll]] for (uint w = 0; w < 4; w++) a[w] = unpackHalf2x16(t[w]);
            [[unroll]] for (uint j = 0; j < TN; j++) {
                float s = acc[i * TN + j];
                [[unroll]] for (uint w = 0; w < 4; w++) s += a[w].x * b[j][w].x + a[w].y * b[j][w].y;
                acc[i * TN + j] = s;
            }
        }
#else
        vec4 b[TN]; // column j: k's 4kt .. 4kt + 3
        [[unroll]] for (uint j = 0; j < TN; j++) b[j] = texelFetch(texels[1], int(wo + j * KT + kt));
        [[unroll]] for (uint i = 0; i < TM; i++) {
            vec4 a = texelFetch(texels[0], int(ao[i] + kt));
            [[unroll]] for (uint j = 0; j < TN; j++) {
                float s = acc[i * TN + j];
                [[unroll]] for (uint u = 0; u < 4; u++) s += a[u] * b[j][u];
                acc[i * TN + j] = s;
            }
        }
#endif
    }

    // A lane's TN columns are contiguous: each row goes out as TN / 4 vec4 stores.
    if (!live) return; // after the last texel fetch; no barriers follow
    Vec4Buf C = Vec4Buf(p.c + uint64_t(z) * p.m * p.n * 4);
    F32Buf bias = F32Buf(p.bias);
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
    // The activation in a loop of its own over what this lane just stored (one copy of act_fwd,
    // as in gemm_window.comp).
    if (p.act != ACT_IDENTITY) {
        uint nr = min(TM, p.m - i0);
        [[dont_unroll]] for (uint x = 0; x < nr * (TN / 4); x++) {
            uint o = ((i0 + x / (TN / 4)) * p.n + c) / 4 + x % (TN / 4);
            vec4 v = C.v[o];
            C.v[o] = vec4(act_fwd(p.act, v.x, 1.0, 0.0), act_fwd(p.act, v.y, 1.0, 0.0), act_fwd(p.act, v.z, 1.0, 0.0), act_fwd(p.act, v.w, 1.0, 0.0));
        }
    }
}
