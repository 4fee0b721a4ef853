#version 460
//! variant triplane_mlp PASS_FWD
//! variant triplane_mlp_save PASS_SAVE
//! variant triplane_mlp_bwd PASS_BWD FIXED_ATOMICS
//! variant triplane_mlp_bwd_cas PASS_BWD CAS_ATOMICS
//! variant triplane_mlp_bwd_t PASS_BWD FIXED_ATOMICS TEXEL_BWD
//! variant triplane_mlp_fixed PASS_FIXED
//! variant triplane_mlp_sg PASS_SG
//! variant triplane_mlp_sg_save PASS_SG PASS_SAVE
//! variant triplane_mlp_sgw PASS_SG WINDOWED
//! variant triplane_mlp_proj PASS_PROJ
//! variant triplane_mlp_t PASS_TEXEL
//! variant triplane_mlp_t_proj PASS_TEXEL TEXEL_PROJ
//! variant triplane_mlp_t_save PASS_TEXEL TEXEL_SAVE
// Fused triplane sampling + MLP head (§2.3, §2.4; src/model/heads.rs), one invocation per query
// point. planes [3, C, R, R] (xy, xz, zy; bilinear, align_corners=False, zero padding) → 3C
// features → Lin(3C,H) ReLU Lin(H,H) ReLU Lin(H,H) ReLU Lin(H,K) → output transform.
// Points: mode grid_n == 0 reads points [M, 3]; grid_n = N > 0 generates the (N+1)³ grid vertex
// (i/N − 0.5)·scale for flat index ix·(N+1)² + iy·(N+1) + iz.
// params: W0 [H, 3C], b0 [H], W1 [H, H], b1, W2 [H, H], b2, W3 [K, H], b3 [K], back to back.
// transform (include/codes.glsl HEAD_*): raw (net_sdf), sigmoid·1.002 − 0.001 (net_rgb), sigmoid
// with channel 1 then r·(1 − 0.0016) + 0.0016 (net_material: metallic, roughness).
//
// Passes:
// * fwd: dst [M, K]; the 3C features are never stored (layer 0 is accumulated channel by channel).
// * save (backward, step 1): for the `m` points from `first`, writes the features and the
//   activations into `acts` (planar: F [m, 3C], A0, A1, A2 [m, H]) and d(loss)/d(pre-transform
//   output) D3 = gy·transform' into `grads` at 3·m·H ([m, K]).
// * bwd (step 2): from `acts` and D3, writes D2, D1, D0 (d loss / d pre-activation of layers 2,
//   1, 0) into `grads` (planar [m, H] each, D0 first), scatters d(loss)/d(features) into
//   `dplanes` (skipped when 0) and writes d(loss)/d(point) into `dpoints` [M, 3] (skipped when
//   0). The weight gradients are GEMMs of these on the host. The scatter (include/atomics.glsl)
//   sums in 64-bit fixed point into a u64 accumulator (deterministic; then the `fixed` pass
//   turns the m accumulated values at `dplanes` into floats at `dst`), or with float
//   compare-and-swap in the _cas variant (devices without 64-bit atomics).
// Splitting the backward in two keeps each invocation's loop iterations near the forward's
// (≤ 3·C·H + 2·H² + K·H), under lavapipe's 65535 (Caps::max_loop_iterations).
// C, H and K are specialization constants so the per-invocation arrays stay in registers and
// the loops have constant trip counts.
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"
#if defined(FIXED_ATOMICS)
#extension GL_EXT_shader_atomic_int64 : require
#endif
#include "codes.glsl"
#include "atomics.glsl"
#if defined(PASS_SG)
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#endif
#extension GL_EXT_control_flow_attributes : require

layout(constant_id = 0) const uint WG = 64;
layout(constant_id = 1) const uint C = 8;
layout(constant_id = 2) const uint H = 16;
layout(constant_id = 3) const uint K = 1;
#if defined(PASS_TEXEL)
layout(constant_id = 4) const uint TP = 4;    // points per invocation
layout(constant_id = 5) const bool FACTORED = false; // grid mode from the proj pass's rows
#else
layout(constant_id = 4) const uint LANES = 8; // sg: the subgroup size the host expects
layout(constant_id = 5) const uint TM = 4;    // sg: points per subgroup
#endif
layout(local_size_x_id = 0) in;
#if defined(WINDOWED)
// sgw: the sg forward reading wsg from uniform window 0, params from window 1 and, when
// PLANE_WINDOWS, the planes from windows 2.. (include/window.glsl: gathers instead of lavapipe's
// per-lane load loops). The host guarantees the sizes, and for PLANE_WINDOWS that the LANES
// channels a subgroup samples together (an aligned group) lie in one window.
#include "window.glsl"
layout(constant_id = 6) const bool PLANE_WINDOWS = false;
// Grid mode with the proj pass's rows (true) or sampled features (false), fixed per pipeline so
// that each specialisation compiles only the path it runs (lavapipe's LLVM time is most of a
// first run; the SDF grid takes one path, vertex colours the other).
layout(constant_id = 7) const bool FACTORED = false;
#define PARAM(i) win[1].v[i]
#else
#define PARAM(i) p.params.v[i]
#endif

layout(push_constant, scalar) uniform Push {
    F32Buf planes;
    F32Buf points;
    F32Buf params;
    F32Buf dst;      // fwd
    F32Buf acts;     // save: written; bwd: read; sg: the proj pass's rows (grid mode), or 0
    F32Buf grads;    // save: D3 written; bwd: D3 read, D0..D2 written
    F32Buf gy;       // save: d(loss)/d(output) [M, K]
    F32Buf dplanes;  // bwd: accumulated, or 0
    F32Buf dpoints;  // bwd: [M, 3], or 0
    F32Buf wsg;      // sg: W0, W1, W2 as [input][lane][t] for unit lane + LANES·t (zero-padded)
    uint m;          // points in this dispatch
    uint first;      // global index of its first point (fwd: 0)
    uint res;
    uint grid_n;
    float grid_scale;
    uint transform;
} p;

const uint F = 3 * C;
const uint OFF_B0 = H * F;
const uint OFF_W1 = OFF_B0 + H;
const uint OFF_B1 = OFF_W1 + H * H;
const uint OFF_W2 = OFF_B1 + H;
const uint OFF_B2 = OFF_W2 + H * H;
const uint OFF_W3 = OFF_B2 + H;
const uint OFF_B3 = OFF_W3 + K * H;

