#version 460
//! variant raster_setup PASS_SETUP
//! variant raster_tri PASS_TRI
//! variant raster_resolve PASS_RESOLVE
//! variant raster_big PASS_TRI PASS_BIG
//! variant raster_args PASS_ARGS
//! variant raster_bwd PASS_BWD FIXED_ATOMICS
//! variant raster_bwd_native PASS_BWD NATIVE_FLOAT_ATOMICS
//! variant raster_bwd_cas PASS_BWD CAS_ATOMICS
// Compute rasterizer (nvdiffrast-like output), see src/render/raster.rs.
//
// Every pixel's ray d = ((x+0.5)/S - 0.5)/f, (0.5 - (y+0.5)/S)/f, -1) in camera space (pixel
// centres at +0.5, row 0 at the top). For a triangle (a, b, c) in camera space the weights
// w_a = d.(b x c), w_b = d.(c x a), w_c = d.(a x b) are the unnormalised perspective-correct
// barycentrics (homogeneous 2-D rasterization); the ray meets the triangle's plane at
// z-depth t = det(a, b, c) / (w_a + w_b + w_c). Both orientations are rasterized (two-sided).
// On a shared edge the two triangles' edge normals are exact negations (all products are
// `precise`, no FMA contraction), so a pixel on the edge (w == 0) belongs to exactly one of them:
// the one whose inward edge normal n satisfies n.x > 0 || (n.x == 0 && n.y > 0) (a top-left rule).
// Near plane: samples with t < near are rejected per pixel, which is exact clipping at the near
// plane; a triangle with all vertices in front of it gets its projected bounding box, one that
// crosses it the whole screen, one entirely behind it none.
//
// setup:   per triangle -> 4 vec4: (n_a, det), (n_b, 0), (n_c, 0), bbox (x0, y0, x1, y1 as uint bits)
// tri:     per triangle, loop over its bbox; pass 0: atomicMin(depth, t bits); pass 1: where the
//          depth equals this triangle's, atomicMin(id, triangle) (ties -> lowest index).
//          Triangles whose box holds more than BIG_PIXELS pixels are skipped here: setup
//          counts their 16x16 tiles (tiles[t]), an exclusive scan makes the counts offsets, and
//          `big` runs one work group per (triangle, tile), one invocation per pixel, with the
//          same tests (so no lane loops over a large box; found by binary search over the
//          offsets). `args` turns the tile total into indirect dispatch arguments.
// resolve: per pixel -> id + 1 (0 = empty) in place, and (u, v, z-depth, distance) with
//          u = lambda_0, v = lambda_1 (the hit is u*v0 + v*v1 + (1-u-v)*v2).
// bwd:     per covered pixel, d(u, v, z, distance) -> d(world positions) of its triangle's three
//          vertices, by differentiating exactly the resolve's formulas (src/render/raster.rs),
//          scatter-added (include/atomics.glsl scatter_add).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#if defined(NATIVE_FLOAT_ATOMICS)
#extension GL_EXT_shader_atomic_float : require
#endif
#if defined(FIXED_ATOMICS)
#extension GL_EXT_shader_atomic_int64 : require
#endif
#include "atomics.glsl"

layout(constant_id = 0) const uint WG = 64;
layout(local_size_x_id = 0) in;

#if defined(PASS_SETUP) || defined(PASS_BWD)
#define HAS_POS 1
#endif
#if defined(PASS_BWD)
layout(push_constant, scalar) uniform Push {
    F32Buf pos;
    U32Buf tris;
    U32Buf ids;     // [P] triangle + 1, 0 = empty
    Vec4Buf gbary;  // [P] d(u, v, z, distance)
    F32Buf acc;     // [V, 3] scatter target
    uint res;
    float focal;
    float w2c[12];
} p;
#elif defined(PASS_SETUP)
layout(push_constant, scalar) uniform Push {
    F32Buf pos;
    U32Buf tris;
    Vec4Buf setup;
    U32Buf tiles;   // [T] 16x16 tiles of a big triangle's box, 0 for the others
    uint ntri;
    uint res;       // raster side in pixels
    float focal;
    float near;
    float w2c[12];   // rows of [R | t]
} p;
#else
layout(push_constant, scalar) uniform Push {
    Vec4Buf setup;
    U32Buf depth;
    U32Buf ids;
    Vec4Buf bary;
    U32Buf tiles;   // [T] exclusive offsets of the big triangles' tiles (big pass)
    U32Buf counts;  // [0] the tile total, [4..6] its dispatch arguments (args pass)
    uint ntri;
    uint res;       // raster side in pixels
    float focal;
    uint pass;
} p;
#endif

