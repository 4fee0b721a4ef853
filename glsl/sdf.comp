#version 460
//! variant sdf_points SDF_POINTS
//! variant sdf_grid SDF_GRID
// Signed distance of a triangle mesh at query points, through a BVH built on the host
// (src/geometry/bvh.rs). Magnitude: exact point–triangle distance, nearest-first stack traversal
// with box-distance pruning. Sign: generalised winding number (Barill et al. 2018, first-order
// dipole far field, exact Van Oosterom–Strackee solid angles near field) through the same BVH;
// inside where |w| > 0.5, and the distance is negated there.
//
// Node layout (4 vec4 = 64 bytes, mirrors `GpuNode` in bvh.rs):
//   v[4i+0] = (lo.xyz, bits(first))   v[4i+1] = (hi.xyz, bits(count))
//   v[4i+2] = (centre.xyz, radius)     v[4i+3] = (area-weighted normal sum .xyz, 0)
// count > 0: leaf over triangles [first, first+count); count == 0: children i+1 and `first`.
// Triangles: 3 vec4 each (a, b, c; w unused), in BVH order.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(constant_id = 0) const uint WG = 64;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    Vec4Buf nodes;
    Vec4Buf tris;
    F32Buf points;  // SDF_POINTS: [n, 3]
    F32Buf out_sdf; // [n] (written at offset + i)
    F32Buf out_w;   // optional winding numbers (address 0: not written)
    uint offset;    // first work item of this chunk
    uint n;         // SDF_POINTS: total points; SDF_GRID: total work items (bricks × 64)
    uint count;     // points in this chunk
    uint res;       // SDF_GRID: cubes per side
    float scale;    // SDF_GRID: grid scale
    float beta;     // far-field acceptance: |p - c| > beta * r
} p;

// Traversal stacks live in shared memory, one column per invocation (entry k of invocation l at
// k·WG + l): private arrays indexed dynamically are lowered to select chains on lavapipe, which
// made the traversal ~50× slower. A depth-first traversal needs at most depth + 1 entries, and
// bvh.rs caps the depth at 30.
const uint STACK = 32;

// Node and triangle vec4s are read with load_vec4 (common.glsl: two 64-bit components).
shared uint s_node[STACK * WG];
shared float s_dist[STACK * WG];
#define PUSH_ND(node, dist) { s_node[sp * WG + lid] = (node); s_dist[sp * WG + lid] = (dist); sp++; }
const float INV_4PI = 0.07957747154594767;

// Squared distance from p to the triangle (a, b, c): Ericson, Real-Time Collision Detection 5.1.5.
float tri_dist2(vec3 q, vec3 a, vec3 b, vec3 c) {
    vec3 ab = b - a, ac = c - a, ap = q - a;
    float d1 = dot(ab, ap), d2 = dot(ac, ap);
    if (d1 <= 0.0 && d2 <= 0.0) return dot(ap, ap);
    vec3 bp = q - b;
    float d3 = dot(ab, bp), d4 = dot(ac, bp);
    if (d3 >= 0.0 && d4 <= d3) return dot(bp, bp);
    float vc = d1 * d4 - d3 * d2;
    if (vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0) {
        float v = d1 / (d1 - d3);
        vec3 e = ap - v * ab;
        return dot(e, e);
    }
    vec3 cp = q - c;
    float d5 = dot(ab, cp), d6 = dot(ac, cp);
    if (d6 >= 0.0 && d5 <= d6) return dot(cp, cp);
    float vb = d5 * d2 - d1 * d6;
    if (vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0) {
        float w = d2 / (d2 - d6);
        vec3 e = ap - w * ac;
        return dot(e, e);
    }
    float va = d3 * d6 - d5 * d4;
    if (va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0) {
        float w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        vec3 e = bp - w * (c - b);
        return dot(e, e);
    }
    // Inside the face region: distance to the plane, computed from the projection directly
    // (more accurate in f32 than subtracting the barycentric reconstruction).
    vec3 nrm = cross(ab, ac);
    float nn = dot(nrm, nrm);
    if (nn <= 0.0) return dot(ap, ap);
    float t = dot(ap, nrm);
    return t * t / nn;
}

float box_dist2(vec3 q, vec3 lo, vec3 hi) {
    vec3 d = max(max(lo - q, q - hi), vec3(0.0));
    return dot(d, d);
}

