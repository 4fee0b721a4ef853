// Atomic scatter-adds.
// * atomic_add_f32: float add into an F32Buf element, native in variants defining
//   NATIVE_FLOAT_ATOMICS (GL_EXT_shader_atomic_float, which the including shader enables right
//   after common.glsl), compare-and-swap in variants defining CAS_ATOMICS (devices without
//   shaderBufferFloat32AtomicAdd; host: Context::native_float_atomics). The order of the
//   additions is not fixed, so sums are not bit-identical from run to run.
// * atomic_add_fixed (variants defining FIXED_ATOMICS; the includer enables
//   GL_EXT_shader_atomic_int64): adds round(v·2^32) into a 64-bit integer accumulator. Integer
//   addition is associative, so the sum is the same whatever the order: deterministic. Each
//   contribution is rounded to 2^-32 (2.3e-10) and the sum must stay within ±2^31; fixed_to_f32
//   reads the result back as a float (host: Context::deterministic_scatter).
#ifndef DIMER_ATOMICS_GLSL
#define DIMER_ATOMICS_GLSL

#if defined(CAS_ATOMICS)
void atomic_add_f32(F32Buf b, uint i, float v) {
    U32Buf u = U32Buf(uint64_t(b));
    uint old = u.v[i];
    for (;;) {
        uint prev = atomicCompSwap(u.v[i], old, floatBitsToUint(uintBitsToFloat(old) + v));
        if (prev == old) break;
        old = prev;
    }
}
#elif defined(NATIVE_FLOAT_ATOMICS)
void atomic_add_f32(F32Buf b, uint i, float v) {
    atomicAdd(b.v[i], v);
}
#endif

#if defined(FIXED_ATOMICS)
const float FIXED_SCALE = 4294967296.0; // 2^32

void atomic_add_fixed(U64Buf acc, uint i, float v) {
    atomicAdd(acc.v[i], uint64_t(int64_t(round(v * FIXED_SCALE))));
}
#endif

// scatter_add(acc, i, v): whichever of the above the variant defines (FIXED_ATOMICS: acc is a
// u64 fixed-point buffer; else an f32 buffer). The host side is `ops::scatter::ScatterAcc`.
#if defined(FIXED_ATOMICS)
void scatter_add(uint64_t acc, uint i, float v) {
    if (v != 0.0) atomic_add_fixed(U64Buf(acc), i, v);
}
#elif defined(CAS_ATOMICS) || defined(NATIVE_FLOAT_ATOMICS)
void scatter_add(uint64_t acc, uint i, float v) {
    if (v != 0.0) atomic_add_f32(F32Buf(acc), i, v);
}
#endif

float fixed_to_f32(uint64_t x) {
    return float(int64_t(x)) * (1.0 / 4294967296.0); // the scale is a power of two: exact
}

#endif
