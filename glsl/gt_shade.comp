#version 460
// Ground-truth shading + supersample resolve, see src/render/gt.rs. One invocation per output
// pixel; it walks its ss x ss samples of the raster (resolution S = R * ss), shades each covered
// sample and averages. Output per pixel, 16 floats:
//   0 mask (covered fraction)          1-3 world normal (triplane frame, unit, two-sided)
//   4-6 local (Lotus) normal            7-9 albedo (linear)       10-12 lit (linear)
//   13 Euclidean distance to the camera 14 z-depth                15 covered sample count
// Averages other than the mask are over covered samples only (0 where nothing is covered);
// normals are renormalised after averaging. Compositing over white happens on the host.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(constant_id = 0) const uint WG = 64;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    U32Buf ids;     // [S*S] triangle + 1
    Vec4Buf bary;   // [S*S] (u, v, z, dist)
    F32Buf fnrm;    // [T, 3] unit face normals from the winding (zero if degenerate)
    U32Buf tris;    // [T, 3]
    F32Buf nrm;     // [V, 3]  (flags & 1)
    F32Buf uv;      // [V, 2]  (flags & 2), OBJ convention: v = 0 at the bottom row
    F32Buf col;     // [V, 4]  (flags & 4), linear
    U32Buf tmat;    // [T]     (flags & 8)
    F32Buf mats;    // [M, 8]: base rgba (linear), texel offset, width, height, has texture (uint bits)
    U32Buf texels;  // packed RGBA8, sRGB-encoded
    F32Buf cam;     // w2c rows (12), camera position (3), focal, sRGB->linear table (256), c2w rotation rows (9)
    F32Buf out_;    // [res*res, 16]
    uint res;       // output side (the raster is res·ss)
    uint ss;
    uint flags;
    float ambient;
} p;

vec3 load3(F32Buf b, uint i) { return vec3(b.v[3 * i], b.v[3 * i + 1], b.v[3 * i + 2]); }

vec3 texel(uint off, int w, int x, int y) {
    uint t = p.texels.v[off + uint(y * w + x)];
    // sRGB decode through the 256-entry table in cam[16..272) (exact per byte, no pow()).
    return vec3(p.cam.v[16u + (t & 255u)], p.cam.v[16u + ((t >> 8) & 255u)], p.cam.v[16u + ((t >> 16) & 255u)]);
}

// Bilinear, repeat wrap, decoded to linear before filtering.
vec3 sample_tex(uint off, int w, int h, vec2 uv) {
    float x = fract(uv.x) * float(w) - 0.5;
    float y = fract(1.0 - uv.y) * float(h) - 0.5;
    float fx = floor(x), fy = floor(y);
    float ax = x - fx, ay = y - fy;
    int x0 = (int(fx) % w + w) % w, y0 = (int(fy) % h + h) % h;
    int x1 = (x0 + 1) % w, y1 = (y0 + 1) % h;
    vec3 top = mix(texel(off, w, x0, y0), texel(off, w, x1, y0), ax);
    vec3 bot = mix(texel(off, w, x0, y1), texel(off, w, x1, y1), ax);
    return mix(top, bot, ay);
}

