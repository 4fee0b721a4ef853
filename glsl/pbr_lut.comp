#version 460
// The split-sum BRDF table (src/render/pbr/lut.rs, docs/pbr.md; the recipe of
// docs/design diffrender.md B.2): [256 roughness rows, 256 NdotV columns, 2] f32 at texel
// centres, single-scatter GGX with alpha = r², Schlick Fc = (1 - V.H)^5 and height-correlated
// Smith visibility, importance-sampled over `samples` Hammersley points:
//   A = mean((1 - Fc) G_v), B = mean(Fc G_v), G_v = Vis 4 N.L V.H / N.H (samples with N.L > 0).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(constant_id = 0) const uint WG = 64;
layout(local_size_x_id = 0) in;

layout(push_constant, scalar) uniform Push {
    F32Buf out_;    // [size, size, 2]
    uint size;      // 256
    uint samples;
} p;

const float PI = 3.14159265358979;

float radical_inverse(uint i) {
    return float(bitfieldReverse(i)) * 2.3283064365386963e-10;
}

void main() {
    uint t = linear_id(WG);
    if (t >= p.size * p.size) return;
    uint row = t / p.size, col = t % p.size;
    float nov = (float(col) + 0.5) / float(p.size);
    float r = (float(row) + 0.5) / float(p.size);
    float a = r * r, a2 = a * a;
    vec3 V = vec3(sqrt(1.0 - nov * nov), 0.0, nov);
    float sa = 0.0, sb = 0.0;
    for (uint k = 0u; k < p.samples; ++k) {
        float e1 = (float(k) + 0.5) / float(p.samples), e2 = radical_inverse(k);
        float phi = 2.0 * PI * e1;
        float ct = sqrt((1.0 - e2) / (1.0 + (a2 - 1.0) * e2));
        float st = sqrt(max(1.0 - ct * ct, 0.0));
        vec3 H = vec3(st * cos(phi), st * sin(phi), ct);
        float voh = dot(V, H);
        vec3 L = 2.0 * voh * H - V;
        float nol = L.z, noh = ct;
        if (nol <= 0.0 || voh <= 0.0) continue;
        float vis = 0.5 / (nol * sqrt(nov * nov * (1.0 - a2) + a2) + nov * sqrt(nol * nol * (1.0 - a2) + a2));
        float gv = vis * 4.0 * nol * voh / noh;
        float fc = pow(1.0 - voh, 5.0);
        sa += (1.0 - fc) * gv;
        sb += fc * gv;
    }
    p.out_.v[2u * t] = sa / float(p.samples);
    p.out_.v[2u * t + 1u] = sb / float(p.samples);
}
