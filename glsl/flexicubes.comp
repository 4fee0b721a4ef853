#version 460
//! variant fc_occ PASS_OCC
//! variant fc_classify PASS_CLASSIFY
//! variant fc_compact PASS_COMPACT
//! variant fc_count PASS_COUNT
//! variant fc_vertices PASS_VERTICES
//! variant fc_quads PASS_QUADS
//! variant fc_faces PASS_FACES
//! variant fc_args PASS_ARGS
//! variant fc_bwd_centre PASS_BWD_CENTRE
//! variant fc_bwd_mark PASS_BWD_MARK
//! variant fc_bwd_list PASS_BWD_LIST
//! variant fc_bwd_sdf PASS_BWD_SDF
// Mesh extraction from an SDF grid (src/geometry/flexicubes.rs): dual marching cubes (FlexiCubes
// with fixed weights; mode 0 inference split, mode 1 training split) and marching cubes (mode 2).
// Grid: n cubes per side, vertex (i/n - 0.5)*scale, flat index (ix*(n+1) + iy)*(n+1) + iz.
// Corner k = (k&1, k>>1&1, k>>2&1); occupied (inside) when sdf < 0. Tables: flexicubes_tables.rs.
//
// Occupancy is bit-packed along z: `occ` holds bit (z & 31) of word (x·R + y)·W + z/32 for every
// grid vertex (R = n + 1, W = ⌈R/32⌉ rounded up to even; padding words are 0), so the grid is
// read once (PASS_OCC) and every later corner test is a bit of a word. `smask` holds the
// surface-cube bits in the same layout over cubes (n·n columns of CW = ⌈n/32⌉ words, even) and
// `cnt` their exclusive prefix sum of popcounts: cube → compact index is cnt[word] + popcount of
// the lower bits, with no n³ array anywhere.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "grid.glsl"

layout(constant_id = 0) const uint WG = 256;
// 0 DMC inference split, 1 DMC training split, 2 MC: a specialisation constant, so each pipeline
// keeps only its own code path (llvmpipe runs both sides of a divergent-looking branch).
layout(constant_id = 1) const uint MODE = 0;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf sdf;
    U32Buf tab;
    U32Buf occ;     // [R*R*W] inside bits of the grid vertices
    U32Buf smask;   // [n*n*CW] surface-cube bits
    U32Buf cnt;     // [n*n*CW] popcount of smask, then (scanned in place) first compact index
    U32Buf counts;  // [0] surface cubes M, [1] vertices, [2] quads (dmc) / triangles (mc)
    U32Buf list;    // [cap_m] compact index -> cube id
    U32Buf cfg;     // [cap_m] table entry of each surface cube
    U32Buf voff;    // [cap_m] vertex count, then (scanned) first vertex
    U32Buf qoff;    // [cap_m] quad / triangle count, then (scanned) first one
    F32Buf verts;   // fwd: out [cap_v,3]; bwd: dL/dvertices in
    U32Buf faces;   // fwd: out [cap_f,3]
    F32Buf aux;     // fwd DMC: quad list (u32); bwd_centre: out dL/d(dual vertex); bwd_sdf: out dL/dsdf
    uint n;
    float scale;
    uint cap_m;
    uint cap_v;
    uint cap_f;
    uint which;     // fc_args: which count (0 surface cubes, 1 quads, 2 touched vertices)
} p;

// Small tables as packed nibbles (lavapipe spills dynamically indexed constant arrays to memory
// on every use). Edge corners EA(e), EB(e):
//   EA = (0, 1, 4, 0, 2, 3, 6, 2, 2, 3, 7, 6), EB = (1, 5, 5, 4, 3, 7, 7, 6, 0, 1, 5, 4).
// AXIS_EDGE(4a + u + 2w): local edge along axis a at offsets (u, w) on the other two axes in
// lexicographic order (x: (y,z), y: (x,z), z: (x,y)) = (0, 4, 2, 6, 8, 9, 11, 10, 3, 1, 7, 5).
const uint64_t EA_P = 0x673226320410ul;
const uint64_t EB_P = 0x451067734551ul;
const uint64_t AE_P = 0x5713ab986240ul;
uint nib(uint64_t t, uint i) { return uint(t >> (4u * i)) & 15u; }
#define EA(e) nib(EA_P, e)
#define EB(e) nib(EB_P, e)
#define AXIS_EDGE(i) nib(AE_P, i)

