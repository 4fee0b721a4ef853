// Uniform-buffer windows (set 0, binding 0, WINDOW_SLOTS of them, bound per dispatch by
// `Args::uniform`; each at most WINDOW_FLOATS floats, both in codes.glsl). Why: on llvmpipe a uniform-buffer load whose offset the
// compiler can prove subgroup-uniform is one scalar load plus a broadcast, and any other is one
// AVX2 gather, where a buffer-reference or storage-buffer load is a loop over the lanes with a
// branch per lane (Mesa's lp_bld_nir_soa.c).
#include "codes.glsl"
layout(set = 0, binding = 0, scalar) uniform Window { float v[WINDOW_FLOATS]; } win[WINDOW_SLOTS];
