#version 460
//! variant aa_edges PASS_EDGES
//! variant aa_pairs PASS_PAIRS
//! variant aa_fwd PASS_FWD
//! variant aa_bwd PASS_BWD FIXED_ATOMICS
//! variant aa_bwd_native PASS_BWD NATIVE_FLOAT_ATOMICS
//! variant aa_bwd_cas PASS_BWD CAS_ATOMICS
// Analytic silhouette antialiasing with position gradients (src/render/antialias.rs has the
// derivation).
// edges: per triangle, its three edges into an open-addressing table keyed by the vertex pair
//        (min+1) | (max+1) << 32, values the opposite vertices (+1) of the first two faces.
// pairs: per pixel p, the analysis of its pairs (p, right) and (p, down) as a signed blend
//        weight: +alpha when p1 is the target (blended towards p0), -alpha when p0 is, 0 when
//        the pair does not count, and its front triangle and exit edge (t << 2 | edge, as
//        float bits) -> pairs [P, 4] = (w right, code right, w down, code down).
// fwd:   per pixel p, over its four neighbour pairs (read from `pairs`): where p is the target,
//        out[p] += alpha (c[src] - c[p]); elsewhere out = c.
// bwd:   per pixel, d color[p] (gathered, no atomics) and, for its own pairs with alpha != 0,
//        from their edge codes, d(loss)/d(crossing) carried to the silhouette edge's two
//        vertices (scatter_add).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#if defined(NATIVE_FLOAT_ATOMICS)
#extension GL_EXT_shader_atomic_float : require
#endif
#extension GL_EXT_shader_atomic_int64 : require
#include "atomics.glsl"

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf pos;      // [V, 3]
    U32Buf tris;     // [T, 3]
    U32Buf ids;      // [P] triangle + 1
    Vec4Buf bary;    // [P] (u, v, z, dist)
    F32Buf color;    // [P, C]
    F32Buf dst;      // [P, C]: the antialiased colour (fwd), d color (bwd)
    F32Buf gy;       // [P, C] (bwd)
    F32Buf acc;      // [V, 3] (bwd) scatter target
    U64Buf keys;     // [cap] edge keys, then [cap, 2] u32 opposite vertices + 1
    F32Buf cam;      // [14]: rows of w2c [R | t] (12), focal, near
    F32Buf pairs;    // [P, 4] signed blend weight and edge code of (p, right), (p, down)
    uint cap_mask;   // capacity - 1 (a power of two)
    uint ntri;
    uint res;
    uint channels;
} p;

#define VALS U32Buf(uint64_t(p.keys) + 8ul * uint64_t(p.cap_mask + 1u))
#define W2C(k) p.cam.v[k]

uint slot_of(uint64_t key) {
    uint64_t z = key * 0x9E3779B97F4A7C15ul;
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ul;
    z = z ^ (z >> 31);
    return uint(z) & p.cap_mask;
}

uint64_t edge_key(uint a, uint b) {
    uint lo = min(a, b), hi = max(a, b);
    return uint64_t(lo + 1u) | (uint64_t(hi + 1u) << 32);
}

#if defined(PASS_EDGES)
void main() {
    uint t = linear_id(WG);
    if (t >= p.ntri) return;
    uint v[3] = uint[3](p.tris.v[3 * t], p.tris.v[3 * t + 1], p.tris.v[3 * t + 2]);
    if (v[0] == v[1] || v[1] == v[2] || v[0] == v[2]) return;
    for (int k = 0; k < 3; ++k) {
        uint a = v[k], b = v[(k + 1) % 3], o = v[(k + 2) % 3];
        uint64_t key = edge_key(a, b);
        uint h = slot_of(key);
        // The table is at most half full, so probing ends long before lavapipe's loop cap.
        for (uint n = 0u; n <= p.cap_mask && n < 65535u; ++n) {
            uint64_t prev = atomicCompSwap(p.keys.v[h], 0ul, key);
            if (prev == 0ul || prev == key) {
                if (atomicCompSwap(VALS.v[2 * h], 0u, o + 1u) != 0u) atomicCompSwap(VALS.v[2 * h + 1], 0u, o + 1u);
                break;
            }
            h = (h + 1u) & p.cap_mask;
        }
    }
}
#else