uint R() { return p.n + 1u; }
uint nonfinite(float x) { return (isnan(x) || isinf(x)) ? 1u : 0u; }
uint vid(uvec3 v) { return grid_index(v, R()); }
float S(uvec3 v) { return p.sdf.v[vid(v)]; }
// Words per column, padded to an even count so that words (2j, 2j + 1) of a column form one
// 8-byte-aligned 64-bit word (classification reads them in pairs).
uint even_words(uint bits) { return (((bits + 31u) >> 5) + 1u) & ~1u; }
uint VW() { return even_words(R()); }  // occupancy words per vertex column
uint CW() { return even_words(p.n); }  // surface words per cube column
uint occ_base(uint x, uint y) { return (x * R() + y) * VW(); }
uvec3 corner(uint k) { return uvec3(k & 1u, (k >> 1) & 1u, (k >> 2) & 1u); }
// Inside bits of vertices z and z + 1 of column (x, y), as bits 0 and 1.
uint occ_pair(uint x, uint y, uint z) {
    uint b = occ_base(x, y) + (z >> 5);
    uint w0 = p.occ.v[b];
    uint s = z & 31u;
    uint hi = s == 31u ? (p.occ.v[b + 1u] & 1u) : ((w0 >> (s + 1u)) & 1u);
    return ((w0 >> s) & 1u) | (hi << 1);
}
uint cube_word(uvec3 c) { return (c.x * p.n + c.y) * CW() + (c.z >> 5); }
// Compact index of surface cube c.
uint cube_index(uvec3 c) {
    uint wi = cube_word(c);
    return p.cnt.v[wi] + bitCount(p.smask.v[wi] & ((1u << (c.z & 31u)) - 1u));
}
// The compact list stores cubes as x << 20 | y << 10 | z (no integer division on the way back).
uint pack_xyz(uvec3 c) { return (c.x << 20) | (c.y << 10) | c.z; }
uvec3 unpack_xyz(uint v) { return uvec3(v >> 20, (v >> 10) & 1023u, v & 1023u); }
vec3 gpos(uvec3 v) { return (vec3(v) / float(p.n) - 0.5) * p.scale; }
uint axis_u(uint a) { return a == 0u ? 1u : 0u; }
uint axis_w(uint a) { return a == 2u ? 1u : 2u; }
uint edge_axis(uint e) { return findLSB(EA(e) ^ EB(e)); }
uint lo_corner(uint e) { return min(EA(e), EB(e)); }

uint case_of(uvec3 c) {
    uint cs = 0u;
    for (uint k = 0u; k < 4u; k++) {
        uint pr = occ_pair(c.x + (k & 1u), c.y + (k >> 1), c.z);
        cs |= ((pr & 1u) << k) | ((pr >> 1) << (k + 4u));
    }
    return cs;
}

// The table entry of cube c (case cs), with the C16/C19 ambiguity resolved against neighbours.
uint entry_of(uvec3 c, uint cs) {
    uint h = p.tab.v[cs];
    uint flags = h >> 16;
    uint sub = 0u, bit = 0u;
    for (uint f = 0u; f < 6u; f++) {
        if (((flags >> f) & 1u) == 0u) continue;
        uint a = f >> 1;
        int coord = int(c[a]) + (((f & 1u) != 0u) ? 1 : -1);
        if (coord >= 0 && coord < int(p.n)) {
            uvec3 nb = c;
            nb[a] = uint(coord);
            uint h2 = p.tab.v[case_of(nb)];
            if ((((h2 >> 16) >> (f ^ 1u)) & 1u) != 0u) sub |= 1u << bit;
        }
        bit++;
    }
    return (h & 0xFFFFu) + sub;
}

