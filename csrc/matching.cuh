// Grouped cosine matching (docs/spec.md, section 1) as a tensor-core GEMM with a running max / argmax epilogue.
//
// For each source of a group: the destination (of the same group) with the highest cosine similarity,
// ties to the smallest destination index. Sources and destinations are gathered rows of the metric
// (their token lists come from the shapes-only layout); channel c of token n is read at
// x[b, c / D, n, c % D] (a (B, H, N, D) query with heads concatenated; a (B, N, C) metric is H = 1, D = C).
//
// CTA tile = BM sources x BN destinations, K loop over channels in BK chunks (cp.async, STAGES deep);
// after the last chunk of a destination tile the fp32 dot products are scaled by the precomputed inverse
// norms and folded into each source's running (max, argmax). The similarity matrix never exists in memory.
//
// Non-finite rows: the norm pass (over every token, also giving the (B, N) `finite` mask) writes NaN as the
// inverse norm of a row holding a NaN or Inf. Every similarity it enters is then NaN, and the epilogue only
// takes a value that compares greater than the running best, which a NaN never does (IEEE comparisons; no
// fast-math): a non-finite destination is never chosen, and a non-finite source, or one whose destinations
// are all non-finite, keeps score -inf and best -1. A NaN in a row reaches only that row's (or column's) dot
// products, never another token's.
#pragma once

#include <climits>
#include <cmath>

#include "common.cuh"

namespace spark3r {

struct MatchParams {
  const void* x;
  int64_t sb, sh, sn;  // element strides of batch, head, token (a head's channels are contiguous)
  int head_dim;        // D (multiple of 8)
  int channels;        // C = H * D
  const int64_t* src_index;
  int64_t n_src;
  const int64_t* dst_index;
  int64_t n_dst;
  const int64_t* tiles;  // [num_tiles][4]: src_begin, src_end, dst_begin, dst_end (group of each source tile)
  const float* inv_src;  // (B, n_src) 1 / max(|x|, 1e-6), NaN for a non-finite row
  const float* inv_dst;  // (B, n_dst)
  float* scores;         // (B, n_src)
  int64_t* best;         // (B, n_src) destination token index, -1 when the group has no destination
};

// ---------------------------------------------------------------------------------------------- norms
// One warp per token n of [0, N): inv[b, n] = 1 / max(|x[b, n]|, 1e-6) (fp32 accumulation), finite[b, n]
// whether every channel is finite; a non-finite row gets inv = NaN. Every token, not only the listed sources
// and destinations, because `finite` is part of the op's result (the plan keeps such tokens unmerged).
template <typename T>
__global__ void inverse_norm_kernel(const void* x_, int64_t sb, int64_t sh, int64_t sn, int head_dim, int channels,
                                    int64_t num_tokens, float* inv, bool* finite) {
  const int lane = threadIdx.x % 32;
  const int64_t n = static_cast<int64_t>(blockIdx.x) * (blockDim.x / 32) + threadIdx.x / 32;
  const int b = blockIdx.y;
  if (n >= num_tokens) return;
  const T* base = static_cast<const T*>(x_) + b * sb + n * sn;
  float acc = 0.f;
  bool ok = true;
  for (int c = lane * 8; c < channels; c += 256) {
    const int h = c / head_dim;
    const uint4 raw = *reinterpret_cast<const uint4*>(base + h * sh + (c - h * head_dim));
    const T* e = reinterpret_cast<const T*>(&raw);
#pragma unroll
    for (int j = 0; j < 8; ++j) {
      const float f = to_float<T>(e[j]);
      ok = ok && fabsf(f) < INFINITY;  // false for NaN and +-Inf
      acc = fmaf(f, f, acc);
    }
  }
#pragma unroll
  for (int off = 16; off > 0; off /= 2) acc += __shfl_xor_sync(0xffffffffu, acc, off);
  ok = __all_sync(0xffffffffu, ok);
  if (lane == 0) {
    inv[b * num_tokens + n] = ok ? 1.f / fmaxf(sqrtf(acc), 1e-6f) : __int_as_float(0x7fc00000);  // quiet NaN
    finite[b * num_tokens + n] = ok;
  }
}

// The fp32 inverse norms and finite flags of every token ((B, N) each).
template <typename T>
cudaError_t inverse_norms(const MatchParams& p, int batch, int64_t num_tokens, float* inv, bool* finite,
                          cudaStream_t stream) {
  constexpr int kWarpsPerBlock = 8;
  if (num_tokens == 0 || batch == 0) return cudaSuccess;
  const dim3 grid((num_tokens + kWarpsPerBlock - 1) / kWarpsPerBlock, batch);
  inverse_norm_kernel<T><<<grid, kWarpsPerBlock * 32, 0, stream>>>(p.x, p.sb, p.sh, p.sn, p.head_dim, p.channels,
                                                                    num_tokens, inv, finite);
  return cudaGetLastError();
}

// ---------------------------------------------------------------------------------------------- GEMM
template <int BM, int BN, int WM, int WN, int BK, int STAGES>
struct MatchConfig {
  static constexpr int kThreads = WM * WN * 32;
  static constexpr int kWarpM = BM / WM;  // 64
  static constexpr int kWarpN = BN / WN;  // 64
  static constexpr int kMT = kWarpM / 16;
  static constexpr int kNT = kWarpN / 8;
  static constexpr int kStride = BK + 8;  // +16 B per row against bank conflicts
  static constexpr int kChunks = BK / 8;  // 16-byte pieces per row and chunk
  static constexpr int kAElems = BM * kStride;
  static constexpr int kBElems = BN * kStride;
  static constexpr size_t kPipeBytes = static_cast<size_t>(STAGES) * (kAElems + kBElems) * 2;
  static constexpr size_t kSmemBytes = kPipeBytes + static_cast<size_t>(WN) * BM * (sizeof(float) + sizeof(int));
};

// Element offsets of the metric rows a thread loads: rows index[first + i * step] for i < kRows, each
// times the token stride; a position at or past `end` gets offset 0 and ok = false (its loads zero-fill).
template <int kRows>
__device__ __forceinline__ void row_offsets(const int64_t* index, int64_t first, int64_t end, int step,
                                            int64_t stride, int64_t (&off)[kRows], bool (&ok)[kRows]) {
#pragma unroll
  for (int i = 0; i < kRows; ++i) {
    const int64_t n = first + static_cast<int64_t>(i) * step;
    ok[i] = n < end;
    off[i] = ok[i] ? index[n] * stride : 0;
  }
}

// The cp.async loader of both GEMM kernels (this one and matching_wgmma.cuh's). A thread copies the 16-byte
// piece `piece` of rows lrow + i * kRowsPerPass of each operand: kARows gathered source rows (fixed for the CTA)
// and kBRows destination rows of the current destination tile (their offsets recomputed when it changes).
// Channel c of a token sits at (c / D) * sh + c % D (heads concatenated); a row past its range or a piece past
// C zero-fills.
template <int BN, int BK, int kRowsPerPass, int kARows, int kBRows>
struct RowGather {
  int64_t a_off[kARows];
  bool a_ok[kARows];
  int64_t b_off[kBRows];
  bool b_ok[kBRows];
  int b_tile = -1;

