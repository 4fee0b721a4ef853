#version 460
//! variant attention_fwd PASS_FWD
//! variant attention_fwd_w PASS_FWD WINDOWED
//! variant attention_fwd_t PASS_FWD TEXELS
//! variant attention_bwd_delta PASS_DELTA
//! variant attention_bwd_dkdv PASS_DKDV
//! variant attention_bwd_dkdv_w PASS_DKDV WINDOWED
//! variant attention_bwd_dkdv_t PASS_DKDV TEXELS
//! variant attention_bwd_dq PASS_DQ
//! variant attention_bwd_dq_w PASS_DQ WINDOWED
//! variant attention_bwd_dq_t PASS_DQ TEXELS
// Flash-style multi-head scaled-dot-product attention, f32, contiguous [BH, N, D] per tensor.
//
// Memory is linear in the sequence lengths: the Nq x Nk score matrix is never stored. Each
// invocation owns RQ rows (their vectors in registers, fully unrolled over HD) and streams the
// other side row by row, so each broadcast element below feeds RQ FMAs. A streamed row is loaded once per subgroup, spread over its lanes
// (lane l holds elements l, SG + l, ...), and each element reaches every lane by
// subgroupBroadcast. This replaces a shared-memory tile: on lavapipe every shared or global
// load inside a loop is a per-lane scalar loop, so one spread load per SG elements is ~3x
// faster than tiles read back element by element, and there are no barriers.
//
//   fwd   (rows = queries; streams k, v): online softmax in blocks of KB keys (one rescale per
//         block); writes o and lse = log(sum_j exp(scale * q.k_j)) (natural log).
//   delta (one invocation per query row): delta_i = sum_d dO_id * O_id.
//   dkdv  (rows = keys; streams q, dO, lse, delta): recomputes P from q, k and lse;
//         dv_j = sum_i p_ij dO_i, dk_j = scale * sum_i p_ij (dO_i.v_j - delta_i) q_i.
//   dq    (rows = queries; streams k, v): dq_i = scale * sum_j p_ij (dO_i.v_j - delta_i) k_j.
// Every output element is written by exactly one invocation: no atomics, deterministic.
//
// Lavapipe caps the iterations of all loops of one invocation together at 65535 (its
// LP_MAX_TGSI_LOOP_ITERATIONS; past it loops silently exit). Hence every loop but the one over
// the streamed rows is unrolled ([[unroll]] with spec-constant bounds), and the host rejects
// streamed lengths above that cap on llvmpipe.
//
// Specialization constants: 0 WG (invocations per group, a multiple of SG), 1 HD (head dim
// D), 2 SG (the device's subgroup size), 3 RQ (query rows per invocation of the forward), 4 VEC4
// (whole rows as vec4s, below).
// Grid: x = row blocks, y + 65535 z = head; groups past
// the heads exit (uniformly). Exponentials run in base 2: scores carry scale * log2(e).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#extension GL_EXT_control_flow_attributes : require
#extension GL_KHR_shader_subgroup_ballot : require
#if defined(WINDOWED)
// *_w: the row passes reading the two matrices they stream (fwd, dq: k and v; dkdv: q and dO)
// from uniform windows (include/window.glsl): slots [0, G·wk) hold the first one's rows of the
// dispatch's G heads, wk windows each from a head's start, and [G·wk, 2·G·wk) the second's;
// G = gl_NumWorkGroups.y. A row (HD floats, HD dividing a window) lies in one window, so the
// window index is subgroup-uniform.
#include "window.glsl"
#endif
#if defined(TEXELS)
// *_t (CPU devices, D % 4 == 0): the two streamed matrices (fwd, dq: k and v; dkdv: q and dO)
// read as RGBA32F uniform texel buffers (set 0, binding 1, views of whole buffers, in that
// order). Every lane fetches the same texel,
// 4 elements of the streamed row at once, so no subgroup broadcasts: on lavapipe a broadcast
// inside a loop also scans the execution mask for its first active lane (a small loop per
// broadcast, ~30 instructions), which made the broadcasts about half of the windowed forward's
// work. The additions are the same, in the same order (d ascending), as the other variants'.
#include "codes.glsl"
layout(set = 0, binding = 1) uniform samplerBuffer texels[TEXEL_SLOTS];
#endif