uint W(uint entry, uint k) { return p.tab.v[256u + entry * 8u + k]; }
// The five words of a table entry, loaded once where a pass walks its loops.
struct Ent { uint w0; uint g0; uint g1; uint l0; uint l1; };
Ent ent(uint entry) {
    uint b = 256u + entry * 8u;
    return Ent(p.tab.v[b], p.tab.v[b + 1u], p.tab.v[b + 2u], p.tab.v[b + 3u], p.tab.v[b + 4u]);
}
// Word 0 of an entry: loop count | loop lengths (4 bits each) << 4.
uint nloops_w0(uint w0) { return w0 & 15u; }
uint loop_len_w0(uint w0, uint g) { return (w0 >> (4u + 4u * g)) & 15u; }
uint nloops(Ent E) { return nloops_w0(E.w0); }
uint loop_len(Ent E, uint g) { return loop_len_w0(E.w0, g); }
uint group_of(Ent E, uint e) { return ((e < 8u ? E.g0 : E.g1) >> (4u * (e & 7u))) & 15u; }
uint loop_edge(Ent E, uint k) { return ((k < 8u ? E.l0 : E.l1) >> (4u * (k & 7u))) & 15u; }
// Single-word lookups where a pass needs one field of an entry.
uint nloops(uint entry) { return nloops_w0(W(entry, 0u)); }
uint loop_len(uint entry, uint g) { return loop_len_w0(W(entry, 0u), g); }
uint group_of(uint entry, uint e) { return (W(entry, e < 8u ? 1u : 2u) >> (4u * (e & 7u))) & 15u; }

// Zero crossing on local edge e of cube c: x0 + (x1 - x0)*s0/(s0 - s1) = (x0*s1 - x1*s0)/(s1 - s0).
vec3 crossing(uvec3 c, uint e) {
    uvec3 a = c + corner(EA(e)), b = c + corner(EB(e));
    float s0 = S(a), s1 = S(b);
    vec3 x0 = gpos(a), x1 = gpos(b);
    return x0 + (x1 - x0) * (s0 / (s0 - s1));
}

// DMC quads owned by cube c (case cs): the surface edges at its corner 0 (bit a = axis a)
// shared by 4 cubes. The far end of the edge along a is corner 1 << a.
uint quad_mask(uvec3 c, uint cs) {
    uint m = 0u;
    for (uint a = 0u; a < 3u; a++) {
        if (c[axis_u(a)] >= 1u && c[axis_w(a)] >= 1u && ((cs ^ (cs >> (1u << a))) & 1u) != 0u) m |= 1u << a;
    }
    return m;
}

// MC: the surface edges of cube c (case cs) whose vertex it stores (bit e = local edge e): a
// grid edge belongs to the lowest cube containing it.
uint mc_owned(uvec3 c, uint cs) {
    uint m = 0u;
    for (uint e = 0u; e < 12u; e++) {
        if ((((cs >> EA(e)) ^ (cs >> EB(e))) & 1u) == 0u) continue;
        uint a = edge_axis(e);
        uvec3 lc = corner(lo_corner(e));
        uint u = axis_u(a), w = axis_w(a);
        if ((lc[u] == 1u || c[u] == 0u) && (lc[w] == 1u || c[w] == 0u)) m |= 1u << e;
    }
    return m;
}

// MC: the vertex index of local edge e of cube c.
uint mc_vertex(uvec3 c, uint e) {
    uint a = edge_axis(e), u = axis_u(a), w = axis_w(a);
    uvec3 g = c + corner(lo_corner(e));
    uvec3 o = g;
    o[u] = g[u] >= 1u ? g[u] - 1u : 0u;
    o[w] = g[w] >= 1u ? g[w] - 1u : 0u;
    uint le = AXIS_EDGE(a * 4u + (g[u] - o[u]) + 2u * (g[w] - o[w]));
    uint oc = cube_index(o);
    uint mask = mc_owned(o, p.cfg.v[oc] >> 24);  // the case, stored by fc_count
    return p.voff.v[oc] + bitCount(mask & ((1u << le) - 1u));
}

