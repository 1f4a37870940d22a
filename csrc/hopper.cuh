// Hopper (sm_90a) helpers of the wgmma matching GEMM: warpgroup MMA fences and waits, the async-proxy fence,
// shared-memory matrix descriptors and the 128-byte swizzle they describe.
#pragma once

#include <cstdint>

#include "common.cuh"
#include "wgmma.cuh"

namespace spark3r {

// True when this translation unit carries sm_90a code (the JIT build and setup.py add -DSPARK3R_SM90A=1 with
// the compute_90a target): the wgmma GEMM is compiled in and runs on compute capability 9.0 devices only.
inline bool sm90a_built() {
#if defined(SPARK3R_SM90A)
  return true;
#else
  return false;
#endif
}

#if defined(__CUDA_ARCH_FEAT_SM90_ALL)
__device__ __forceinline__ void wgmma_fence() { asm volatile("wgmma.fence.sync.aligned;\n" ::: "memory"); }
__device__ __forceinline__ void wgmma_commit() { asm volatile("wgmma.commit_group.sync.aligned;\n" ::: "memory"); }
template <int N>
__device__ __forceinline__ void wgmma_wait() {
  asm volatile("wgmma.wait_group.sync.aligned %0;\n" ::"n"(N) : "memory");
}
// cp.async writes shared memory through the generic proxy, wgmma reads it through the async proxy.
__device__ __forceinline__ void fence_proxy_async() { asm volatile("fence.proxy.async.shared::cta;\n" ::: "memory"); }
// Keeps the compiler from moving accumulator reads/writes across the asynchronous MMA that owns them.
template <int N>
__device__ __forceinline__ void fence_operands(float (&x)[N]) {
#pragma unroll
  for (int i = 0; i < N; ++i) asm volatile("" : "+f"(x[i])::"memory");
}
#endif

// Shared-memory matrix descriptor, 128-byte swizzle: start address, leading and stride byte offsets (in 16-byte
// units, 14 bits each), swizzle mode 1 in bits 62-63. Tile bases are 1024-byte aligned (base offset 0).
__device__ __forceinline__ uint64_t smem_desc_sw128(uint32_t addr, uint32_t lead_bytes, uint32_t stride_bytes) {
  return static_cast<uint64_t>((addr & 0x3FFFF) >> 4) | (static_cast<uint64_t>((lead_bytes >> 4) & 0x3FFF) << 16) |
         (static_cast<uint64_t>((stride_bytes >> 4) & 0x3FFF) << 32) | (uint64_t{1} << 62);
}

// Byte offset of 16-byte chunk `chunk` of row `row` in a swizzled tile of `rows` rows: 64-column blocks of
// 128-byte rows, each block a stack of 1024-byte atoms of 8 rows.
__device__ __forceinline__ uint32_t sw128_offset(int row, int chunk, int rows) {
  return static_cast<uint32_t>((chunk >> 3) * rows * 128 + row * 128 + (((chunk & 7) ^ (row & 7)) << 4));
}

}  // namespace spark3r
