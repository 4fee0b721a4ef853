#version 460
// General strided copy over a rank-<=6 index space (leading dims padded with size 1):
// dst[dst_off + sum_d c_d * dstr[d]] (+)= src[src_off + sum_d c_d * sstr[d]] for every index
// (c_0..c_5) of `shape`. Elements are moved as 32-bit words, so f32 and u32 copy bit-exactly;
// with acc != 0 the words are f32 and are added to dst. Serves permute, slice, concat,
// broadcast_to (stride 0) and the slice backward. dst positions must be distinct (host checks).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    U32Buf src;
    U32Buf dst;
    uint n;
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
    uint si = p.src_off;
    uint di = p.dst_off;
    uint rem = i;
    for (int d = 5; d >= 6 - int(p.rank); --d) {
        uint c = rem % p.shape[d];
        rem /= p.shape[d];
        si += c * p.sstr[d];
        di += c * p.dstr[d];
    }
    uint v = p.src.v[si];
    if (p.acc != 0u) {
        v = floatBitsToUint(uintBitsToFloat(p.dst.v[di]) + uintBitsToFloat(v));
    }
    p.dst.v[di] = v;
}