// cfg[i] packs the table entry (bits 0-15), the DMC quad mask (16-18) and the case (24-31).
uint entry_at(uint i) { return p.cfg.v[i] & 0xFFFFu; }
// DMC: the dual vertex of compact cube ci that serves its local edge le.
uint dmc_vertex_at(uint ci, uint le) { return p.voff.v[ci] + group_of(entry_at(ci), le); }

U32Buf quads() { return U32Buf(uint64_t(p.aux)); }
uint surface_cubes() { return min(p.counts.v[0], p.cap_m); }

void store_vert(uint v, vec3 x) {
    if (v < p.cap_v) {
        p.verts.v[3u * v] = x.x;
        p.verts.v[3u * v + 1u] = x.y;
        p.verts.v[3u * v + 2u] = x.z;
    }
}
vec3 load_vert(uint v) { return vec3(p.verts.v[3u * v], p.verts.v[3u * v + 1u], p.verts.v[3u * v + 2u]); }
void store_tri(uint t, uint a, uint b, uint c) {
    if (t < p.cap_f) {
        p.faces.v[3u * t] = a;
        p.faces.v[3u * t + 1u] = b;
        p.faces.v[3u * t + 2u] = c;
    }
}

#if defined(PASS_BWD_MARK) || defined(PASS_BWD_LIST) || defined(PASS_BWD_SDF)
// Backward scratch (in the `faces` slot, unused by the backward): per occupancy word the count of
// touched vertices, scanned into offsets, then at R·R·VW the list of touched vertex ids.
U32Buf scratch() { return U32Buf(uint64_t(p.faces)); }

// Bit k: vertex z = 32w + k of column (x, y) (word id) has a face neighbour of the other sign.
uint touched_mask(uint id) {
    uint r = R(), vw = VW();
    uint col = id / vw, w = id % vw;
    uint x = col / r, y = col % r;
    if (32u * w >= r) return 0u;  // padding word
    uint len = min(32u, r - 32u * w);
    uint valid = len == 32u ? ~0u : (1u << len) - 1u;
    uint A = p.occ.v[id];
    uint dn = (A << 1) | (w > 0u ? p.occ.v[id - 1u] >> 31 : (A & 1u));
    uint up = (A >> 1) | (w + 1u < vw ? p.occ.v[id + 1u] << 31 : 0u);
    uint top = 1u << (len - 1u);
    if (w + 1u == vw) up = (up & ~top) | (A & top);
    uint e = (A ^ dn) | (A ^ up);
    if (x > 0u) e |= A ^ p.occ.v[occ_base(x - 1u, y) + w];
    if (x + 1u < r) e |= A ^ p.occ.v[occ_base(x + 1u, y) + w];
    if (y > 0u) e |= A ^ p.occ.v[occ_base(x, y - 1u) + w];
    if (y + 1u < r) e |= A ^ p.occ.v[occ_base(x, y + 1u) + w];
    return e & valid;
}
#endif

#if defined(PASS_BWD_SDF)
    // dL/ds at one grid vertex: over its (up to 6) surface edges, through the crossing
    // u = x0 + h*s0/(s0 - s1) along the edge axis (du/ds0 = -h*s1/d^2, du/ds1 = h*s0/d^2,
    // d = s0 - s1), and through the 1/|group| mean of every dual vertex using that edge.