float unsigned_dist2(vec3 q) {
    uint lid = gl_LocalInvocationID.x;
    uint sp = 0;
    float best = 3.4e38;
    PUSH_ND(0u, box_dist2(q, load_vec4(p.nodes, 0).xyz, load_vec4(p.nodes, 1).xyz));
    while (sp > 0) {
        sp--;
        if (s_dist[sp * WG + lid] >= best) continue;
        uint i = s_node[sp * WG + lid];
        vec4 a0 = load_vec4(p.nodes, 4 * i);
        vec4 a1 = load_vec4(p.nodes, 4 * i + 1);
        uint first = floatBitsToUint(a0.w);
        uint cnt = floatBitsToUint(a1.w);
        if (cnt > 0u) {
            for (uint t = first; t < first + cnt; t++) {
                vec3 ta = load_vec4(p.tris, 3 * t).xyz, tb = load_vec4(p.tris, 3 * t + 1).xyz, tc = load_vec4(p.tris, 3 * t + 2).xyz;
                best = min(best, tri_dist2(q, ta, tb, tc));
            }
        } else {
            uint l = i + 1u, r = first;
            float dl = box_dist2(q, load_vec4(p.nodes, 4 * l).xyz, load_vec4(p.nodes, 4 * l + 1).xyz);
            float dr = box_dist2(q, load_vec4(p.nodes, 4 * r).xyz, load_vec4(p.nodes, 4 * r + 1).xyz);
            // Push the farther child first so the nearer one is visited next.
            uint nf = dl <= dr ? r : l, nn = dl <= dr ? l : r;
            float df = max(dl, dr), dn = min(dl, dr);
            if (df < best && sp < STACK) PUSH_ND(nf, df);
            if (dn < best && sp < STACK) PUSH_ND(nn, dn);
        }
    }
    return best;
}

// Signed solid angle of triangle (a, b, c) seen from q, divided by 4π.
float tri_winding(vec3 q, vec3 a, vec3 b, vec3 c) {
    vec3 x = a - q, y = b - q, z = c - q;
    float lx = length(x), ly = length(y), lz = length(z);
    float det = dot(x, cross(y, z));
    float den = lx * ly * lz + dot(x, y) * lz + dot(x, z) * ly + dot(y, z) * lx;
    if (det == 0.0 && den == 0.0) return 0.0;
    return 2.0 * atan(det, den) * INV_4PI;
}

float winding(vec3 q) {
    uint lid = gl_LocalInvocationID.x;
    uint sp = 1;
    s_node[lid] = 0u;
    float w = 0.0;
    while (sp > 0) {
        sp--;
        uint i = s_node[sp * WG + lid];
        vec4 a2 = load_vec4(p.nodes, 4 * i + 2);
        vec3 dc = a2.xyz - q;
        float d2 = dot(dc, dc);
        if (d2 > p.beta * p.beta * a2.w * a2.w) {
            // Far field: the node's triangles as one dipole, N·(c − q) / (4π |c − q|³).
            vec3 nsum = load_vec4(p.nodes, 4 * i + 3).xyz;
            w += dot(nsum, dc) * INV_4PI / (d2 * sqrt(d2));
            continue;
        }
        vec4 a0 = load_vec4(p.nodes, 4 * i);
        vec4 a1 = load_vec4(p.nodes, 4 * i + 1);
        uint first = floatBitsToUint(a0.w);
        uint cnt = floatBitsToUint(a1.w);
        if (cnt > 0u) {
            for (uint t = first; t < first + cnt; t++) {
                w += tri_winding(q, load_vec4(p.tris, 3 * t).xyz, load_vec4(p.tris, 3 * t + 1).xyz, load_vec4(p.tris, 3 * t + 2).xyz);
            }
        } else if (sp + 2u <= STACK) {
            s_node[sp * WG + lid] = first;
            s_node[(sp + 1u) * WG + lid] = i + 1u;
            sp += 2u;
        }
    }
    return w;
}

void main() {
    // The shared stacks are per invocation and there are no barriers, so idle invocations may
    // simply leave.
    uint local = linear_id(WG);
    if (local >= p.count) return;
    uint g = p.offset + local;
    if (g >= p.n) return;
#if defined(SDF_POINTS)
    uint idx = g;
    vec3 q = vec3(p.points.v[3 * idx], p.points.v[3 * idx + 1], p.points.v[3 * idx + 2]);
#else
    // Work items walk the grid in 4×4×4 bricks, so neighbouring invocations (SIMD lanes) query
    // neighbouring points and follow nearly the same BVH path.
    uint m = p.res + 1u;
    uint nb = (m + 3u) / 4u;
    uint brick = g / 64u, within = g % 64u;
    uint bx = brick / (nb * nb), by = (brick / nb) % nb, bz = brick % nb;
    uint ix = bx * 4u + (within >> 4), iy = by * 4u + ((within >> 2) & 3u), iz = bz * 4u + (within & 3u);
    if (ix >= m || iy >= m || iz >= m) return;
    uint idx = (ix * m + iy) * m + iz;
    vec3 q = (vec3(ix, iy, iz) / float(p.res) - 0.5) * p.scale;
#endif
    float d = sqrt(unsigned_dist2(q));
    float w = winding(q);
    p.out_sdf.v[idx] = abs(w) > 0.5 ? -d : d;
    if (uint64_t(p.out_w) != 0ul) p.out_w.v[idx] = w;
}
