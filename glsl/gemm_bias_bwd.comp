#version 460
// Column sums: out[j] = sum_r x[r * cols + j] for a row-major [rows, cols] f32 matrix.
// Used for d(bias) of gemm/linear (rows = every leading index) and for summing a batched
// gradient over the batch of a broadcast operand (rows = batch, cols = one matrix).
// One invocation per column; rows are summed in order.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(constant_id = 0) const uint WG = 64;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf x;
    F32Buf y;
    uint rows;
    uint cols;
} p;

void main() {
    uint j = linear_id(WG);
    if (j >= p.cols) return;
    float s = 0.0;
    for (uint r = 0; r < p.rows; r++) s += p.x.v[r * p.cols + j];
    p.y.v[j] = s;
}
