#version 460
//! variant gemm_window
// C = act(alpha · A · Wᵀ + bias) for one block of C, f32: A [M, K] and W [N, K] both contiguous
// along K (the `linear` layout of the model's projections), read from uniform windows
// (include/window.glsl), so every load is one gather on lavapipe instead of a loop over the
// lanes. Used on CPU devices for K ≤ 1024 (src/ops/gemm.rs `windowed`).
//
// The host splits C into blocks whose A rows and W rows fit the eight windows: slots 0..NA-1
// hold RA rows of A each, from row r0 (window s: rows r0 + s·RA ..), slots NA..7 hold RW rows
// of W each, from row c0. RA is a multiple of TM and RW of TN, so a tile never straddles
// two windows.
//
// Design (no shared memory, no barriers, no broadcasts): a subgroup owns a TM × TN tile of the
// block and splits K across its lanes: in each step of LANES k's, lane l reads A(i, k + l) and
// W(j, k + l) for its tile's TM rows and TN columns (TM + TN gathers) and adds their TM · TN
// products to private partial sums; at the end one subgroupAdd per output sums the lanes, and
// the lanes share the stores (output x goes to lane x mod LANES). Rows or columns past the
// block's edge are clamped on load and masked on store; k past K reads a zero.
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_arithmetic : require
#extension GL_EXT_control_flow_attributes : require
#include "common.glsl"
#include "act.glsl"
#include "window.glsl"

layout(constant_id = 0) const uint WG = 32;
layout(constant_id = 1) const uint TM = 16;
layout(constant_id = 2) const uint TN = 16;
layout(constant_id = 3) const uint LANES = 8;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    uint64_t bias;   // [N] f32, 0: none
    uint64_t c;      // [M, N] f32
    uint n, k;       // C's columns, the reduction length
    uint r0, c0;     // the block's first row and column of C
    uint rows, cols; // the block's extent
    uint ra, rw;     // rows of A per window, rows of W per window
    uint na;         // windows holding A (the rest hold W)
    uint act;        // ACT_* code
    float alpha;
} p;

void main() {
    uint sgs = WG / LANES;
    uint group = gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x;
    uint tile = group * sgs + gl_SubgroupID;
    uint tiles_c = (p.cols + TN - 1) / TN;
    uint tiles_r = (p.rows + TM - 1) / TM;
    // Subgroup-uniform; there are no barriers. A pipeline whose subgroups are not LANES wide
    // would sum the wrong lanes: the host only picks this kernel where they are.
    if (tile >= tiles_r * tiles_c || gl_SubgroupSize != LANES) return;
    uint lane = gl_SubgroupInvocationID;
    uint i0 = (tile / tiles_c) * TM;
    uint j0 = (tile % tiles_c) * TN;
    uint sa = i0 / p.ra;
    uint sw = p.na + j0 / p.rw;
    uint K = p.k;

    // Element offsets of each row inside its window (clamped rows stay in the tile's window).
    uint ao[TM];
    [[unroll]] for (uint i = 0; i < TM; i++) ao[i] = (min(i0 + i, p.rows - 1) - sa * p.ra) * K;
    uint bo[TN];
    [[unroll]] for (uint j = 0; j < TN; j++) bo[j] = (min(j0 + j, p.cols - 1) - (sw - p.na) * p.rw) * K;

    float acc[TM * TN];
    [[unroll]] for (uint x = 0; x < TM * TN; x++) acc[x] = 0.0;
    for (uint k0 = 0; k0 < K; k0 += LANES) {
        uint kk = min(k0 + lane, K - 1);
        float live = k0 + lane < K ? 1.0 : 0.0;
        float a[TM];
        [[unroll]] for (uint i = 0; i < TM; i++) a[i] = win[sa].v[ao[i] + kk];
        float b[TN];
        [[unroll]] for (uint j = 0; j < TN; j++) b[j] = win[sw].v[bo[j] + kk] * live;
        [[unroll]] for (uint i = 0; i < TM; i++) {
            [[unroll]] for (uint j = 0; j < TN; j++) acc[i * TN + j] += a[i] * b[j];
        }
    }

    F32Buf C = F32Buf(p.c);
    F32Buf bias = F32Buf(p.bias);
    bool has_bias = p.bias != 0;
    [[unroll]] for (uint x = 0; x < TM * TN; x++) {
        float s = subgroupAdd(acc[x]);
        uint i = i0 + x / TN, j = j0 + x % TN;
        if (x % LANES == lane && i < p.rows && j < p.cols) {
            uint r = p.r0 + i, c = p.c0 + j;
            float bj = has_bias ? bias.v[c] : 0.0;
            C.v[r * p.n + c] = act_fwd(p.act, p.alpha * s + bj, 1.0, 0.0);
        }
    }
}
