#version 460
//! variant gemm_f32
//! variant gemm_f16 T_F16
// C[b] = act(alpha * op(A[b]) . op(B[b]) + bias), row-major, f32 accumulation.
//   op(A) is [M, K] (stored [M, K], or [K, M] when TRANS_A), op(B) is [K, N] (stored [K, N], or
//   [N, K] when TRANS_B). bias is [N] f32 (address 0: none). C is [M, N] f32 in both variants:
//   gemm_f16 reads A and B as f16 and accumulates and writes in f32.
//   Batch b = gl_WorkGroupID.z; batch strides are in elements, 0 broadcasts one matrix.
//
// Design ("direct-sg", tuned for llvmpipe/lavapipe, correct everywhere): no shared memory and no
// barriers. Each subgroup owns TM rows of C, so every A load has a subgroup-uniform address
// (llvmpipe turns those into one scalar load plus a broadcast, while per-lane addresses become
// gathers); a lane owns TN columns strided by LANES, so the arithmetic is lane-parallel and
// the TM x TN accumulators stay in registers. K is consumed 4 at a time with vec4 loads where
// the data is contiguous along K (A not transposed; B transposed, i.e. `linear`), scalar
// strided loads otherwise. Out-of-range rows/columns are clamped on load and masked on store,
// so edge tiles need no branches in the inner loop. There is no BK: nothing is staged.
//
// A work group is (BM/TM) x (BN/(LANES*TN)) subgroups of LANES lanes; WG = their product * LANES.
// The host sets LANES to the device's subgroup size; if the pipeline's actual subgroup size
// differs, lanes are assigned from gl_LocalInvocationID instead (still correct, just without
// the uniform-load advantage).
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#extension GL_EXT_control_flow_attributes : require
#include "common.glsl"
#include "act.glsl"

layout(constant_id = 0) const uint WG = 64;
layout(constant_id = 1) const uint BM = 32;
layout(constant_id = 2) const uint BN = 64;
layout(constant_id = 3) const uint TM = 8;
layout(constant_id = 4) const uint TN = 4;
layout(constant_id = 5) const uint LANES = 8;
// Which inner loop (set by the host from the flags, so that a pipeline holds only the loop it
// runs; the loops are fully unrolled over TM x TN and would be slow to JIT all together):
// 0 general strides, 1 vec4 dot (A [M,K], B [N,K]), 2 vec4 A, B strided,
// 3 subgroup-shared A + scalar B, 4 ... + 64-bit B rows (PAIR_B), 5 ... + 64-bit B along K.
layout(constant_id = 6) const uint PATH = 0;
layout(local_size_x_id = 0) in;

#if defined(T_F16)
layout(buffer_reference, std430, buffer_reference_align = 8) buffer V4Buf { f16vec4 v[]; };
#define ESZ 2u
#define VW 4u   // elements per 64-bit load
#else
layout(buffer_reference, std430, buffer_reference_align = 16) buffer V4Buf { vec4 v[]; };
#define ESZ 4u
#define VW 2u
#endif
// 64-bit loads (U64Buf, common.glsl): llvmpipe turns every loaded component into a loop over the
// lanes, so one uint64 component that carries VW elements costs what one element would.

// flags
const uint TRANS_A = 1u;
const uint TRANS_B = 2u;
const uint VEC_A = 4u;   // A rows contiguous along K, K % 4 == 0, A 16-byte (f16: 8-byte) aligned
const uint VEC_B = 8u;   // same for B stored [N, K] (TRANS_B)
const uint PAIR_B = 16u; // B [K, N] read VW columns per 64-bit load: N % VW == 0, B 8-byte
                         // aligned, TN % VW == 0; a lane then owns runs of VW adjacent columns

layout(push_constant, scalar) uniform Push {
    uint64_t a;
    uint64_t b;
    uint64_t bias;   // 0: none
    uint64_t c;
    uint m, n, k;
    uint flags;
    uint batch;
    uint sa, sb, sc; // batch strides in elements
    uint act;        // ACT_* code (include/codes.glsl): identity, relu, gelu (erf), silu
    float alpha;
} p;

// The output column of a lane's j-th accumulator.
uint col_of(uint j, uint cbase, uint lane, bool pair) {
    return pair ? cbase + (j / VW) * (VW * LANES) + VW * lane + j % VW : cbase + lane + LANES * j;
}

