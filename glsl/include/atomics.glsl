// Float atomic add into an F32Buf element. Native (GL_EXT_shader_atomic_float, which the
// including shader enables right after common.glsl) unless the variant defines CAS_ATOMICS, the
// compare-and-swap fallback for devices without shaderBufferFloat32AtomicAdd (the host picks
// the variant: Context::native_float_atomics). Either way the order of the additions is not
// fixed, so sums are not bit-identical from run to run.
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
#else
void atomic_add_f32(F32Buf b, uint i, float v) {
    atomicAdd(b.v[i], v);
}
#endif

#endif
