// Uniform-buffer windows (set 0, binding 0, WINDOW_SLOTS of them, bound per dispatch by
// `Args::uniform`; each at most 64 KiB). Why: on llvmpipe a uniform-buffer load whose offset the
// compiler can prove subgroup-uniform is one scalar load plus a broadcast, and any other is one
// AVX2 gather, where a buffer-reference or storage-buffer load is a loop over the lanes with a
// branch per lane (Mesa's lp_bld_nir_soa.c). Must match gpu::UNIFORM_SLOTS.
#define WINDOW_SLOTS 8
#define WINDOW_FLOATS 16384
layout(set = 0, binding = 0, scalar) uniform Window { float v[WINDOW_FLOATS]; } win[WINDOW_SLOTS];