layout(constant_id = 0) const uint WG = 64;
layout(constant_id = 1) const uint HD = 64;
layout(constant_id = 2) const uint SG = 8;  // subgroup size (the device's, fixed)
layout(constant_id = 3) const uint RQ = 1;  // forward: query rows per invocation
// 1: HD % 4 == 0 and every [*, HD] matrix a row pass loads or stores whole is 16-byte aligned
// (the host checks), so its owned rows move as vec4s: on lavapipe each buffer-reference access
// is a loop over the lanes, and 4x fewer of them made the forward's LLVM compile ~2x faster.
layout(constant_id = 4) const uint VEC4 = 0;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf q;      // [BH, NQ, HD]
    F32Buf k;      // [BH, NK, HD]
    F32Buf v;      // [BH, NK, HD]
    F32Buf o;      // [BH, NQ, HD]  fwd: written; delta: read
    F32Buf lse;    // [BH, NQ]      fwd: written; dkdv, dq: read
    F32Buf dout;   // [BH, NQ, HD]  backward passes
    F32Buf delta;  // [BH, NQ]      delta: written; dkdv, dq: read
    F32Buf g0;     // dkdv: dk [BH, NK, HD]; dq: dq [BH, NQ, HD]
    F32Buf g1;     // dkdv: dv [BH, NK, HD]
    uint nq;
    uint nk;
    uint bh;
    float scale;
    uint head0;    // *_w: the first head of this dispatch (y + 65535 z counts from it)
    uint wk;       // *_w: windows per head of each streamed matrix
} p;

const float LOG2E = 1.4426950408889634;
const float LN2 = 0.6931471805599453;
// A finite "minus infinity": exp2(NEG - m) is 0 for any finite m, and NEG - NEG is not NaN.
const float NEG = -1e30;

F32Buf at(F32Buf b, uint64_t elem) { return F32Buf(uint64_t(b) + elem * 4ul); }

// DST[OFF + d] = B[R, d] · SCALE for d < HD (a row an invocation owns), and the store back.
#define LOAD_ROW(DST, OFF, B, R, SCALE)                                                          \
    if (VEC4 != 0) {                                                                             \
        [[unroll]] for (uint d_ = 0; d_ < HD; d_ += 4) {                                         \
            vec4 x_ = load_vec4(Vec4Buf(uint64_t(B)), ((R) * HD + d_) / 4) * (SCALE);            \
            DST[(OFF) + d_] = x_.x;                                                              \
            DST[(OFF) + d_ + 1] = x_.y;                                                          \
            DST[(OFF) + d_ + 2] = x_.z;                                                          \
            DST[(OFF) + d_ + 3] = x_.w;                                                          \
        }                                                                                        \
    } else {                                                                                     \
        [[unroll]] for (uint d_ = 0; d_ < HD; d_++) DST[(OFF) + d_] = (B).v[(R) * HD + d_] * (SCALE); \
    }
#define STORE_ROW(B, R, SRC, OFF, SCALE)                                                         \
    if (VEC4 != 0) {                                                                             \
        [[unroll]] for (uint d_ = 0; d_ < HD; d_ += 4)                                           \
            Vec4Buf(uint64_t(B)).v[((R) * HD + d_) / 4] =                                        \
                vec4(SRC[(OFF) + d_], SRC[(OFF) + d_ + 1], SRC[(OFF) + d_ + 2], SRC[(OFF) + d_ + 3]) * (SCALE); \
    } else {                                                                                     \
        [[unroll]] for (uint d_ = 0; d_ < HD; d_++) (B).v[(R) * HD + d_] = SRC[(OFF) + d_] * (SCALE); \
    }

