#version 460
//! variant roof_fma PASS_FMA
//! variant roof_fma_f16 PASS_FMA T_F16
//! variant roof_read1 PASS_READ WIDTH1
//! variant roof_read2 PASS_READ WIDTH2
//! variant roof_read4 PASS_READ WIDTH4
//! variant roof_read4_u64 PASS_READ WIDTH4 VIA_U64
//! variant roof_write4 PASS_WRITE
//! variant roof_uniform PASS_UNIFORM
//! variant roof_uniform4 PASS_UNIFORM4
//! variant roof_gather PASS_GATHER
//! variant roof_broadcast PASS_BROADCAST
//! variant roof_broadcast_unrolled PASS_BROADCAST_UNROLLED
//! variant roof_shared PASS_SHARED
//! variant roof_local PASS_LOCAL
//! variant roof_empty PASS_EMPTY
//! variant roof_window PASS_WINDOW
//! variant roof_window_same PASS_WINDOW_SAME
//! variant roof_texel PASS_TEXEL
//! variant roof_texel_same PASS_TEXEL_SAME
// The device's limits, measured with tiny kernels (src/roofline.rs, `dimer info --bench`,
// `cargo bench --bench roofline`). Every pass writes one value per invocation (or the data it
// streams) so that nothing is optimised away, and src/roofline.rs checks each value against the
// CPU, so a pass that stopped doing its work fails instead of reporting a fantastic rate.
//
// * fma: 8 independent vec4 chains x ← x·a + b, `iters` times (64 flops per iteration);
//   f16 arithmetic (f16vec4) in the _f16 variant. dst[i] = the sum of the chains' components.
// * read (WIDTH1/2/4 floats per load; VIA_U64 reads a vec4 as two 64-bit words, the trick of
//   common.glsl's load_vec4): invocation i of T reads loads i, i + T, … (`iters` of them; each
//   step of the work group is contiguous) and writes their sum to dst[i].
// * write4: the same pattern storing vec4(index) into dst.
// * uniform: every invocation reads src[0..iters) (the same address across the subgroup each
//   step, as weights in a fused MLP are) and writes the sum + i.
// * uniform4: the same with a vec4 per step (read as two 64-bit words); sums its components.
// * gather: per-invocation scattered addresses: src[(i·2654435761 + k·40503) & (n − 1)].
// * broadcast: v = src[i]; `iters` steps of s += subgroupBroadcast(v, k mod size) · (k + 1).
// * broadcast_unrolled: the lane index of each broadcast a compile-time constant after
//   specialisation (LANES = the subgroup size, an unrolled inner loop), as a kernel that owns
//   its subgroup's layout writes it: s += subgroupBroadcast(v, t) · (k·LANES + t + 1).
// * shared: a work group fills 1024 shared floats from src, then each invocation sums
//   sh[(lid·5 + k) mod 1024] over `iters` steps.
// * local: a 32-float per-invocation array filled from src, summed at the run-time index
//   (i + 7k) mod 32: the cost of private arrays indexed by a value the compiler cannot fold.
// * window: the read1 pattern from a uniform-buffer window (include/window.glsl) of the first
//   16384 floats of src: invocation i reads v[(i + k·T) mod 16384].
// * window_same: every invocation reads v[k mod 16384] of the window (the uniform pattern).
// * texel: the read1 pattern over the RGBA32F texels of the same 16384 floats, bound as a
//   uniform texel buffer (set 0, binding 1): invocation i fetches texel (i + k·T) mod 4096.
// * texel_same: every invocation fetches texel k mod 4096 (the equal-index pattern of the texel
//   GEMM's A and attention's streamed rows).
// * empty: writes dst[i] = i for i < n (n = a work group or less): dispatch and barrier costs.
#extension GL_GOOGLE_include_directive : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#if defined(T_F16)
#extension GL_EXT_shader_explicit_arithmetic_types_float16 : require
#endif
#include "common.glsl"
#if defined(PASS_WINDOW) || defined(PASS_WINDOW_SAME)
#include "window.glsl"
#endif
#if defined(PASS_TEXEL) || defined(PASS_TEXEL_SAME)
#include "codes.glsl"
layout(set = 0, binding = 1) uniform samplerBuffer texels[TEXEL_SLOTS];
#endif

#extension GL_EXT_control_flow_attributes : require

layout(constant_id = 0) const uint WG = 64;
layout(constant_id = 1) const uint LANES = 8;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf src;
    F32Buf dst;
    uint n;      // elements of src (gather: a power of two), or invocations (empty)
    uint iters;  // loop steps per invocation
    uint total;  // invocations in the dispatch (read, write: the load stride)
    float a;
    float b;
} p;

layout(buffer_reference, std430, buffer_reference_align = 8) buffer Vec2Buf { vec2 v[]; };

#if defined(PASS_SHARED)
shared float sh[1024];
#endif

