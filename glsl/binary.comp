#version 460
//! variant binary_f32 PASS_BINARY
//! variant sum_to_shape_f32 PASS_SUM
// binary_f32: y[i] = a[ai] OP b[bi] over the (broadcast) output index space of rank <= 6,
// leading dims padded with size 1; broadcast dims carry stride 0; rank 0: flat, in vec4s.
// OP: 0 add, 1 sub, 2 mul, 3 div, 4 a + s, 5 a * s (b unread).
// sum_to_shape_f32: deterministic reduction. Output t = j * chunks + c sums, in index order,
// the reduced elements [c * chunk_len, min(r, (c + 1) * chunk_len)) of output j; j walks the
// kept dims (kshape/kstr) and k walks the reduced dims (rshape/rstr), strides into x.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "codes.glsl"

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

#if defined(PASS_BINARY)
layout(push_constant, scalar) uniform Push {
    F32Buf a;
    F32Buf b;
    F32Buf y;
    uint n;
    uint op;
    float s;
    uint rank;   // dims in use (the last `rank` entries of the arrays)
    uint shape[6];
    uint astr[6];
    uint bstr[6];
} p;

// One op on a vec4 (a flat launch) or a float.
#define APPLY(x, bv, r) \
    switch (p.op) { \
        case BIN_ADD: r = x + (bv); break; \
        case BIN_SUB: r = x - (bv); break; \
        case BIN_MUL: r = x * (bv); break; \
        case BIN_DIV: r = x / (bv); break; \
        case BIN_ADD_SCALAR: r = x + p.s; break; \
        default: r = x * p.s; break; \
    }

void main() {
    uint i = linear_id(WG);
    if (i >= p.n) return;
    if (p.rank == 0u) {
        // Flat (the host's choice): a, b and y contiguous, one shape, 16-byte aligned; n and i
        // count vec4s. No index decomposition (integer divisions run lane by lane on llvmpipe)
        // and a quarter of the loads.
        vec4 x4 = load_vec4(Vec4Buf(uint64_t(p.a)), i);
        vec4 r4;
        APPLY(x4, load_vec4(Vec4Buf(uint64_t(p.b)), i), r4)
        Vec4Buf(uint64_t(p.y)).v[i] = r4;
        return;
    }
    uint ai = 0u;
    uint bi = 0u;
    uint rem = i;
    for (int d = 5; d >= 6 - int(p.rank); --d) {
        uint c = rem % p.shape[d];
        rem /= p.shape[d];
        ai += c * p.astr[d];
        bi += c * p.bstr[d];
    }
    float x = p.a.v[ai];
    float r;
    APPLY(x, p.b.v[bi], r)
    p.y.v[i] = r;
}
#else
layout(push_constant, scalar) uniform Push {
    F32Buf x;
    F32Buf y;
    uint n;
    uint chunks;
    uint chunk_len;
    uint ranks;  // kept dims in use | reduced dims in use << 16 (last entries of the arrays)
    uint kshape[6];
    uint kstr[6];
    uint rshape[6];
    uint rstr[6];
} p;

void main() {
    uint t = linear_id(WG);
    if (t >= p.n) return;
    uint j = t / p.chunks;
    uint c = t % p.chunks;
    int klo = 6 - int(p.ranks & 0xffffu);
    int rlo = 6 - int(p.ranks >> 16);
    uint off = 0u;
    uint rem = j;
    for (int d = 5; d >= klo; --d) {
        off += (rem % p.kshape[d]) * p.kstr[d];
        rem /= p.kshape[d];
    }
    uint r = 1u;
    for (int d = 5; d >= rlo; --d) {
        r *= p.rshape[d];
    }
    uint k0 = c * p.chunk_len;
    uint k1 = min(r, k0 + p.chunk_len);
    uint idx[6];
    uint q = k0;
    for (int d = 0; d < 6; ++d) {
        idx[d] = 0u;
    }
    for (int d = 5; d >= rlo; --d) {
        idx[d] = q % p.rshape[d];
        q /= p.rshape[d];
        off += idx[d] * p.rstr[d];
    }
    float acc = 0.0;
    for (uint k = k0; k < k1; ++k) {
        acc += p.x.v[off];
        // Advance the reduced index (row-major), carrying into outer dims.
        int d = 5;
        idx[d] += 1u;
        off += p.rstr[d];
        while (d > 0 && idx[d] == p.rshape[d]) {
            off -= p.rshape[d] * p.rstr[d];
            idx[d] = 0u;
            d -= 1;
            idx[d] += 1u;
            off += p.rstr[d];
        }
    }
    p.y.v[t] = acc;
}
#endif