#if defined(PASS_DELTA)
void main() {
    uint i = linear_id(WG);
    if (i >= p.bh * p.nq) return;
    F32Buf G = at(p.dout, uint64_t(i) * HD);
    F32Buf O = at(p.o, uint64_t(i) * HD);
    float s = 0.0;
    [[unroll]] for (uint d = 0; d < HD; d++) s += G.v[d] * O.v[d];
    p.delta.v[i] = s;
}
#else

const uint NC = (HD + SG - 1) / SG;  // row chunks of SG elements
// Forward: keys per softmax block. One rescale per key costs little next to RQ rows of
// FMAs, and KB = 1 halves the unrolled code of KB = 4 at the same speed (4 heads × 1024
// tokens, D = 64, RQ = 8: 105 vs 104 ms, pipeline creation 7.6 vs 15.7 s).
const uint KB = 1;

// Loads chunk c of row r of a [*, HD] matrix spread over the subgroup: lane l gets element
// c*SG + l (0 past HD). Every lane of the subgroup then reads element c*SG + i with
// subgroupBroadcast(part, i): one load per SG elements instead of one per element.
float chunk(F32Buf m, uint r, uint c) {
    uint e = c * SG + gl_SubgroupInvocationID;
    return e < HD ? m.v[r * HD + min(e, HD - 1)] : 0.0;
}

#if defined(WINDOWED)
// chunk() of row r of the head whose windows start at `slot`.
float chunk_w(uint slot, uint r, uint c) {
    uint e = c * SG + gl_SubgroupInvocationID;
    uint g = r * HD + min(e, HD - 1);
    return e < HD ? win[slot + g / WINDOW_FLOATS].v[g % WINDOW_FLOATS] : 0.0;
}
#endif