  __device__ __forceinline__ RowGather(const MatchParams& p, int64_t s_begin, int64_t s_end, int lrow) {
    row_offsets(p.src_index, s_begin + lrow, s_end, kRowsPerPass, p.sn, a_off, a_ok);
  }

  // Chunk `it` (destination tile it / num_k, channels from (it % num_k) * BK) into pipeline stage `stage`:
  // a_dst(stage, r) / b_dst(stage, r) is the shared-memory address of row r's piece.
  template <typename T, typename DstA, typename DstB>
  __device__ __forceinline__ void load(const MatchParams& p, const T* xb, int it, int stage, int num_k,
                                       int64_t d_begin, int64_t d_end, int piece, int lrow, DstA a_dst, DstB b_dst) {
    const int dt = it / num_k;
    const int kc = it - dt * num_k;
    if (dt != b_tile) {
      b_tile = dt;
      const int64_t first = d_begin + static_cast<int64_t>(dt) * BN + lrow;
      row_offsets(p.dst_index, first, d_end, kRowsPerPass, p.sn, b_off, b_ok);
    }
    const int c = kc * BK + piece * 8;
    const bool c_ok = c < p.channels;
    const int h = c / p.head_dim;
    const int64_t c_off = c_ok ? h * p.sh + (c - h * p.head_dim) : 0;
#pragma unroll
    for (int i = 0; i < kARows; ++i) {
      const int r = lrow + i * kRowsPerPass;
      const bool ok = a_ok[i] && c_ok;
      cp_async_16(a_dst(stage, r), ok ? xb + a_off[i] + c_off : xb, ok);
    }
#pragma unroll
    for (int i = 0; i < kBRows; ++i) {
      const int r = lrow + i * kRowsPerPass;
      const bool ok = b_ok[i] && c_ok;
      cp_async_16(b_dst(stage, r), ok ? xb + b_off[i] + c_off : xb, ok);
    }
  }
};

__device__ __forceinline__ void better_of(float& v, int& i, float ov, int oi) {
  if (ov > v || (ov == v && oi < i)) {
    v = ov;
    i = oi;
  }
}

template <typename T, int BM, int BN, int WM, int WN, int BK, int STAGES>
__global__ void __launch_bounds__(WM* WN * 32) cosine_match_kernel(const MatchParams p) {
  using Cfg = MatchConfig<BM, BN, WM, WN, BK, STAGES>;
  constexpr int kThreads = Cfg::kThreads;
  constexpr int kStride = Cfg::kStride;
  constexpr int kChunks = Cfg::kChunks;
  constexpr int kMT = Cfg::kMT;
  constexpr int kNT = Cfg::kNT;
  constexpr int kRowsPerPass = kThreads / kChunks;
  constexpr int kARows = BM / kRowsPerPass;  // A rows loaded per thread
  constexpr int kBRows = BN / kRowsPerPass;
  static_assert(BM % kRowsPerPass == 0 && BN % kRowsPerPass == 0, "loader shape");
  static_assert(kNT % 2 == 0 && BK % 16 == 0, "fragment shape");
  static_assert(BM <= kThreads, "final reduction: one thread per source row");

  extern __shared__ __align__(16) unsigned char smem_raw[];
  T* s_a = reinterpret_cast<T*>(smem_raw);      // [STAGES][BM][kStride]
  T* s_b = s_a + STAGES * Cfg::kAElems;         // [STAGES][BN][kStride]
  float* s_red_v = reinterpret_cast<float*>(smem_raw + Cfg::kPipeBytes);  // [WN][BM]
  int* s_red_i = reinterpret_cast<int*>(s_red_v + WN * BM);               // [WN][BM]

  const int tid = threadIdx.x;
  const int warp = tid / 32;
  const int lane = tid % 32;
  const int wm = warp / WN;
  const int wn = warp % WN;
  const int b = blockIdx.y;
  const int64_t* tile = p.tiles + 4 * static_cast<int64_t>(blockIdx.x);
  const int64_t s_begin = tile[0], s_end = tile[1], d_begin = tile[2], d_end = tile[3];
  const int n_dst_g = static_cast<int>(d_end - d_begin);
  const int n_dt = (n_dst_g + BN - 1) / BN;
  const int num_k = (p.channels + BK - 1) / BK;
  const int total = n_dt * num_k;

  const T* xb = static_cast<const T*>(p.x) + b * p.sb;
  const int piece = tid % kChunks;
  const int lrow = tid / kChunks;

  RowGather<BN, BK, kRowsPerPass, kARows, kBRows> gather(p, s_begin, s_end, lrow);
  auto load = [&](int it, int stage) {
    gather.load(p, xb, it, stage, num_k, d_begin, d_end, piece, lrow,
                [&](int st, int r) { return smem_addr(s_a + st * Cfg::kAElems + r * kStride + piece * 8); },
                [&](int st, int r) { return smem_addr(s_b + st * Cfg::kBElems + r * kStride + piece * 8); });
  };

#pragma unroll
  for (int s = 0; s < STAGES - 1; ++s) {
    if (s < total) load(s, s);
    cp_async_commit();
  }

  float acc[kMT][kNT][4];
  zero_fill(acc);
  float best_v[kMT][2];
  int best_i[kMT][2];
  float inv_a[kMT][2];
#pragma unroll
  for (int mt = 0; mt < kMT; ++mt) {
#pragma unroll
    for (int rh = 0; rh < 2; ++rh) {
      best_v[mt][rh] = -INFINITY;
      best_i[mt][rh] = INT_MAX;
      const int64_t s = s_begin + wm * Cfg::kWarpM + mt * 16 + lane / 4 + rh * 8;
      inv_a[mt][rh] = s < s_end ? p.inv_src[b * p.n_src + s] : 0.f;
    }
  }

  for (int it = 0; it < total; ++it) {
    cp_async_wait<STAGES - 2>();
    __syncthreads();  // chunk `it` landed everywhere; every warp is done with the stage refilled below
    const int nxt = it + STAGES - 1;
    if (nxt < total) load(nxt, nxt % STAGES);
    cp_async_commit();

    const int stage = it % STAGES;
    const T* sa = s_a + stage * Cfg::kAElems;
    const T* sb = s_b + stage * Cfg::kBElems;
#pragma unroll
    for (int kk = 0; kk < BK / 16; ++kk) {
      uint32_t af[kMT][4];
#pragma unroll
      for (int mt = 0; mt < kMT; ++mt) {
        const int row = wm * Cfg::kWarpM + mt * 16 + (lane % 8) + ((lane / 8) % 2) * 8;
        const int col = kk * 16 + (lane / 16) * 8;
        ldmatrix_x4(af[mt], smem_addr(sa + row * kStride + col));
      }
#pragma unroll
      for (int np = 0; np < kNT / 2; ++np) {
        uint32_t bf[4];
        const int row = wn * Cfg::kWarpN + np * 16 + (lane % 8) + (lane / 16) * 8;
        const int col = kk * 16 + ((lane / 8) % 2) * 8;
        ldmatrix_x4(bf, smem_addr(sb + row * kStride + col));
#pragma unroll
        for (int mt = 0; mt < kMT; ++mt) {
          mma_16816<T>(acc[mt][2 * np], af[mt], bf[0], bf[1]);
          mma_16816<T>(acc[mt][2 * np + 1], af[mt], bf[2], bf[3]);
        }
      }
    }

    const int dt = it / num_k;
    if (it - dt * num_k == num_k - 1) {
      // Epilogue of destination tile dt: columns are visited in ascending order and only a strictly larger
      // value replaces the running best, so ties keep the smallest destination inside each thread.
#pragma unroll
      for (int nt = 0; nt < kNT; ++nt) {
#pragma unroll
        for (int e = 0; e < 2; ++e) {
          const int j = dt * BN + wn * Cfg::kWarpN + nt * 8 + (lane % 4) * 2 + e;
          const bool valid = j < n_dst_g;
          const float inv_b = valid ? p.inv_dst[b * p.n_dst + d_begin + j] : 0.f;
#pragma unroll
          for (int mt = 0; mt < kMT; ++mt) {
#pragma unroll
            for (int rh = 0; rh < 2; ++rh) {
              // NaN when the source or the destination is non-finite: never greater than the running best.
              const float v = acc[mt][nt][2 * rh + e] * inv_a[mt][rh] * inv_b;
              if (valid && v > best_v[mt][rh]) {
                best_v[mt][rh] = v;
                best_i[mt][rh] = j;
              }
            }
          }
        }
      }
      zero_fill(acc);
    }
  }
  cp_async_wait<0>();

  // ---- reduce the running bests: over the 4 lanes sharing a row, then over the WN warps sharing it
#pragma unroll
  for (int mt = 0; mt < kMT; ++mt) {
#pragma unroll
    for (int rh = 0; rh < 2; ++rh) {
      float v = best_v[mt][rh];
      int i = best_i[mt][rh];
#pragma unroll
      for (int off = 1; off <= 2; off *= 2) {
        const float ov = __shfl_xor_sync(0xffffffffu, v, off);
        const int oi = __shfl_xor_sync(0xffffffffu, i, off);
        better_of(v, i, ov, oi);
      }
      if (lane % 4 == 0) {
        const int row = wm * Cfg::kWarpM + mt * 16 + lane / 4 + rh * 8;
        s_red_v[wn * BM + row] = v;
        s_red_i[wn * BM + row] = i;
      }
    }
  }
  __syncthreads();
  if (tid < BM) {
    float v = s_red_v[tid];
    int i = s_red_i[tid];
#pragma unroll
    for (int w = 1; w < WN; ++w) better_of(v, i, s_red_v[w * BM + tid], s_red_i[w * BM + tid]);
    const int64_t s = s_begin + tid;
    if (s < s_end) {
      const bool found = i != INT_MAX;
      p.scores[b * p.n_src + s] = found ? v : -INFINITY;
      p.best[b * p.n_src + s] = found ? p.dst_index[d_begin + i] : -1;
    }
  }
}

// Sources per CTA (both GEMM kernels): the host builds the per-tile table with this many sources per tile.
inline constexpr int kMatchBlockM = 128;

// 128 sources x 256 destinations, 8 warps (64 x 64 each), BK = 32 channels, 4 cp.async stages: the fallback
// where the wgmma GEMM (matching_wgmma.cuh) cannot run. Inverse norms come first (see inverse_norms).
template <typename T>
cudaError_t cosine_match_gemm(const MatchParams& p, int batch, int64_t num_tiles, cudaStream_t stream) {
  constexpr int kBN = 256, kWM = 2, kWN = 4, kBK = 32, kStages = 4;
  using Cfg = MatchConfig<kMatchBlockM, kBN, kWM, kWN, kBK, kStages>;
  return launch_with_smem(cosine_match_kernel<T, kMatchBlockM, kBN, kWM, kWN, kBK, kStages>,
                          dim3(static_cast<unsigned>(num_tiles), batch), Cfg::kThreads, Cfg::kSmemBytes, stream, p);
}

}  // namespace spark3r
