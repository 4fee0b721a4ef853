// Shared by every dimer kernel: buffer-reference types (all tensors travel as device addresses in
// the push-constant block, so no descriptor sets and no maxStorageBufferRange limit), element-type
// macros and index helpers.
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_scalar_block_layout : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require

layout(buffer_reference, std430, buffer_reference_align = 4) buffer F32Buf { float v[]; };
layout(buffer_reference, std430, buffer_reference_align = 16) buffer Vec4Buf { vec4 v[]; };
layout(buffer_reference, std430, buffer_reference_align = 4) buffer U32Buf { uint v[]; };

#if defined(T_F16)
#extension GL_EXT_shader_16bit_storage : require
#extension GL_EXT_shader_explicit_arithmetic_types_float16 : require
layout(buffer_reference, std430, buffer_reference_align = 2) buffer TBuf { float16_t v[]; };
#define LOAD_T(b, i) float((b).v[i])
#define STORE_T(b, i, x) (b).v[i] = float16_t(x)
#else
layout(buffer_reference, std430, buffer_reference_align = 4) buffer TBuf { float v[]; };
#define LOAD_T(b, i) ((b).v[i])
#define STORE_T(b, i, x) (b).v[i] = (x)
#endif

// A vec4 read as two 64-bit components: on llvmpipe every load costs the same per component
// whatever its width (each lane's access is a scalar loop), so this halves the load work there
// and changes nothing on real GPUs.
layout(buffer_reference, std430, buffer_reference_align = 16) buffer V64Buf { u64vec2 v[]; };
// The same trick for pairs of 32-bit elements (8-byte aligned): U64Buf(uint64_t(buf)).v[i / 2].
layout(buffer_reference, std430, buffer_reference_align = 8) buffer U64Buf { uint64_t v[]; };
vec4 load_vec4(Vec4Buf b, uint i) {
    u64vec2 x = V64Buf(uint64_t(b)).v[i];
    return vec4(uintBitsToFloat(uint(x.x)), uintBitsToFloat(uint(x.x >> 32)), uintBitsToFloat(uint(x.y)), uintBitsToFloat(uint(x.y >> 32)));
}

// Linear invocation index over a 2-D grid of work groups (x is capped at 65535 groups, so large
// 1-D problems spill into y). The host side is `gpu::grid_1d`. `wg` is the work-group size
// (pass the spec constant: lavapipe mis-evaluates gl_WorkGroupSize under local_size_x_id).
uint linear_id(uint wg) {
    uint group = gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x;
    return group * wg + gl_LocalInvocationID.x;
}