float sigmoid(float x) {
    return 1.0 / (1.0 + exp(-x));
}

// The head's output transform (HEAD_*) of pre-transform output s, channel o.
float out_transform(float s, uint o) {
    if (p.transform == HEAD_RGB) return sigmoid(s) * 1.002 - 0.001;
    if (p.transform == HEAD_MATERIAL) {
        float g = sigmoid(s);
        return o == 1 ? g * (1.0 - 0.0016) + 0.0016 : g;
    }
    return s;
}

// d(output transform)/d(pre-transform output).
float out_derivative(float s, uint o) {
    if (p.transform == HEAD_RGB) {
        float g = sigmoid(s);
        return 1.002 * g * (1.0 - g);
    }
    if (p.transform == HEAD_MATERIAL) {
        float g = sigmoid(s);
        return (o == 1 ? 1.0 - 0.0016 : 1.0) * g * (1.0 - g);
    }
    return 1.0;
}

vec3 point_of(uint gi) {
    if (p.grid_n == 0) return vec3(p.points.v[3 * gi], p.points.v[3 * gi + 1], p.points.v[3 * gi + 2]);
    uint n1 = p.grid_n + 1;
    uint ix = gi / (n1 * n1);
    uint iy = (gi / n1) % n1;
    uint iz = gi % n1;
    float fn = float(p.grid_n);
    return (vec3(float(ix) / fn, float(iy) / fn, float(iz) / fn) - 0.5) * p.grid_scale;
}

vec2 plane_coords(vec3 pt, uint pl) {
    return pl == 0 ? pt.xy : (pl == 1 ? pt.xz : pt.zy);
}

// The four bilinear taps of plane coordinates g: texel offsets (00, 10, 01, 11), their weights
// (0 outside the plane) and the weights' derivatives with respect to g.x and g.y.
void taps(vec2 g, out uvec4 o, out vec4 w, out vec4 wdx, out vec4 wdy) {
    int r = int(p.res);
    float fr = float(p.res);
    float ixf = ((g.x + 1.0) * fr - 1.0) * 0.5;
    float iyf = ((g.y + 1.0) * fr - 1.0) * 0.5;
    float x0f = floor(ixf);
    float y0f = floor(iyf);
    int x0 = int(x0f);
    int y0 = int(y0f);
    int x1 = x0 + 1;
    int y1 = y0 + 1;
    float wx1 = ixf - x0f, wx0 = 1.0 - wx1;
    float wy1 = iyf - y0f, wy0 = 1.0 - wy1;
    bool vx0 = x0 >= 0 && x0 < r, vx1 = x1 >= 0 && x1 < r;
    bool vy0 = y0 >= 0 && y0 < r, vy1 = y1 >= 0 && y1 < r;
    vec4 v = vec4((vx0 && vy0) ? 1.0 : 0.0, (vx1 && vy0) ? 1.0 : 0.0, (vx0 && vy1) ? 1.0 : 0.0,
                  (vx1 && vy1) ? 1.0 : 0.0);
    w = v * vec4(wx0 * wy0, wx1 * wy0, wx0 * wy1, wx1 * wy1);
    float h = 0.5 * fr; // d(ixf)/d(g.x) = d(iyf)/d(g.y)
    wdx = v * vec4(-wy0, wy0, -wy1, wy1) * h;
    wdy = v * vec4(-wx0, -wx1, wx0, wx1) * h;
    uint cx0 = uint(clamp(x0, 0, r - 1)), cx1 = uint(clamp(x1, 0, r - 1));
    uint cy0 = uint(clamp(y0, 0, r - 1)), cy1 = uint(clamp(y1, 0, r - 1));
    o = uvec4(cy0 * p.res + cx0, cy0 * p.res + cx1, cy1 * p.res + cx0, cy1 * p.res + cx1);
}

float tap_sum(uint base, uvec4 o, vec4 w) {
#if defined(WINDOWED)
    if (PLANE_WINDOWS) {
        uint s = 2u + base / WINDOW_FLOATS, b = base % WINDOW_FLOATS;
        return w.x * win[s].v[b + o.x] + w.y * win[s].v[b + o.y] + w.z * win[s].v[b + o.z] + w.w * win[s].v[b + o.w];
    }
#endif
    return w.x * p.planes.v[base + o.x] + w.y * p.planes.v[base + o.y] + w.z * p.planes.v[base + o.z]
         + w.w * p.planes.v[base + o.w];
}

#if defined(PASS_FIXED)
void main() {
    uint i = linear_id(WG);
    if (i >= p.m) return;
    p.dst.v[i] = fixed_to_f32(U64Buf(uint64_t(p.dplanes)).v[i]);
}
#elif defined(PASS_PROJ)
// Grid mode's layer 0, factored by plane: on the (N+1)³ grid the xy plane is sampled at
// (ix, iy) whatever iz, so W0·[f_xy; f_xz; f_zy] = P_xy[ix, iy] + P_xz[ix, iz] + P_zy[iz, iy]
// with P_pl[a, b] = W0[:, pl·C .. pl·C + C] · f_pl(a, b). Invocation i of 3·(N+1)² writes
// P[i] (H values, dst [3, (N+1)², H]); the sg pass adds the three rows and the bias. When
// LANES divides H the H values of a row are stored lane-major (unit j at (j % LANES)·H/LANES +
// j / LANES), so the sg lane owning units lane + LANES·t reads them as one contiguous run.
void main() {
    uint i = linear_id(WG);
    uint n1 = p.grid_n + 1;
    if (i >= 3 * n1 * n1) return;
    uint pl = i / (n1 * n1);
    uint ab = i % (n1 * n1);
    float fn = float(p.grid_n);
    vec2 g = (vec2(float(ab / n1) / fn, float(ab % n1) / fn) - 0.5) * p.grid_scale;
    uvec4 o;
    vec4 w, wdx, wdy;
    taps(g, o, w, wdx, wdy);
    uint plane_size = p.res * p.res;
    float f[C];
    [[dont_unroll]] for (uint c = 0; c < C; ++c) f[c] = tap_sum((pl * C + c) * plane_size, o, w);
    [[dont_unroll]] for (uint j = 0; j < H; ++j) {
        float s = 0.0;
        [[dont_unroll]] for (uint c = 0; c < C; ++c) s += p.params.v[j * F + pl * C + c] * f[c];
        p.dst.v[i * H + (H % LANES == 0 ? (j % LANES) * (H / LANES) + j / LANES : j)] = s;
    }
}
#elif defined(PASS_TEXEL)
// The texel forward (CPU devices, src/model/heads.rs `HeadKernel::Texel`): TP consecutive points
// per invocation with all H units of each in its registers. Every weight and bias is fetched from
// a uniform texel buffer 4 at a time, at the same texel in every lane (on llvmpipe one 16-byte
// load per lane: no subgroup broadcasts, which cost a scan of the exec mask each inside a loop,
// and no per-lane gathers), and used for the TP points. Texel slot 0: the packed params (C and H
// are multiples of 4, so every row and bias starts on a texel); slot 1: the planes channel-last
// [3, R, R, C] (a texel is 4 channels of one plane texel) or, when FACTORED, the proj pass's rows
// [3, (N+1)², H] in the plain layout. Each output is b + Σ_k W[j, k]·x_k added in k order, as
// the one-point-per-invocation pass does.
layout(set = 0, binding = 1) uniform samplerBuffer texels[TEXEL_SLOTS];

