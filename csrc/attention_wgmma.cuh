// Frame-stride attention on Hopper warpgroup MMA (wgmma.mma_async, sm_90a), same contract as attention.cuh.
//
// Why a second kernel: mma.sync tops out near FlashAttention-2's ~300 TF/s on H100 at head dim 64; wgmma
// starts a 64xNx16 MMA per warpgroup asynchronously, so the tensor cores run while the same warps do the
// softmax bookkeeping of the previous instruction group.
//
// Layout: one CTA = NWG warpgroups x 64 query rows of one (b, h). Q fragments stay in registers (the wgmma
// A operand may come from registers, which also keeps the exact sign flip of negative scales); K and V tiles
// of BN kept rows are staged by cp.async into 128-byte-swizzled shared memory (the canonical wgmma layout:
// 16-byte chunk c of row r sits at chunk c ^ (r % 8) of its 128-byte row), read by wgmma through matrix
// descriptors: K K-major for S = Q K^T, V MN-major (transposed read) for O += P V. P goes from the S
// accumulators to A fragments in registers, never through shared memory. Rows past a kept frame's end are
// zero-filled by their in-frame index and their scores replaced by -inf (as in attention.cuh), so a pruned
// frame never reaches the output; the scale multiplies the fp32 scores inside the exponent.
//
// Pipeline (per tile t, two K/V buffers): wait for tile t, barrier, start the loads of tile t+1 into the
// other buffer (retired: every warpgroup waited for its MMAs of tile t-1 before the barrier), S(t) = Q K^T,
// softmax, O += P V(t). The loads run under the MMAs and the softmax; the warpgroups of a CTA interleave one's
// softmax with another's MMAs. Not waiting for P V(t) until S(t+1) would let one warpgroup overlap itself,
// but ptxas (CUDA 13.0) then serializes every wgmma (C7515): the loop-carried accumulators get register moves
// inside the open pipeline stage. The tile, 3 warpgroups x 64 query rows x 128 keys, measured fastest on H200
// against 2 warpgroups, 64-key tiles and key tiles split into two sub-tiles (softmax of one under the MMAs of
// the other).
#pragma once

#include <cmath>

#include "attention.cuh"
#include "common.cuh"
#include "hopper.cuh"