void main() {
#if defined(WINDOWED)
    uint local_head = gl_WorkGroupID.z * 65535u + gl_WorkGroupID.y;
    uint head = p.head0 + local_head;
    uint slot0 = local_head * p.wk, slot1 = (gl_NumWorkGroups.y + local_head) * p.wk;
#define CHUNK_S0(j, c) chunk_w(slot0, j, c)
#define CHUNK_S1(j, c) chunk_w(slot1, j, c)
#else
    uint head = gl_WorkGroupID.z * 65535u + gl_WorkGroupID.y;
#if defined(PASS_DKDV)
#define CHUNK_S0(j, c) chunk(Q, j, c)
#define CHUNK_S1(j, c) chunk(DO, j, c)
#else
#define CHUNK_S0(j, c) chunk(K, j, c)
#define CHUNK_S1(j, c) chunk(V, j, c)
#endif
#endif
    if (head >= p.bh) return;  // uniform over the group
    uint64_t qoff = uint64_t(head) * p.nq * HD;
    uint64_t koff = uint64_t(head) * p.nk * HD;
    F32Buf Q = at(p.q, qoff);
    F32Buf K = at(p.k, koff);
    F32Buf V = at(p.v, koff);
    F32Buf DO = at(p.dout, qoff);
    F32Buf LSE = at(p.lse, uint64_t(head) * p.nq);
    F32Buf DL = at(p.delta, uint64_t(head) * p.nq);
    float qs = p.scale * LOG2E;
    // Rows past the end compute on a clamped row (every lane must take part in the subgroup
    // broadcasts) and write nothing.

#if defined(PASS_FWD)
    // ---- rows are queries, RQ of them per invocation; stream keys and values ----
    // Each broadcast element of a streamed row feeds RQ FMAs (one per owned query row), so the
    // broadcasts, which bind this kernel on lavapipe, are amortised over RQ rows.
    uint row0 = (gl_WorkGroupID.x * WG + gl_LocalInvocationID.x) * RQ;
#if defined(TEXELS)
    uint tbase = head * p.nk * (HD / 4); // the head's first texel of k and v
#endif
    float qr[RQ * HD];
    float acc[RQ * HD];
    float m[RQ];
    float l[RQ];
    [[unroll]] for (uint t = 0; t < RQ; t++) {
        uint r = min(row0 + t, p.nq - 1);
        LOAD_ROW(qr, t * HD, Q, r, qs)
        [[unroll]] for (uint d = 0; d < HD; d++) acc[t * HD + d] = 0.0;
        m[t] = NEG;
        l[t] = 0.0;
    }
    for (uint j0 = 0; j0 < p.nk; j0 += KB) {
        float x[RQ * KB];
        float mt[RQ];
        [[unroll]] for (uint t = 0; t < RQ; t++) mt[t] = m[t];
        [[unroll]] for (uint b = 0; b < KB; b++) {
            uint j = min(j0 + b, p.nk - 1);
            float s[RQ];
            [[unroll]] for (uint t = 0; t < RQ; t++) s[t] = 0.0;
#if defined(TEXELS)
            [[unroll]] for (uint c4 = 0; c4 < HD / 4; c4++) {
                vec4 kv = texelFetch(texels[0], int(tbase + j * (HD / 4) + c4));
                [[unroll]] for (uint e = 0; e < 4; e++)
                    [[unroll]] for (uint t = 0; t < RQ; t++) s[t] += qr[t * HD + 4 * c4 + e] * kv[e];
            }
#else
            [[unroll]] for (uint c = 0; c < NC; c++) {
                float part = CHUNK_S0(j, c);
                [[unroll]] for (uint i = 0; i < SG; i++) {
                    if (c * SG + i < HD) {
                        float kv = subgroupBroadcast(part, i);
                        [[unroll]] for (uint t = 0; t < RQ; t++) s[t] += qr[t * HD + c * SG + i] * kv;
                    }
                }
            }
#endif
            [[unroll]] for (uint t = 0; t < RQ; t++) {
                x[t * KB + b] = j0 + b < p.nk ? s[t] : NEG;
                mt[t] = max(mt[t], x[t * KB + b]);
            }
        }
        [[unroll]] for (uint t = 0; t < RQ; t++) {
            float corr = exp2(m[t] - mt[t]);
            l[t] *= corr;
            [[unroll]] for (uint d = 0; d < HD; d++) acc[t * HD + d] *= corr;
            m[t] = mt[t];
        }
        [[unroll]] for (uint b = 0; b < KB; b++) {
            uint j = min(j0 + b, p.nk - 1);
            float pj[RQ];
            [[unroll]] for (uint t = 0; t < RQ; t++) {
                pj[t] = exp2(x[t * KB + b] - m[t]);
                l[t] += pj[t];
            }
#if defined(TEXELS)
            [[unroll]] for (uint c4 = 0; c4 < HD / 4; c4++) {
                vec4 vv = texelFetch(texels[1], int(tbase + j * (HD / 4) + c4));
                [[unroll]] for (uint e = 0; e < 4; e++)
                    [[unroll]] for (uint t = 0; t < RQ; t++) acc[t * HD + 4 * c4 + e] += pj[t] * vv[e];
            }
#else
            [[unroll]] for (uint c = 0; c < NC; c++) {
                float part = CHUNK_S1(j, c);
                [[unroll]] for (uint i = 0; i < SG; i++) {
                    if (c * SG + i < HD) {
                        float vv = subgroupBroadcast(part, i);
                        [[unroll]] for (uint t = 0; t < RQ; t++) acc[t * HD + c * SG + i] += pj[t] * vv;
                    }
                }
            }
#endif
        }
    }
    F32Buf O = at(p.o, qoff);
    [[unroll]] for (uint t = 0; t < RQ; t++) {
        uint r = row0 + t;
        if (r < p.nq) {
            float inv = 1.0 / l[t];
            STORE_ROW(O, r, acc, t * HD, inv)
            LSE.v[r] = m[t] * LN2 + log(l[t]);
        }
    }
#elif defined(PASS_DQ)
    // ---- rows are queries, RQ of them per invocation; stream keys and values ----
    uint row0 = (gl_WorkGroupID.x * WG + gl_LocalInvocationID.x) * RQ;
#if defined(TEXELS)
    uint tbase = head * p.nk * (HD / 4); // the head's first texel of k and v
#endif
    float qr[RQ * HD];
    float dor[RQ * HD];
    float acc[RQ * HD];
    float l2[RQ];
    float dl[RQ];
    [[unroll]] for (uint t = 0; t < RQ; t++) {
        uint r = min(row0 + t, p.nq - 1);
        LOAD_ROW(qr, t * HD, Q, r, qs)
        LOAD_ROW(dor, t * HD, DO, r, 1.0)
        [[unroll]] for (uint d = 0; d < HD; d++) acc[t * HD + d] = 0.0;
        l2[t] = LSE.v[r] * LOG2E;
        dl[t] = DL.v[r];
    }
    for (uint j = 0; j < p.nk; j++) {
        float kp[NC];
        float s[RQ];
        float dp[RQ];
        [[unroll]] for (uint t = 0; t < RQ; t++) {
            s[t] = 0.0;
            dp[t] = 0.0;
        }
#if defined(TEXELS)
        vec4 kt[HD / 4];
        [[unroll]] for (uint c4 = 0; c4 < HD / 4; c4++) {
            kt[c4] = texelFetch(texels[0], int(tbase + j * (HD / 4) + c4));
            vec4 vt = texelFetch(texels[1], int(tbase + j * (HD / 4) + c4));
            [[unroll]] for (uint e = 0; e < 4; e++) {
                [[unroll]] for (uint t = 0; t < RQ; t++) {
                    s[t] += qr[t * HD + 4 * c4 + e] * kt[c4][e];
                    dp[t] += dor[t * HD + 4 * c4 + e] * vt[e];
                }
            }
        }
        float ds[RQ];
        [[unroll]] for (uint t = 0; t < RQ; t++) ds[t] = exp2(s[t] - l2[t]) * (dp[t] - dl[t]);
        [[unroll]] for (uint c4 = 0; c4 < HD / 4; c4++)
            [[unroll]] for (uint e = 0; e < 4; e++)
                [[unroll]] for (uint t = 0; t < RQ; t++) acc[t * HD + 4 * c4 + e] += ds[t] * kt[c4][e];
#else
        [[unroll]] for (uint c = 0; c < NC; c++) {
            kp[c] = CHUNK_S0(j, c);
            float vp = CHUNK_S1(j, c);
            [[unroll]] for (uint i = 0; i < SG; i++) {
                if (c * SG + i < HD) {
                    float kv = subgroupBroadcast(kp[c], i);
                    float vv = subgroupBroadcast(vp, i);
                    [[unroll]] for (uint t = 0; t < RQ; t++) {
                        s[t] += qr[t * HD + c * SG + i] * kv;
                        dp[t] += dor[t * HD + c * SG + i] * vv;
                    }
                }
            }
        }
        float ds[RQ];
        [[unroll]] for (uint t = 0; t < RQ; t++) ds[t] = exp2(s[t] - l2[t]) * (dp[t] - dl[t]);
        [[unroll]] for (uint c = 0; c < NC; c++) {
            [[unroll]] for (uint i = 0; i < SG; i++) {
                if (c * SG + i < HD) {
                    float kv = subgroupBroadcast(kp[c], i);
                    [[unroll]] for (uint t = 0; t < RQ; t++) acc[t * HD + c * SG + i] += ds[t] * kv;
                }
            }
        }
#endif
    }
    F32Buf DQ = at(p.g0, qoff);
    [[unroll]] for (uint t = 0; t < RQ; t++) {
        uint r = row0 + t;
        if (r < p.nq) {
            STORE_ROW(DQ, r, acc, t * HD, p.scale)
        }
    }

#elif defined(PASS_DKDV)
    // ---- rows are keys, RQ of them per invocation; stream queries, dO, lse and delta ----
    uint row0 = (gl_WorkGroupID.x * WG + gl_LocalInvocationID.x) * RQ;
#if defined(TEXELS)
    uint tbase = head * p.nq * (HD / 4); // the head's first texel of q and dO
#endif
    float kr[RQ * HD];
    float vr[RQ * HD];
    float dk[RQ * HD];
    float dv[RQ * HD];
    [[unroll]] for (uint t = 0; t < RQ; t++) {
        uint r = min(row0 + t, p.nk - 1);
        LOAD_ROW(kr, t * HD, K, r, qs)
        LOAD_ROW(vr, t * HD, V, r, 1.0)
        [[unroll]] for (uint d = 0; d < HD; d++) {
            dk[t * HD + d] = 0.0;
            dv[t * HD + d] = 0.0;
        }
    }
    for (uint i = 0; i < p.nq; i++) {
        float qp[NC];
        float gp[NC];
        float s[RQ];
        float dp[RQ];
        [[unroll]] for (uint t = 0; t < RQ; t++) {
            s[t] = 0.0;
            dp[t] = 0.0;
        }
#if defined(TEXELS)
        vec4 qt[HD / 4];
        vec4 gt[HD / 4];
        [[unroll]] for (uint c4 = 0; c4 < HD / 4; c4++) {
            qt[c4] = texelFetch(texels[0], int(tbase + i * (HD / 4) + c4));
            gt[c4] = texelFetch(texels[1], int(tbase + i * (HD / 4) + c4));
            [[unroll]] for (uint e = 0; e < 4; e++) {
                [[unroll]] for (uint t = 0; t < RQ; t++) {
                    s[t] += kr[t * HD + 4 * c4 + e] * qt[c4][e];
                    dp[t] += vr[t * HD + 4 * c4 + e] * gt[c4][e];
                }
            }
        }
#else
        [[unroll]] for (uint c = 0; c < NC; c++) {
            qp[c] = CHUNK_S0(i, c);
            gp[c] = CHUNK_S1(i, c);
            [[unroll]] for (uint e = 0; e < SG; e++) {
                if (c * SG + e < HD) {
                    float qv = subgroupBroadcast(qp[c], e);
                    float gv = subgroupBroadcast(gp[c], e);
                    [[unroll]] for (uint t = 0; t < RQ; t++) {
                        s[t] += kr[t * HD + c * SG + e] * qv;
                        dp[t] += vr[t * HD + c * SG + e] * gv;
                    }
                }
            }
        }
#endif
        float li = LSE.v[i] * LOG2E;
        float di = DL.v[i];
        float pi[RQ];
        float ds[RQ];
        [[unroll]] for (uint t = 0; t < RQ; t++) {
            pi[t] = exp2(s[t] - li);
            ds[t] = pi[t] * (dp[t] - di);
        }
#if defined(TEXELS)
        [[unroll]] for (uint c4 = 0; c4 < HD / 4; c4++) {
            [[unroll]] for (uint e = 0; e < 4; e++) {
                [[unroll]] for (uint t = 0; t < RQ; t++) {
                    dv[t * HD + 4 * c4 + e] += pi[t] * gt[c4][e];
                    dk[t * HD + 4 * c4 + e] += ds[t] * qt[c4][e];
                }
            }
        }
#else
        [[unroll]] for (uint c = 0; c < NC; c++) {
            [[unroll]] for (uint e = 0; e < SG; e++) {
                if (c * SG + e < HD) {
                    float gv = subgroupBroadcast(gp[c], e);
                    float qv = subgroupBroadcast(qp[c], e);
                    [[unroll]] for (uint t = 0; t < RQ; t++) {
                        dv[t * HD + c * SG + e] += pi[t] * gv;
                        dk[t * HD + c * SG + e] += ds[t] * qv;
                    }
                }
            }
        }
#endif
    }
    F32Buf DK = at(p.g0, koff);
    F32Buf DV = at(p.g1, koff);
    [[unroll]] for (uint t = 0; t < RQ; t++) {
        uint r = row0 + t;
        if (r < p.nk) {
            STORE_ROW(DK, r, dk, t * HD, p.scale)
            STORE_ROW(DV, r, dv, t * HD, 1.0)
        }
    }
#endif
}
#endif