void main() {
    const uint SG_COLS = BN / (LANES * TN);
    uint tiles_n = (p.n + BN - 1) / BN;
    uint tiles_m = (p.m + BM - 1) / BM;
    uint tile = gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x;
    if (tile >= tiles_n * tiles_m) return;
    uint tn = tile % tiles_n;
    uint tm = tile / tiles_n;
    uint bz = gl_WorkGroupID.z;

    uint sg, lane;
    if (gl_SubgroupSize == LANES) {
        sg = gl_SubgroupID;
        lane = gl_SubgroupInvocationID;
    } else {
        sg = gl_LocalInvocationID.x / LANES;
        lane = gl_LocalInvocationID.x % LANES;
    }
    uint row0 = tm * BM + (sg / SG_COLS) * TM;
    uint cbase = tn * BN + (sg % SG_COLS) * (LANES * TN);
    bool pair = PATH == 4;
    if (row0 >= p.m) return;   // subgroup-uniform; there are no barriers

    uint M = p.m, N = p.n, K = p.k;
    uint64_t abase = p.a + uint64_t(bz * p.sa) * ESZ;
    uint64_t bbase = p.b + uint64_t(bz * p.sb) * ESZ;
    TBuf A = TBuf(abase);
    TBuf B = TBuf(bbase);
    V4Buf A4 = V4Buf(abase);
    V4Buf B4 = V4Buf(bbase);

    // Clamped row / column indices (loads stay in bounds; stores are masked).
    uint ri[TM];
    [[unroll]] for (uint i = 0; i < TM; i++) ri[i] = min(row0 + i, M - 1);
    uint cj[TN];
    [[unroll]] for (uint j = 0; j < TN; j++) cj[j] = min(col_of(j, cbase, lane, pair), N - 1);

    float acc[TM * TN];
    [[unroll]] for (uint x = 0; x < TM * TN; x++) acc[x] = 0.0;

    bool ta = (p.flags & TRANS_A) != 0;
    bool tb = (p.flags & TRANS_B) != 0;
    // Element strides of op(A)(i, k) and op(B)(k, j).
    uint a_rs = ta ? 1 : K, a_ks = ta ? M : 1;
    uint b_ks = tb ? 1 : N, b_cs = tb ? K : 1;
    uint k4 = K & ~3u;
    uint k = 0;

    bool sg_ok = gl_SubgroupSize == LANES;
    if (PATH >= 3 && sg_ok) {
        // A loads shared through the subgroup: for a block of LANES k-steps, lane l loads
        // A(row i, k + l) once and the others read it with subgroupBroadcast (a register
        // shuffle), instead of every lane loading the same (uniform) value.
        uint kl = K - K % LANES;
        for (; k < kl; k += LANES) {
            float ar[TM];
            [[unroll]] for (uint i = 0; i < TM; i++) ar[i] = LOAD_T(A, ri[i] * K + k + lane);
            if (PATH == 5 && LANES % VW == 0) {
                // linear(): B [N, K], a lane's rows are contiguous along K: one 64-bit load
                // brings VW k-steps of one column.
                U64Buf B8 = U64Buf(bbase);
                [[dont_unroll]] for (uint t0 = 0; t0 < LANES; t0 += VW) {
                    float bk[TN * VW];
                    [[unroll]] for (uint j = 0; j < TN; j++) {
                        uint64_t u = B8.v[(cj[j] * K + k + t0) / VW];
                        uvec2 w = unpackUint2x32(u);
#if defined(T_F16)
                        vec2 lo = vec2(unpackFloat2x16(w.x)), hi = vec2(unpackFloat2x16(w.y));
                        bk[j * 4] = lo.x; bk[j * 4 + 1] = lo.y; bk[j * 4 + 2] = hi.x; bk[j * 4 + 3] = hi.y;
#else
                        bk[j * 2] = uintBitsToFloat(w.x);
                        bk[j * 2 + 1] = uintBitsToFloat(w.y);
#endif
                    }
                    [[unroll]] for (uint tt = 0; tt < VW; tt++) {
                        [[unroll]] for (uint i = 0; i < TM; i++) {
                            float av = subgroupBroadcast(ar[i], t0 + tt);
                            [[unroll]] for (uint j = 0; j < TN; j++) acc[i * TN + j] += av * bk[j * VW + tt];
                        }
                    }
                }
                continue;
            }
            [[dont_unroll]] for (uint t = 0; t < LANES; t++) {
                float bs[TN];
                if (pair) {
                    U64Buf B8 = U64Buf(bbase);
                    [[unroll]] for (uint jp = 0; jp < TN / VW; jp++) {
                        uint c = min(col_of(jp * VW, cbase, lane, true), N - VW);
                        uint64_t u = B8.v[((k + t) * N + c) / VW];
#if defined(T_F16)
                        uvec2 w = unpackUint2x32(u);
                        vec4 h = vec4(vec2(unpackFloat2x16(w.x)), vec2(unpackFloat2x16(w.y)));
                        bs[jp * 4] = h.x; bs[jp * 4 + 1] = h.y; bs[jp * 4 + 2] = h.z; bs[jp * 4 + 3] = h.w;
#else
                        uvec2 w = unpackUint2x32(u);
                        bs[jp * 2] = uintBitsToFloat(w.x);
                        bs[jp * 2 + 1] = uintBitsToFloat(w.y);
#endif
                    }
                } else {
                    [[unroll]] for (uint j = 0; j < TN; j++) bs[j] = LOAD_T(B, (k + t) * b_ks + cj[j] * b_cs);
                }
                [[unroll]] for (uint i = 0; i < TM; i++) {
                    float av = subgroupBroadcast(ar[i], t);
                    [[unroll]] for (uint j = 0; j < TN; j++) acc[i * TN + j] += av * bs[j];
                }
            }
        }
    } else if (PATH == 1) {
        // linear(): A [M, K] and B [N, K], both contiguous along K: dot products of vec4s.
        for (; k < k4; k += 4) {
            vec4 bv[TN];
            [[unroll]] for (uint j = 0; j < TN; j++) bv[j] = vec4(B4.v[(cj[j] * K + k) >> 2]);
            [[unroll]] for (uint i = 0; i < TM; i++) {
                vec4 av = vec4(A4.v[(ri[i] * K + k) >> 2]);
                [[unroll]] for (uint j = 0; j < TN; j++) acc[i * TN + j] += dot(av, bv[j]);
            }
        }
    } else if (PATH == 2) {
        // A [M, K] contiguous along K (uniform vec4), B strided (per-lane scalar loads).
        for (; k < k4; k += 4) {
            vec4 bv[TN];
            [[unroll]] for (uint j = 0; j < TN; j++) {
                uint o = k * b_ks + cj[j] * b_cs;
                bv[j] = vec4(LOAD_T(B, o), LOAD_T(B, o + b_ks), LOAD_T(B, o + 2 * b_ks), LOAD_T(B, o + 3 * b_ks));
            }
            [[unroll]] for (uint i = 0; i < TM; i++) {
                vec4 av = vec4(A4.v[(ri[i] * K + k) >> 2]);
                [[unroll]] for (uint j = 0; j < TN; j++) acc[i * TN + j] += dot(av, bv[j]);
            }
        }
    } else {
        // General strides (transposed A, unaligned or K % 4 != 0).
        for (; k < k4; k += 4) {
            vec4 bv[TN];
            [[unroll]] for (uint j = 0; j < TN; j++) {
                uint o = k * b_ks + cj[j] * b_cs;
                bv[j] = vec4(LOAD_T(B, o), LOAD_T(B, o + b_ks), LOAD_T(B, o + 2 * b_ks), LOAD_T(B, o + 3 * b_ks));
            }
            [[unroll]] for (uint i = 0; i < TM; i++) {
                uint o = ri[i] * a_rs + k * a_ks;
                vec4 av = vec4(LOAD_T(A, o), LOAD_T(A, o + a_ks), LOAD_T(A, o + 2 * a_ks), LOAD_T(A, o + 3 * a_ks));
                [[unroll]] for (uint j = 0; j < TN; j++) acc[i * TN + j] += dot(av, bv[j]);
            }
        }
    }
    for (; k < K; k++) {
        float bs[TN];
        [[unroll]] for (uint j = 0; j < TN; j++) bs[j] = LOAD_T(B, k * b_ks + cj[j] * b_cs);
        [[unroll]] for (uint i = 0; i < TM; i++) {
            float av = LOAD_T(A, ri[i] * a_rs + k * a_ks);
            [[unroll]] for (uint j = 0; j < TN; j++) acc[i * TN + j] += av * bs[j];
        }
    }

    F32Buf C = F32Buf(p.c + uint64_t(bz * p.sc) * 4u);
    bool has_bias = p.bias != 0;
    F32Buf bias = F32Buf(p.bias);
    [[unroll]] for (uint j = 0; j < TN; j++) {
        uint c = col_of(j, cbase, lane, pair);
        if (c >= N) continue;
        float bj = has_bias ? bias.v[c] : 0.0;
        [[unroll]] for (uint i = 0; i < TM; i++) {
            uint r = row0 + i;
            if (r >= M) break;
            C.v[r * N + c] = act_fwd(p.act, p.alpha * acc[i * TN + j] + bj, 1.0, 0.0);
        }
    }
}