namespace spark3r {

template <int D, int BN, int NWG>
struct WgmmaAttnConfig {
  static_assert(D == 64 && BN == 128, "csrc/wgmma.cuh holds the m64n64 (P V) and m64n128 (scores) wrappers");
  static constexpr int kStages = 2;
  static constexpr int kBM = 64 * NWG;
  static constexpr int kThreads = 128 * NWG;
  static constexpr int kChunks = D / 8;               // 16-byte chunks per row
  static constexpr int kTileBytes = BN * D * 2;       // one K or V tile, swizzled, no padding
  static constexpr int kColBlockBytes = BN * 128;     // 64 columns of every row of a tile
  static constexpr int kQStride = D + 8;              // Q staging rows padded (ldmatrix, read once)
  static constexpr size_t kSmemBytes = 1024 + static_cast<size_t>(2 * kStages * kTileBytes) + kBM * kQStride * 2;
};

template <typename T, int D, int BN, int NWG>
__global__ void __launch_bounds__(NWG * 128, 1) frame_stride_attention_wgmma_kernel(const AttnParams p) {
#if defined(__CUDA_ARCH_FEAT_SM90_ALL)
  using Cfg = WgmmaAttnConfig<D, BN, NWG>;
  constexpr int kStages = Cfg::kStages;
  constexpr int kNT = BN / 8;  // n8 tiles of scores
  constexpr int kDT = D / 8;   // n8 tiles of the output
  constexpr float kNegInf = -INFINITY;

  extern __shared__ __align__(16) unsigned char smem_raw[];
  // Swizzle atoms must start on 1024-byte boundaries (the descriptors' base offset is 0).
  const uint32_t raw_addr = smem_addr(smem_raw);
  unsigned char* smem = smem_raw + ((1024 - (raw_addr & 1023)) & 1023);
  unsigned char* s_k = smem;                                // [kStages][tile]
  unsigned char* s_v = smem + kStages * Cfg::kTileBytes;    // [kStages][tile]
  T* s_q = reinterpret_cast<T*>(smem + 2 * kStages * Cfg::kTileBytes);
  const uint32_t k_addr = smem_addr(s_k);
  const uint32_t v_addr = smem_addr(s_v);

  const int tid = threadIdx.x;
  const int wg = tid / 128;
  const int warp_in_wg = (tid % 128) / 32;
  const int lane = tid % 32;
  const int m0 = blockIdx.x * Cfg::kBM;
  const int bh = blockIdx.z * gridDim.y + blockIdx.y;
  if (bh >= p.batch_heads) return;
  const AttnHead<T, BN> hd(p, bh);

  // 3 warpgroups (384 threads) do not divide the 16-byte chunks of a tile evenly: guarded round-robin loops.
  constexpr int kQCopies = Cfg::kBM * Cfg::kChunks, kTileCopies = BN * Cfg::kChunks;
#pragma unroll
  for (int it = 0; it < (kQCopies + Cfg::kThreads - 1) / Cfg::kThreads; ++it) {
    const int i = tid + it * Cfg::kThreads;
    if (kQCopies % Cfg::kThreads != 0 && i >= kQCopies) break;
    const int r = i / Cfg::kChunks, c = i % Cfg::kChunks;
    const bool ok = m0 + r < p.lq;
    cp_async_16(smem_addr(s_q + r * Cfg::kQStride + c * 8),
                hd.q + static_cast<int64_t>(ok ? m0 + r : 0) * p.q_sn + c * 8, ok);
  }

  // Rows j0 + r >= P belong to the next (pruned) frame or lie past the tensor: zero-filled, never read.
  auto load_tile = [&](int t, int stage) {
    const int frame = t / hd.tiles_per_frame;
    const int j0 = (t - frame * hd.tiles_per_frame) * BN;
    const int64_t row0 = static_cast<int64_t>(frame) * p.r_kv * hd.P + j0;
#pragma unroll
    for (int it = 0; it < (kTileCopies + Cfg::kThreads - 1) / Cfg::kThreads; ++it) {
      const int i = tid + it * Cfg::kThreads;
      if (kTileCopies % Cfg::kThreads != 0 && i >= kTileCopies) break;
      const int r = i / Cfg::kChunks, c = i % Cfg::kChunks;
      const bool ok = j0 + r < hd.P;
      const int64_t row = row0 + (ok ? r : 0);
      const uint32_t off = stage * Cfg::kTileBytes + sw128_offset(r, c, BN);
      cp_async_16(k_addr + off, hd.k + row * p.k_sn + c * 8, ok);
      cp_async_16(v_addr + off, hd.v + row * p.v_sn + c * 8, ok);
    }
  };

  load_tile(0, 0);
  cp_async_commit();  // group: Q + tile 0
  cp_async_wait<0>();
  __syncthreads();

  // Q fragments of this warp's 16 rows (the A layout of wgmma per warp equals mma.sync m16n8k16's).
  uint32_t qf[D / 16][4];
#pragma unroll
  for (int kk = 0; kk < D / 16; ++kk) {
    const int row = wg * 64 + warp_in_wg * 16 + (lane % 8) + ((lane / 8) % 2) * 8;
    const int col = kk * 16 + (lane / 16) * 8;
    ldmatrix_x4(qf[kk], smem_addr(s_q + row * Cfg::kQStride + col));
    if (p.negate_q) {
#pragma unroll
      for (int e = 0; e < 4; ++e) qf[kk][e] ^= 0x80008000u;
    }
  }

  float acc_o[kDT * 4];
#pragma unroll
  for (int i = 0; i < kDT * 4; ++i) acc_o[i] = 0.f;
  float s[kNT * 4];  // scores, then probabilities
#pragma unroll
  for (int i = 0; i < kNT * 4; ++i) s[i] = 0.f;
  float row_max[2] = {kNegInf, kNegInf};
  float row_sum[2] = {0.f, 0.f};
  const float sl2 = p.scale_log2;
  uint32_t pa[BN / 16][4];

  for (int t = 0; t < hd.num_tiles; ++t) {
    const int stage = t % kStages;
    if (t > 0) cp_async_wait<0>();  // tile t (requested last iteration) landed for this thread
    fence_proxy_async();
    __syncthreads();  // ... for every thread; every warpgroup retired its MMAs of tile t-1 (see header)
    if (t + 1 < hd.num_tiles) load_tile(t + 1, (t + 1) % kStages);
    cp_async_commit();
    __syncwarp();  // the 3-warpgroup copy loop exits unevenly; .aligned wgmma needs the warp converged

    // ---- S = Q K^T: B = K^T, K-major (rows of K are keys, head dim contiguous), 16 head-dim columns each
    const uint32_t k_stage = k_addr + stage * Cfg::kTileBytes;
    wgmma_fence();
#pragma unroll
    for (int kk = 0; kk < D / 16; ++kk) {
      const uint32_t addr = k_stage + (kk / 4) * Cfg::kColBlockBytes + (kk % 4) * 32;
      WgmmaRS<BN, T>::template run<0>(s, qf[kk], smem_desc_sw128(addr, 16, 1024), kk > 0 ? 1 : 0);
    }
    wgmma_commit();
    wgmma_wait<0>();
    fence_operands(s);

    // ---- rows past the frame end: the score is replaced by -inf (a select), so exp2 gives exactly 0
    const int frame = t / hd.tiles_per_frame;
    const int j0 = (t - frame * hd.tiles_per_frame) * BN;
    if (j0 + BN > hd.P) {
#pragma unroll
      for (int nt = 0; nt < kNT; ++nt) {
#pragma unroll
        for (int e = 0; e < 4; ++e) {
          const int col = nt * 8 + (lane % 4) * 2 + (e % 2);
          if (j0 + col >= hd.P) s[nt * 4 + e] = kNegInf;
        }
      }
    }

    // ---- online softmax (base 2). Every tile holds an in-frame key, so the running maxima are finite.
    float corr[2];
#pragma unroll
    for (int rh = 0; rh < 2; ++rh) {
      float mx = kNegInf;
#pragma unroll
      for (int nt = 0; nt < kNT; ++nt) mx = fmaxf(mx, fmaxf(s[nt * 4 + 2 * rh], s[nt * 4 + 2 * rh + 1]));
      mx = fmaxf(mx, __shfl_xor_sync(0xffffffffu, mx, 1));
      mx = fmaxf(mx, __shfl_xor_sync(0xffffffffu, mx, 2));
      const float m_new = fmaxf(row_max[rh], mx * sl2);
      corr[rh] = fast_exp2(row_max[rh] - m_new);
      row_max[rh] = m_new;
      float sum = 0.f;
#pragma unroll
      for (int nt = 0; nt < kNT; ++nt) {
#pragma unroll
        for (int e = 0; e < 2; ++e) {
          // Masked keys hold -inf: exp2(-inf) = 0 since sl2 > 0 (the adapter keeps it positive).
          const float pe = fast_exp2(fmaf(s[nt * 4 + 2 * rh + e], sl2, -m_new));
          s[nt * 4 + 2 * rh + e] = pe;
          sum += pe;
        }
      }
      row_sum[rh] = row_sum[rh] * corr[rh] + sum;
    }
#pragma unroll
    for (int kk = 0; kk < BN / 16; ++kk) {
      pa[kk][0] = pack2<T>(s[(2 * kk) * 4 + 0], s[(2 * kk) * 4 + 1]);
      pa[kk][1] = pack2<T>(s[(2 * kk) * 4 + 2], s[(2 * kk) * 4 + 3]);
      pa[kk][2] = pack2<T>(s[(2 * kk + 1) * 4 + 0], s[(2 * kk + 1) * 4 + 1]);
      pa[kk][3] = pack2<T>(s[(2 * kk + 1) * 4 + 2], s[(2 * kk + 1) * 4 + 3]);
    }
    fence_operands(acc_o);
#pragma unroll
    for (int rh = 0; rh < 2; ++rh) {
#pragma unroll
      for (int nt = 0; nt < kDT; ++nt) {
        acc_o[nt * 4 + 2 * rh] *= corr[rh];
        acc_o[nt * 4 + 2 * rh + 1] *= corr[rh];
      }
    }

    // ---- O += P V: B = V, MN-major (head dim contiguous) read transposed; 16 keys (2 swizzle atoms) each
    const uint32_t v_stage = v_addr + stage * Cfg::kTileBytes;
    wgmma_fence();
#pragma unroll
    for (int kk = 0; kk < BN / 16; ++kk) {
      const uint32_t addr = v_stage + kk * 16 * 128;
      WgmmaRS<D, T>::template run<1>(acc_o, pa[kk], smem_desc_sw128(addr, Cfg::kColBlockBytes, 1024), 1);
    }
    wgmma_commit();
    wgmma_wait<0>();
    fence_operands(acc_o);
  }

  // ---- normalise and store
#pragma unroll
  for (int rh = 0; rh < 2; ++rh) {
    float l = row_sum[rh];
    l += __shfl_xor_sync(0xffffffffu, l, 1);
    l += __shfl_xor_sync(0xffffffffu, l, 2);
    const float inv = 1.f / l;
    const int row = m0 + wg * 64 + warp_in_wg * 16 + lane / 4 + rh * 8;
    if (row < p.lq) {
      T* dst = hd.o + static_cast<int64_t>(row) * p.o_sn + (lane % 4) * 2;
#pragma unroll
      for (int nt = 0; nt < kDT; ++nt) {
        *reinterpret_cast<uint32_t*>(dst + nt * 8) = pack2<T>(acc_o[nt * 4 + 2 * rh] * inv, acc_o[nt * 4 + 2 * rh + 1] * inv);
      }
    }
  }
#else
  // Built without sm_90a code: the host never launches this (sm90a_built() is false, or the device
  // is not compute capability 9.0).
  __trap();
#endif
}

// Head dim 64 only (VGGT's; the only one measured on wgmma): other head dims run the mma.sync kernel of
// attention.cuh on every arch.
template <typename T>
cudaError_t frame_stride_attention_wgmma(const AttnParams& p, cudaStream_t stream) {
  constexpr int kD = 64, kBN = 128, kNWG = 3;
  using Cfg = WgmmaAttnConfig<kD, kBN, kNWG>;
  return launch_with_smem(frame_stride_attention_wgmma_kernel<T, kD, kBN, kNWG>,
                          attention_grid((p.lq + Cfg::kBM - 1) / Cfg::kBM, p.batch_heads), Cfg::kThreads,
                          Cfg::kSmemBytes, stream, p);
}

}  // namespace spark3r