float grad_at(uvec3 x) {
    float sx = S(x);
    bool inx = sx < 0.0;
    float h = p.scale / float(p.n);
    float grad = 0.0;
    for (uint a = 0u; a < 3u; a++) {
        for (uint side = 0u; side < 2u; side++) {
            if (side == 0u && x[a] == 0u) continue;
            if (side == 1u && x[a] == p.n) continue;
            uvec3 y = x;
            y[a] = side == 1u ? x[a] + 1u : x[a] - 1u;
            float sy = S(y);
            if ((sy < 0.0) == inx) continue;
            uvec3 g = side == 1u ? x : y;       // low end of the grid edge
            float s0 = side == 1u ? sx : sy;
            float s1 = side == 1u ? sy : sx;
            float d = s0 - s1;
            float du = side == 1u ? (-h * s1 / (d * d)) : (h * s0 / (d * d));
            uint u = axis_u(a), w = axis_w(a);
            if (MODE == 2u) {
                uvec3 o = g;
                o[u] = g[u] >= 1u ? g[u] - 1u : 0u;
                o[w] = g[w] >= 1u ? g[w] - 1u : 0u;
                uint le = AXIS_EDGE(a * 4u + (g[u] - o[u]) + 2u * (g[w] - o[w]));
                grad += p.verts.v[3u * mc_vertex(o, le) + a] * du;
            } else {
                for (uint j = 0u; j < 4u; j++) {
                    uint dU = j >> 1, dW = j & 1u;
                    if (g[u] + dU < 1u || g[u] + dU > p.n || g[w] + dW < 1u || g[w] + dW > p.n) continue;
                    uvec3 cc = g;
                    cc[u] = g[u] + dU - 1u;
                    cc[w] = g[w] + dW - 1u;
                    if (cc[a] >= p.n) continue;
                    uint le = AXIS_EDGE(a * 4u + (1u - dU) + 2u * (1u - dW));
                    uint ci = cube_index(cc);
                    uint en = entry_at(ci);
                    uint gr = group_of(en, le);
                    uint v = p.voff.v[ci] + gr;
                    grad += p.verts.v[3u * v + a] * du / float(loop_len(en, gr));
                }
            }
        }
    }
    return grad;
}
#endif