vec3 xcross(vec3 a, vec3 b) {
    precise vec3 r = vec3(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x);
    return r;
}

float xdot(vec3 a, vec3 b) {
    precise float r = a.x * b.x + a.y * b.y + a.z * b.z;
    return r;
}

vec3 pixel_dir(uint x, uint y, uint S, float focal) {
    precise float fs = float(S);
    precise float u = ((float(x) + 0.5) / fs - 0.5) / focal;
    precise float v = (0.5 - (float(y) + 0.5) / fs) / focal;
    return vec3(u, v, -1.0);
}

// Boxes with more pixels than this go to the tiled pass.
const int BIG_PIXELS = 256;

int tiles_of(ivec4 box) {
    if (box.x > box.z || box.y > box.w) return 0;
    int w = box.z - box.x + 1, h = box.w - box.y + 1;
    return w * h > BIG_PIXELS ? ((w + 15) / 16) * ((h + 15) / 16) : 0;
}

bool edge_in(float w, vec3 n) {
    return w > 0.0 || (w == 0.0 && (n.x > 0.0 || (n.x == 0.0 && n.y > 0.0)));
}

#if defined(HAS_POS)
vec3 to_cam(uint v) {
    precise vec3 q = vec3(p.pos.v[3 * v], p.pos.v[3 * v + 1], p.pos.v[3 * v + 2]);
    precise vec3 r;
    r.x = p.w2c[0] * q.x + p.w2c[1] * q.y + p.w2c[2] * q.z + p.w2c[3];
    r.y = p.w2c[4] * q.x + p.w2c[5] * q.y + p.w2c[6] * q.z + p.w2c[7];
    r.z = p.w2c[8] * q.x + p.w2c[9] * q.y + p.w2c[10] * q.z + p.w2c[11];
    return r;
}
#endif