const uint C4 = C / 4;
const uint H4 = H / 4;

vec4 param4(uint off) {
    return texelFetch(texels[0], int(off / 4));
}

// dst[q][j] = Σ_k W[j, k]·src[q][k] added to dst's initial value (the bias), for a layer of NO
// outputs stored from `off_w` (rows of H, so H4 texels each); the loop over blocks of 4 inputs
// stays a loop (src read at a run-time index), the NO rows and TP points inside it are unrolled.
#define DENSE_T(NAME, NO)                                                                         \
void NAME(float src[TP][H], uint off_w, inout float dst[TP][NO]) {                                \
    [[dont_unroll]] for (uint kb = 0; kb < H4; ++kb) {                                            \
        vec4 x[TP];                                                                               \
        [[unroll]] for (uint q = 0; q < TP; ++q)                                                  \
            x[q] = vec4(src[q][4 * kb], src[q][4 * kb + 1], src[q][4 * kb + 2], src[q][4 * kb + 3]); \
        [[unroll]] for (uint j = 0; j < NO; ++j) {                                                \
            vec4 w = texelFetch(texels[0], int(off_w / 4 + j * H4 + kb));                         \
            [[unroll]] for (uint q = 0; q < TP; ++q) {                                            \
                float s = dst[q][j];                                                              \
                s += w.x * x[q].x;                                                                \
                s += w.y * x[q].y;                                                                \
                s += w.z * x[q].z;                                                                \
                s += w.w * x[q].w;                                                                \
                dst[q][j] = s;                                                                    \
            }                                                                                     \
        }                                                                                         \
    }                                                                                             \
}
DENSE_T(hidden_t, H)
DENSE_T(out_t, K)

// Layer 0's share of plane `pl` for TP samples of it at plane coordinates g[q]: added to acc[q][j]
// as Σ_c W0[j, pl·C + c]·f_c in c order (f_c bilinear in the channel-last planes, slot 1).
void plane_layer0(uint pl, vec2 g[TP], uint i0, inout float acc[TP][H]) {
    uvec4 o[TP];
    vec4 w[TP];
    [[unroll]] for (uint q = 0; q < TP; ++q) {
        vec4 dx, dy;
        taps(g[q], o[q], w[q], dx, dy);
        o[q] = (o[q] + pl * p.res * p.res) * C4;
    }
    [[dont_unroll]] for (uint cb = 0; cb < C4; ++cb) {
        vec4 x[TP];
        [[unroll]] for (uint q = 0; q < TP; ++q) {
            x[q] = w[q].x * texelFetch(texels[1], int(o[q].x + cb)) + w[q].y * texelFetch(texels[1], int(o[q].y + cb))
                 + w[q].z * texelFetch(texels[1], int(o[q].z + cb)) + w[q].w * texelFetch(texels[1], int(o[q].w + cb));
#if defined(TEXEL_SAVE)
            // The save pass's features F [m, 3C] (4 channels, one vec4 store).
            if (i0 + q < p.m) Vec4Buf(uint64_t(p.acts)).v[((i0 + q) * F + pl * C) / 4 + cb] = x[q];
#endif
        }
        uint col = pl * C4 + cb; // W0's texel column
        [[unroll]] for (uint j = 0; j < H; ++j) {
            vec4 wt = texelFetch(texels[0], int(j * (F / 4) + col));
            [[unroll]] for (uint q = 0; q < TP; ++q) {
                float s = acc[q][j];
                s += wt.x * x[q].x;
                s += wt.y * x[q].y;
                s += wt.z * x[q].z;
                s += wt.w * x[q].w;
                acc[q][j] = s;
            }
        }
    }
}

#if defined(TEXEL_PROJ)
// The proj pass (see PASS_PROJ) on texels: TP rows of one plane per invocation, stored plain
// (dst [3, (N+1)², H], a row as H / 4 vec4s); each value is 0 + Σ_c in c order, as there.
void main() {
    uint n1 = p.grid_n + 1, nn = n1 * n1;
    uint per_plane = (nn + TP - 1) / TP;
    uint id = linear_id(WG);
    if (id >= 3 * per_plane) return;
    uint pl = id / per_plane;
    uint ab0 = (id % per_plane) * TP;
    float fn = float(p.grid_n);
    vec2 g[TP];
    float acc[TP][H];
    [[unroll]] for (uint q = 0; q < TP; ++q) {
        uint ab = min(ab0 + q, nn - 1);
        g[q] = (vec2(float(ab / n1) / fn, float(ab % n1) / fn) - 0.5) * p.grid_scale;
        [[unroll]] for (uint j = 0; j < H; ++j) acc[q][j] = 0.0;
    }
    plane_layer0(pl, g, 0, acc);
    Vec4Buf dst = Vec4Buf(uint64_t(p.dst));
    [[unroll]] for (uint q = 0; q < TP; ++q) {
        if (ab0 + q >= nn) break;
        uint row = pl * nn + ab0 + q;
        [[unroll]] for (uint jb = 0; jb < H4; ++jb)
            dst.v[row * H4 + jb] = vec4(acc[q][4 * jb], acc[q][4 * jb + 1], acc[q][4 * jb + 2], acc[q][4 * jb + 3]);
    }
}
#else
#if defined(TEXEL_SAVE)
// The save pass (see the header) of the texel forward: features, A0, A1, A2 into `acts` and D3
// into `grads`, for the m points from `first` (grid mode samples the grid points: no proj rows).
void save_acts(float h[TP][H], uint i0, uint off) {
    [[unroll]] for (uint q = 0; q < TP; ++q) {
        if (i0 + q >= p.m) break;
        [[unroll]] for (uint jb = 0; jb < H4; ++jb)
            Vec4Buf(uint64_t(p.acts)).v[(off + (i0 + q) * H) / 4 + jb] = vec4(h[q][4 * jb], h[q][4 * jb + 1], h[q][4 * jb + 2], h[q][4 * jb + 3]);
    }
}
const bool factored = false;
#else
const bool factored = FACTORED;
#endif

