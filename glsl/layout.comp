#version 460
// General strided copy over a rank-<=6 index space (leading dims padded with size 1):
// dst[dst_off + sum_d c_d * dstr[d]] (+)= src[src_off + sum_d c_d * sstr[d]] for every index
// (c_0..c_5) of `shape`. Elements are moved as 32-bit words, so f32 and u32 copy bit-exactly;
// with acc != 0 the words are f32 and are added to dst. Serves permute, slice, concat,
// broadcast_to (stride 0) and the slice backward. dst positions must be distinct (host checks).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(constant_id = 0) const uint WG = 256;
// Elements per invocation, consecutive along the last dimension: the index decomposition (integer
// divisions, which llvmpipe runs lane by lane) is paid once per CH elements.
layout(constant_id = 1) const uint CH = 8;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    U32Buf src;
    U32Buf dst;
    uint n;      // work items: rows (the product of all but the last dim) × ceil(last / CH)
    uint src_off;
    uint dst_off;
    uint acc;
    uint rank;   // dims in use (the last `rank` entries of the arrays)
    uint pad_;
    uint shape[6];
    uint sstr[6];
    uint dstr[6];
} p;

void main() {
    uint i = linear_id(WG);
    if (i >= p.n) return;
    uint inner = p.shape[5];
    uint chunks = (inner + CH - 1u) / CH;
    uint rem = i / chunks;
    uint j0 = (i % chunks) * CH;
    uint si = p.src_off + j0 * p.sstr[5];
    uint di = p.dst_off + j0 * p.dstr[5];
    for (int d = 4; d >= 6 - int(p.rank); --d) {
        uint c = rem % p.shape[d];
        rem /= p.shape[d];
        si += c * p.sstr[d];
        di += c * p.dstr[d];
    }
    uint j1 = min(j0 + CH, inner);
    for (uint j = j0; j < j1; ++j) {
        uint v = p.src.v[si];
        if (p.acc != 0u) {
            v = floatBitsToUint(uintBitsToFloat(p.dst.v[di]) + uintBitsToFloat(v));
        }
        p.dst.v[di] = v;
        si += p.sstr[5];
        di += p.dstr[5];
    }
}
