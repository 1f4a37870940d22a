// Frame-stride attention (docs/spec.md, sections 2 and 3), FlashAttention-2 style, mma.sync m16n8k16 (sm_80+, runs on sm_90).
//
// softmax(q k_kept^T * scale) v_kept where k_kept / v_kept are the frames f % r_kv == 0 of the full k, v.
// The kept rows are read in place: the kernel walks kept frames, and BLOCK_N-row tiles inside each frame;
// the tile at in-frame offset j0 of kept frame i is the contiguous physical block starting at row
// (i * r_kv) * P + j0. Rows past the frame end (j0 + r >= P) belong to a pruned frame (or lie past the
// tensor): cp.async zero-fills them by their in-frame index and never reads them, and their scores are
// replaced by -inf (a select, not an addition), so their probabilities are exactly 0 and multiply zero V
// rows: whatever a pruned frame holds, NaN and Inf included, cannot reach the output.
//
// One CTA = BM query rows of one (b, h); NWARPS warps each own BM / NWARPS rows (MT m16 tiles). Q stays
// in registers; K and V tiles are double-buffered in shared memory (rows padded by 16 bytes so that
// ldmatrix and cp.async are bank-conflict free). The logit scale multiplies the fp32 scores inside the
// exponent (fmaf(s, scale * log2(e), -max)); q is never rescaled in half precision.
#pragma once

#include <cmath>

#include "common.cuh"

namespace spark3r {

struct AttnParams {
  const void* q;
  const void* k;
  const void* v;
  void* o;
  // Element strides of the batch, head and token axes (the last axis is contiguous).
  int64_t q_sb, q_sh, q_sn;
  int64_t k_sb, k_sh, k_sn;
  int64_t v_sb, v_sh, v_sn;
  int64_t o_sb, o_sh, o_sn;
  int heads;
  int batch_heads;      // B * H (blockIdx.z * gridDim.y + blockIdx.y runs over it: no 65535 grid.y limit)
  int lq;               // query rows
  int tokens_per_frame; // P
  int kept_frames;      // ceil(S / r_kv)
  int r_kv;
  float scale_log2;     // |scale| * log2(e), at least 1e-30 (> 0, so that masked -inf scores stay -inf)
  bool negate_q;        // scale < 0: softmax(s * scale) == softmax((-s) * |scale|), sign flip is exact
};

// What both attention kernels (this one and attention_wgmma.cuh's) derive from the CTA's (b, h) = bh: the
// kept K/V tiles of BN rows (every kept frame cut into tiles_per_frame tiles) and the (b, h) slices of q, k, v, o.
template <typename T, int BN>
struct AttnHead {
  int P, tiles_per_frame, num_tiles;
  const T* q;
  const T* k;
  const T* v;
  T* o;

