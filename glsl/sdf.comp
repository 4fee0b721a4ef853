#version 460
//! variant sdf_points SDF_POINTS
//! variant sdf_grid SDF_GRID
// Signed distance of a triangle mesh at query points, through a BVH built on the host
// (src/geometry/bvh.rs). Magnitude: exact point–triangle distance, nearest-first stack traversal
// with box-distance pruning. Sign: generalised winding number (Barill et al. 2018, first-order
// dipole far field, exact Van Oosterom–Strackee solid angles near field) through the same BVH;
// inside where |w| > 0.5, and the distance is negated there. The grid variant measures the
// distance once per subgroup for a packet of neighbouring vertices (packet_dist2).
//
// Node layout (4 vec4 = 64 bytes, mirrors `GpuNode` in bvh.rs):
//   v[4i+0] = (lo.xyz, bits(first))   v[4i+1] = (hi.xyz, bits(count))
//   v[4i+2] = (centre.xyz, radius)     v[4i+3] = (area-weighted normal sum .xyz, 0)
// count > 0: leaf over triangles [first, first+count); count == 0: children i+1 and `first`.
// Triangles: 3 vec4 each (a, b, c; w unused), in BVH order.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#if defined(SDF_GRID)
#extension GL_EXT_control_flow_attributes : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_vote : require
#extension GL_KHR_shader_subgroup_arithmetic : require
#extension GL_KHR_shader_subgroup_ballot : require
#extension GL_KHR_shader_subgroup_shuffle : require
#endif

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

#if defined(SDF_GRID)
// Grid vertex of work item `w` (0..63) of the 4×4×4 brick at `origin`. The low three bits of w
// pick a corner of a 2×2×2 octant and the high three the octant, so a subgroup of 8 lanes holds
// one 2×2×2 block of vertices (32 lanes: a 4×4×2 slab, 64: the whole brick).
uvec3 brick_vertex(uvec3 origin, uint w) {
    return origin + uvec3(((w >> 4) & 2u) | ((w >> 2) & 1u), ((w >> 3) & 2u) | ((w >> 1) & 1u), ((w >> 2) & 2u) | (w & 1u));
}

vec3 grid_point(uvec3 v) {
    return (vec3(v) / float(p.res) - 0.5) * p.scale;
}

// Squared unsigned distance at every vertex of the subgroup's packet: lane l holds work item
// `sg_base + l` of the brick at `origin` (its point `q`; `valid` false past the grid's edge, where
// the lane asks for nothing). One traversal per subgroup, with unsigned_dist2's order and
// pruning: the stack is uniform, a child is pushed when any lane's box distance beats that lane's
// best, and a leaf's triangles are spread over the lanes (lane l loads triangle first + k·SG + l,
// once) while each lane measures its triangle from every packet vertex in turn, the lanes'
// minimum going to that vertex's lane. Each vertex prunes with its own best and ends with the
// minimum of tri_dist2 over every triangle that could be nearer, so the values are
// unsigned_dist2's.
// On lavapipe, where each lane's global load is a scalar load, a triangle costs one load per
// packet instead of one per vertex: the tower_holes grid at N = 192 took 103–117 s of CPU
// instead of 180–187 s.
float packet_dist2(vec3 q, bool valid, uvec3 origin, uint sg_base) {
    uint lid = gl_LocalInvocationID.x;
    uint lane = gl_SubgroupInvocationID;
    float best = valid ? 3.4e38 : 0.0;
    uint sp = 0;
    PUSH_ND(0u, box_dist2(q, load_vec4(p.nodes, 0).xyz, load_vec4(p.nodes, 1).xyz));
    while (sp > 0) {
        sp--;
        if (!subgroupAny(s_dist[sp * WG + lid] < best)) continue;
        uint i = s_node[sp * WG + lid];
        vec4 a0 = load_vec4(p.nodes, 4 * i);
        vec4 a1 = load_vec4(p.nodes, 4 * i + 1);
        uint first = floatBitsToUint(a0.w);
        uint cnt = floatBitsToUint(a1.w);
        if (cnt > 0u) {
            uint end = first + cnt;
            [[dont_unroll]] for (uint base = first; base < end; base += gl_SubgroupSize) {
                uint t = min(base + lane, end - 1u);
                bool has = base + lane < end;
                vec3 ta = load_vec4(p.tris, 3 * t).xyz, tb = load_vec4(p.tris, 3 * t + 1).xyz, tc = load_vec4(p.tris, 3 * t + 2).xyz;
                vec3 tlo = min(min(ta, tb), tc), thi = max(max(ta, tb), tc);
                [[dont_unroll]] for (uint v = 0u; v < gl_SubgroupSize; v++) {
                    vec3 qv = grid_point(brick_vertex(origin, sg_base + v));
                    float bv = subgroupShuffle(best, v);
                    float d = 3.4e38;
                    if (has && box_dist2(qv, tlo, thi) < bv) d = tri_dist2(qv, ta, tb, tc);
                    float m = subgroupMin(d);
                    if (lane == v) best = min(best, m);
                }
            }
        } else {
            uint l = i + 1u, r = first;
            float dl = box_dist2(q, load_vec4(p.nodes, 4 * l).xyz, load_vec4(p.nodes, 4 * l + 1).xyz);
            float dr = box_dist2(q, load_vec4(p.nodes, 4 * r).xyz, load_vec4(p.nodes, 4 * r + 1).xyz);
            // Push the farther child (as the first lane sees them) first, so the nearer is next.
            // (Subgroup operations stay outside && and ?:, whose short circuit would leave lanes
            // out of them.)
            bool left_near = subgroupBroadcastFirst(dl <= dr ? 1u : 0u) != 0u;
            uint nf = left_near ? r : l, nn = left_near ? l : r;
            float df = left_near ? dr : dl, dn = left_near ? dl : dr;
            if (subgroupAny(df < best) && sp < STACK) PUSH_ND(nf, df);
            if (subgroupAny(dn < best) && sp < STACK) PUSH_ND(nn, dn);
        }
    }
    return best;
}
#endif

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
    float d = sqrt(unsigned_dist2(q));
#else
    // One 4×4×4 brick of vertices per work group (the host starts every chunk on a brick, so the
    // returns above are uniform); each subgroup measures its packet of the brick together.
    uint m = p.res + 1u;
    uint nb = (m + 3u) / 4u;
    uint brick = g / 64u;
    uvec3 origin = 4u * uvec3(brick / (nb * nb), (brick / nb) % nb, brick % nb);
    uint sg_base = gl_SubgroupID * gl_SubgroupSize;
    uvec3 v = brick_vertex(origin, sg_base + gl_SubgroupInvocationID);
    bool valid = all(lessThan(v, uvec3(m)));
    vec3 q = grid_point(v);
    float d = sqrt(packet_dist2(q, valid, origin, sg_base));
    if (!valid) return;
    uint idx = (v.x * m + v.y) * m + v.z;
#endif
    float w = winding(q);
    p.out_sdf.v[idx] = abs(w) > 0.5 ? -d : d;
    if (uint64_t(p.out_w) != 0ul) p.out_w.v[idx] = w;
}
