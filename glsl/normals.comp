#version 460
//! variant vn_faces PASS_FACES FIXED_ATOMICS
//! variant vn_faces_native PASS_FACES NATIVE_FLOAT_ATOMICS
//! variant vn_faces_cas PASS_FACES CAS_ATOMICS
//! variant vn_faces_bwd PASS_FACES_BWD FIXED_ATOMICS
//! variant vn_faces_bwd_native PASS_FACES_BWD NATIVE_FLOAT_ATOMICS
//! variant vn_faces_bwd_cas PASS_FACES_BWD CAS_ATOMICS
//! variant normalize3 PASS_NORM
//! variant normalize3_bwd PASS_NORM_BWD
// Normals for the differentiable renderer (src/render/normals.rs).
// faces:      per triangle (a, b, c), its area-weighted normal s = (b - a) x (c - a)
//             scatter-added to its three vertices (acc [V, 3]).
// faces_bwd:  per triangle, g_s = g[a] + g[b] + g[c] (the vertex-sum's transpose), then
//             d/da = (c - b) x g_s ... scattered to the three positions.
// normalize3: rows of x [N, 3] → x / |x| (0 where |x| <= 1e-20); with `cam` set (pixel rows
//             of a res x res raster) also flipped to face the camera: n <- -n where n.d > 0,
//             d the pixel's ray in world space (two-sided shading, as the GT renders).
// normalize3_bwd: d x = (g - n (n.g)) / |x| (times the same flip).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#if defined(NATIVE_FLOAT_ATOMICS)
#extension GL_EXT_shader_atomic_float : require
#endif
#if defined(FIXED_ATOMICS)
#extension GL_EXT_shader_atomic_int64 : require
#endif
#include "atomics.glsl"

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf x;      // positions [V, 3] (faces) or rows [N, 3] (normalize)
    U32Buf tris;   // [T, 3]
    F32Buf gy;     // upstream gradient (bwd)
    F32Buf dst;    // scatter target (faces) or output rows (normalize)
    F32Buf cam;    // 0, or [13]: c2w rotation rows (9), focal, res (as float), 0, 0
    uint n;        // triangles or rows
} p;

vec3 load3(F32Buf b, uint i) { return vec3(b.v[3 * i], b.v[3 * i + 1], b.v[3 * i + 2]); }

#if defined(PASS_FACES) || defined(PASS_FACES_BWD)
void add3(uint i, vec3 v) {
    uint64_t acc = uint64_t(p.dst);
    scatter_add(acc, 3 * i, v.x);
    scatter_add(acc, 3 * i + 1, v.y);
    scatter_add(acc, 3 * i + 2, v.z);
}

void main() {
    uint t = linear_id(WG);
    if (t >= p.n) return;
    uint i0 = p.tris.v[3 * t], i1 = p.tris.v[3 * t + 1], i2 = p.tris.v[3 * t + 2];
    vec3 a = load3(p.x, i0), b = load3(p.x, i1), c = load3(p.x, i2);
#if defined(PASS_FACES)
    vec3 s = cross(b - a, c - a);
    add3(i0, s);
    add3(i1, s);
    add3(i2, s);
#else
    vec3 g = load3(p.gy, i0) + load3(p.gy, i1) + load3(p.gy, i2);
    // s = a x b + b x c + c x a: ds/da . = (b - c) x . transposed, i.e. d/da = (c - b) x ... as
    // g . (a x u) = a . (u x g).
    add3(i0, cross(b - c, g));
    add3(i1, cross(c - a, g));
    add3(i2, cross(a - b, g));
#endif
}
#else

// +1, or -1 where the row (a pixel's normal) faces away from that pixel's camera ray.
float flip_of(uint i, vec3 n) {
    if (uint64_t(p.cam) == 0ul) return 1.0;
    float f = p.cam.v[9], S = p.cam.v[10];
    uint res = uint(S);
    float x = float(i % res), y = float(i / res);
    vec3 dc = vec3(((x + 0.5) / S - 0.5) / f, (0.5 - (y + 0.5) / S) / f, -1.0);
    // World ray = R_c2w dc, rows of R_c2w in cam[0..9].
    vec3 d = vec3(dot(vec3(p.cam.v[0], p.cam.v[1], p.cam.v[2]), dc), dot(vec3(p.cam.v[3], p.cam.v[4], p.cam.v[5]), dc),
                  dot(vec3(p.cam.v[6], p.cam.v[7], p.cam.v[8]), dc));
    return dot(n, d) > 0.0 ? -1.0 : 1.0;
}

void main() {
    uint i = linear_id(WG);
    if (i >= p.n) return;
    vec3 v = load3(p.x, i);
    float l = length(v);
    vec3 o = vec3(0.0);
    if (l > 1e-20) {
        vec3 n = v / l;
        float s = flip_of(i, n);
#if defined(PASS_NORM)
        o = s * n;
#else
        vec3 g = s * load3(p.gy, i);
        o = (g - n * dot(n, g)) / l;
#endif
    }
    p.dst.v[3 * i] = o.x;
    p.dst.v[3 * i + 1] = o.y;
    p.dst.v[3 * i + 2] = o.z;
}
#endif
