#version 460
//! variant attention_fwd PASS_FWD
//! variant attention_bwd_delta PASS_DELTA
//! variant attention_bwd_dkdv PASS_DKDV
//! variant attention_bwd_dq PASS_DQ
// Flash-style multi-head scaled-dot-product attention, f32, contiguous [BH, N, D] per tensor.
//
// Memory is linear in the sequence lengths: the Nq x Nk score matrix is never stored. A work
// group owns WG rows (one invocation per row, the row's vectors in registers) and streams the
// other side through shared memory in tiles of BC rows.
//
//   fwd   (rows = queries, tiles = keys/values): online softmax; writes o and the per-row
//         logsumexp lse = log(sum_j exp(scale * q.k_j)) (natural log).
//   delta (one invocation per query row): delta_i = sum_d dO_id * O_id.
//   dkdv  (rows = keys, tiles = queries, dO, lse, delta): recomputes P from q, k and lse;
//         dv_j = sum_i p_ij dO_i, dk_j = scale * sum_i p_ij (dO_i.v_j - delta_i) q_i.
//   dq    (rows = queries, tiles = keys/values): dq_i = scale * sum_j p_ij (dO_i.v_j - delta_i) k_j.
// Every output element is written by exactly one invocation: no atomics, deterministic.
//
// Specialization constants: 0 WG (rows per group), 1 HD (head dim D), 2 BC (tile rows).
// Grid: x = row blocks, y/z = head index (y + 65535 z), heads >= bh exit (uniformly per group).
// Exponentials run in base 2: scores are pre-multiplied by scale * log2(e).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#extension GL_EXT_control_flow_attributes : require
#extension GL_KHR_shader_subgroup_vote : require

layout(constant_id = 0) const uint WG = 64;
layout(constant_id = 1) const uint HD = 64;
layout(constant_id = 2) const uint BC = 32;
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
} p;

const float LOG2E = 1.4426950408889634;
const float LN2 = 0.6931471805599453;
// A finite "minus infinity": exp2(NEG - m) is 0 for any finite m, and NEG - NEG is not NaN.
const float NEG = -1e30;

F32Buf at(F32Buf b, uint64_t elem) { return F32Buf(uint64_t(b) + elem * 4ul); }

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

shared float sa[BC * HD];  // fwd, dq: k tile; dkdv: q tile
shared float sb[BC * HD];  // fwd, dq: v tile; dkdv: dO tile
#if defined(PASS_DKDV)
shared float sl[BC];       // lse * log2(e) of the tile's queries (+huge past the end: p = 0)
shared float sd[BC];       // delta of the tile's queries
#endif

// Loads rows [r0, r0 + BC) of two [n, HD] matrices into sa, sb; rows past n read as 0.
void load_tile(F32Buf a, F32Buf b, uint r0, uint n) {
    uint lim = (min(r0 + BC, n) - r0) * HD;
    uint off = r0 * HD;
    [[unroll]] for (uint c = 0; c < (BC * HD + WG - 1) / WG; c++) {
        uint e = c * WG + gl_LocalInvocationID.x;
        if (e < BC * HD) {
            bool in_range = e < lim;
            sa[e] = in_range ? a.v[off + e] : 0.0;
            sb[e] = in_range ? b.v[off + e] : 0.0;
        }
    }
}