void main() {
    uint i = linear_id(WG);
    if (i >= p.res * p.res) return;
    uint px = i % p.res, py = i / p.res;
    uint S = p.res * p.ss;
    float focal = p.cam.v[15];
    vec3 c2w0 = vec3(p.cam.v[272], p.cam.v[273], p.cam.v[274]);
    vec3 c2w1 = vec3(p.cam.v[275], p.cam.v[276], p.cam.v[277]);
    vec3 c2w2 = vec3(p.cam.v[278], p.cam.v[279], p.cam.v[280]);
    float cnt = 0.0, dist = 0.0, zd = 0.0;
    vec3 nsum = vec3(0.0), asum = vec3(0.0), lsum = vec3(0.0);
    for (uint sy = 0u; sy < p.ss; ++sy) {
        for (uint sx = 0u; sx < p.ss; ++sx) {
            uint s = (py * p.ss + sy) * S + px * p.ss + sx;
            uint id = p.ids.v[s];
            if (id == 0u) continue;
            uint t = id - 1u;
            vec4 b = p.bary.v[s];
            vec3 l = vec3(b.x, b.y, 1.0 - b.x - b.y);
            uint i0 = p.tris.v[3 * t], i1 = p.tris.v[3 * t + 1], i2 = p.tris.v[3 * t + 2];
            // View vector from the sample's ray (the same ray the rasterizer used).
            vec3 dc = vec3((float(px * p.ss + sx) + 0.5) / float(S) - 0.5, 0.5 - (float(py * p.ss + sy) + 0.5) / float(S), -focal);
            vec3 view = -normalize(vec3(dot(c2w0, dc), dot(c2w1, dc), dot(c2w2, dc)));
            vec3 ng = load3(p.fnrm, t);
            if (ng == vec3(0.0)) ng = view;
            if (dot(ng, view) < 0.0) ng = -ng;
            vec3 n = ng;
            if ((p.flags & 1u) != 0u) {
                vec3 ns = l.x * load3(p.nrm, i0) + l.y * load3(p.nrm, i1) + l.z * load3(p.nrm, i2);
                float ln = length(ns);
                if (ln > 0.0) {
                    ns /= ln;
                    n = dot(ns, ng) < 0.0 ? -ns : ns;   // orient with the camera-facing face
                }
            }
            vec3 albedo = vec3(1.0);
            uint m = (p.flags & 8u) != 0u ? p.tmat.v[t] : 0u;
            if ((p.flags & 16u) != 0u) {
                albedo = vec3(p.mats.v[8 * m], p.mats.v[8 * m + 1], p.mats.v[8 * m + 2]);
                uint has_tex = floatBitsToUint(p.mats.v[8 * m + 7]);
                if (has_tex != 0u && (p.flags & 2u) != 0u) {
                    uint off = floatBitsToUint(p.mats.v[8 * m + 4]);
                    int w = int(floatBitsToUint(p.mats.v[8 * m + 5]));
                    int h = int(floatBitsToUint(p.mats.v[8 * m + 6]));
                    vec2 uv = l.x * vec2(p.uv.v[2 * i0], p.uv.v[2 * i0 + 1]) + l.y * vec2(p.uv.v[2 * i1], p.uv.v[2 * i1 + 1])
                            + l.z * vec2(p.uv.v[2 * i2], p.uv.v[2 * i2 + 1]);
                    albedo *= sample_tex(off, w, h, uv);
                }
            }
            if ((p.flags & 4u) != 0u) {
                vec3 c0 = vec3(p.col.v[4 * i0], p.col.v[4 * i0 + 1], p.col.v[4 * i0 + 2]);
                vec3 c1 = vec3(p.col.v[4 * i1], p.col.v[4 * i1 + 1], p.col.v[4 * i1 + 2]);
                vec3 c2 = vec3(p.col.v[4 * i2], p.col.v[4 * i2 + 1], p.col.v[4 * i2 + 2]);
                albedo *= l.x * c0 + l.y * c1 + l.z * c2;
            }
            albedo = clamp(albedo, 0.0, 1.0);
            float shade = p.ambient + (1.0 - p.ambient) * max(dot(n, view), 0.0);
            cnt += 1.0;
            nsum += n;
            asum += albedo;
            lsum += albedo * shade;
            dist += b.w;
            zd += b.z;
        }
    }
    uint o = 16u * i;
    if (cnt == 0.0) {
        for (uint k = 0u; k < 16u; ++k) p.out_.v[o + k] = 0.0;
        return;
    }
    float inv = 1.0 / cnt;
    float ln = length(nsum);
    vec3 nw = ln > 0.0 ? nsum / ln : vec3(0.0);
    // Lotus local normal: diag(-1, 1, 1) * R_w2c * n.
    vec3 nc = vec3(p.cam.v[0] * nw.x + p.cam.v[1] * nw.y + p.cam.v[2] * nw.z,
                   p.cam.v[4] * nw.x + p.cam.v[5] * nw.y + p.cam.v[6] * nw.z,
                   p.cam.v[8] * nw.x + p.cam.v[9] * nw.y + p.cam.v[10] * nw.z);
    float vals[16] = float[16](cnt / float(p.ss * p.ss), nw.x, nw.y, nw.z, -nc.x, nc.y, nc.z,
                               asum.x * inv, asum.y * inv, asum.z * inv, lsum.x * inv, lsum.y * inv, lsum.z * inv,
                               dist * inv, zd * inv, cnt);
    for (uint k = 0u; k < 16u; ++k) p.out_.v[o + k] = vals[k];
}
