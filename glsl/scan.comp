#version 460
//! variant scan_block PASS_BLOCK
//! variant scan_add PASS_ADD
// In-place exclusive prefix sum of u32 (src/ops/scan.rs). Each work group scans
// WG*16 elements and writes its total to sums[block]; the host recurses on `sums` and then adds
// the scanned block offsets back (PASS_ADD). The single top-level block writes the grand total to
// total[slot], so the count never leaves the GPU until the caller reads it.
// len_slot > 0: only the first min(n, total[len_slot - 1]) elements are scanned (a length that
// an earlier pass left on the GPU); blocks past it leave their data alone and report 0.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    U32Buf data;
    U32Buf sums;
    U32Buf total;
    uint n;
    uint slot;
    uint write_total;
    uint len_slot;
} p;

const uint PER = 16;
// Pairs of elements move as one 64-bit access where both are in range (a lane's PER elements
// start 64-byte aligned; U64Buf in common.glsl): on llvmpipe an access costs the same per
// component whatever its width.
shared uint sh[WG];

void main() {
    uint block = gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x;
    if (block * WG * PER >= p.n) return;  // whole group: spill groups of grid_1d
    uint t = gl_LocalInvocationID.x;
    uint n = p.len_slot > 0u ? min(p.n, p.total.v[p.len_slot - 1u]) : p.n;
    if (block * WG * PER >= n) {
#if defined(PASS_BLOCK)
        if (t == 0u) {
            p.sums.v[block] = 0u;
            // An empty scan still reports its total.
            if (p.write_total != 0u) p.total.v[p.slot] = 0u;
        }
#endif
        return;
    }
    uint base = block * WG * PER + t * PER;
#if defined(PASS_BLOCK)
    uint v[PER];
    uint s = 0;
    U64Buf d2 = U64Buf(uint64_t(p.data));
    for (uint k = 0; k < PER; k += 2u) {
        uint idx = base + k;
        if (idx + 1u < n) {
            uint64_t x = d2.v[idx >> 1];
            v[k] = uint(x);
            v[k + 1u] = uint(x >> 32);
        } else {
            v[k] = idx < n ? p.data.v[idx] : 0u;
            v[k + 1u] = 0u;
        }
        s += v[k] + v[k + 1u];
    }
    sh[t] = s;
    barrier();
    for (uint off = 1; off < WG; off <<= 1) {
        uint x = t >= off ? sh[t - off] : 0u;
        barrier();
        sh[t] += x;
        barrier();
    }
    uint excl = sh[t] - s;
    for (uint k = 0; k < PER; k += 2u) {
        uint idx = base + k;
        uint e0 = excl, e1 = excl + v[k];
        excl = e1 + v[k + 1u];
        if (idx + 1u < n) {
            d2.v[idx >> 1] = uint64_t(e0) | (uint64_t(e1) << 32);
        } else if (idx < n) {
            p.data.v[idx] = e0;
        }
    }
    if (t == WG - 1) {
        p.sums.v[block] = sh[t];
        if (p.write_total != 0u) p.total.v[p.slot] = sh[t];
    }
#else
    uint add = p.sums.v[block];
    U64Buf d2 = U64Buf(uint64_t(p.data));
    for (uint k = 0; k < PER; k += 2u) {
        uint idx = base + k;
        if (idx + 1u < n) {
            uint64_t x = d2.v[idx >> 1];
            d2.v[idx >> 1] = uint64_t(uint(x) + add) | (uint64_t(uint(x >> 32) + add) << 32);
        } else if (idx < n) {
            p.data.v[idx] += add;
        }
    }
#endif
}
