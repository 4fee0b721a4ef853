#version 460
//! variant pbr_latlong PASS_LATLONG
//! variant pbr_mip PASS_MIP
//! variant pbr_prefilter PASS_PREFILTER
//! variant pbr_irradiance PASS_IRRADIANCE
// Environment-map preprocessing (src/render/pbr/envmap.rs, docs/pbr.md), one invocation per
// output texel of a [6, n, n, 3] cube level:
//   latlong:    equirect [h, w, 3] -> cube (nvdiffrec latlong_to_cubemap: texel centres,
//               u = atan2(d.x, -d.z)/2pi + 0.5, v = acos(d.y)/pi, bilinear, wrap in u, clamp in v)
//   mip:        2x2 box average of the level above (src has 2n per side)
//   prefilter:  GGX lobe average over a box level: sum(w c)/sum(w), w = (N.L) D(N.H) dOmega,
//               texels with N.L >= cos_cut only (nvdiffrec's cone cut), V = N
//   irradiance: sum(c clamp(N.L, 0, 0.999) Omega)/pi over every texel (exact texel solid angle)
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#include "cube.glsl"

layout(constant_id = 0) const uint WG = 64;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf src;     // latlong: [h, w, 3]; mip: [6, 2n, 2n, 3]; prefilter, irradiance: [6, m, m, 3]
    F32Buf dst;     // [6, n, n, 3]
    uint n;         // output side
    uint src_w;     // latlong: w; prefilter, irradiance: m (source side)
    uint src_h;     // latlong: h
    float alpha2;   // prefilter: roughness^4
    float cos_cut;  // prefilter: the cone cut on N.L
} p;

void store3(uint t, vec3 c) {
    p.dst.v[3u * t] = c.x;
    p.dst.v[3u * t + 1u] = c.y;
    p.dst.v[3u * t + 2u] = c.z;
}

// Exact solid angle of the face region [-1, u] x [-1, v] minus constants: F(u, v) = atan2(uv, sqrt(u²+v²+1)).
float area_f(float u, float v) {
    return atan(u * v, sqrt(u * u + v * v + 1.0));
}

