#version 460
//! variant reduce_seg PASS_SEG
//! variant reduce_cols PASS_COLS
//! variant reduce_bwd PASS_BWD
// Deterministic reductions (fixed tree order, no atomics).
//
// reduce_seg: x is [rows, cols]; every row is cut into `spr` segments of `seg` elements (the
//   last one shorter); one work group reduces one segment into y[row*spr + s], so y is
//   [rows, spr]. The host repeats the pass until spr == 1.
//   op 0: sum · scale; op 1: max with argmax (first index on ties; idx_in, when set, holds the
//   column index of every input element from an earlier pass); op 2: Σ (x - x2)² · scale.
//   WG must be a power of two.
// reduce_cols: a (and b) are [batches, rows, cols]; out[bt, k, col] = Σ over rows
//   k*chunk .. min((k+1)*chunk, rows) of a (op 0) or a·b (op 1), summed in row order.
//   Grid: (ceil(cols/WG), chunks, batches).
// reduce_bwd: elementwise over n = rows·cols with r = i / cols, col = i % cols.
//   op 0: out = gy[r]·scale; op 1: out = col == idx[r] ? gy[r] : 0;
//   op 2 (mse): d = 2·(a - b)·scale·gy[0]; out = d and, when out2 is set, out2 = -d.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "codes.glsl"

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    uint64_t a;      // seg: x       cols: a     bwd: gy
    uint64_t b;      // seg: x2      cols: b     bwd: idx
    uint64_t c;      // seg: idx_in              bwd: a
    uint64_t d;      // seg: y       cols: out   bwd: b
    uint64_t e;      // seg: idx_out             bwd: out
    uint64_t f;      //                          bwd: out2
    uint n0;         // seg: segments (rows*spr) cols: batches  bwd: n
    uint n1;         // seg: cols                cols: rows     bwd: cols
    uint n2;         // seg: seg                 cols: cols
    uint n3;         // seg: spr                 cols: chunk
    uint op;
    float scale;
} p;

#if defined(PASS_SEG)
shared float s_v[256];
shared uint s_i[256];

// True when (vb, ib) beats (va, ia) for max: larger, or equal with the smaller index.
bool better(float va, uint ia, float vb, uint ib) {
    return vb > va || (vb == va && ib < ia);
}

void main() {
    uint g = gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x;
    if (g >= p.n0) return; // uniform over the work group
    uint t = gl_LocalInvocationID.x;
    uint row = g / p.n3;
    uint s = g % p.n3;
    uint lo = s * p.n2;
    uint hi = min(lo + p.n2, p.n1);
    uint base = row * p.n1;
    F32Buf x = F32Buf(p.a);
    if (p.op == SEG_MAX) {
        float v = -1.0 / 0.0;
        uint vi = 0xffffffffu;
        bool chained = p.c != 0;
        U32Buf idx_in = U32Buf(p.c);
        for (uint j = lo + t; j < hi; j += WG) {
            float xv = x.v[base + j];
            uint xi = chained ? idx_in.v[base + j] : j;
            if (vi == 0xffffffffu || better(v, vi, xv, xi)) { v = xv; vi = xi; }
        }
        s_v[t] = v;
        s_i[t] = vi;
        barrier();
        for (uint h = WG / 2; h > 0; h >>= 1) {
            if (t < h) {
                float vb = s_v[t + h];
                uint ib = s_i[t + h];
                if (ib != 0xffffffffu && (s_i[t] == 0xffffffffu || better(s_v[t], s_i[t], vb, ib))) {
                    s_v[t] = vb;
                    s_i[t] = ib;
                }
            }
            barrier();
        }
        if (t == 0) {
            F32Buf(p.d).v[g] = s_v[0];
            U32Buf(p.e).v[g] = s_i[0];
        }
    } else {
        float acc = 0.0;
        if (p.op == SEG_SQDIFF) {
            F32Buf x2 = F32Buf(p.b);
            for (uint j = lo + t; j < hi; j += WG) {
                float dd = x.v[base + j] - x2.v[base + j];
                acc += dd * dd;
            }
        } else {
            for (uint j = lo + t; j < hi; j += WG) acc += x.v[base + j];
        }
        s_v[t] = acc;
        barrier();
        for (uint h = WG / 2; h > 0; h >>= 1) {
            if (t < h) s_v[t] += s_v[t + h];
            barrier();
        }
        if (t == 0) F32Buf(p.d).v[g] = s_v[0] * p.scale;
    }
}
#elif defined(PASS_COLS)
void main() {
    uint col = gl_WorkGroupID.x * WG + gl_LocalInvocationID.x;
    uint k = gl_WorkGroupID.y;
    uint bt = gl_WorkGroupID.z;
    uint rows = p.n1, cols = p.n2, chunk = p.n3;
    if (col >= cols) return;
    uint r0 = k * chunk;
    uint r1 = min(r0 + chunk, rows);
    F32Buf a = F32Buf(p.a);
    F32Buf b = F32Buf(p.b);
    float acc = 0.0;
    uint i = (bt * rows + r0) * cols + col;
    if (p.op == COLS_SUM_PRODUCT) {
        for (uint r = r0; r < r1; r++, i += cols) acc += a.v[i] * b.v[i];
    } else {
        for (uint r = r0; r < r1; r++, i += cols) acc += a.v[i];
    }
    uint chunks = gl_NumWorkGroups.y;
    F32Buf(p.d).v[(bt * chunks + k) * cols + col] = acc;
}
#else
void main() {
    uint i = linear_id(WG);
    if (i >= p.n0) return;
    uint r = i / p.n1;
    uint col = i % p.n1;
    F32Buf gy = F32Buf(p.a);
    F32Buf o = F32Buf(p.e);
    if (p.op == RBWD_BROADCAST) {
        o.v[i] = gy.v[r] * p.scale;
    } else if (p.op == RBWD_ARGMAX) {
        o.v[i] = col == U32Buf(p.b).v[r] ? gy.v[r] : 0.0;
    } else {
        float dd = 2.0 * (F32Buf(p.c).v[i] - F32Buf(p.d).v[i]) * p.scale * gy.v[0];
        o.v[i] = dd;
        if (p.f != 0) F32Buf(p.f).v[i] = -dd;
    }
}
#endif
