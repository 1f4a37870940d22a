// Grouped cosine matching on Hopper warpgroup MMA (wgmma.mma_async, sm_90a), same contract as matching.cuh.
//
// Why: the mma.sync GEMM of matching.cuh reaches a third of the matmul ceiling; wgmma starts 64xBNx16 MMAs
// from shared memory asynchronously, so the next chunk's barrier and copies overlap the running MMAs.
//
// CTA = 2 warpgroups x 64 sources (kMatchBlockM = 128) x 256 destinations; the K loop walks the C = H*D
// channels in chunks of 64 (one 128-byte row per token: the 128-byte swizzle atom), gathered rows staged by
// cp.async into swizzled shared memory, STAGES buffers, prefetch distance STAGES - 2, one wgmma commit group
// per chunk with one group kept in flight. After the last chunk of a destination tile the accumulators
// (each warp holds its 16 sources x all BN destinations) are scaled by the inverse norms and folded into
// each source's running (max, argmax); the first MMA of the next tile overwrites them (scale-d = 0).
// Non-finite rows are handled as in matching.cuh (NaN inverse norms never beat the running best). The tile,
// 128 x 256 with 4 stages (192 KB, one CTA per SM), measured faster on H200 than 128 x 128 with 3 stages.
#pragma once

#include <climits>
#include <cmath>

#include "hopper.cuh"
#include "matching.cuh"