// The wing of edge (a, b) seen from the face whose third vertex is o: the other face's third
// vertex, or -1 for an open edge.
int wing_of(uint a, uint b, uint o) {
    uint64_t key = edge_key(a, b);
    uint h = slot_of(key);
    for (uint n = 0u; n <= p.cap_mask && n < 65535u; ++n) {
        uint64_t k = p.keys.v[h];
        if (k == 0ul) return -1;
        if (k == key) {
            uint x = VALS.v[2 * h], y = VALS.v[2 * h + 1];
            if (x != 0u && x - 1u != o) return int(x - 1u);
            if (y != 0u && y - 1u != o) return int(y - 1u);
            return -1;
        }
        h = (h + 1u) & p.cap_mask;
    }
    return -1;
}

// The camera, read once per invocation (main calls load_camera): on llvmpipe every buffer load
// is a per-lane gather, and the analysis projects up to seven vertices per pair.
vec4 cam_r0, cam_r1, cam_r2;
float cam_focal, cam_near;

void load_camera() {
    cam_r0 = vec4(W2C(0), W2C(1), W2C(2), W2C(3));
    cam_r1 = vec4(W2C(4), W2C(5), W2C(6), W2C(7));
    cam_r2 = vec4(W2C(8), W2C(9), W2C(10), W2C(11));
    cam_focal = p.cam.v[12];
    cam_near = p.cam.v[13];
}

vec3 to_cam(uint v) {
    vec4 q = vec4(p.pos.v[3 * v], p.pos.v[3 * v + 1], p.pos.v[3 * v + 2], 1.0);
    return vec3(dot(cam_r0, q), dot(cam_r1, q), dot(cam_r2, q));
}

// Continuous pixel coordinates (pixel i's centre at i, rows down) of a camera-space point.
vec2 to_pixel(vec3 c) {
    float zc = -c.z, S = float(p.res);
    return vec2((c.x / zc * cam_focal + 0.5) * S - 0.5, (0.5 - c.y / zc * cam_focal) * S - 0.5);
}

// One neighbour pair (p0, p1 = p0 + 1 along x for axis 0, + res along y for axis 1).
struct Pair {
    uint target;   // the pixel that is blended
    uint src;      // the pixel whose colour it is blended towards
    float alpha;   // blend weight in (0, 0.5]
    float dadt;    // d alpha / d t (+1 or -1)
    uint va, vb;   // the silhouette edge's vertices
    uint ref;      // the pixel of the front triangle
    float s;       // +1 when p1 lies in +axis from ref, else -1
    uint code;     // front triangle << 2 | exit edge
};

