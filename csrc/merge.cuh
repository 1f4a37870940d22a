// Merge (segment mean of each row's member tokens) and unmerge (gather rows back to tokens), docs/spec.md, section 1.
//
// Both are bandwidth-bound copies: one thread moves VEC contiguous elements (16 bytes when the head dim and
// strides allow it) of one (b, h, row) and the flat index runs fastest over the head dim, so a warp reads
// whole token rows. Merge sums the members of a row in their CSR order (ascending token index) in fp32:
// the result is deterministic, with no atomics. A row with no members is written as 0: num_rows is the maximum
// over the batch, and an element has more rows than another when its non-finite tokens keep rows of their own.
#pragma once

#include "common.cuh"

namespace spark3r {

struct MergeParams {
  const void* x;  // (B, H, N, D) with element strides below (last axis contiguous)
  int64_t x_sb, x_sh, x_sn;
  void* out;  // (B, H, R, D) contiguous
  const int64_t* members;  // (B, N) token indices sorted by row
  const int64_t* offsets;  // (B, R + 1) CSR offsets into members
  int heads;
  int64_t num_tokens;  // N
  int64_t num_rows;    // R
  int head_dim;        // D
};

struct UnmergeParams {
  const void* y;  // (B, H, R, D) with element strides below
  int64_t y_sb, y_sh, y_sn;
  void* out;  // (B, H, N, D) contiguous
  const int64_t* token_to_row;  // (B, N)
  int heads;
  int64_t num_tokens;
  int64_t num_rows;
  int head_dim;
};

template <typename T, int VEC>
struct alignas(sizeof(T) * VEC) Vec {
  T v[VEC];
};

// Grid: x runs (grid-stride) over row * (D / VEC) of one (b, h), y (grid-stride) over b * H + h, so the
// per-thread index math is one 32-bit division.
template <typename T, int VEC>
__global__ void merge_kernel(const MergeParams p, int batch_heads) {
  const int dv = p.head_dim / VEC;
  const int inner = static_cast<int>(p.num_rows) * dv;
  for (int bh = blockIdx.y; bh < batch_heads; bh += gridDim.y) {
    const int64_t b = bh / p.heads, h = bh % p.heads;
    const int64_t* offsets = p.offsets + b * (p.num_rows + 1);
    const int64_t* members = p.members + b * p.num_tokens;
    const T* xb = static_cast<const T*>(p.x) + b * p.x_sb + h * p.x_sh;
    T* ob = static_cast<T*>(p.out) + static_cast<int64_t>(bh) * inner * VEC;
    for (int i = blockIdx.x * blockDim.x + threadIdx.x; i < inner; i += gridDim.x * blockDim.x) {
      const int r = i / dv, c = i - r * dv;
      const int64_t begin = offsets[r], end = offsets[r + 1];
      float acc[VEC];
#pragma unroll
      for (int e = 0; e < VEC; ++e) acc[e] = 0.f;
      for (int64_t m = begin; m < end; ++m) {
        const Vec<T, VEC> val = *reinterpret_cast<const Vec<T, VEC>*>(xb + members[m] * p.x_sn + c * VEC);
#pragma unroll
        for (int e = 0; e < VEC; ++e) acc[e] += to_float<T>(val.v[e]);
      }
      // A row without members (trailing rows of a shorter batch element) is written as 0, not 0/0.
      const float inv = end > begin ? 1.f / static_cast<float>(end - begin) : 0.f;
      Vec<T, VEC> res;
#pragma unroll
      for (int e = 0; e < VEC; ++e) res.v[e] = from_float<T>(acc[e] * inv);
      *reinterpret_cast<Vec<T, VEC>*>(ob + static_cast<int64_t>(i) * VEC) = res;
    }
  }
}

template <typename T, int VEC>
__global__ void unmerge_kernel(const UnmergeParams p, int batch_heads) {
  const int dv = p.head_dim / VEC;
  const int inner = static_cast<int>(p.num_tokens) * dv;
  for (int bh = blockIdx.y; bh < batch_heads; bh += gridDim.y) {
    const int64_t b = bh / p.heads, h = bh % p.heads;
    const int64_t* t2r = p.token_to_row + b * p.num_tokens;
    const T* yb = static_cast<const T*>(p.y) + b * p.y_sb + h * p.y_sh;
    T* ob = static_cast<T*>(p.out) + static_cast<int64_t>(bh) * inner * VEC;
    for (int i = blockIdx.x * blockDim.x + threadIdx.x; i < inner; i += gridDim.x * blockDim.x) {
      const int n = i / dv, c = i - n * dv;
      const Vec<T, VEC> val = *reinterpret_cast<const Vec<T, VEC>*>(yb + t2r[n] * p.y_sn + c * VEC);
      *reinterpret_cast<Vec<T, VEC>*>(ob + static_cast<int64_t>(i) * VEC) = val;
    }
  }
}

inline dim3 grid_for(int64_t inner, int batch_heads, int threads, int sm_count) {
  const int64_t want = (inner + threads - 1) / threads;
  // Enough CTAs to fill the chip ~8 times over; the grid-stride loops cover the rest.
  const int64_t cap_x = (static_cast<int64_t>(sm_count) * 8 + batch_heads - 1) / batch_heads;
  const int64_t x = want < cap_x ? want : (cap_x > 0 ? cap_x : 1);
  const int y = batch_heads < 65535 ? batch_heads : 65535;
  return dim3(static_cast<unsigned>(x > 0 ? x : 1), static_cast<unsigned>(y));
}

// `vec` is 16 / sizeof(T) when head_dim, the strides and the pointers allow 16-byte accesses, else 1.
// The caller guarantees rows * D and tokens * D fit in int32 (checked by the adapter).
template <typename T>
cudaError_t merge_rows(const MergeParams& p, int batch, int vec, int sm_count, cudaStream_t stream) {
  constexpr int kThreads = 256;
  constexpr int kWide = 16 / sizeof(T);
  const int batch_heads = batch * p.heads;
  const int64_t inner = p.num_rows * (p.head_dim / vec);
  if (inner == 0 || batch_heads == 0) return cudaSuccess;
  const dim3 grid = grid_for(inner, batch_heads, kThreads, sm_count);
  if (vec == kWide) {
    merge_kernel<T, kWide><<<grid, kThreads, 0, stream>>>(p, batch_heads);
  } else {
    merge_kernel<T, 1><<<grid, kThreads, 0, stream>>>(p, batch_heads);
  }
  return cudaGetLastError();
}

template <typename T>
cudaError_t unmerge_rows(const UnmergeParams& p, int batch, int vec, int sm_count, cudaStream_t stream) {
  constexpr int kThreads = 256;
  constexpr int kWide = 16 / sizeof(T);
  const int batch_heads = batch * p.heads;
  const int64_t inner = p.num_tokens * (p.head_dim / vec);
  if (inner == 0 || batch_heads == 0) return cudaSuccess;
  const dim3 grid = grid_for(inner, batch_heads, kThreads, sm_count);
  if (vec == kWide) {
    unmerge_kernel<T, kWide><<<grid, kThreads, 0, stream>>>(p, batch_heads);
  } else {
    unmerge_kernel<T, 1><<<grid, kThreads, 0, stream>>>(p, batch_heads);
  }
  return cudaGetLastError();
}

}  // namespace spark3r
