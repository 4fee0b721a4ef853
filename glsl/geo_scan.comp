#version 460
//! variant geo_scan_block PASS_BLOCK
//! variant geo_scan_add PASS_ADD
// In-place exclusive prefix sum of u32 (src/geometry/flexicubes.rs::scan). Each work group scans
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
    for (uint k = 0; k < PER; k++) {
        uint idx = base + k;
        v[k] = idx < n ? p.data.v[idx] : 0u;
        s += v[k];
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
    for (uint k = 0; k < PER; k++) {
        uint idx = base + k;
        if (idx < n) p.data.v[idx] = excl;
        excl += v[k];
    }
    if (t == WG - 1) {
        p.sums.v[block] = sh[t];
        if (p.write_total != 0u) p.total.v[p.slot] = sh[t];
    }
#else
    uint add = p.sums.v[block];
    for (uint k = 0; k < PER; k++) {
        uint idx = base + k;
        if (idx < n) p.data.v[idx] += add;
    }
#endif
}