void main() {
    uint i0 = linear_id(WG) * TP;
    if (i0 >= p.m) return;
    float h[TP][H];
    [[unroll]] for (uint jb = 0; jb < H4; ++jb) {
        vec4 b = param4(OFF_B0 + 4 * jb);
        [[unroll]] for (uint q = 0; q < TP; ++q) {
            [[unroll]] for (uint u = 0; u < 4; ++u) h[q][4 * jb + u] = b[u];
        }
    }
    if (factored) {
        // Grid mode: layer 0 = b0 + the three planes' rows (the proj pass), added in that order.
        uint n1 = p.grid_n + 1;
        [[unroll]] for (uint q = 0; q < TP; ++q) {
            uint gi = min(i0 + q, p.m - 1);
            uint ix = gi / (n1 * n1), iy = (gi / n1) % n1, iz = gi % n1;
            uint r0 = ix * n1 + iy, r1 = n1 * n1 + ix * n1 + iz, r2 = 2 * n1 * n1 + iz * n1 + iy;
            [[unroll]] for (uint jb = 0; jb < H4; ++jb) {
                vec4 v0 = texelFetch(texels[1], int(r0 * H4 + jb));
                vec4 v1 = texelFetch(texels[1], int(r1 * H4 + jb));
                vec4 v2 = texelFetch(texels[1], int(r2 * H4 + jb));
                [[unroll]] for (uint u = 0; u < 4; ++u) h[q][4 * jb + u] = ((h[q][4 * jb + u] + v0[u]) + v1[u]) + v2[u];
            }
        }
    } else {
        // Layer 0 over the sampled features, 4 channels of one plane at a time: a texel per tap.
        [[dont_unroll]] for (uint pl = 0; pl < 3; ++pl) {
            vec2 g[TP];
            [[unroll]] for (uint q = 0; q < TP; ++q) g[q] = plane_coords(point_of(p.first + min(i0 + q, p.m - 1)), pl);
            plane_layer0(pl, g, i0, h);
        }
    }
    [[unroll]] for (uint q = 0; q < TP; ++q) {
        [[unroll]] for (uint j = 0; j < H; ++j) h[q][j] = max(h[q][j], 0.0);
    }
#if defined(TEXEL_SAVE)
    save_acts(h, i0, p.m * F);
#endif
    // Layers 1 and 2 (H → H) as a loop: one copy of the dense code.
    [[dont_unroll]] for (uint li = 0u; li < 2u; ++li) {
        uint off = OFF_W1 + li * (H * H + H);
        float g[TP][H];
        [[unroll]] for (uint jb = 0; jb < H4; ++jb) {
            vec4 b = param4(off + H * H + 4 * jb);
            [[unroll]] for (uint q = 0; q < TP; ++q) {
                [[unroll]] for (uint u = 0; u < 4; ++u) g[q][4 * jb + u] = b[u];
            }
        }
        hidden_t(h, off, g);
        [[unroll]] for (uint q = 0; q < TP; ++q) {
            [[unroll]] for (uint j = 0; j < H; ++j) h[q][j] = max(g[q][j], 0.0);
        }
#if defined(TEXEL_SAVE)
        save_acts(h, i0, p.m * F + (li + 1) * p.m * H);
#endif
    }
    // Layer 3 (H → K) and the output transform.
    float y[TP][K];
    vec4 b3 = param4(OFF_B3);
    [[unroll]] for (uint q = 0; q < TP; ++q) {
        [[unroll]] for (uint o = 0; o < K; ++o) y[q][o] = b3[o];
    }
    out_t(h, OFF_W3, y);
    [[unroll]] for (uint q = 0; q < TP; ++q) {
        if (i0 + q >= p.m) break;
#if defined(TEXEL_SAVE)
        uint i = i0 + q;
        [[unroll]] for (uint o = 0; o < K; ++o) p.grads.v[3 * p.m * H + i * K + o] = p.gy.v[(p.first + i) * K + o] * out_derivative(y[q][o], o);
#else
        [[unroll]] for (uint o = 0; o < K; ++o) p.dst.v[(i0 + q) * K + o] = out_transform(y[q][o], o);
#endif
    }
}
#endif
#elif defined(PASS_FWD) || defined(PASS_SAVE) || defined(PASS_SG)
// One point per invocation (fwd, save; the sg pass's fallback when the pipeline's subgroup size
// is not LANES).
void point_fwd(uint i) {
    uint gi = p.first + i;
    vec3 pt = point_of(gi);
    uint plane_size = p.res * p.res;
#if defined(PASS_SAVE)
    uint off_a0 = p.m * F;
#endif

    float h0[H];
    [[dont_unroll]] for (uint j = 0; j < H; ++j) h0[j] = p.params.v[OFF_B0 + j];
    [[dont_unroll]] for (uint pl = 0; pl < 3; ++pl) {
        uvec4 o;
        vec4 w, wdx, wdy;
        taps(plane_coords(pt, pl), o, w, wdx, wdy);
        [[dont_unroll]] for (uint c = 0; c < C; ++c) {
            uint col = pl * C + c;
            float f = tap_sum(col * plane_size, o, w);
#if defined(PASS_SAVE)
            p.acts.v[i * F + col] = f;
#endif
            [[dont_unroll]] for (uint j = 0; j < H; ++j) h0[j] += p.params.v[j * F + col] * f;
        }
    }
    [[dont_unroll]] for (uint j = 0; j < H; ++j) h0[j] = max(h0[j], 0.0);
    float h1[H];
    [[dont_unroll]] for (uint j = 0; j < H; ++j) {
        float s = p.params.v[OFF_B1 + j];
        [[dont_unroll]] for (uint k = 0; k < H; ++k) s += p.params.v[OFF_W1 + j * H + k] * h0[k];
        h1[j] = max(s, 0.0);
    }
#if defined(PASS_SAVE)
    [[dont_unroll]] for (uint j = 0; j < H; ++j) {
        p.acts.v[off_a0 + i * H + j] = h0[j];
        p.acts.v[off_a0 + (p.m + i) * H + j] = h1[j];
    }
#endif
    [[dont_unroll]] for (uint j = 0; j < H; ++j) {
        float s = p.params.v[OFF_B2 + j];
        [[dont_unroll]] for (uint k = 0; k < H; ++k) s += p.params.v[OFF_W2 + j * H + k] * h1[k];
        h0[j] = max(s, 0.0);
    }
#if defined(PASS_SAVE)
    [[dont_unroll]] for (uint j = 0; j < H; ++j) p.acts.v[off_a0 + (2 * p.m + i) * H + j] = h0[j];
#endif
    [[dont_unroll]] for (uint o = 0; o < K; ++o) {
        float s = p.params.v[OFF_B3 + o];
        [[dont_unroll]] for (uint k = 0; k < H; ++k) s += p.params.v[OFF_W3 + o * H + k] * h0[k];
        float y = s, dy = 1.0;
        if (p.transform == HEAD_RGB) {
            float g = sigmoid(s);
            y = g * 1.002 - 0.001;
            dy = 1.002 * g * (1.0 - g);
        } else if (p.transform == HEAD_MATERIAL) {
            float g = sigmoid(s);
            float a = o == 1 ? 1.0 - 0.0016 : 1.0;
            y = o == 1 ? g * a + 0.0016 : g;
            dy = a * g * (1.0 - g);
        }
#if !defined(PASS_SAVE)
        p.dst.v[i * K + o] = y;
#else
        p.grads.v[3 * p.m * H + i * K + o] = p.gy.v[gi * K + o] * dy;
#endif
    }
}