void main() {
#if defined(PASS_OCC)
    // One lane per occupancy word: 32 consecutive z of one vertex column.
    uint id = linear_id(WG);
    uint r = R(), vw = VW();
    if (id >= r * r * vw) return;
    uint col = id / vw, w = id % vw;
    if (32u * w >= r) {  // padding word
        p.occ.v[id] = 0u;
        return;
    }
    uint base = col * r + 32u * w;
    uint len = min(32u, r - 32u * w);
    // Two values per 64-bit load (8-byte aligned: an odd start takes one value alone first);
    // on llvmpipe a load costs the same per component whatever its width.
    // Non-finite values are counted into counts[7] (extraction refuses them).
    uint bits = 0u, bad = 0u;
    uint k = 0u;
    if ((base & 1u) != 0u) {
        float x = p.sdf.v[base];
        bits = x < 0.0 ? 1u : 0u;
        bad += nonfinite(x);
        k = 1u;
    }
    for (; k + 1u < len; k += 2u) {
        uint64_t v = U64Buf(uint64_t(p.sdf)).v[(base + k) >> 1];  // base + k is even
        float x0 = uintBitsToFloat(uint(v)), x1 = uintBitsToFloat(uint(v >> 32));
        bits |= (x0 < 0.0 ? 1u : 0u) << k;
        bits |= (x1 < 0.0 ? 1u : 0u) << (k + 1u);
        bad += nonfinite(x0) + nonfinite(x1);
    }
    if (k < len) {
        float x = p.sdf.v[base + k];
        if (x < 0.0) bits |= 1u << k;
        bad += nonfinite(x);
    }
    p.occ.v[id] = bits;
    if (bad != 0u) atomicAdd(p.counts.v[7], bad);
#elif defined(PASS_CLASSIFY)
    // One lane per pair of surface words: cubes z = 64j .. 64j+63 of column (x, y) from the 4
    // vertex columns around it, each read as one 64-bit pair of occupancy words plus the next
    // word. A cube is on the surface when its 8 corners are neither all inside nor all outside.
    uint id = linear_id(WG);
    uint cw = CW(), vw = VW();
    uint pairs = cw >> 1;
    if (id >= p.n * p.n * pairs) return;
    uint col = id / pairs, j = id % pairs;
    uint x = col / p.n, y = col % p.n;
    uint w = 2u * j;
    uvec2 all_in = uvec2(~0u), any_in = uvec2(0u);
    for (uint k = 0u; k < 4u; k++) {
        uint b = occ_base(x + (k & 1u), y + (k >> 1)) + w;  // even: VW is even
        uint64_t pr = U64Buf(uint64_t(p.occ)).v[b >> 1];
        uint lo0 = uint(pr), lo1 = uint(pr >> 32);
        uint nx = w + 2u < vw ? p.occ.v[b + 2u] : 0u;
        uint hi0 = (lo0 >> 1) | (lo1 << 31), hi1 = (lo1 >> 1) | (nx << 31);
        all_in &= uvec2(lo0 & hi0, lo1 & hi1);
        any_in |= uvec2(lo0 | hi0, lo1 | hi1);
    }
    uvec2 valid;
    for (uint h = 0u; h < 2u; h++) {
        int left = int(p.n) - int(32u * (w + h));
        valid[h] = left >= 32 ? ~0u : (left <= 0 ? 0u : ((1u << uint(left)) - 1u));
    }
    uvec2 m = any_in & ~all_in & valid;
    uint o = col * cw + w;  // even
    U64Buf(uint64_t(p.smask)).v[o >> 1] = uint64_t(m.x) | (uint64_t(m.y) << 32);
    U64Buf(uint64_t(p.cnt)).v[o >> 1] = uint64_t(bitCount(m.x)) | (uint64_t(bitCount(m.y)) << 32);
#elif defined(PASS_COMPACT)
    uint id = linear_id(WG);
    uint cw = CW();
    if (id >= p.n * p.n * cw) return;
    uint col = id / cw, w = id % cw;
    uvec3 c = uvec3(col / p.n, col % p.n, 32u * w);
    uint m = p.smask.v[id];
    uint i = p.cnt.v[id];
    while (m != 0u) {
        uint b = findLSB(m);
        m &= m - 1u;
        if (i < p.cap_m) p.list.v[i] = pack_xyz(uvec3(c.xy, c.z + b));
        i++;
    }
#elif defined(PASS_COUNT)
    uint m = surface_cubes();
    uint i = linear_id(WG);
    if (i >= m) return;
    {
        uvec3 c = unpack_xyz(p.list.v[i]);
        uint cs = case_of(c);
        uint en = entry_of(c, cs);
        uint qm = MODE == 2u ? 0u : quad_mask(c, cs);
        p.cfg.v[i] = en | (qm << 16) | (cs << 24);
        if (MODE == 2u) {
            p.voff.v[i] = bitCount(mc_owned(c, cs));
            uint t = 0u;
            uint w0 = W(en, 0u);
            for (uint g = 0u; g < nloops_w0(w0); g++) t += loop_len_w0(w0, g) - 2u;
            p.qoff.v[i] = t;
        } else {
            p.voff.v[i] = nloops(en);
            p.qoff.v[i] = bitCount(qm);
        }
    }
#elif defined(PASS_VERTICES)
    uint m = surface_cubes();
    uint i = linear_id(WG);
    if (i >= m) return;
    {
        uvec3 c = unpack_xyz(p.list.v[i]);
        uint base = p.voff.v[i];
        if (MODE == 2u) {
            uint owned = mc_owned(c, p.cfg.v[i] >> 24);
            uint k = 0u;
            for (uint e = 0u; e < 12u; e++) {
                if (((owned >> e) & 1u) != 0u) store_vert(base + k++, crossing(c, e));
            }
        } else {
            Ent E = ent(entry_at(i));
            uint k = 0u;
            for (uint g = 0u; g < nloops(E); g++) {
                uint len = loop_len(E, g);
                vec3 acc = vec3(0.0);
                for (uint j = 0u; j < len; j++) acc += crossing(c, loop_edge(E, k + j));
                k += len;
                store_vert(base + g, acc / float(len));
            }
        }
    }
#elif defined(PASS_FACES)
    uint nv = p.counts.v[1];
    if (MODE == 2u) {
        // MC: one lane per surface cube, fanning its loops.
        uint m = surface_cubes();
        uint i = linear_id(WG);
        if (i >= m) return;
        uvec3 c = unpack_xyz(p.list.v[i]);
        Ent E = ent(entry_at(i));
        uint t = p.qoff.v[i];
        uint k = 0u;
        for (uint g = 0u; g < nloops(E); g++) {
            uint len = loop_len(E, g);
            uint v0 = mc_vertex(c, loop_edge(E, k));
            uint prev = mc_vertex(c, loop_edge(E, k + 1u));
            for (uint j = 2u; j < len; j++) {
                uint cur = mc_vertex(c, loop_edge(E, k + j));
                store_tri(t++, v0, cur, prev);
                prev = cur;
            }
            k += len;
        }
    } else {
        // DMC: one lane per quad (PASS_QUADS listed them as cube << 2 | axis, in quad order).
        uint nq = min(p.counts.v[2], 3u * p.cap_m);
        uint q = linear_id(WG);
        if (q >= nq) return;
        uint e = quads().v[q];
        uint i = e >> 2, a = e & 3u;
        uvec3 c = unpack_xyz(p.list.v[i]);
        bool in0 = ((p.cfg.v[i] >> 24) & 1u) != 0u;
        // The 4 cubes around the edge at corner 0 along a are c - (1 - du)·e_u - (1 - dw)·e_w.
        // The compact list is in (x, y, z) order and all four are surface cubes, so the one
        // below along z is the previous entry: only the x / y neighbours are looked up.
        // Compact indices of the cubes at (du, dw) = (0,0), (0,1), (1,0), (1,1):
        uint c00, c01, c10;
        if (a == 0u) {
            c01 = cube_index(c - uvec3(0u, 1u, 0u));
            c00 = c01 - 1u;
            c10 = i - 1u;
        } else if (a == 1u) {
            c01 = cube_index(c - uvec3(1u, 0u, 0u));
            c00 = c01 - 1u;
            c10 = i - 1u;
        } else {
            c00 = cube_index(c - uvec3(1u, 1u, 0u));
            c01 = cube_index(c - uvec3(1u, 0u, 0u));
            c10 = cube_index(c - uvec3(0u, 1u, 0u));
        }
        uint qv[4];
        qv[0] = dmc_vertex_at(c00, AXIS_EDGE(a * 4u + 3u));
        qv[1] = dmc_vertex_at(c01, AXIS_EDGE(a * 4u + 1u));
        qv[2] = dmc_vertex_at(c10, AXIS_EDGE(a * 4u + 2u));
        qv[3] = dmc_vertex_at(i, AXIS_EDGE(a * 4u));
        // Cycle [c0,c1,c3,c2] turns clockwise about +a in the (u,w) plane for a = x, z and
        // counter-clockwise for a = y; faces must point toward positive SDF, i.e. toward +a
        // when the low end of the edge is inside.
        bool cyc_pos = a == 1u;
        uint o[4];
        if (in0 == cyc_pos) {
            o = uint[4](qv[0], qv[1], qv[3], qv[2]);
        } else {
            o = uint[4](qv[2], qv[3], qv[1], qv[0]);
        }
        if (MODE == 0u) {
            store_tri(2u * q, o[0], o[1], o[3]);
            store_tri(2u * q + 1u, o[3], o[1], o[2]);
        } else {
            uint mid = nv + q;
            if (o[0] < p.cap_v && o[1] < p.cap_v && o[2] < p.cap_v && o[3] < p.cap_v) {
                store_vert(mid, 0.25 * (load_vert(o[0]) + load_vert(o[1]) + load_vert(o[2]) + load_vert(o[3])));
            }
            store_tri(4u * q, o[0], o[1], mid);
            store_tri(4u * q + 1u, o[1], o[2], mid);
            store_tri(4u * q + 2u, o[2], o[3], mid);
            store_tri(4u * q + 3u, o[3], o[0], mid);
        }
    }
#elif defined(PASS_QUADS)
    // DMC: the quad list, cube << 2 | axis at each quad's index.
    uint m = surface_cubes();
    uint i = linear_id(WG);
    if (i >= m) return;
    uint qm = (p.cfg.v[i] >> 16) & 7u;
    uint q = p.qoff.v[i];
    for (uint a = 0u; a < 3u; a++) {
        if (((qm >> a) & 1u) != 0u) quads().v[q++] = (i << 2) | a;
    }
#elif defined(PASS_ARGS)
    // Indirect dispatch arguments for a count on the GPU: which = 0 surface cubes (counts[0])
    // into counts[4..6], which = 1 quads (counts[2]) or which = 2 touched vertices (counts[3],
    // backward) into counts[8..10], in grid_1d's layout.
    if (linear_id(WG) != 0u) return;
    uint v = p.which == 0u ? surface_cubes() : (p.which == 1u ? min(p.counts.v[2], 3u * p.cap_m) : p.counts.v[3]);
    uint groups = (v + WG - 1u) / WG;
    uint gx = min(groups, 65535u), gy = (groups + 65534u) / 65535u;
    uint at = p.which == 0u ? 4u : 8u;
    p.counts.v[at] = gx;
    p.counts.v[at + 1u] = gx == 0u ? 0u : gy;
    p.counts.v[at + 2u] = 1u;
#elif defined(PASS_BWD_CENTRE)
    // Training split: each quad's centre is the mean of its 4 dual vertices, so a dual vertex
    // gathers 1/4 of the centre gradient of every quad around it (one per interior edge).
    uint m = surface_cubes();
    uint nv = p.counts.v[1];
    uint i = linear_id(WG);
    if (i >= m) return;
    {
        uvec3 c = unpack_xyz(p.list.v[i]);
        Ent E = ent(entry_at(i));
        uint k = 0u;
        for (uint g = 0u; g < nloops(E); g++) {
            uint v = p.voff.v[i] + g;
            vec3 acc = load_vert(v);
            uint len = loop_len(E, g);
            for (uint j = 0u; j < len; j++) {
                uint e = loop_edge(E, k + j);
                uint a = edge_axis(e);
                uvec3 o = c + corner(lo_corner(e));
                if (o[axis_u(a)] >= 1u && o[axis_u(a)] < p.n && o[axis_w(a)] >= 1u && o[axis_w(a)] < p.n) {
                    uint oi = cube_index(o);
                    uint q = p.qoff.v[oi] + bitCount((p.cfg.v[oi] >> 16) & ((1u << a) - 1u));
                    acc += 0.25 * load_vert(nv + q);
                }
            }
            k += len;
            p.aux.v[3u * v] = acc.x;
            p.aux.v[3u * v + 1u] = acc.y;
            p.aux.v[3u * v + 2u] = acc.z;
        }
    }
#elif defined(PASS_BWD_MARK) || defined(PASS_BWD_LIST)
    // One lane per occupancy word (32 vertices along z): the vertices with a neighbour of the
    // other sign, i.e. the ends of surface edges (exactly those: a missing neighbour counts as
    // unchanged). MARK counts them per word, LIST writes their ids after the scan.
    uint id = linear_id(WG);
    uint r = R(), vw = VW();
    if (id >= r * r * vw) return;
    uint e = touched_mask(id);
#if defined(PASS_BWD_MARK)
    scratch().v[id] = bitCount(e);
#else
    uint col = id / vw, w = id % vw;
    uint base = col * r + 32u * w;
    uint i = r * r * vw + scratch().v[id];
    while (e != 0u) {
        uint k = findLSB(e);
        e &= e - 1u;
        scratch().v[i++] = base + k;
    }
#endif
#elif defined(PASS_BWD_SDF)
    // One lane per touched vertex (an indirect dispatch over the list); the others stay 0.
    uint r = R();
    uint i = linear_id(WG);
    if (i >= p.counts.v[3]) return;
    uint v = scratch().v[r * r * VW() + i];
    p.aux.v[v] = grad_at(uvec3(v / (r * r), (v / r) % r, v % r));
#endif
}
