#version 460
//! variant geo_reduce PASS_REDUCE
//! variant geo_eik_fwd PASS_EIK_FWD
//! variant geo_eik_bwd PASS_EIK_BWD NATIVE_FLOAT_ATOMICS
//! variant geo_eik_bwd_cas PASS_EIK_BWD CAS_ATOMICS
//! variant geo_eik_bwd_fixed PASS_EIK_BWD FIXED_ATOMICS
//! variant geo_l2_bwd PASS_L2_BWD
// 3-D supervision losses on a dense SDF grid (src/geometry/losses.rs).
// geo_reduce: out[group] = factor * sum over a grid-stride slice of (mode 0) a[i] or (mode 1)
//   (a[i] - b[i])^2; run with many groups, then once with one group over the partial sums.
// geo_eik_fwd: per random point, (|grad f| - 1)^2 with grad f by central differences of the
//   trilinear interpolant. geo_eik_bwd: scatters d/d(grid) (scatter_add, include/atomics.glsl: 64-bit fixed point in _fixed, float atomics
//   native, or compare-and-swap in the _cas variant). geo_l2_bwd: d/ds of mean (s - gt)^2.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#if defined(NATIVE_FLOAT_ATOMICS)
#extension GL_EXT_shader_atomic_float : require
#endif
#if defined(FIXED_ATOMICS)
#extension GL_EXT_shader_atomic_int64 : require
#endif
#include "grid.glsl"
#if defined(PASS_EIK_BWD)
#include "atomics.glsl"
#endif

layout(constant_id = 0) const uint WG = 256;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf a;     // grid / values
    F32Buf b;     // gt (l2)
    U32Buf res_out; // results (as float bits), or the gradient accumulator
    F32Buf gy;    // [1] upstream gradient (bwd)
    uint n;       // element count / number of points
    uint res;     // cubes per side
    float scale;
    float h;      // finite-difference step
    uint seed;
    uint mode;
    float factor;
} p;

shared float sh[WG];

uint pcg(uint v) {
    uint state = v * 747796405u + 2891336453u;
    uint word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}

// Point i: uniform in [-1, 1]^3 from the seed.
vec3 point(uint i) {
    vec3 x;
    for (uint k = 0u; k < 3u; k++) {
        uint r = pcg(pcg(p.seed + 0x9E3779B9u * k) ^ (i * 3u + k));
        x[k] = float(r >> 8) * (2.0 / 16777216.0) - 1.0;
    }
    return x;
}

uint R() { return p.res + 1u; }
uint vid(uvec3 v) { return grid_index(v, R()); }

// Trilinear cell and weights of world point x.
void cell(vec3 x, out uvec3 i0, out vec3 f) {
    vec3 t = (x / p.scale + 0.5) * float(p.res);
    vec3 fl = clamp(floor(t), vec3(0.0), vec3(float(p.res - 1u)));
    i0 = uvec3(fl);
    f = t - fl;
}

float sample_grid(vec3 x) {
    uvec3 i0;
    vec3 f;
    cell(x, i0, f);
    float acc = 0.0;
    for (uint k = 0u; k < 8u; k++) {
        uvec3 o = uvec3(k & 1u, (k >> 1) & 1u, (k >> 2) & 1u);
        vec3 w = mix(1.0 - f, f, vec3(o));
        acc += w.x * w.y * w.z * p.a.v[vid(i0 + o)];
    }
    return acc;
}

#if defined(PASS_EIK_BWD)
void scatter(vec3 x, float g) {
    uvec3 i0;
    vec3 f;
    cell(x, i0, f);
    for (uint k = 0u; k < 8u; k++) {
        uvec3 o = uvec3(k & 1u, (k >> 1) & 1u, (k >> 2) & 1u);
        vec3 w = mix(1.0 - f, f, vec3(o));
        scatter_add(uint64_t(p.res_out), vid(i0 + o), w.x * w.y * w.z * g);
    }
}
#endif

vec3 fd_grad(vec3 x) {
    vec3 g;
    for (uint k = 0u; k < 3u; k++) {
        vec3 d = vec3(0.0);
        d[k] = p.h;
        g[k] = (sample_grid(x + d) - sample_grid(x - d)) / (2.0 * p.h);
    }
    return g;
}

void main() {
#if defined(PASS_REDUCE)
    uint t = gl_LocalInvocationID.x;
    float s = 0.0;
    for (uint i = gl_WorkGroupID.x * WG + t; i < p.n; i += gl_NumWorkGroups.x * WG) {
        float v = p.a.v[i];
        if (p.mode == 1u) {
            float d = v - p.b.v[i];
            v = d * d;
        }
        s += v;
    }
    sh[t] = s;
    barrier();
    for (uint off = WG / 2u; off > 0u; off >>= 1) {
        if (t < off) sh[t] += sh[t + off];
        barrier();
    }
    if (t == 0u) p.res_out.v[gl_WorkGroupID.x] = floatBitsToUint(sh[0] * p.factor);
#elif defined(PASS_EIK_FWD)
    uint i = linear_id(WG);
    if (i >= p.n) return;
    float r = length(fd_grad(point(i))) - 1.0;
    p.res_out.v[i] = floatBitsToUint(r * r);
#elif defined(PASS_EIK_BWD)
    uint i = linear_id(WG);
    if (i >= p.n) return;
    vec3 x = point(i);
    vec3 g = fd_grad(x);
    float len = length(g);
    if (len < 1e-20) return;
    // d/dg_k of (|g| - 1)^2 / M = 2 (|g| - 1) g_k / |g| / M; g_k = (f(x+h e_k) - f(x-h e_k)) / 2h.
    float c = p.gy.v[0] * 2.0 * (len - 1.0) / len / float(p.n) / (2.0 * p.h);
    for (uint k = 0u; k < 3u; k++) {
        vec3 d = vec3(0.0);
        d[k] = p.h;
        scatter(x + d, c * g[k]);
        scatter(x - d, -c * g[k]);
    }
#elif defined(PASS_L2_BWD)
    uint i = linear_id(WG);
    if (i >= p.n) return;
    p.res_out.v[i] = floatBitsToUint(p.gy.v[0] * 2.0 * (p.a.v[i] - p.b.v[i]) / float(p.n));
#endif
}