void main() {
    uint i = linear_id(WG);
#if defined(PASS_FMA)
#if defined(T_F16)
#define V f16vec4
#define S float16_t
#else
#define V vec4
#define S float
#endif
    V va = V(S(p.a)), vb = V(S(p.b));
    S base = S(float(i % 64u) * (1.0 / 64.0));
    V x0 = V(base), x1 = V(base + S(0.125)), x2 = V(base + S(0.25)), x3 = V(base + S(0.375));
    V x4 = V(base + S(0.5)), x5 = V(base + S(0.625)), x6 = V(base + S(0.75)), x7 = V(base + S(0.875));
    for (uint k = 0; k < p.iters; ++k) {
        x0 = x0 * va + vb;
        x1 = x1 * va + vb;
        x2 = x2 * va + vb;
        x3 = x3 * va + vb;
        x4 = x4 * va + vb;
        x5 = x5 * va + vb;
        x6 = x6 * va + vb;
        x7 = x7 * va + vb;
    }
    vec4 s = vec4(x0) + vec4(x1) + vec4(x2) + vec4(x3) + vec4(x4) + vec4(x5) + vec4(x6) + vec4(x7);
    p.dst.v[i] = s.x + s.y + s.z + s.w;
#elif defined(PASS_READ)
    float s = 0.0;
    for (uint k = 0; k < p.iters; ++k) {
        uint j = i + k * p.total;
#if defined(WIDTH1)
        s += p.src.v[j];
#elif defined(WIDTH2)
        vec2 x = Vec2Buf(uint64_t(p.src)).v[j];
        s += x.x + x.y;
#elif defined(VIA_U64)
        vec4 x = load_vec4(Vec4Buf(uint64_t(p.src)), j);
        s += (x.x + x.y) + (x.z + x.w);
#else
        vec4 x = Vec4Buf(uint64_t(p.src)).v[j];
        s += (x.x + x.y) + (x.z + x.w);
#endif
    }
    p.dst.v[i] = s;
#elif defined(PASS_WRITE)
    for (uint k = 0; k < p.iters; ++k) {
        uint j = i + k * p.total;
        Vec4Buf(uint64_t(p.dst)).v[j] = vec4(float(j));
    }
#elif defined(PASS_UNIFORM)
    float s = 0.0;
    for (uint k = 0; k < p.iters; ++k) s += p.src.v[k];
    p.dst.v[i] = s + float(i);
#elif defined(PASS_UNIFORM4)
    vec4 s = vec4(0.0);
    for (uint k = 0; k < p.iters; ++k) s += load_vec4(Vec4Buf(uint64_t(p.src)), k);
    p.dst.v[i] = (s.x + s.y) + (s.z + s.w) + float(i);
#elif defined(PASS_GATHER)
    float s = 0.0;
    uint h = i * 2654435761u;
    for (uint k = 0; k < p.iters; ++k) s += p.src.v[(h + k * 40503u) & (p.n - 1u)];
    p.dst.v[i] = s;
#elif defined(PASS_BROADCAST)
    float v = p.src.v[i];
    float s = 0.0;
    uint size = gl_SubgroupSize;
    for (uint k = 0; k < p.iters; ++k) s += subgroupBroadcast(v, k % size) * float(k + 1);
    p.dst.v[i] = s;
#elif defined(PASS_BROADCAST_UNROLLED)
    float v = p.src.v[i];
    float s = 0.0;
    for (uint k = 0; k < p.iters; ++k) {
        [[unroll]] for (uint t = 0; t < LANES; ++t) s += subgroupBroadcast(v, t) * float(k * LANES + t + 1);
    }
    p.dst.v[i] = s;
#elif defined(PASS_SHARED)
    uint lid = gl_LocalInvocationID.x;
    uint group = i / WG;
    for (uint t = lid; t < 1024u; t += WG) sh[t] = p.src.v[(group * 1024u + t) % p.n];
    barrier();
    float s = 0.0;
    for (uint k = 0; k < p.iters; ++k) s += sh[(lid * 5u + k) & 1023u];
    p.dst.v[i] = s;
#elif defined(PASS_LOCAL)
    float arr[32];
    for (uint t = 0; t < 32u; ++t) arr[t] = p.src.v[(i * 32u + t) % p.n];
    float s = 0.0;
    for (uint k = 0; k < p.iters; ++k) s += arr[(i + 7u * k) & 31u];
    p.dst.v[i] = s;
#elif defined(PASS_WINDOW)
    float s = 0.0;
    for (uint k = 0; k < p.iters; ++k) s += win[0].v[(i + k * p.total) & (WINDOW_FLOATS - 1)];
    p.dst.v[i] = s;
#elif defined(PASS_WINDOW_SAME)
    float s = 0.0;
    for (uint k = 0; k < p.iters; ++k) s += win[0].v[k & (WINDOW_FLOATS - 1)];
    p.dst.v[i] = s + float(i);
#elif defined(PASS_TEXEL)
    vec4 s = vec4(0.0);
    for (uint k = 0; k < p.iters; ++k) s += texelFetch(texels[0], int((i + k * p.total) & (p.n / 4 - 1)));
    p.dst.v[i] = (s.x + s.y) + (s.z + s.w);
#elif defined(PASS_TEXEL_SAME)
    vec4 s = vec4(0.0);
    for (uint k = 0; k < p.iters; ++k) s += texelFetch(texels[0], int(k & (p.n / 4 - 1)));
    p.dst.v[i] = (s.x + s.y) + (s.z + s.w) + float(i);
#elif defined(PASS_EMPTY)
    if (i < p.n) p.dst.v[i] = float(i);
#endif
}
