#version 460
//! variant layer_norm_fwd PASS_FWD
//! variant layer_norm_bwd_dx PASS_BWD_DX
//! variant layer_norm_bwd_wb PASS_BWD_WB
// Layer norm over the last dimension of a [rows, cols] tensor with optional affine w, b [cols].
// fwd (one subgroup per row, ROWS rows per work group; groups spill into gl_WorkGroupID.y):
//   two-pass mean and variance, rstd = 1/sqrt(var + eps), y = (x - mean)·rstd·w + b; saves mean
//   and rstd per row.
// bwd_dx (one subgroup per row): g = dy·w, x̂ = (x - mean)·rstd,
//   dx = rstd·(g - mean(g) - x̂·mean(g·x̂)).
// Rows reduce with subgroupAdd, without barriers: on lavapipe a work group's barrier switches
// every invocation's coroutine, and the old one-work-group-per-row tree (2·log2(WG) barriers a
// row) ran the small config's layer norms at 0.07 GB/s. The work group's subgroups take its
// ROWS rows in turn (gl_NumSubgroups apart), so any subgroup size the pipeline gets is correct.
// bwd_wb (grid: ceil(cols/WG) × chunks): per column, partial sums over `chunk` rows of dy·x̂
//   (dw) and dy (db) into [chunks, cols]; the host sums the chunks with reduce_cols.
// flags: bit 0 = has w, bit 1 = has b. WG is a power of two.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#if !defined(PASS_BWD_WB)
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_arithmetic : require
#endif

layout(constant_id = 0) const uint WG = 256;
// fwd, bwd_dx: rows per work group (WG / the device's subgroup size).
layout(constant_id = 1) const uint ROWS = 8;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf x;
    F32Buf w;      // fwd, bwd_dx
    F32Buf b;      // fwd: b;  bwd: dy
    F32Buf y;      // fwd: y;  bwd_dx: dx;  bwd_wb: dw partials
    F32Buf mean;
    F32Buf rstd;
    F32Buf db;     // bwd_wb: db partials
    uint rows;
    uint cols;
    float eps;     // fwd
    uint flags;    // fwd, bwd_dx; bwd_wb: chunk
} p;

void main() {
#if defined(PASS_BWD_WB)
    uint col = gl_WorkGroupID.x * WG + gl_LocalInvocationID.x;
    if (col >= p.cols) return;
    uint k = gl_WorkGroupID.y;
    uint r0 = k * p.flags;
    uint r1 = min(r0 + p.flags, p.rows);
    float dw = 0.0, db = 0.0;
    for (uint r = r0; r < r1; r++) {
        uint i = r * p.cols + col;
        float g = p.b.v[i];
        dw += g * (p.x.v[i] - p.mean.v[r]) * p.rstd.v[r];
        db += g;
    }
    p.y.v[k * p.cols + col] = dw;
    p.db.v[k * p.cols + col] = db;
#else
    uint row0 = (gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x) * ROWS;
    uint row1 = min(row0 + ROWS, p.rows);
    uint t = gl_SubgroupInvocationID;
    uint SG = gl_SubgroupSize;
    bool has_w = (p.flags & 1u) != 0;
    float fn = float(p.cols);
    for (uint row = row0 + gl_SubgroupID; row < row1; row += gl_NumSubgroups) {
        uint base = row * p.cols;
#if defined(PASS_FWD)
        bool has_b = (p.flags & 2u) != 0;
        float s = 0.0;
        for (uint j = t; j < p.cols; j += SG) s += p.x.v[base + j];
        float mu = subgroupAdd(s) / fn;
        float q = 0.0;
        for (uint j = t; j < p.cols; j += SG) {
            float d = p.x.v[base + j] - mu;
            q += d * d;
        }
        float var = subgroupAdd(q) / fn;
        float rs = inversesqrt(var + p.eps);
        for (uint j = t; j < p.cols; j += SG) {
            float v = (p.x.v[base + j] - mu) * rs;
            if (has_w) v *= p.w.v[j];
            if (has_b) v += p.b.v[j];
            p.y.v[base + j] = v;
        }
        if (t == 0) {
            p.mean.v[row] = mu;
            p.rstd.v[row] = rs;
        }
#else
        float mu = p.mean.v[row];
        float rs = p.rstd.v[row];
        vec2 acc = vec2(0.0);
        for (uint j = t; j < p.cols; j += SG) {
            float g = p.b.v[base + j];
            if (has_w) g *= p.w.v[j];
            float xh = (p.x.v[base + j] - mu) * rs;
            acc += vec2(g, g * xh);
        }
        vec2 m = subgroupAdd(acc) / fn;
        for (uint j = t; j < p.cols; j += SG) {
            float g = p.b.v[base + j];
            if (has_w) g *= p.w.v[j];
            float xh = (p.x.v[base + j] - mu) * rs;
            p.y.v[base + j] = rs * (g - m.x - xh * m.y);
        }
#endif
    }
#endif
}