#if !defined(PASS_SG)
void main() {
    uint i = linear_id(WG);
    if (i < p.m) point_fwd(i);
}
#else
// The sg forward: a subgroup of LANES lanes owns TM consecutive points; lane l holds feature /
// hidden unit j = l + LANES·t (t < TF, TN) of each of them, so a weight is loaded by the lanes
// that own its output (per-lane addresses, each weight once per subgroup and TM points) and an
// input activation reaches every lane by a subgroup broadcast whose lane is a constant once the
// loops are unrolled. llvmpipe turns same-address loads into per-lane gathers (the roofline's
// "uniform-address loads" rate, ~5x below its constant-lane broadcasts), so the one-point-per-
// invocation loop, which loads every weight in every lane, is bound by those loads.
const uint TF = (F + LANES - 1) / LANES;
const uint TN = (H + LANES - 1) / LANES;
const uint TK = (K + LANES - 1) / LANES;


// A lane's TN weights of one input from the sg weight layout `wsg` ([input][lane][t], so they are
// side by side): as TN/2 64-bit loads when TN is even (llvmpipe's per-lane load loop costs the
// same per component whatever its width: half the loads), else one by one.
void load_units(uint base, out float w[TN]) {
#if defined(WINDOWED)
    [[unroll]] for (uint t = 0; t < TN; ++t) w[t] = win[0].v[base + t];
#else
    if (TN % 2u == 0u) {
        [[unroll]] for (uint tp = 0; tp < TN / 2u; ++tp) {
            uint64_t x = U64Buf(uint64_t(p.wsg)).v[base / 2u + tp];
            w[2u * tp] = uintBitsToFloat(uint(x));
            w[2u * tp + 1u] = uintBitsToFloat(uint(x >> 32));
        }
    } else {
        [[unroll]] for (uint t = 0; t < TN; ++t) w[t] = p.wsg.v[base + t];
    }
#endif
}

// One dense layer + ReLU over the subgroup's TM points: out[q][t] (unit lane + LANES·t) =
// relu(b + Σ_k W[unit, k] · in_k), input k held by lane k % LANES in register k / LANES. The loop
// over input blocks stays a loop (small code: lavapipe JIT-compiles every unrolled step); the
// LANES broadcasts inside a block are unrolled, so their lane is a constant.
#define DENSE(NAME, TI, NIN)                                                                      \
void NAME(float src[TM][TI], uint off_w, uint off_b, out float dst[TM][TN]) {                     \
    uint lane = gl_SubgroupInvocationID;                                                          \
    float acc[TM][TN];                                                                            \
    [[unroll]] for (uint t = 0; t < TN; ++t) {                                                    \
        float b = PARAM(off_b + min(lane + LANES * t, H - 1));                                 \
        [[unroll]] for (uint q = 0; q < TM; ++q) acc[q][t] = b;                                   \
    }                                                                                             \
    [[dont_unroll]] for (uint kb = 0; kb < TI; ++kb) {                                                            \
        float v[TM];                                                                              \
        [[unroll]] for (uint q = 0; q < TM; ++q) v[q] = src[q][kb];                               \
        [[unroll]] for (uint l = 0; l < LANES; ++l) {                                             \
            uint k = min(kb * LANES + l, NIN - 1);                                                \
            float w[TN];                                                                          \
            load_units(off_w + (k * LANES + lane) * TN, w);                                     \
            [[unroll]] for (uint q = 0; q < TM; ++q) {                                            \
                float b = subgroupBroadcast(v[q], l);                                             \
                [[unroll]] for (uint t = 0; t < TN; ++t) acc[q][t] += w[t] * b;                   \
            }                                                                                     \
        }                                                                                         \
    }                                                                                             \
    [[unroll]] for (uint q = 0; q < TM; ++q) {                                                    \
        [[unroll]] for (uint t = 0; t < TN; ++t) dst[q][t] = lane + LANES * t < H ? max(acc[q][t], 0.0) : 0.0; \
    }                                                                                             \
}
DENSE(layer, TF, F)
DENSE(hidden, TN, H)