bool analyse(uint p0, uint p1, uint axis, out Pair r) {
    uint id0 = p.ids.v[p0], id1 = p.ids.v[p1];
    if (id0 == id1) return false;
    bool first = id1 == 0u || (id0 != 0u && p.bary.v[p0].z <= p.bary.v[p1].z);
    uint ref = first ? p0 : p1, q = first ? p1 : p0;
    uint t = (first ? id0 : id1) - 1u;
    float s = first ? 1.0 : -1.0;
    uint v[3] = uint[3](p.tris.v[3 * t], p.tris.v[3 * t + 1], p.tris.v[3 * t + 2]);
    vec2 c = vec2(float(ref % p.res), float(ref / p.res));
    vec2 x[3];
    for (int k = 0; k < 3; ++k) {
        vec3 cv = to_cam(v[k]);
        if (-cv.z < cam_near) return false;
        vec2 px = to_pixel(cv) - c;
        x[k] = axis == 0u ? px : px.yx;   // (along the pair, across it)
    }
    // The edge the segment from ref's centre towards q's leaves the triangle through: the
    // largest crossing among the edges that straddle the pair's axis line.
    int best = -1;
    float tb = -1e30;
    for (int k = 0; k < 3; ++k) {
        vec2 a = x[k], b = x[(k + 1) % 3];
        if (!(a.y * b.y < 0.0)) continue;
        float tc = s * (a.x * b.y - a.y * b.x) / (b.y - a.y);
        if (tc > tb) { tb = tc; best = k; }
    }
    if (best < 0 || !(tb >= 0.0 && tb <= 1.0)) return false;
    vec2 a = x[best], b = x[(best + 1) % 3];
    if (abs(b.y - a.y) < abs(b.x - a.x)) return false;   // the other axis handles flat edges
    uint va = v[best], vb = v[(best + 1) % 3], vo = v[(best + 2) % 3];
    // Most pairs inside a fine mesh are two neighbours across the exit edge: q's own triangle
    // holds both of its vertices, and its third vertex is the wing, with no table lookup.
    int w = -2;
    uint iq = p.ids.v[q];
    if (iq != 0u) {
        uint tq = iq - 1u;
        uint q0 = p.tris.v[3 * tq], q1 = p.tris.v[3 * tq + 1], q2 = p.tris.v[3 * tq + 2];
        bool ha = q0 == va || q1 == va || q2 == va, hb = q0 == vb || q1 == vb || q2 == vb;
        if (ha && hb) w = int(q0 != va && q0 != vb ? q0 : (q1 != va && q1 != vb ? q1 : q2));
    }
    if (w == -2) w = wing_of(va, vb, vo);
    if (w >= 0) {
        vec3 cw = to_cam(uint(w));
        if (-cw.z >= cam_near) {
            vec2 pw = to_pixel(cw) - c, po = x[(best + 2) % 3];
            if (axis == 1u) pw = pw.yx;
            vec2 e = b - a;
            float so = e.x * (po.y - a.y) - e.y * (po.x - a.x);
            float sw = e.x * (pw.y - a.y) - e.y * (pw.x - a.x);
            if (so * sw <= 0.0) return false;   // the neighbour folds away: not a silhouette
        }
    }
    r.va = va;
    r.vb = vb;
    r.code = (t << 2) | uint(best);
    r.ref = ref;
    r.s = s;
    if (tb >= 0.5) {
        r.target = q; r.src = ref; r.alpha = tb - 0.5; r.dadt = 1.0;
    } else {
        r.target = ref; r.src = q; r.alpha = 0.5 - tb; r.dadt = -1.0;
    }
    return r.alpha > 0.0;
}

// The signed weight of pair k of pixel i (0: (left, i), 1: (i, right), 2: (up, i), 3: (i, down)):
// returns alpha >= 0 and whether i is the pair's target.
float pair_weight(uint i, int k, bool has, out bool target) {
    target = false;
    if (!has) return 0.0;
    uint S = p.res;
    float w = k == 0 ? p.pairs.v[4 * (i - 1u)] : k == 1 ? p.pairs.v[4 * i] : k == 2 ? p.pairs.v[4 * (i - S) + 2] : p.pairs.v[4 * i + 2];
    // +w: p1 is the target; i is p1 in pairs 0 and 2.
    bool i_is_p1 = (k & 1) == 0;
    target = (w > 0.0) == i_is_p1;
    return abs(w);
}