namespace spark3r {

template <int BN, int STAGES>
struct WgmmaMatchConfig {
  static_assert(BN == 256, "csrc/wgmma.cuh holds the m64n256 shared-memory wrapper only");
  static_assert(STAGES >= 3, "prefetch distance STAGES - 2 must be positive");
  static constexpr int kBM = 128;
  static constexpr int kThreads = 256;
  static constexpr int kBK = 64;  // channels per chunk: 128 bytes per row
  static constexpr int kABytes = kBM * 128;
  static constexpr int kBBytes = BN * 128;
  static constexpr int kStageBytes = kABytes + kBBytes;
  static constexpr size_t kSmemBytes = 1024 + static_cast<size_t>(STAGES) * kStageBytes;
};

template <typename T, int BN, int STAGES, int MIN_BLOCKS>
__global__ void __launch_bounds__(256, MIN_BLOCKS) cosine_match_wgmma_kernel(const MatchParams p) {
#if defined(__CUDA_ARCH_FEAT_SM90_ALL)
  using Cfg = WgmmaMatchConfig<BN, STAGES>;
  static_assert(Cfg::kBM == kMatchBlockM, "the host builds tiles of kMatchBlockM sources");
  constexpr int kRowsPerPass = Cfg::kThreads / 8;  // 8 chunks of 16 bytes per 128-byte row
  constexpr int kARows = Cfg::kBM / kRowsPerPass;
  constexpr int kBRows = BN / kRowsPerPass;
  constexpr int kNT = BN / 8;

  extern __shared__ __align__(16) unsigned char smem_raw[];
  const uint32_t raw_addr = smem_addr(smem_raw);
  const uint32_t base = raw_addr + ((1024 - (raw_addr & 1023)) & 1023);  // swizzle atoms on 1024 B

  const int tid = threadIdx.x;
  const int wg = tid / 128;
  const int warp_in_wg = (tid % 128) / 32;
  const int lane = tid % 32;
  const int b = blockIdx.y;
  const int64_t* tile = p.tiles + 4 * static_cast<int64_t>(blockIdx.x);
  const int64_t s_begin = tile[0], s_end = tile[1], d_begin = tile[2], d_end = tile[3];
  const int n_dst_g = static_cast<int>(d_end - d_begin);
  const int n_dt = (n_dst_g + BN - 1) / BN;
  const int num_k = (p.channels + Cfg::kBK - 1) / Cfg::kBK;
  const int total = n_dt * num_k;

  const T* xb = static_cast<const T*>(p.x) + b * p.sb;
  const int piece = tid % 8;
  const int lrow = tid / 8;

  RowGather<BN, Cfg::kBK, kRowsPerPass, kARows, kBRows> gather(p, s_begin, s_end, lrow);
  auto load = [&](int it, int stage) {
    gather.load(p, xb, it, stage, num_k, d_begin, d_end, piece, lrow,
                [&](int st, int r) { return base + st * Cfg::kStageBytes + sw128_offset(r, piece, Cfg::kBM); },
                [&](int st, int r) {
                  return base + st * Cfg::kStageBytes + Cfg::kABytes + sw128_offset(r, piece, BN);
                });
  };

#pragma unroll
  for (int s = 0; s < STAGES - 2; ++s) {
    if (s < total) load(s, s);
    cp_async_commit();
  }

  float acc[BN / 2];
#pragma unroll
  for (int i = 0; i < BN / 2; ++i) acc[i] = 0.f;
  float best_v[2] = {-INFINITY, -INFINITY};
  int best_i[2] = {INT_MAX, INT_MAX};
  float inv_a[2];
#pragma unroll
  for (int rh = 0; rh < 2; ++rh) {
    const int64_t s = s_begin + wg * 64 + warp_in_wg * 16 + lane / 4 + rh * 8;
    inv_a[rh] = s < s_end ? p.inv_src[b * p.n_src + s] : 0.f;
  }

  // One chunk: wait for its copies, barrier, refill the buffer of chunk it-2 (retired), start its MMAs.
  auto step = [&](int it, int kc) {
    cp_async_wait<STAGES - 3>();  // chunk `it` landed for this thread
    fence_proxy_async();
    __syncthreads();  // ... for every thread; every warpgroup retired chunk it-2, whose buffer is refilled here
    const int nxt = it + STAGES - 2;
    if (nxt < total) load(nxt, nxt % STAGES);
    cp_async_commit();
    const int stage = it % STAGES;
    const uint32_t a_stage = base + stage * Cfg::kStageBytes + wg * 64 * 128;
    const uint32_t b_stage = base + stage * Cfg::kStageBytes + Cfg::kABytes;
    wgmma_fence();
#pragma unroll
    for (int kk = 0; kk < Cfg::kBK / 16; ++kk) {
      WgmmaSS<BN, T>::run(acc, smem_desc_sw128(a_stage + kk * 32, 16, 1024), smem_desc_sw128(b_stage + kk * 32, 16, 1024),
                          (kc > 0 || kk > 0) ? 1 : 0);
    }
    wgmma_commit();
  };

  // The loops keep the same number of MMA groups in flight on every path into a loop header (0 before a
  // destination tile, 1 inside its channel loop); otherwise ptxas inserts full waits at the joins (C7517).
  int it = 0;
  for (int dt = 0; dt < n_dt; ++dt) {
    step(it++, 0);
    for (int kc = 1; kc < num_k; ++kc) {
      step(it++, kc);
      wgmma_wait<1>();  // chunk it-2 retired: its buffer may be refilled after the next barrier
    }
    wgmma_wait<0>();
    fence_operands(acc);
    // Epilogue of destination tile dt: columns ascending, strictly larger values replace the running best,
    // so ties keep the smallest destination inside each thread.
#pragma unroll
    for (int nt = 0; nt < kNT; ++nt) {
#pragma unroll
      for (int e = 0; e < 2; ++e) {
        const int j = dt * BN + nt * 8 + (lane % 4) * 2 + e;
        const bool valid = j < n_dst_g;
        const float inv_b = valid ? p.inv_dst[b * p.n_dst + d_begin + j] : 0.f;
#pragma unroll
        for (int rh = 0; rh < 2; ++rh) {
          // NaN when the source or the destination is non-finite: never greater than the running best.
          const float v = acc[nt * 4 + 2 * rh + e] * inv_a[rh] * inv_b;
          if (valid && v > best_v[rh]) {
            best_v[rh] = v;
            best_i[rh] = j;
          }
        }
      }
    }
  }
  cp_async_wait<0>();

  // ---- each source row lives in the 4 lanes of one warp: reduce there, lane 0 of the four writes
#pragma unroll
  for (int rh = 0; rh < 2; ++rh) {
    float v = best_v[rh];
    int i = best_i[rh];
#pragma unroll
    for (int off = 1; off <= 2; off *= 2) {
      const float ov = __shfl_xor_sync(0xffffffffu, v, off);
      const int oi = __shfl_xor_sync(0xffffffffu, i, off);
      better_of(v, i, ov, oi);
    }
    const int64_t s = s_begin + wg * 64 + warp_in_wg * 16 + lane / 4 + rh * 8;
    if (lane % 4 == 0 && s < s_end) {
      const bool found = i != INT_MAX;
      p.scores[b * p.n_src + s] = found ? v : -INFINITY;
      p.best[b * p.n_src + s] = found ? p.dst_index[d_begin + i] : -1;
    }
  }
#else
  // Built without sm_90a code: the host never launches this (sm90a_built() is false, or the device
  // is not compute capability 9.0).
  __trap();
#endif
}

template <typename T>
cudaError_t cosine_match_gemm_wgmma(const MatchParams& p, int batch, int64_t num_tiles, cudaStream_t stream) {
  constexpr int kBN = 256, kStages = 4, kMinBlocks = 1;
  using Cfg = WgmmaMatchConfig<kBN, kStages>;
  return launch_with_smem(cosine_match_wgmma_kernel<T, kBN, kStages, kMinBlocks>,
                          dim3(static_cast<unsigned>(num_tiles), batch), Cfg::kThreads, Cfg::kSmemBytes, stream, p);
}

}  // namespace spark3r