#if defined(PASS_BWD)
// d(loss)/d(camera-space a, b, c) for pixel ray d, weights w_a = d.(b x c), w_b = d.(c x a),
// w_c = d.(a x b), S = w_a + w_b + w_c, lambda = w / S, z = det(a, b, c) / S, dist = z |d|.
void main() {
    uint i = linear_id(WG);
    if (i >= p.res * p.res) return;
    uint id = p.ids.v[i];
    if (id == 0u) return;
    vec4 g = p.gbary.v[i];
    if (g == vec4(0.0)) return;
    uint t = id - 1u;
    uint i0 = p.tris.v[3 * t], i1 = p.tris.v[3 * t + 1], i2 = p.tris.v[3 * t + 2];
    vec3 a = to_cam(i0), b = to_cam(i1), c = to_cam(i2);
    vec3 d = pixel_dir(i % p.res, i / p.res, p.res, p.focal);
    float wa = xdot(d, xcross(b, c)), wb = xdot(d, xcross(c, a)), wc = xdot(d, xcross(a, b));
    float S = wa + wb + wc;
    if (S == 0.0) return;
    float det = xdot(a, xcross(b, c));
    float la = wa / S, lb = wb / S, z = det / S;
    float gz = g.z + g.w * length(d);
    float gl = g.x * la + g.y * lb;
    float gwa = (g.x - gl - gz * z) / S;
    float gwb = (g.y - gl - gz * z) / S;
    float gwc = (-gl - gz * z) / S;
    float gdet = gz / S;
    vec3 ga = gwb * cross(d, c) + gwc * cross(b, d) + gdet * cross(b, c);
    vec3 gb = gwa * cross(c, d) + gwc * cross(d, a) + gdet * cross(c, a);
    vec3 gc = gwa * cross(d, b) + gwb * cross(a, d) + gdet * cross(a, b);
    // Camera = R world + t: d/d(world) = R^T d/d(camera).
    mat3 rt = mat3(p.w2c[0], p.w2c[1], p.w2c[2], p.w2c[4], p.w2c[5], p.w2c[6], p.w2c[8], p.w2c[9], p.w2c[10]);
    uint64_t acc = uint64_t(p.acc);
    vec3 q0 = rt * ga, q1 = rt * gb, q2 = rt * gc;
    for (int k = 0; k < 3; ++k) {
        scatter_add(acc, 3 * i0 + k, q0[k]);
        scatter_add(acc, 3 * i1 + k, q1[k]);
        scatter_add(acc, 3 * i2 + k, q2[k]);
    }
}
#elif defined(PASS_SETUP)
void main() {
    uint t = linear_id(WG);
    if (t >= p.ntri) return;
    vec3 a = to_cam(p.tris.v[3 * t]);
    vec3 b = to_cam(p.tris.v[3 * t + 1]);
    vec3 c = to_cam(p.tris.v[3 * t + 2]);
    precise vec3 na = xcross(b, c);
    precise vec3 nb = xcross(c, a);
    precise vec3 nc = xcross(a, b);
    precise float det = xdot(a, na);
    // Bounding box in continuous pixel coordinates (pixel i's centre at i).
    int S = int(p.res);
    ivec4 box = ivec4(1, 1, 0, 0);   // empty
    float za = -a.z, zb = -b.z, zc = -c.z;
    if (za >= p.near && zb >= p.near && zc >= p.near) {
        vec3 xs = vec3(a.x / za, b.x / zb, c.x / zc) * p.focal;
        vec3 ys = vec3(a.y / za, b.y / zb, c.y / zc) * p.focal;
        float fs = float(S);
        float x0 = (min(xs.x, min(xs.y, xs.z)) + 0.5) * fs - 0.5;
        float x1 = (max(xs.x, max(xs.y, xs.z)) + 0.5) * fs - 0.5;
        float y0 = (0.5 - max(ys.x, max(ys.y, ys.z))) * fs - 0.5;
        float y1 = (0.5 - min(ys.x, min(ys.y, ys.z))) * fs - 0.5;
        // Pixel i's centre is at continuous coordinate i: the box holds the centres inside the
        // projected triangle, with 0.01 px of slack for the projection's rounding (the exact
        // edge test decides).
        if (x1 >= -1.0 && y1 >= -1.0 && x0 <= fs && y0 <= fs) {
            box = ivec4(max(int(ceil(x0 - 0.01)), 0), max(int(ceil(y0 - 0.01)), 0),
                        min(int(floor(x1 + 0.01)), S - 1), min(int(floor(y1 + 0.01)), S - 1));
        }
    } else if (za >= p.near || zb >= p.near || zc >= p.near) {
        box = ivec4(0, 0, S - 1, S - 1);
    }
    if (det == 0.0) box = ivec4(1, 1, 0, 0);   // degenerate or edge-on through the eye
    p.setup.v[4 * t] = vec4(na, det);
    p.setup.v[4 * t + 1] = vec4(nb, 0.0);
    p.setup.v[4 * t + 2] = vec4(nc, 0.0);
    p.setup.v[4 * t + 3] = intBitsToFloat(box);
    p.tiles.v[t] = uint(tiles_of(box));
}
#else

// The sample test shared by pass 0, pass 1 and resolve: inside and in front of the near plane?
// Returns t (z-depth) and the normalised barycentrics.
bool sample_tri(vec3 na, vec3 nb, vec3 nc, float det, uint x, uint y, out float depth, out vec3 lambda) {
    precise vec3 d = pixel_dir(x, y, p.res, p.focal);
    precise float wa = xdot(na, d);
    precise float wb = xdot(nb, d);
    precise float wc = xdot(nc, d);
    precise float total = wa + wb + wc;
    depth = 0.0;
    lambda = vec3(0.0);
    if (total == 0.0) return false;
    float sg = total > 0.0 ? 1.0 : -1.0;
    if (!(edge_in(sg * wa, sg * na) && edge_in(sg * wb, sg * nb) && edge_in(sg * wc, sg * nc))) return false;
    precise float z = det / total;
    depth = z;
    lambda = vec3(wa, wb, wc) / total;
    return z >= 0.1;   // the camera's near plane (Camera::projection)
}