void main() {
    uint head = gl_WorkGroupID.z * 65535u + gl_WorkGroupID.y;
    if (head >= p.bh) return;  // uniform over the group: before any barrier
    uint row = gl_WorkGroupID.x * WG + gl_LocalInvocationID.x;
    uint64_t qoff = uint64_t(head) * p.nq * HD;
    uint64_t koff = uint64_t(head) * p.nk * HD;
    F32Buf Q = at(p.q, qoff);
    F32Buf K = at(p.k, koff);
    F32Buf V = at(p.v, koff);
    float qs = p.scale * LOG2E;

#if defined(PASS_FWD) || defined(PASS_DQ)
    // ---- rows are queries; stream keys and values ----
    bool live = row < p.nq;
    uint r = live ? row : 0;
    float qr[HD];
    [[unroll]] for (uint d = 0; d < HD; d++) qr[d] = live ? Q.v[r * HD + d] * qs : 0.0;
    float acc[HD];
    [[unroll]] for (uint d = 0; d < HD; d++) acc[d] = 0.0;
#if defined(PASS_FWD)
    float m = NEG;
    float l = 0.0;
#else
    F32Buf DO = at(p.dout, qoff);
    float dor[HD];
    [[unroll]] for (uint d = 0; d < HD; d++) dor[d] = live ? DO.v[r * HD + d] : 0.0;
    float l2 = live ? at(p.lse, uint64_t(head) * p.nq).v[r] * LOG2E : 0.0;
    float dl = live ? at(p.delta, uint64_t(head) * p.nq).v[r] : 0.0;
#endif
    for (uint j0 = 0; j0 < p.nk; j0 += BC) {
        barrier();
        load_tile(K, V, j0, p.nk);
        barrier();
        uint jn = min(BC, p.nk - j0);
#if defined(PASS_FWD)
        for (uint j = 0; j < jn; j++) {
            float x = 0.0;
            [[unroll]] for (uint d = 0; d < HD; d++) x += qr[d] * sa[j * HD + d];
            // Rescale only when the running max grows (rarely after the first keys); the vote
            // keeps the branch uniform, so SIMD implementations skip it as a whole.
            if (subgroupAny(x > m)) {
                float mn = max(m, x);
                float corr = exp2(m - mn);
                l *= corr;
                [[unroll]] for (uint d = 0; d < HD; d++) acc[d] *= corr;
                m = mn;
            }
            float pj = exp2(x - m);
            l += pj;
            [[unroll]] for (uint d = 0; d < HD; d++) acc[d] += pj * sb[j * HD + d];
        }
#else
        for (uint j = 0; j < jn; j++) {
            float x = 0.0;
            float dp = 0.0;
            [[unroll]] for (uint d = 0; d < HD; d++) {
                x += qr[d] * sa[j * HD + d];
                dp += dor[d] * sb[j * HD + d];
            }
            float pj = exp2(x - l2);
            float ds = pj * (dp - dl);
            [[unroll]] for (uint d = 0; d < HD; d++) acc[d] += ds * sa[j * HD + d];
        }
#endif
    }
    if (!live) return;
#if defined(PASS_FWD)
    float inv = 1.0 / l;
    F32Buf O = at(p.o, qoff);
    [[unroll]] for (uint d = 0; d < HD; d++) O.v[row * HD + d] = acc[d] * inv;
    at(p.lse, uint64_t(head) * p.nq).v[row] = m * LN2 + log(l);
#else
    F32Buf DQ = at(p.g0, qoff);
    [[unroll]] for (uint d = 0; d < HD; d++) DQ.v[row * HD + d] = acc[d] * p.scale;
#endif

#elif defined(PASS_DKDV)
    // ---- rows are keys; stream queries, dO, lse and delta ----
    bool live = row < p.nk;
    uint r = live ? row : 0;
    float kr[HD];
    float vr[HD];
    float dk[HD];
    float dv[HD];
    [[unroll]] for (uint d = 0; d < HD; d++) {
        kr[d] = live ? K.v[r * HD + d] * qs : 0.0;
        vr[d] = live ? V.v[r * HD + d] : 0.0;
        dk[d] = 0.0;
        dv[d] = 0.0;
    }
    F32Buf DO = at(p.dout, qoff);
    F32Buf LSE = at(p.lse, uint64_t(head) * p.nq);
    F32Buf DL = at(p.delta, uint64_t(head) * p.nq);
    for (uint i0 = 0; i0 < p.nq; i0 += BC) {
        barrier();
        load_tile(Q, DO, i0, p.nq);
        // BC <= WG (host side): one element per invocation.
        uint e = gl_LocalInvocationID.x;
        if (e < BC) {
            bool in_range = i0 + e < p.nq;
            sl[e] = in_range ? LSE.v[i0 + e] * LOG2E : -NEG;
            sd[e] = in_range ? DL.v[i0 + e] : 0.0;
        }
        barrier();
        uint in_ = min(BC, p.nq - i0);
        for (uint i = 0; i < in_; i++) {
            float x = 0.0;
            float dp = 0.0;
            [[unroll]] for (uint d = 0; d < HD; d++) {
                x += kr[d] * sa[i * HD + d];
                dp += vr[d] * sb[i * HD + d];
            }
            float pi = exp2(x - sl[i]);
            float ds = pi * (dp - sd[i]);
            [[unroll]] for (uint d = 0; d < HD; d++) {
                dv[d] += pi * sb[i * HD + d];
                dk[d] += ds * sa[i * HD + d];
            }
        }
    }
    if (!live) return;
    F32Buf DK = at(p.g0, koff);
    F32Buf DV = at(p.g1, koff);
    [[unroll]] for (uint d = 0; d < HD; d++) {
        DK.v[row * HD + d] = dk[d] * p.scale;
        DV.v[row * HD + d] = dv[d];
    }
#endif
}
#endif