// atan2 to ~1e-7 (Cephes atanf's range reduction and polynomial): the built-in may be far
// coarser (llvmpipe's put latlong samples off by ~1e-4 rad).
float atan2_precise(float y, float x) {
    float ax = abs(x), ay = abs(y);
    float t = min(ax, ay) / max(max(ax, ay), 1e-30);
    float off = 0.0;
    if (t > 0.41421356) {
        off = PI / 4.0;
        t = (t - 1.0) / (t + 1.0);
    }
    float z = t * t;
    float a = off + ((((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z - 3.33329491539e-1) * z * t + t);
    if (ay > ax) a = PI / 2.0 - a;
    if (x < 0.0) a = PI - a;
    return y < 0.0 ? -a : a;
}

void main() {
    uint t = linear_id(WG);
    uint n = p.n;
    if (t >= 6u * n * n) return;
    uint f = t / (n * n), j = (t / n) % n, i = t % n;
    vec3 N = normalize(cube_dir(f, cube_coord(int(i), n), cube_coord(int(j), n)));
#if defined(PASS_LATLONG)
    // u = atan2(d.x, -d.z)/2pi + 0.5, v = acos(d.y)/pi (as atan2(|d.xz|, d.y), better conditioned).
    float rxz = length(N.xz);
    float tu = rxz > 0.0 ? atan2_precise(N.x, -N.z) / (2.0 * PI) + 0.5 : 0.5;
    float tv = atan2_precise(rxz, N.y) / PI;
    int w = int(p.src_w), h = int(p.src_h);
    float x = tu * float(w) - 0.5, y = tv * float(h) - 0.5;
    float x0 = floor(x), y0 = floor(y);
    float fx = x - x0, fy = y - y0;
    int xa = int(x0), ya = int(y0);
    int xl = ((xa % w) + w) % w, xr = (((xa + 1) % w) + w) % w;
    int yt = clamp(ya, 0, h - 1), yb = clamp(ya + 1, 0, h - 1);
    vec3 c = (1.0 - fy) * ((1.0 - fx) * load3(p.src, uint(yt * w + xl)) + fx * load3(p.src, uint(yt * w + xr)))
           + fy * ((1.0 - fx) * load3(p.src, uint(yb * w + xl)) + fx * load3(p.src, uint(yb * w + xr)));
    store3(t, c);
#elif defined(PASS_MIP)
    uint m = 2u * n;
    uint b = (f * m + 2u * j) * m + 2u * i;
    vec3 c = load3(p.src, b) + load3(p.src, b + 1u) + load3(p.src, b + m) + load3(p.src, b + m + 1u);
    store3(t, 0.25 * c);
#elif defined(PASS_PREFILTER)
    // The lobe is summed over the texels of `src`, a box level of side m = src_w (the output's
    // own level, or a coarser one when the cone would hold more texels than the host's budget).
    uint m = p.src_w;
    float cc = p.cos_cut, sc = sqrt(max(1.0 - cc * cc, 0.0));
    // A face's directions lie within acos(1/sqrt(3)) of its axis: the cone misses the face when
    // N.A < cos(cut + 54.74 deg).
    float cos_skip = cc * 0.57735027 - sc * 0.81649658;
    vec3 acc = vec3(0.0);
    float wsum = 0.0;
    for (uint g = 0u; g < 6u; ++g) {
        vec3 fa = cube_a(g), fu = cube_u(g), fv = cube_v(g);
        float na = dot(N, fa), nu = dot(N, fu), nv = dot(N, fv);
        if (na < cos_skip) continue;
        vec2 ur = vec2(-1.0, 1.0), vr = vec2(-1.0, 1.0);
        float den = na * na - sc * sc;
        if (na > sc && den > 1e-6) {
            // The cone lies in front of the face plane: its projection is an ellipse whose
            // u-extremes solve (nu - u na)² = sin²(cut) (1 + u²) (tangent planes), likewise v.
            float ru = sc * sqrt(max(na * na + nu * nu - sc * sc, 0.0));
            float rv = sc * sqrt(max(na * na + nv * nv - sc * sc, 0.0));
            ur = vec2(nu * na - ru, nu * na + ru) / den;
            vr = vec2(nv * na - rv, nv * na + rv) / den;
        }
        float h = 0.5 * float(m);
        int i0 = max(int(ceil((ur.x + 1.0) * h - 0.5)) - 1, 0), i1 = min(int(floor((ur.y + 1.0) * h - 0.5)) + 1, int(m) - 1);
        int j0 = max(int(ceil((vr.x + 1.0) * h - 0.5)) - 1, 0), j1 = min(int(floor((vr.y + 1.0) * h - 0.5)) + 1, int(m) - 1);
        for (int jj = j0; jj <= j1; ++jj) {
            vec3 row = fa + cube_coord(jj, m) * fv;
            uint base = (g * m + uint(jj)) * m;
            for (int ii = i0; ii <= i1; ++ii) {
                vec3 L = row + cube_coord(ii, m) * fu;
                float il = inversesqrt(dot(L, L));
                L *= il;
                float nl = dot(N, L);
                if (nl < cc) continue;
                // D_GGX(N.H) with 1 - (N.H)² (1 - a²) written as |N-L|²/4 + (N.H)² a², which
                // has no cancellation near N = L; (N.H)² = (1 + N.L)/2. The dOmega factor
                // (2/m)² il³ keeps only il³: constants cancel in the normalisation.
                vec3 nm = N - L;
                float nh2 = 0.5 + 0.5 * min(nl, 1.0);
                float d = 0.25 * dot(nm, nm) + nh2 * p.alpha2;
                float wgt = nl * (p.alpha2 / (d * d)) * il * il * il;
                acc += wgt * load3(p.src, base + uint(ii));
                wsum += wgt;
            }
        }
    }
    store3(t, acc / wsum);
#elif defined(PASS_IRRADIANCE)
    uint m = p.src_w;
    vec3 acc = vec3(0.0);
    for (uint g = 0u; g < 6u; ++g) {
        for (uint jj = 0u; jj < m; ++jj) {
            float v0 = 2.0 * float(jj) / float(m) - 1.0, v1 = 2.0 * float(jj + 1u) / float(m) - 1.0;
            for (uint ii = 0u; ii < m; ++ii) {
                float u0 = 2.0 * float(ii) / float(m) - 1.0, u1 = 2.0 * float(ii + 1u) / float(m) - 1.0;
                float omega = area_f(u1, v1) - area_f(u0, v1) - area_f(u1, v0) + area_f(u0, v0);
                vec3 L = normalize(cube_dir(g, cube_coord(int(ii), m), cube_coord(int(jj), m)));
                float w = clamp(dot(N, L), 0.0, 0.999) * omega;
                acc += w * load3(p.src, (g * m + jj) * m + ii);
            }
        }
    }
    store3(t, acc / PI);
#endif
}