#if defined(PASS_TRI)
void visit(uint t, vec3 na, vec3 nb, vec3 nc, float det, int x, int y) {
    float z;
    vec3 l;
    if (!sample_tri(na, nb, nc, det, uint(x), uint(y), z, l)) return;
    uint pix = uint(y) * p.res + uint(x);
    uint bits = floatBitsToUint(z);
    if (p.pass == 0u) {
        if (bits < p.depth.v[pix]) atomicMin(p.depth.v[pix], bits);   // early out: fewer atomics
    } else if (p.depth.v[pix] == bits) {
        atomicMin(p.ids.v[pix], t);
    }
}

#if defined(PASS_BIG)
void main() {
    uint item = gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x;
    if (item >= p.counts.v[0]) return;
    // The triangle whose tiles hold `item`: the last t with tiles[t] <= item.
    uint lo = 0u, hi = p.ntri;   // upper bound search over [lo, hi)
    while (lo < hi) {
        uint mid = (lo + hi) / 2u;
        if (p.tiles.v[mid] <= item) lo = mid + 1u; else hi = mid;
    }
    uint t = lo - 1u;
    ivec4 box = floatBitsToInt(p.setup.v[4 * t + 3]);
    int tw = (box.z - box.x + 16) / 16;
    int k = int(item - p.tiles.v[t]);
    int x = box.x + (k % tw) * 16 + int(gl_LocalInvocationID.x % 16u);
    int y = box.y + (k / tw) * 16 + int(gl_LocalInvocationID.x / 16u);
    if (x > box.z || y > box.w) return;
    vec4 s0 = p.setup.v[4 * t];
    visit(t, s0.xyz, p.setup.v[4 * t + 1].xyz, p.setup.v[4 * t + 2].xyz, s0.w, x, y);
}
#else
void main() {
    uint t = linear_id(WG);
    if (t >= p.ntri) return;
    ivec4 box = floatBitsToInt(p.setup.v[4 * t + 3]);
    if (box.x > box.z || box.y > box.w || tiles_of(box) > 0) return;
    vec4 s0 = p.setup.v[4 * t];
    vec3 na = s0.xyz, nb = p.setup.v[4 * t + 1].xyz, nc = p.setup.v[4 * t + 2].xyz;
    float det = s0.w;
    for (int y = box.y; y <= box.w; ++y) {
        for (int x = box.x; x <= box.z; ++x) visit(t, na, nb, nc, det, x, y);
    }
}
#endif
#elif defined(PASS_ARGS)
void main() {
    if (linear_id(WG) != 0u) return;
    uint n = p.counts.v[0];
    uint gx = min(n, 65535u);
    p.counts.v[4] = gx;
    p.counts.v[5] = gx == 0u ? 0u : (n + 65534u) / 65535u;
    p.counts.v[6] = 1u;
}
#else
void main() {
    uint i = linear_id(WG);
    if (i >= p.res * p.res) return;
    uint t = p.ids.v[i];
    vec4 outv = vec4(0.0);
    uint id = 0u;
    if (t != 0xFFFFFFFFu) {
        uint x = i % p.res, y = i / p.res;
        float z;
        vec3 l;
        vec4 s0 = p.setup.v[4 * t];
        sample_tri(s0.xyz, p.setup.v[4 * t + 1].xyz, p.setup.v[4 * t + 2].xyz, s0.w, x, y, z, l);
        vec3 d = pixel_dir(x, y, p.res, p.focal);
        outv = vec4(l.x, l.y, z, z * length(d));
        id = t + 1u;
    }
    p.ids.v[i] = id;
    p.bary.v[i] = outv;
}
#endif
#endif
