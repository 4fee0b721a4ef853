#version 460
//! variant gemm_window
//! variant gemm_window_f16 T_F16
// C = act(alpha · A · B + bias) for one block of C, f32, A [M, K] row-major and B [K, N] given
// packed in panels of 64 columns: Wp [N / 64, K, 64], Wp[p, k, c] = B[k, 64 p + c] (the host
// packs it from B [K, N] or, for `linear`, from W = Bᵀ [N, K]). Both are read from
// uniform windows (include/window.glsl), so every load is one gather on lavapipe instead of a
// loop over the lanes. Used on CPU devices (src/ops/gemm.rs `WindowPlan`); K above 1024 comes
// in chunks (`mode`), each a separate A [M, chunk] copy and its own packed panels.
//
// The host splits C into blocks of rows × (64 · panels) and binds, per block: slots 0..NA-1,
// RA rows of A each from the block's first row r0 (RA a multiple of TM, so a tile never
// straddles two windows); slots NA.., the block's panels of Wp back to back from panel c0 / 64
// (a window holds 256 k-rows of a panel: 16384 floats / 64).
//
// gemm_window_f16: A and W f16 (the `linear` layout, K even), read as u32 words of two
// adjacent k's: the host plans and packs in words (`k` below counts words, a window row of Wp
// holds two k's of 64 columns), each word is unpacked to two f32 and accumulated in f32; C f32.
//
// A subgroup owns TM rows × one panel: lane l owns the TN contiguous columns TN·l + j (j < TN,
// LANES·TN = 64) and, for each k, reads its TN values of Wp's k-row (TN gathers: a gather costs
// the same whatever its addresses) and the TM values A(i, k) that every lane shares (a gather of
// equal addresses: no broadcasts, no reduction, no barriers), then adds the TM · TN products to
// registers. A lane's contiguous columns leave as vec4 stores (C 16-byte aligned, N % 64 == 0),
// 4× fewer per-lane store loops than scalar stores, which also halved the kernel's LLVM compile
// time on lavapipe. Rows past the block are clamped on load and masked on store; columns are
// whole panels (the host requires N % 64 == 0).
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
const uint PANEL_ROWS = WINDOW_FLOATS / PANEL; // k-rows of a panel per window

layout(push_constant, scalar) uniform Push {
    uint64_t bias;   // [N] f32, 0: none
    uint64_t c;      // [M, N] f32
    uint n, k;       // C's columns, the reduction length
    uint r0, c0;     // the block's first row and column of C (c0 a multiple of 64)
    uint rows;       // the block's rows
    uint panels;     // the block's panels (its columns / 64)
    uint ra;         // rows of A per window
    uint na;         // windows holding A (the rest hold Wp)
    uint act;        // ACT_* code
    float alpha;
    uint mode;       // GEMM_WRITE, or GEMM_FIRST / GEMM_ADD / GEMM_LAST for a chunk of K
} p;

void main() {
    uint sgs = WG / LANES;
    uint group = gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x;
    uint tile = group * sgs + gl_SubgroupID;
    uint tiles_r = (p.rows + TM - 1) / TM;
    // Subgroup-uniform; there are no barriers. The host picks this kernel only where the
    // pipeline's subgroups are LANES wide (a lane's columns assume it).
    if (tile >= tiles_r * p.panels || gl_SubgroupSize != LANES) return;
    uint lane = gl_SubgroupInvocationID;
    uint i0 = (tile / p.panels) * TM;
    uint pl = tile % p.panels;
    uint sa = i0 / p.ra;
    uint K = p.k;

    // Each row's offset inside its window (clamped rows stay in the tile's window).
    uint ao[TM];
    [[unroll]] for (uint i = 0; i < TM; i++) ao[i] = (min(i0 + i, p.rows - 1) - sa * p.ra) * K;

    float acc[TM * TN];
    [[unroll]] for (uint x = 0; x < TM * TN; x++) acc[x] = 0.0;
    for (uint k = 0; k < K; k++) {
        uint row = pl * K + k; // the k-row of Wp within the block's panels
        uint sw = p.na + row / PANEL_ROWS;
        uint base = (row % PANEL_ROWS) * PANEL + lane * TN;
#if defined(T_F16)
        vec2 b[TN];
        [[unroll]] for (uint j = 0; j < TN; j++) b[j] = unpackHalf2x16(floatBitsToUint(win[sw].v[base + j]));
        [[unroll]] for (uint i = 0; i < TM; i++) {
            vec2 a = unpackHalf2x16(floatBitsToUint(win[sa].v[ao[i] + k]));
            [[unroll]] for (uint j = 0; j < TN; j++) acc[i * TN + j] += a.x * b[j].x + a.y * b[j].y;
        }
#else
        float b[TN];
        [[unroll]] for (uint j = 0; j < TN; j++) b[j] = win[sw].v[base + j];
        [[unroll]] for (uint i = 0; i < TM; i++) {
            float a = win[sa].v[ao[i] + k];
            [[unroll]] for (uint j = 0; j < TN; j++) acc[i * TN + j] += a * b[j];
        }
#endif
    }

    // Each lane's TN columns are contiguous: the row goes out as TN / 4 vec4 stores (a
    // buffer-reference access is a loop over the lanes on lavapipe, so one per vec4, not one
    // per float; and far less code for LLVM to compile).
    Vec4Buf C = Vec4Buf(p.c);
    F32Buf bias = F32Buf(p.bias);
    bool first_pass = p.mode == GEMM_WRITE || p.mode == GEMM_FIRST;
    bool last_pass = p.mode == GEMM_WRITE || p.mode == GEMM_LAST;
    uint c = p.c0 + pl * PANEL + lane * TN;
    float bj[TN];
    [[unroll]] for (uint j = 0; j < TN; j++) bj[j] = p.bias != 0 && last_pass ? bias.v[c + j] : 0.0;
    [[unroll]] for (uint i = 0; i < TM; i++) {
        if (i0 + i >= p.rows) continue;
        uint o = ((p.r0 + i0 + i) * p.n + c) / 4;
        [[unroll]] for (uint q = 0; q < TN / 4; q++) {
            vec4 v = p.alpha * vec4(acc[i * TN + 4 * q], acc[i * TN + 4 * q + 1], acc[i * TN + 4 * q + 2], acc[i * TN + 4 * q + 3]);
            if (!first_pass) v += load_vec4(C, o + q);
            if (last_pass) v += vec4(bj[4 * q], bj[4 * q + 1], bj[4 * q + 2], bj[4 * q + 3]);
            C.v[o + q] = v;
        }
    }
    // The activation in a loop of its own over what this lane just stored: one copy of
    // act_fwd's code instead of TM·TN unrolled ones (they were 1.0–1.5 s of this kernel's
    // 1.9–2.4 s LLVM compile on lavapipe); the same values, a tile's extra read and write.
    if (last_pass && p.act != ACT_IDENTITY) {
        uint nr = min(TM, p.rows - i0);
        [[dont_unroll]] for (uint x = 0; x < nr * (TN / 4); x++) {
            uint o = ((p.r0 + i0 + x / (TN / 4)) * p.n + c) / 4 + x % (TN / 4);
            vec4 v = C.v[o];
            C.v[o] = vec4(act_fwd(p.act, v.x, 1.0, 0.0), act_fwd(p.act, v.y, 1.0, 0.0), act_fwd(p.act, v.z, 1.0, 0.0), act_fwd(p.act, v.w, 1.0, 0.0));
        }
    }
}