void main() {
    uint i = linear_id(WG);
    if (i >= p.res * p.res) return;
    load_camera();
    uint S = p.res, C = p.channels;
    uint x = i % S, y = i / S;
    // The four pairs holding i: (left, i), (i, right), (up, i), (i, down).
    uint p0s[4] = uint[4](i - 1u, i, i - S, i);
    uint p1s[4] = uint[4](i, i + 1u, i, i + S);
    bool has[4] = bool[4](x > 0u, x + 1u < S, y > 0u, y + 1u < S);
#if defined(PASS_PAIRS)
    for (int k = 1; k < 4; k += 2) {
        Pair r;
        float w = 0.0;
        uint code = 0u;
        if (has[k] && analyse(p0s[k], p1s[k], uint(k / 2), r)) {
            w = r.target == p1s[k] ? r.alpha : -r.alpha;
            code = r.code;
        }
        p.pairs.v[4 * i + 2 * uint(k / 2)] = w;
        p.pairs.v[4 * i + 2 * uint(k / 2) + 1] = uintBitsToFloat(code);
    }
#elif defined(PASS_FWD)
    for (uint ch = 0u; ch < C; ++ch) p.dst.v[i * C + ch] = p.color.v[i * C + ch];
    for (int k = 0; k < 4; ++k) {
        bool tg;
        float a = pair_weight(i, k, has[k], tg);
        if (a == 0.0 || !tg) continue;
        uint src = (k & 1) == 0 ? p0s[k] : p1s[k];
        for (uint ch = 0u; ch < C; ++ch)
            p.dst.v[i * C + ch] += a * (p.color.v[src * C + ch] - p.color.v[i * C + ch]);
    }
#else
    for (uint ch = 0u; ch < C; ++ch) p.dst.v[i * C + ch] = p.gy.v[i * C + ch];
    uint64_t acc = uint64_t(p.acc);
    for (int k = 0; k < 4; ++k) {
        bool tg;
        float wk = pair_weight(i, k, has[k], tg);
        if (wk == 0.0) continue;
        uint other = (k & 1) == 0 ? p0s[k] : p1s[k];
        if (tg) {
            for (uint ch = 0u; ch < C; ++ch) p.dst.v[i * C + ch] -= wk * p.gy.v[i * C + ch];
        } else {
            for (uint ch = 0u; ch < C; ++ch) p.dst.v[i * C + ch] += wk * p.gy.v[other * C + ch];
        }
        if ((k & 1) == 0 || acc == 0ul) continue;   // positions: once per pair, from p0 = i
        // The pair as the forward analysed it, from its edge code.
        Pair r;
        uint code = floatBitsToUint(p.pairs.v[4 * i + 2 * uint(k / 2) + 1]);
        uint T = code >> 2, e = code & 3u;
        r.va = p.tris.v[3 * T + e];
        r.vb = p.tris.v[3 * T + (e + 1u) % 3u];
        bool ref0 = p.ids.v[p0s[k]] == T + 1u;
        r.ref = ref0 ? p0s[k] : p1s[k];
        r.s = ref0 ? 1.0 : -1.0;
        bool to_p1 = (k == 1 ? p.pairs.v[4 * i] : p.pairs.v[4 * i + 2]) > 0.0;
        r.target = to_p1 ? p1s[k] : p0s[k];
        r.src = to_p1 ? p0s[k] : p1s[k];
        r.dadt = r.target == r.ref ? -1.0 : 1.0;
        uint tg_px = r.target;
        float dd = 0.0;
        for (uint ch = 0u; ch < C; ++ch)
            dd += p.gy.v[tg_px * C + ch] * (p.color.v[r.src * C + ch] - p.color.v[tg_px * C + ch]);
        float gt = r.dadt * dd;   // d loss / d t
        if (gt == 0.0) continue;
        uint axis = uint(k / 2);
        vec2 c = vec2(float(r.ref % S), float(r.ref / S));
        vec3 ca = to_cam(r.va), cb = to_cam(r.vb);
        vec2 a = to_pixel(ca) - c, b = to_pixel(cb) - c;
        if (axis == 1u) { a = a.yx; b = b.yx; }
        // t = s (a.x b.y - a.y b.x) / (b.y - a.y), in (along, across) pair coordinates.
        float D = b.y - a.y;
        float ac = (a.x * b.y - a.y * b.x) / D;
        vec2 ga = gt * r.s * vec2(b.y / D, (ac - b.x) / D);
        vec2 gb = gt * r.s * vec2(-a.y / D, (a.x - ac) / D);
        if (axis == 1u) { ga = ga.yx; gb = gb.yx; }
        // Pixel coordinates of a camera-space point (x, y, z), zc = -z:
        // px = (x/zc f + 1/2) S - 1/2, py = (1/2 - y/zc f) S - 1/2.
        mat3 rt = mat3(cam_r0.xyz, cam_r1.xyz, cam_r2.xyz);
        float fS = cam_focal * float(S);
        for (int e = 0; e < 2; ++e) {
            vec3 cv = e == 0 ? ca : cb;
            vec2 g = e == 0 ? ga : gb;
            float zc = -cv.z;
            vec3 gc = vec3(g.x * fS / zc, -g.y * fS / zc, g.x * cv.x * fS / (zc * zc) - g.y * cv.y * fS / (zc * zc));
            vec3 gw = rt * gc;
            uint vi = e == 0 ? r.va : r.vb;
            scatter_add(acc, 3 * vi, gw.x);
            scatter_add(acc, 3 * vi + 1, gw.y);
            scatter_add(acc, 3 * vi + 2, gw.z);
        }
    }
#endif
}
#endif
