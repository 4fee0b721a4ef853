// Cube-map conventions of the PBR kernels (src/render/pbr, docs/pbr.md): OpenGL face order and
// nvdiffrec's `cube_to_dir`. Face f holds the directions A(f) + u·U(f) + v·V(f), (u, v) in
// [-1, 1]²; texel (i, j) of an N² face (column i, row j) has its centre at
// u = 2(i + 0.5)/N - 1, v = 2(j + 0.5)/N - 1. A level is stored [6, N, N, 3] f32, texel
// (f, j, i) at ((f·N + j)·N + i)·3. Directions are in the env's (render, Y-up) frame.
#ifndef DIMER_CUBE_GLSL
#define DIMER_CUBE_GLSL

const float PI = 3.14159265358979;

// The face frames as selects, not constant arrays: llvmpipe turns a dynamically indexed
// constant array into per-lane memory gathers.
vec3 cube_a(uint f) {
    float s = (f & 1u) == 0u ? 1.0 : -1.0;
    return f < 2u ? vec3(s, 0.0, 0.0) : f < 4u ? vec3(0.0, s, 0.0) : vec3(0.0, 0.0, s);
}
vec3 cube_u(uint f) {
    return f == 0u ? vec3(0.0, 0.0, -1.0) : f == 1u ? vec3(0.0, 0.0, 1.0) : f == 5u ? vec3(-1.0, 0.0, 0.0) : vec3(1.0, 0.0, 0.0);
}
vec3 cube_v(uint f) {
    return f == 2u ? vec3(0.0, 0.0, 1.0) : f == 3u ? vec3(0.0, 0.0, -1.0) : vec3(0.0, -1.0, 0.0);
}

// The (unnormalised) direction of face coordinates (u, v) on face f.
vec3 cube_dir(uint f, float u, float v) {
    return cube_a(f) + u * cube_u(f) + v * cube_v(f);
}

// Face coordinate of texel index i on an n-texel side (its centre).
float cube_coord(int i, uint n) {
    return 2.0 * (float(i) + 0.5) / float(n) - 1.0;
}

// The face a direction falls on: its largest |component| (ties go to x, then y).
uint cube_face(vec3 d) {
    vec3 a = abs(d);
    if (a.x >= a.y && a.x >= a.z) return d.x >= 0.0 ? 0u : 1u;
    if (a.y >= a.z) return d.y >= 0.0 ? 2u : 3u;
    return d.z >= 0.0 ? 4u : 5u;
}

vec3 load3(F32Buf b, uint t) {
    return vec3(b.v[3u * t], b.v[3u * t + 1u], b.v[3u * t + 2u]);
}

// Flat index of texel (i, j) of face f, where one of i, j may lie one texel outside [0, n):
// such a tap is the texel of the neighbouring face that holds the tap's extended centre
// direction (which is the mirrored texel across the seam).
uint cube_texel(uint f, int i, int j, uint n) {
    int ni = int(n);
    if (i >= 0 && j >= 0 && i < ni && j < ni) return (f * n + uint(j)) * n + uint(i);
    vec3 d = cube_dir(f, cube_coord(i, n), cube_coord(j, n));
    uint g = cube_face(d);
    float w = dot(d, cube_a(g));
    float u = dot(d, cube_u(g)) / w, v = dot(d, cube_v(g)) / w;
    int ii = clamp(int(floor((u + 1.0) * 0.5 * float(n))), 0, ni - 1);
    int jj = clamp(int(floor((v + 1.0) * 0.5 * float(n))), 0, ni - 1);
    return (g * n + uint(jj)) * n + uint(ii);
}

// The value of bilinear tap (i, j) of face f (one texel outside the face at most, per axis):
// across an edge the mirrored texel of the neighbour; a corner tap, where three faces meet, is
// the mean of the three corner texels (the face's own and its two edge neighbours'), which makes
// the lookup continuous across both edges and at the cube corner itself.
vec3 cube_tap(F32Buf lvl, uint f, int i, int j, uint n) {
    int ni = int(n);
    bool oi = i < 0 || i >= ni, oj = j < 0 || j >= ni;
    if (oi && oj) {
        int ci = clamp(i, 0, ni - 1), cj = clamp(j, 0, ni - 1);
        vec3 own = load3(lvl, (f * n + uint(cj)) * n + uint(ci));
        return (own + load3(lvl, cube_texel(f, i, cj, n)) + load3(lvl, cube_texel(f, ci, j, n))) / 3.0;
    }
    return load3(lvl, cube_texel(f, i, j, n));
}

// Seam-aware bilinear lookup of level `lvl` (n² faces) in direction d (any length > 0).
// `jac[k]` is d(colour)/d(d[k]) (the face projection's and the bilinear weights' derivative).
vec3 cube_bilinear(F32Buf lvl, uint n, vec3 d, out mat3 jac) {
    uint f = cube_face(d);
    vec3 fa = cube_a(f), fu = cube_u(f), fv = cube_v(f);
    float w = dot(d, fa);
    float u = dot(d, fu) / w, v = dot(d, fv) / w;
    vec3 du = (fu - u * fa) / w;
    vec3 dv = (fv - v * fa) / w;
    float x = (u + 1.0) * 0.5 * float(n) - 0.5, y = (v + 1.0) * 0.5 * float(n) - 0.5;
    float x0 = floor(x), y0 = floor(y);
    float tx = x - x0, ty = y - y0;
    int i0 = int(x0), j0 = int(y0);
    vec3 c00 = cube_tap(lvl, f, i0, j0, n);
    vec3 c10 = cube_tap(lvl, f, i0 + 1, j0, n);
    vec3 c01 = cube_tap(lvl, f, i0, j0 + 1, n);
    vec3 c11 = cube_tap(lvl, f, i0 + 1, j0 + 1, n);
    vec3 dtx = (1.0 - ty) * (c10 - c00) + ty * (c11 - c01);
    vec3 dty = (1.0 - tx) * (c01 - c00) + tx * (c11 - c10);
    float s = 0.5 * float(n);
    jac = outerProduct(dtx, s * du) + outerProduct(dty, s * dv);
    return (1.0 - ty) * ((1.0 - tx) * c00 + tx * c10) + ty * ((1.0 - tx) * c01 + tx * c11);
}

#endif