// This lane's units lane + LANES·t (t < TN) of row `row` of the proj pass's output: lane-major
// when LANES divides H (contiguous: vec4 or 64-bit loads, each one lavapipe per-lane loop
// instead of TN), else plain [H] rows.
void row_units(uint row, out float v[TN]) {
    uint lane = gl_SubgroupInvocationID;
    if (H % LANES == 0 && TN % 4u == 0u) {
        [[unroll]] for (uint t = 0; t < TN; t += 4u) {
            vec4 x = load_vec4(Vec4Buf(uint64_t(p.acts)), (row * H + lane * TN + t) / 4u);
            v[t] = x.x;
            v[t + 1u] = x.y;
            v[t + 2u] = x.z;
            v[t + 3u] = x.w;
        }
    } else if (H % LANES == 0 && TN % 2u == 0u) {
        [[unroll]] for (uint t = 0; t < TN; t += 2u) {
            uint64_t x = U64Buf(uint64_t(p.acts)).v[(row * H + lane * TN + t) / 2u];
            v[t] = uintBitsToFloat(uint(x));
            v[t + 1u] = uintBitsToFloat(uint(x >> 32));
        }
    } else if (H % LANES == 0) {
        [[unroll]] for (uint t = 0; t < TN; ++t) v[t] = p.acts.v[row * H + lane * TN + t];
    } else {
        [[unroll]] for (uint t = 0; t < TN; ++t) v[t] = p.acts.v[row * H + min(lane + LANES * t, H - 1)];
    }
}

// Writes the subgroup's hidden units v[q][t] (unit lane + LANES·t of point p0 + q) to acts
// from `off` ([m, H], planar like the save pass's).
void save_units(float v[TM][TN], uint off) {
    uint lane = gl_SubgroupInvocationID;
    uint group = gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x;
    uint p0 = group * (WG / LANES) * TM + gl_SubgroupID * TM;
    [[unroll]] for (uint q = 0; q < TM; ++q) {
        [[unroll]] for (uint t = 0; t < TN; ++t) {
            uint j = lane + LANES * t;
            if (p0 + q < p.m && j < H) p.acts.v[off + (p0 + q) * H + j] = v[q][t];
        }
    }
}

void main() {
    uint lid = gl_LocalInvocationID.x;
    uint group = gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x;
    uint per_group = (WG / LANES) * TM;
    if (gl_SubgroupSize != LANES) {
        for (uint r = lid; r < per_group; r += WG) {
            uint i = group * per_group + r;
            if (i < p.m) point_fwd(i);
        }
        return;
    }
    uint lane = gl_SubgroupInvocationID;
    uint p0 = group * per_group + gl_SubgroupID * TM;
    if (p0 >= p.m) return; // subgroup-uniform
    uint plane_size = p.res * p.res;

    float h[TM][TN];
#if defined(PASS_SAVE)
    // The backward's save pass (see the header): features, activations and D3 of the chunk;
    // the weight gradients need the features, so no factored rows.
    uint off_a0 = p.m * F;
    const bool factored = false;
#elif defined(WINDOWED)
    const bool factored = FACTORED;
#else
    bool factored = p.grid_n > 0 && uint64_t(p.acts) != 0;
#endif
    if (factored) {
        // Grid mode with the proj pass's rows in `acts`: layer 0 = the three planes' rows + b0.
        uint n1 = p.grid_n + 1;
        [[unroll]] for (uint q = 0; q < TM; ++q) {
            uint gi = min(p0 + q, p.m - 1);
            uint ix = gi / (n1 * n1), iy = (gi / n1) % n1, iz = gi % n1;
            uint r0 = ix * n1 + iy, r1 = n1 * n1 + ix * n1 + iz, r2 = 2 * n1 * n1 + iz * n1 + iy;
            float v0[TN], v1[TN], v2[TN];
            row_units(r0, v0);
            row_units(r1, v1);
            row_units(r2, v2);
            [[unroll]] for (uint t = 0; t < TN; ++t) {
                uint j = min(lane + LANES * t, H - 1);
                float v = PARAM(OFF_B0 + j) + v0[t] + v1[t] + v2[t];
                h[q][t] = lane + LANES * t < H ? max(v, 0.0) : 0.0;
            }
        }
    } else {
        // Features: lane l samples features l, l + LANES, … of each point (plane k / C, channel k % C).
        float x[TM][TF];
        [[unroll]] for (uint q = 0; q < TM; ++q) {
            vec3 pt = point_of(p.first + min(p0 + q, p.m - 1));
            uvec4 o0, o1, o2;
            vec4 w0, w1, w2, dx, dy;
            taps(plane_coords(pt, 0), o0, w0, dx, dy);
            taps(plane_coords(pt, 1), o1, w1, dx, dy);
            taps(plane_coords(pt, 2), o2, w2, dx, dy);
            [[dont_unroll]] for (uint t = 0; t < TF; ++t) {
                uint k = lane + LANES * t;
                uint kk = min(k, F - 1);
                uint pl = kk / C;
                uvec4 o = pl == 0 ? o0 : (pl == 1 ? o1 : o2);
                vec4 w = pl == 0 ? w0 : (pl == 1 ? w1 : w2);
                x[q][t] = k < F ? tap_sum(kk * plane_size, o, w) : 0.0;
            }
        }
#if defined(PASS_SAVE)
        [[unroll]] for (uint q = 0; q < TM; ++q) {
            [[dont_unroll]] for (uint t = 0; t < TF; ++t) {
                uint k = lane + LANES * t;
                if (p0 + q < p.m && k < F) p.acts.v[(p0 + q) * F + k] = x[q][t];
            }
        }
#endif
        // Layer 0 (F → H), then layers 1 and 2 (H → H), ReLU after each.
        layer(x, 0, OFF_B0, h);
    }
#if defined(PASS_SAVE)
    float g[TM][TN];
    hidden(h, F * LANES * TN, OFF_B1, g);
    save_units(h, off_a0);
    save_units(g, off_a0 + p.m * H);
    hidden(g, (F + H) * LANES * TN, OFF_B2, h);
    save_units(h, off_a0 + 2 * p.m * H);
#else
    // Layers 1 and 2 (H → H) as a loop: one copy of the unrolled dense code, not two (LLVM's
    // time on lavapipe grows with every copy; the offsets were lane-dependent gathers already).
    [[dont_unroll]] for (uint li = 0u; li < 2u; ++li) {
        float g[TM][TN];
        hidden(h, (F + li * H) * LANES * TN, OFF_B1 + li * (H * H + H), g);
        [[unroll]] for (uint q = 0; q < TM; ++q) {
            [[unroll]] for (uint t = 0; t < TN; ++t) h[q][t] = g[q][t];
        }
    }
#endif
    // Layer 3: H → K, lane l owning outputs l, l + LANES, …
    float y[TM][TK];
    [[unroll]] for (uint t = 0; t < TK; ++t) {
        float b = PARAM(OFF_B3 + min(lane + LANES * t, K - 1));
        [[unroll]] for (uint q = 0; q < TM; ++q) y[q][t] = b;
    }
    [[dont_unroll]] for (uint kb = 0; kb < TN; ++kb) {
        float v[TM];
        [[unroll]] for (uint q = 0; q < TM; ++q) v[q] = h[q][kb];
        [[unroll]] for (uint l = 0; l < LANES; ++l) {
            uint k = min(kb * LANES + l, H - 1);
            float w[TK];
            [[unroll]] for (uint t = 0; t < TK; ++t) w[t] = PARAM(OFF_W3 + min(lane + LANES * t, K - 1) * H + k);
            [[unroll]] for (uint q = 0; q < TM; ++q) {
                float b = subgroupBroadcast(v[q], l);
                [[unroll]] for (uint t = 0; t < TK; ++t) y[q][t] += w[t] * b;
            }
        }
    }
    [[unroll]] for (uint q = 0; q < TM; ++q) {
        uint i = p0 + q;
        [[unroll]] for (uint t = 0; t < TK; ++t) {
            uint o = lane + LANES * t;
#if defined(PASS_SAVE)
            if (i < p.m && o < K) p.grads.v[3 * p.m * H + i * K + o] = p.gy.v[(p.first + i) * K + o] * out_derivative(y[q][t], o);
#else
            if (i < p.m && o < K) p.dst.v[i * K + o] = out_transform(y[q][t], o);
#endif
        }
    }
}
#endif
#elif defined(TEXEL_BWD)
// The bwd pass (below) on texels (CPU devices, where the texel forward applies): the params from
// texel slot 0, 4 per fetch at the same texel in every lane, and for d(points) the planes
// channel-last [3, R, R, C] from slot 1 (a tap's 4 channels per fetch), where the buffer-reference
// pass loads every weight in every lane one by one. The same additions in the same order, so the
// same bits; the scatter into d(planes) is unchanged.
layout(set = 0, binding = 1) uniform samplerBuffer texels[TEXEL_SLOTS];
const uint C4 = C / 4;
const uint H4 = H / 4;