  __device__ __forceinline__ AttnHead(const AttnParams& p, int bh) {
    const int b = bh / p.heads;
    const int h = bh % p.heads;
    P = p.tokens_per_frame;
    tiles_per_frame = (P + BN - 1) / BN;
    num_tiles = p.kept_frames * tiles_per_frame;
    q = static_cast<const T*>(p.q) + b * p.q_sb + h * p.q_sh;
    k = static_cast<const T*>(p.k) + b * p.k_sb + h * p.k_sh;
    v = static_cast<const T*>(p.v) + b * p.v_sb + h * p.v_sh;
    o = static_cast<T*>(p.o) + b * p.o_sb + h * p.o_sh;
  }
};

template <typename T, int D, int BM, int BN, int NWARPS>
struct AttnConfig {
  static_assert(D % 16 == 0 && BN % 16 == 0, "head dim and BLOCK_N must be multiples of 16");
  static_assert(BM % (16 * NWARPS) == 0, "BLOCK_M must be a multiple of 16 * warps");
  static constexpr int kThreads = NWARPS * 32;
  static constexpr int kMT = BM / (16 * NWARPS);  // m16 tiles per warp
  static constexpr int kStride = D + 8;           // smem row stride (elements): +16 B against bank conflicts
  static constexpr int kChunks = D / 8;           // 16-byte chunks per row
  static constexpr int kQElems = BM * kStride;
  static constexpr int kKVElems = BN * kStride;
  static constexpr size_t kSmemBytes = static_cast<size_t>(kQElems + 4 * kKVElems) * sizeof(T);
};

// One cp.async group per K/V tile (K and V together), one barrier per tile.
template <typename T, int D, int BM, int BN, int NWARPS>
__global__ void __launch_bounds__(NWARPS * 32) frame_stride_attention_kernel(const AttnParams p) {
  using Cfg = AttnConfig<T, D, BM, BN, NWARPS>;
  constexpr int kMT = Cfg::kMT;
  constexpr int kStride = Cfg::kStride;
  constexpr int kChunks = Cfg::kChunks;
  constexpr int kNT = BN / 8;  // n8 tiles of scores per row block
  constexpr int kDT = D / 8;   // n8 tiles of the output
  constexpr float kNegInf = -INFINITY;

  extern __shared__ __align__(16) unsigned char smem_raw[];
  T* s_q = reinterpret_cast<T*>(smem_raw);
  T* s_k = s_q + Cfg::kQElems;       // [2][BN][kStride]
  T* s_v = s_k + 2 * Cfg::kKVElems;  // [2][BN][kStride]

  const int tid = threadIdx.x;
  const int warp = tid / 32;
  const int lane = tid % 32;
  const int m0 = blockIdx.x * BM;
  const int bh = blockIdx.z * gridDim.y + blockIdx.y;
  if (bh >= p.batch_heads) return;
  const AttnHead<T, BN> hd(p, bh);

  // ---- Q tile -> smem (rows past Lq zero-filled)
  static_assert((BM * kChunks) % Cfg::kThreads == 0 && (BN * kChunks) % Cfg::kThreads == 0, "tile / threads");
#pragma unroll
  for (int it = 0; it < BM * kChunks / Cfg::kThreads; ++it) {
    const int i = tid + it * Cfg::kThreads;
    const int r = i / kChunks, c = i % kChunks;
    const bool ok = m0 + r < p.lq;
    const T* src = hd.q + static_cast<int64_t>(ok ? m0 + r : 0) * p.q_sn + c * 8;
    cp_async_16(smem_addr(s_q + r * kStride + c * 8), src, ok);
  }

  // Rows j0 + r >= P belong to the next (pruned) frame or lie past the tensor: zero-filled, never read.
  auto load_tile = [&](int t, const T* src_base, int64_t sn, T* dst) {
    const int frame = t / hd.tiles_per_frame;
    const int j0 = (t - frame * hd.tiles_per_frame) * BN;
    const int64_t row0 = static_cast<int64_t>(frame) * p.r_kv * hd.P + j0;
#pragma unroll
    for (int it = 0; it < BN * kChunks / Cfg::kThreads; ++it) {
      const int i = tid + it * Cfg::kThreads;
      const int r = i / kChunks, c = i % kChunks;
      const bool ok = j0 + r < hd.P;
      const int64_t row = row0 + (ok ? r : 0);
      cp_async_16(smem_addr(dst + r * kStride + c * 8), src_base + row * sn + c * 8, ok);
    }
  };
  auto load_k = [&](int t, int stage) { load_tile(t, hd.k, p.k_sn, s_k + stage * Cfg::kKVElems); };
  auto load_v = [&](int t, int stage) { load_tile(t, hd.v, p.v_sn, s_v + stage * Cfg::kKVElems); };

  load_k(0, 0);
  load_v(0, 0);
  cp_async_commit();
  cp_async_wait<0>();
  __syncthreads();

  // ---- Q fragments (A operand, row-major), kept in registers for the whole KV loop
  uint32_t qf[kMT][D / 16][4];
#pragma unroll
  for (int mt = 0; mt < kMT; ++mt) {
#pragma unroll
    for (int kk = 0; kk < D / 16; ++kk) {
      const int row = (warp * kMT + mt) * 16 + (lane % 8) + ((lane / 8) % 2) * 8;
      const int col = kk * 16 + (lane / 16) * 8;
      ldmatrix_x4(qf[mt][kk], smem_addr(s_q + row * kStride + col));
      if (p.negate_q) {
#pragma unroll
        for (int e = 0; e < 4; ++e) qf[mt][kk][e] ^= 0x80008000u;
      }
    }
  }

  float acc_o[kMT][kDT][4];
  zero_fill(acc_o);
  float row_max[kMT][2];
  float row_sum[kMT][2];
#pragma unroll
  for (int mt = 0; mt < kMT; ++mt) {
    row_max[mt][0] = row_max[mt][1] = kNegInf;
    row_sum[mt][0] = row_sum[mt][1] = 0.f;
  }
  const float sl2 = p.scale_log2;

  for (int t = 0; t < hd.num_tiles; ++t) {
    const int stage = t & 1;
    if (t > 0) {
      cp_async_wait<0>();
      __syncthreads();  // tile t landed for every thread; every warp is done with stage (t+1)&1
    }
    if (t + 1 < hd.num_tiles) {
      load_k(t + 1, stage ^ 1);
      load_v(t + 1, stage ^ 1);
    }
    cp_async_commit();

    const T* sk = s_k + stage * Cfg::kKVElems;
    const T* sv = s_v + stage * Cfg::kKVElems;

    // ---- S = Q K^T
    float s[kMT][kNT][4];
    zero_fill(s);
#pragma unroll
    for (int kk = 0; kk < D / 16; ++kk) {
#pragma unroll
      for (int np = 0; np < kNT / 2; ++np) {
        uint32_t kf[4];
        const int key = np * 16 + (lane % 8) + (lane / 16) * 8;
        const int d = kk * 16 + ((lane / 8) % 2) * 8;
        ldmatrix_x4(kf, smem_addr(sk + key * kStride + d));
#pragma unroll
        for (int mt = 0; mt < kMT; ++mt) {
          mma_16816<T>(s[mt][2 * np], qf[mt][kk], kf[0], kf[1]);
          mma_16816<T>(s[mt][2 * np + 1], qf[mt][kk], kf[2], kf[3]);
        }
      }
    }

    // ---- rows past the frame end (only the last tile of each frame has any): the score is replaced by -inf,
    // so exp2 gives exactly 0 whatever the product held
    const int frame = t / hd.tiles_per_frame;
    const int j0 = (t - frame * hd.tiles_per_frame) * BN;
    const bool partial = j0 + BN > hd.P;
    if (partial) {
#pragma unroll
      for (int mt = 0; mt < kMT; ++mt) {
#pragma unroll
        for (int nt = 0; nt < kNT; ++nt) {
#pragma unroll
          for (int e = 0; e < 4; ++e) {
            const int col = nt * 8 + (lane % 4) * 2 + (e % 2);
            if (j0 + col >= hd.P) s[mt][nt][e] = kNegInf;
          }
        }
      }
    }

    // ---- online softmax (base 2); every row of every tile has at least one valid key, so maxima are finite
#pragma unroll
    for (int mt = 0; mt < kMT; ++mt) {
#pragma unroll
      for (int rh = 0; rh < 2; ++rh) {
        float mx = kNegInf;
#pragma unroll
        for (int nt = 0; nt < kNT; ++nt) mx = fmaxf(mx, fmaxf(s[mt][nt][2 * rh], s[mt][nt][2 * rh + 1]));
        mx = fmaxf(mx, __shfl_xor_sync(0xffffffffu, mx, 1));
        mx = fmaxf(mx, __shfl_xor_sync(0xffffffffu, mx, 2));
        const float m_new = fmaxf(row_max[mt][rh], mx * sl2);
        const float corr = fast_exp2(row_max[mt][rh] - m_new);
        row_max[mt][rh] = m_new;
        float sum = 0.f;
#pragma unroll
        for (int nt = 0; nt < kNT; ++nt) {
#pragma unroll
          for (int e = 0; e < 2; ++e) {
            // Masked keys hold -inf: exp2(-inf) = 0 since sl2 > 0 (the adapter keeps it positive).
            const float pe = fast_exp2(fmaf(s[mt][nt][2 * rh + e], sl2, -m_new));
            s[mt][nt][2 * rh + e] = pe;
            sum += pe;
          }
        }
        row_sum[mt][rh] = row_sum[mt][rh] * corr + sum;
#pragma unroll
        for (int nt = 0; nt < kDT; ++nt) {
          acc_o[mt][nt][2 * rh] *= corr;
          acc_o[mt][nt][2 * rh + 1] *= corr;
        }
      }
    }

    // ---- O += P V (P re-packed from the score accumulators: the m16n8 C layout is the A layout)
#pragma unroll
    for (int kk = 0; kk < BN / 16; ++kk) {
      uint32_t pa[kMT][4];
#pragma unroll
      for (int mt = 0; mt < kMT; ++mt) {
        pa[mt][0] = pack2<T>(s[mt][2 * kk][0], s[mt][2 * kk][1]);
        pa[mt][1] = pack2<T>(s[mt][2 * kk][2], s[mt][2 * kk][3]);
        pa[mt][2] = pack2<T>(s[mt][2 * kk + 1][0], s[mt][2 * kk + 1][1]);
        pa[mt][3] = pack2<T>(s[mt][2 * kk + 1][2], s[mt][2 * kk + 1][3]);
      }
#pragma unroll
      for (int dp = 0; dp < D / 16; ++dp) {
        uint32_t vf[4];
        const int key = kk * 16 + (lane % 8) + ((lane / 8) % 2) * 8;
        const int d = dp * 16 + (lane / 16) * 8;
        ldmatrix_x4_trans(vf, smem_addr(sv + key * kStride + d));
#pragma unroll
        for (int mt = 0; mt < kMT; ++mt) {
          mma_16816<T>(acc_o[mt][2 * dp], pa[mt], vf[0], vf[1]);
          mma_16816<T>(acc_o[mt][2 * dp + 1], pa[mt], vf[2], vf[3]);
        }
      }
    }
  }

  // ---- normalise and store
#pragma unroll
  for (int mt = 0; mt < kMT; ++mt) {
#pragma unroll
    for (int rh = 0; rh < 2; ++rh) {
      float l = row_sum[mt][rh];
      l += __shfl_xor_sync(0xffffffffu, l, 1);
      l += __shfl_xor_sync(0xffffffffu, l, 2);
      const float inv = 1.f / l;
      const int row = m0 + (warp * kMT + mt) * 16 + lane / 4 + rh * 8;
      if (row < p.lq) {
        T* dst = hd.o + static_cast<int64_t>(row) * p.o_sn + (lane % 4) * 2;
#pragma unroll
        for (int nt = 0; nt < kDT; ++nt) {
          *reinterpret_cast<uint32_t*>(dst + nt * 8) =
              pack2<T>(acc_o[mt][nt][2 * rh] * inv, acc_o[mt][nt][2 * rh + 1] * inv);
        }
      }
    }
  }
}

// B * H (> 0) goes on grid.y, and grid.z past 65535, so that consecutive CTAs share one (b, h)'s K/V in L2.
inline dim3 attention_grid(int row_tiles, int batch_heads) {
  const unsigned y = batch_heads < 65535 ? batch_heads : 65535;
  return dim3(static_cast<unsigned>(row_tiles), y, (static_cast<unsigned>(batch_heads) + y - 1) / y);
}

template <typename T, int D, int BM, int BN, int NWARPS>
cudaError_t launch_frame_stride_attention(const AttnParams& p, cudaStream_t stream) {
  using Cfg = AttnConfig<T, D, BM, BN, NWARPS>;
  return launch_with_smem(frame_stride_attention_kernel<T, D, BM, BN, NWARPS>,
                          attention_grid((p.lq + BM - 1) / BM, p.batch_heads), Cfg::kThreads, Cfg::kSmemBytes,
                          stream, p);
}

// The tile per head dim: 128 query rows x 64 keys; 4 warps at D = 32 / 64 (two CTAs per SM: at D = 64 this
// measured fastest against 64 x 64, 128 x 128 and 8-warp tiles on H100), 8 warps at D = 128 (the output
// accumulators of 32 rows x 128 columns per warp would not fit in registers).
template <typename T>
cudaError_t frame_stride_attention(const AttnParams& p, int head_dim, cudaStream_t stream) {
  switch (head_dim) {
    case 32:
      return launch_frame_stride_attention<T, 32, 128, 64, 4>(p, stream);
    case 64:
      return launch_frame_stride_attention<T, 64, 128, 64, 4>(p, stream);
    case 128:
      return launch_frame_stride_attention<T, 128, 128, 64, 8>(p, stream);
    default:
      return cudaErrorInvalidValue;
  }
}

}  // namespace spark3r
