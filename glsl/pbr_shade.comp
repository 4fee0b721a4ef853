#version 460
//! variant pbr_shade_fwd PASS_FWD
//! variant pbr_shade_bwd PASS_BWD
// Split-sum light maps per pixel (src/render/pbr/shade.rs, docs/pbr.md): PRM's shade_with_env.
//   wo = normalize(campos - pos), n' = normalize(n) flipped to face wo (two-sided shading),
//   R = 2 (wo.n') n' - wo,
//   diffuse  = cube(irradiance, n'),  specular = lerp(cube(spec_lo, R), cube(spec_hi, R), frac),
//   shaded   = specular (spec_col FG.x + FG.y) + diffuse kd (1 - m), FG = LUT(max(wo.n', 1e-4), r)
//   (only when SHADED), every output clamp(srgb(x), 0, 1), each [P, 3].
// Directions are looked up in the env's render frame (y, z, x) of the triplane frame. Pixels
// with mask <= 0 get `bg` (fwd) and no gradient (bwd); masked-in pixels with a non-finite or
// zero normal or position count into status (fwd) and are treated as background.
// bwd: recomputes the pixel and writes d/d normals and d/d positions from the gy of the outputs
// present in `mode`, evaluating only the lookups they depend on (no atomics).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "cube.glsl"

layout(constant_id = 0) const uint WG = 64;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf nrm;       // [P, 3] world (triplane-frame) normals, any length
    F32Buf pos;       // [P, 3] world positions
    F32Buf mask;      // [P]
    F32Buf diffuse;   // [6, n_diff, n_diff, 3] irradiance
    F32Buf spec_lo;   // [6, n_lo, n_lo, 3] prefiltered level floor(mip)
    F32Buf spec_hi;   // [6, n_hi, n_hi, 3] level floor(mip) + 1 (read when frac > 0)
    F32Buf lut;       // [256, 256, 2] BRDF table (read for the shaded image)
    F32Buf prm;       // [10]: campos xyz, frac, roughness, metallic, kd rgb, bg
    F32Buf d;         // fwd: diffuse light map [P, 3]; bwd: its gy (MODE_DIFFUSE)
    F32Buf s;         // fwd: specular light map [P, 3]; bwd: its gy (MODE_SPECULAR)
    F32Buf h;         // fwd: shaded image [P, 3] (MODE_SHADED); bwd: its gy (MODE_SHADED)
    F32Buf gn;        // bwd: d normals [P, 3]
    uint64_t gp;      // fwd: U32Buf status [2] (bad-pixel count, first bad pixel); bwd: F32Buf d positions [P, 3]
    uint npix;
    uint n_diff;
    uint n_lo;
    uint n_hi;
    uint mode;        // bits MODE_*: fwd: MODE_SHADED = also the shaded image; bwd: the gys present
} p;

const uint MODE_DIFFUSE = 1u, MODE_SPECULAR = 2u, MODE_SHADED = 4u;

layout(buffer_reference, std430, buffer_reference_align = 4) buffer StatusBuf { uint v[]; };

const uint LUT_N = 256u;

// Triplane frame -> the env's render frame, and the transpose for gradients.
vec3 to_env(vec3 d) { return vec3(d.y, d.z, d.x); }
vec3 from_env(vec3 g) { return vec3(g.z, g.x, g.y); }

void store3(F32Buf b, uint t, vec3 v) {
    b.v[3u * t] = v.x;
    b.v[3u * t + 1u] = v.y;
    b.v[3u * t + 2u] = v.z;
}

bool finite3(vec3 v) {
    uvec3 b = floatBitsToUint(v) & 0x7f800000u;
    return all(notEqual(b, uvec3(0x7f800000u)));
}

float srgb(float f) {
    return f <= 0.0031308 ? f * 12.92 : 1.055 * pow(max(f, 0.0031308), 1.0 / 2.4) - 0.055;
}
vec3 srgb3(vec3 f) { return vec3(srgb(f.x), srgb(f.y), srgb(f.z)); }

// d clamp(srgb(f), 0, 1)/df: zero where the clamp is active.
float srgb_grad(float f) {
    float s = srgb(f);
    if (!(s > 0.0 && s < 1.0)) return 0.0;
    return f <= 0.0031308 ? 12.92 : (1.055 / 2.4) * pow(f, 1.0 / 2.4 - 1.0);
}
vec3 srgb_grad3(vec3 f) { return vec3(srgb_grad(f.x), srgb_grad(f.y), srgb_grad(f.z)); }

vec2 lut_at(uint r, uint c) {
    uint t = r * LUT_N + c;
    return vec2(p.lut.v[2u * t], p.lut.v[2u * t + 1u]);
}

// Bilinear LUT lookup at (NdotV, roughness), texel centres, clamped; dnov = d(FG)/d(NdotV).
vec2 lut_bilinear(float nov, float r, out vec2 dnov) {
    float s = float(LUT_N);
    float xr = nov * s - 0.5, yr = r * s - 0.5;
    float x = clamp(xr, 0.0, s - 1.0), y = clamp(yr, 0.0, s - 1.0);
    float x0 = min(floor(x), s - 2.0), y0 = min(floor(y), s - 2.0);
    float tx = x - x0, ty = y - y0;
    uint i = uint(x0), j = uint(y0);
    vec2 a = mix(lut_at(j, i), lut_at(j, i + 1u), tx);
    vec2 b = mix(lut_at(j + 1u, i), lut_at(j + 1u, i + 1u), tx);
    vec2 da = lut_at(j, i + 1u) - lut_at(j, i), db = lut_at(j + 1u, i + 1u) - lut_at(j + 1u, i);
    dnov = (xr > 0.0 && xr < s - 1.0) ? s * mix(da, db, ty) : vec2(0.0);
    return mix(a, b, ty);
}