// dst[k] = Σ_j W[j, k]·src[j] (j ascending) for the [H, H] matrix at `off` (a multiple of 4).
void back_t(uint off, float src[H], out float dst[H]) {
    [[unroll]] for (uint k = 0; k < H; ++k) dst[k] = 0.0;
    [[dont_unroll]] for (uint j = 0; j < H; ++j) {
        float s = src[j];
        [[unroll]] for (uint kb = 0; kb < H4; ++kb) {
            vec4 w = texelFetch(texels[0], int(off / 4 + j * H4 + kb));
            [[unroll]] for (uint u = 0; u < 4; ++u) dst[4 * kb + u] += w[u] * s;
        }
    }
}

void main() {
    uint i = linear_id(WG);
    if (i >= p.m) return;
    uint gi = p.first + i;
    uint off_a0 = p.m * F;
    // D2 = (W3ᵀ D3) ∘ [A2 > 0]
    float d[H];
    [[unroll]] for (uint k = 0; k < H; ++k) d[k] = 0.0;
    [[unroll]] for (uint o = 0; o < K; ++o) {
        float g = p.grads.v[3 * p.m * H + i * K + o];
        [[unroll]] for (uint kb = 0; kb < H4; ++kb) {
            vec4 w = texelFetch(texels[0], int((OFF_W3 + o * H) / 4 + kb));
            [[unroll]] for (uint u = 0; u < 4; ++u) d[4 * kb + u] += w[u] * g;
        }
    }
    [[unroll]] for (uint k = 0; k < H; ++k) {
        if (p.acts.v[off_a0 + (2 * p.m + i) * H + k] <= 0.0) d[k] = 0.0;
        p.grads.v[(2 * p.m + i) * H + k] = d[k];
    }
    // D1 = (W2ᵀ D2) ∘ [A1 > 0], D0 = (W1ᵀ D1) ∘ [A0 > 0]
    float e[H];
    back_t(OFF_W2, d, e);
    [[unroll]] for (uint k = 0; k < H; ++k) {
        if (p.acts.v[off_a0 + (p.m + i) * H + k] <= 0.0) e[k] = 0.0;
        p.grads.v[(p.m + i) * H + k] = e[k];
    }
    back_t(OFF_W1, e, d);
    [[unroll]] for (uint k = 0; k < H; ++k) {
        if (p.acts.v[off_a0 + i * H + k] <= 0.0) d[k] = 0.0;
        p.grads.v[i * H + k] = d[k];
    }
    bool want_planes = uint64_t(p.dplanes) != 0;
    bool want_points = uint64_t(p.dpoints) != 0 && p.grid_n == 0;
    if (!want_planes && !want_points) return;
    vec3 pt = point_of(gi);
    vec3 dpt = vec3(0.0);
    uint plane_size = p.res * p.res;
    U64Buf acc = U64Buf(uint64_t(p.dplanes));
    [[dont_unroll]] for (uint pl = 0; pl < 3; ++pl) {
        uvec4 o;
        vec4 w, wdx, wdy;
        taps(plane_coords(pt, pl), o, w, wdx, wdy);
        uvec4 t = (o + pl * plane_size) * C4; // the taps' first texels in the channel-last planes
        vec2 dg = vec2(0.0);
        [[dont_unroll]] for (uint cb = 0; cb < C4; ++cb) {
            // d(features) of 4 channels: Σ_j W0[j, col]·D0[j], j ascending.
            vec4 df = vec4(0.0);
            [[dont_unroll]] for (uint j = 0; j < H; ++j) df += texelFetch(texels[0], int(j * (F / 4) + pl * C4 + cb)) * d[j];
            vec4 f00 = vec4(0.0), f10 = vec4(0.0), f01 = vec4(0.0), f11 = vec4(0.0);
            if (want_points) {
                f00 = texelFetch(texels[1], int(t.x + cb));
                f10 = texelFetch(texels[1], int(t.y + cb));
                f01 = texelFetch(texels[1], int(t.z + cb));
                f11 = texelFetch(texels[1], int(t.w + cb));
            }
            [[unroll]] for (uint u = 0; u < 4; ++u) {
                uint base = (pl * C + 4 * cb + u) * plane_size;
                if (want_planes) {
                    if (w.x != 0.0) atomic_add_fixed(acc, base + o.x, w.x * df[u]);
                    if (w.y != 0.0) atomic_add_fixed(acc, base + o.y, w.y * df[u]);
                    if (w.z != 0.0) atomic_add_fixed(acc, base + o.z, w.z * df[u]);
                    if (w.w != 0.0) atomic_add_fixed(acc, base + o.w, w.w * df[u]);
                }
                if (want_points) {
                    float sx = wdx.x * f00[u] + wdx.y * f10[u] + wdx.z * f01[u] + wdx.w * f11[u];
                    float sy = wdy.x * f00[u] + wdy.y * f10[u] + wdy.z * f01[u] + wdy.w * f11[u];
                    dg += df[u] * vec2(sx, sy);
                }
            }
        }
        if (pl == 0) dpt.xy += dg;
        else if (pl == 1) dpt.xz += dg;
        else dpt.zy += dg;
    }
    if (want_points) {
        p.dpoints.v[3 * gi] = dpt.x;
        p.dpoints.v[3 * gi + 1] = dpt.y;
        p.dpoints.v[3 * gi + 2] = dpt.z;
    }
}
#else
void main() {
    uint i = linear_id(WG);
    if (i >= p.m) return;
    uint gi = p.first + i;
    uint off_a0 = p.m * F;
    // D2 = (W3ᵀ D3) ∘ [A2 > 0]
    float d[H];
    [[dont_unroll]] for (uint k = 0; k < H; ++k) d[k] = 0.0;
    [[dont_unroll]] for (uint o = 0; o < K; ++o) {
        float g = p.grads.v[3 * p.m * H + i * K + o];
        [[dont_unroll]] for (uint k = 0; k < H; ++k) d[k] += p.params.v[OFF_W3 + o * H + k] * g;
    }
    [[dont_unroll]] for (uint k = 0; k < H; ++k) {
        if (p.acts.v[off_a0 + (2 * p.m + i) * H + k] <= 0.0) d[k] = 0.0;
        p.grads.v[(2 * p.m + i) * H + k] = d[k];
    }
    // D1 = (W2ᵀ D2) ∘ [A1 > 0]
    float e[H];
    [[dont_unroll]] for (uint k = 0; k < H; ++k) e[k] = 0.0;
    [[dont_unroll]] for (uint j = 0; j < H; ++j) {
        [[dont_unroll]] for (uint k = 0; k < H; ++k) e[k] += p.params.v[OFF_W2 + j * H + k] * d[j];
    }
    [[dont_unroll]] for (uint k = 0; k < H; ++k) {
        if (p.acts.v[off_a0 + (p.m + i) * H + k] <= 0.0) e[k] = 0.0;
        p.grads.v[(p.m + i) * H + k] = e[k];
    }
    // D0 = (W1ᵀ D1) ∘ [A0 > 0]
    [[dont_unroll]] for (uint k = 0; k < H; ++k) d[k] = 0.0;
    [[dont_unroll]] for (uint j = 0; j < H; ++j) {
        [[dont_unroll]] for (uint k = 0; k < H; ++k) d[k] += p.params.v[OFF_W1 + j * H + k] * e[j];
    }
    [[dont_unroll]] for (uint k = 0; k < H; ++k) {
        if (p.acts.v[off_a0 + i * H + k] <= 0.0) d[k] = 0.0;
        p.grads.v[i * H + k] = d[k];
    }
    // d(features) = W0ᵀ D0, scattered to the planes through the taps; d(point) through the
    // taps' derivatives.
    bool want_planes = uint64_t(p.dplanes) != 0;
    bool want_points = uint64_t(p.dpoints) != 0 && p.grid_n == 0;
    if (!want_planes && !want_points) return;
    vec3 pt = point_of(gi);
    vec3 dpt = vec3(0.0);
    uint plane_size = p.res * p.res;
    [[dont_unroll]] for (uint pl = 0; pl < 3; ++pl) {
        uvec4 o;
        vec4 w, wdx, wdy;
        taps(plane_coords(pt, pl), o, w, wdx, wdy);
        vec2 dg = vec2(0.0);
        [[dont_unroll]] for (uint c = 0; c < C; ++c) {
            uint col = pl * C + c;
            float df = 0.0;
            [[dont_unroll]] for (uint j = 0; j < H; ++j) df += p.params.v[j * F + col] * d[j];
            uint base = col * plane_size;
            if (want_planes) {
#if defined(FIXED_ATOMICS)
                U64Buf acc = U64Buf(uint64_t(p.dplanes));
                if (w.x != 0.0) atomic_add_fixed(acc, base + o.x, w.x * df);
                if (w.y != 0.0) atomic_add_fixed(acc, base + o.y, w.y * df);
                if (w.z != 0.0) atomic_add_fixed(acc, base + o.z, w.z * df);
                if (w.w != 0.0) atomic_add_fixed(acc, base + o.w, w.w * df);
#else
                if (w.x != 0.0) atomic_add_f32(p.dplanes, base + o.x, w.x * df);
                if (w.y != 0.0) atomic_add_f32(p.dplanes, base + o.y, w.y * df);
                if (w.z != 0.0) atomic_add_f32(p.dplanes, base + o.z, w.z * df);
                if (w.w != 0.0) atomic_add_f32(p.dplanes, base + o.w, w.w * df);
#endif
            }
            if (want_points) dg += df * vec2(tap_sum(base, o, wdx), tap_sum(base, o, wdy));
        }
        if (pl == 0) dpt.xy += dg;
        else if (pl == 1) dpt.xz += dg;
        else dpt.zy += dg;
    }
    if (want_points) {
        p.dpoints.v[3 * gi] = dpt.x;
        p.dpoints.v[3 * gi + 1] = dpt.y;
        p.dpoints.v[3 * gi + 2] = dpt.z;
    }
}
#endif
