#version 460
// Exact nearest neighbour of each query point among reference points binned in a uniform grid
// of cubic cells (built on the host, see src/eval/nn.rs). The search visits Chebyshev rings of
// cells around the query's (clamped) cell, r = 0, 1, 2, ...; after ring r every unvisited point
// lies at least r·h + m away (m: the query's distance to the nearest face of its own cell,
// clamped at 0), so the search stops as soon as the best squared distance is ≤ (r·h + m)².
// pts: reference points sorted by cell, xyz + original index (as float bits) in w.
// cells: prefix offsets into pts, one per cell plus the end (cell id = (z·ny + y)·nx + x).
// Cells, rows and z slabs that lie entirely outside the ball of the current best distance are
// skipped without loading their offsets, and row scans are clipped to the ball's x extent.
// queries: xyz + original index bits in w (in Morton order of their cells, so neighbouring
// invocations walk the same cells); results go to out_d[idx] (squared) / out_i[idx].
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#extension GL_EXT_control_flow_attributes : require
#extension GL_KHR_shader_subgroup_ballot : require

layout(constant_id = 0) const uint WG = 64;
layout(constant_id = 1) const uint SG = 8;  // subgroup size (the device's; WG is a multiple)
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    Vec4Buf pts;
    U32Buf cells;
    Vec4Buf queries;
    F32Buf out_d;
    U32Buf out_i;
    vec3 lo;
    float h;
    ivec3 dims;
    uint nq;
} p;

void scan(uint a, uint b, vec3 q, inout float best, inout uint bi, inout vec3 bp) {
    for (uint j = a; j < b; ++j) {
        vec4 r = load_vec4(p.pts, j);
        vec3 d = r.xyz - q;
        float d2 = dot(d, d);
        if (d2 < best) { best = d2; bi = floatBitsToUint(r.w); bp = r.xyz; }
    }
}

// Squared distance from coordinate v to cell slab [lo + i·h, lo + (i+1)·h) along one axis.
float slab2(float v, float lo, float h, int i) {
    float a = lo + float(i) * h;
    float d = max(max(a - v, v - (a + h)), 0.0);
    return d * d;
}

void main() {
    uint t = linear_id(WG);
    // Invocations past the end repeat the last query (the subgroup stays whole for the
    // broadcasts below) and write nothing.
    bool live = t < p.nq;
    vec4 qv = p.queries.v[min(t, p.nq - 1u)];
    vec3 q = qv.xyz;
    vec3 rel = (q - p.lo) / p.h;
    ivec3 c = clamp(ivec3(floor(rel)), ivec3(0), p.dims - 1);
    vec3 f = rel - vec3(c);                       // position inside the cell, in cell units
    float m = max(0.0, min(min(min(f.x, 1.0 - f.x), min(f.y, 1.0 - f.y)), min(f.z, 1.0 - f.z))) * p.h;
    int maxr = max(max(p.dims.x, p.dims.y), p.dims.z);
    float best = 1.0 / 0.0;
    uint bi = 0xffffffffu;
    vec3 bp = vec3(0.0);
    // Ring 0 (the query's own cell), then every lane tries the points its subgroup neighbours
    // found: the queries are spatially sorted, so this usually gives a tight bound before the
    // rings that cost the most loads.
    uint own = uint((c.z * p.dims.y + c.y) * p.dims.x + c.x);
    scan(p.cells.v[own], p.cells.v[own + 1u], q, best, bi, bp);
    [[unroll]] for (uint k = 0u; k < SG; ++k) {
        vec3 o = subgroupBroadcast(bp, k);
        uint oi = subgroupBroadcast(bi, k);
        vec3 d = o - q;
        float d2 = dot(d, d);
        if (oi != 0xffffffffu && d2 < best) { best = d2; bi = oi; bp = o; }
    }
    for (int r = 1; r <= maxr; ++r) {
        float lb0 = float(r - 1) * p.h + m;
        if (best <= lb0 * lb0) break;
        int z0 = max(c.z - r, 0), z1 = min(c.z + r, p.dims.z - 1);
        int y0 = max(c.y - r, 0), y1 = min(c.y + r, p.dims.y - 1);
        int x0 = max(c.x - r, 0), x1 = min(c.x + r, p.dims.x - 1);
        for (int z = z0; z <= z1; ++z) {
            bool zface = abs(z - c.z) == r;
            float dz2 = slab2(q.z, p.lo.z, p.h, z);
            if (dz2 > best) continue;              // the whole slab is farther than the best
            for (int y = y0; y <= y1; ++y) {
                float dyz2 = dz2 + slab2(q.y, p.lo.y, p.h, y);
                if (dyz2 > best) continue;         // the whole row is
                uint row = uint((z * p.dims.y + y) * p.dims.x);
                if (zface || abs(y - c.y) == r) {
                    // Only the cells of the row that reach into the ball of radius √best.
                    int a = x0, b = x1;
                    if (best < 1.0 / 0.0) {
                        float s = sqrt(best - dyz2);
                        a = max(a, int(floor((q.x - s - p.lo.x) / p.h)));
                        b = min(b, int(floor((q.x + s - p.lo.x) / p.h)));
                    }
                    if (a <= b) scan(p.cells.v[row + uint(a)], p.cells.v[row + uint(b) + 1u], q, best, bi, bp);
                } else {
                    if (c.x - r >= 0 && dyz2 + slab2(q.x, p.lo.x, p.h, c.x - r) <= best) {
                        uint k = row + uint(c.x - r);
                        scan(p.cells.v[k], p.cells.v[k + 1u], q, best, bi, bp);
                    }
                    if (c.x + r < p.dims.x && dyz2 + slab2(q.x, p.lo.x, p.h, c.x + r) <= best) {
                        uint k = row + uint(c.x + r);
                        scan(p.cells.v[k], p.cells.v[k + 1u], q, best, bi, bp);
                    }
                }
            }
        }
    }
    if (live) {
        uint idx = floatBitsToUint(qv.w);
        p.out_d.v[idx] = best;
        p.out_i.v[idx] = bi;
    }
}