void main() {
    uint i = linear_id(WG);
    if (i >= p.npix) return;
    bool want_h = (p.mode & MODE_SHADED) != 0u;
#if defined(PASS_FWD)
    bool want_d = true, want_s = true;
#else
    bool want_d = (p.mode & MODE_DIFFUSE) != 0u, want_s = (p.mode & MODE_SPECULAR) != 0u;
#endif
    vec3 campos = vec3(p.prm.v[0], p.prm.v[1], p.prm.v[2]);
    float frac = p.prm.v[3], rough = p.prm.v[4], metal = p.prm.v[5];
    vec3 kd = vec3(p.prm.v[6], p.prm.v[7], p.prm.v[8]);
    bool inside = p.mask.v[i] > 0.0;
    vec3 n = load3(p.nrm, i), x = load3(p.pos, i);
    vec3 q = campos - x;
    float ln = length(n), lq = length(q);
    bool bad = inside && !(finite3(n) && finite3(x) && finite3(vec3(ln, lq, 0.0)) && ln > 1e-20 && lq > 1e-20);
#if defined(PASS_FWD)
    if (bad) {
        atomicAdd(StatusBuf(p.gp).v[0], 1u);
        atomicMin(StatusBuf(p.gp).v[1], i);
    }
    if (!inside || bad) {
        float bg = p.prm.v[9];
        store3(p.d, i, vec3(bg));
        store3(p.s, i, vec3(bg));
        if (want_h) store3(p.h, i, vec3(bg));
        return;
    }
#else
    if (!inside || bad) {
        store3(p.gn, i, vec3(0.0));
        store3(F32Buf(p.gp), i, vec3(0.0));
        return;
    }
#endif
    vec3 wo = q / lq, nh = n / ln;
    float sgn = dot(nh, wo) > 0.0 ? 1.0 : -1.0;
    vec3 ns = sgn * nh;
    float von = dot(wo, ns);
    vec3 R = 2.0 * von * ns - wo;
    mat3 jd = mat3(0.0), jl = mat3(0.0), jh = mat3(0.0);
    vec3 dlin = vec3(0.0), slin = vec3(0.0);
    if (want_d || want_h) dlin = cube_bilinear(p.diffuse, p.n_diff, to_env(ns), jd);
    if (want_s || want_h) {
        slin = cube_bilinear(p.spec_lo, p.n_lo, to_env(R), jl);
        if (frac > 0.0) {
            vec3 shi = cube_bilinear(p.spec_hi, p.n_hi, to_env(R), jh);
            slin = mix(slin, shi, frac);
        }
    }
    vec3 spec_col = 0.04 * (1.0 - metal) + kd * metal, diff_col = kd * (1.0 - metal);
    vec2 fg = vec2(0.0), dfg = vec2(0.0);
    vec3 shlin = vec3(0.0);
    if (want_h) {
        fg = lut_bilinear(max(von, 1e-4), rough, dfg);
        if (von < 1e-4) dfg = vec2(0.0);
        shlin = slin * (spec_col * fg.x + fg.y) + dlin * diff_col;
    }
#if defined(PASS_FWD)
    store3(p.d, i, clamp(srgb3(dlin), 0.0, 1.0));
    store3(p.s, i, clamp(srgb3(slin), 0.0, 1.0));
    if (want_h) store3(p.h, i, clamp(srgb3(shlin), 0.0, 1.0));
#else
    vec3 gd = vec3(0.0), gs = vec3(0.0);
    vec3 g_ns = vec3(0.0), g_wo = vec3(0.0);
    if (want_d) gd = load3(p.d, i) * srgb_grad3(dlin);
    if (want_s) gs = load3(p.s, i) * srgb_grad3(slin);
    if (want_h) {
        vec3 gsh = load3(p.h, i) * srgb_grad3(shlin);
        gd += gsh * diff_col;
        gs += gsh * (spec_col * fg.x + fg.y);
        float gnov = dot(gsh, slin * spec_col) * dfg.x + dot(gsh, slin) * dfg.y;
        g_ns += gnov * wo;
        g_wo += gnov * ns;
    }
    g_ns += from_env(transpose(jd) * gd);
    vec3 gR = from_env(transpose((1.0 - frac) * jl + frac * jh) * gs);
    g_ns += 2.0 * (von * gR + dot(gR, ns) * wo);
    g_wo += 2.0 * dot(gR, ns) * ns - gR;
    vec3 g_nh = sgn * g_ns;
    vec3 gn = (g_nh - nh * dot(nh, g_nh)) / ln;
    vec3 gq = (g_wo - wo * dot(wo, g_wo)) / lq;
    store3(p.gn, i, gn);
    store3(F32Buf(p.gp), i, -gq);
#endif
}
