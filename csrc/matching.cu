// Adapter: grouped cosine matching (kernels in matching.cuh). Checks arguments, allocates the fp32 inverse
// norms (two small (B, n) buffers) and dispatches on dtype.
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/util/Exception.h>

#include "matching.cuh"
#include "matching_wgmma.cuh"
#include "ops.h"

namespace spark3r {

namespace {

void check_index(const at::Tensor& t, const char* name) {
  check_cuda_tensor(t, "cosine_matches", name);
  TORCH_CHECK(t.scalar_type() == at::kLong && t.is_contiguous(), "spark3r_cuda.cosine_matches: ", name,
              " must be a contiguous int64 tensor");
}

}  // namespace

std::tuple<at::Tensor&, at::Tensor&> cosine_matches_out(const at::Tensor& metric, const at::Tensor& src_index,
                                                        const at::Tensor& dst_index, const at::Tensor& tiles,
                                                        int64_t variant, at::Tensor& scores, at::Tensor& best) {
  check_cuda_tensor(metric, "cosine_matches", "metric");
  const auto dtype = metric.scalar_type();
  TORCH_CHECK(dtype == at::kHalf || dtype == at::kBFloat16,
              "spark3r_cuda.cosine_matches runs float16 or bfloat16 metrics (tensor cores, fp32 accumulation); got ",
              dtype, ". Cast the metric or use backend='triton' / 'torch' for float32");
  TORCH_CHECK(metric.dim() == 3 || metric.dim() == 4,
              "spark3r_cuda.cosine_matches: metric must be (B, N, C) or (B, H, N, D), got ", metric.sizes());
  check_index(src_index, "src_index");
  check_index(dst_index, "dst_index");
  check_index(tiles, "tiles");
  TORCH_CHECK(src_index.dim() == 1 && dst_index.dim() == 1, "spark3r_cuda.cosine_matches: index lists must be 1-D");
  TORCH_CHECK(tiles.dim() == 2 && tiles.size(1) == 4, "spark3r_cuda.cosine_matches: tiles must be (T, 4), got ",
              tiles.sizes());
  const bool heads_first = metric.dim() == 4;
  const int64_t B = metric.size(0);
  const int64_t H = heads_first ? metric.size(1) : 1;
  const int64_t D = metric.size(-1);
  TORCH_CHECK(metric.stride(-1) == 1, "spark3r_cuda.cosine_matches: metric needs stride(-1) == 1");
  TORCH_CHECK(D % 8 == 0, "spark3r_cuda.cosine_matches: the last axis must be a multiple of 8 (16-byte loads), got ",
              D, "; the Python wrapper pads it");
  const int64_t sb = metric.stride(0);
  const int64_t sh = heads_first ? metric.stride(1) : 0;
  const int64_t sn = heads_first ? metric.stride(2) : metric.stride(1);
  TORCH_CHECK(reinterpret_cast<uintptr_t>(metric.data_ptr()) % 16 == 0 && sb % 8 == 0 && sh % 8 == 0 && sn % 8 == 0,
              "spark3r_cuda.cosine_matches: metric must be 16-byte aligned with strides multiple of 8 elements");
  TORCH_CHECK(B <= 65535, "spark3r_cuda.cosine_matches: batch must be <= 65535");
  TORCH_CHECK(H * D < (int64_t{1} << 31), "spark3r_cuda.cosine_matches: too many channels");
  const int64_t n_src = src_index.size(0), n_dst = dst_index.size(0);
  TORCH_CHECK(scores.scalar_type() == at::kFloat && scores.is_contiguous() && scores.dim() == 2 &&
                  scores.size(0) == B && scores.size(1) == n_src,
              "spark3r_cuda.cosine_matches: scores must be contiguous float32 (B, n_src)");
  TORCH_CHECK(best.scalar_type() == at::kLong && best.is_contiguous() && best.dim() == 2 && best.size(0) == B &&
                  best.size(1) == n_src,
              "spark3r_cuda.cosine_matches: best must be contiguous int64 (B, n_src)");
  check_cuda_tensor(scores, "cosine_matches", "scores");
  check_cuda_tensor(best, "cosine_matches", "best");
  if (B == 0 || n_src == 0) return {scores, best};
  TORCH_CHECK(tiles.size(0) <= 0x7fffffff, "spark3r_cuda.cosine_matches: too many tiles");
  TORCH_CHECK(variant >= 0 && variant < kMatchVariants + kWgmmaMatchVariants,
              "spark3r_cuda.cosine_matches: variant must be in [0, ", kMatchVariants + kWgmmaMatchVariants, "), got ",
              variant);
  const bool wgmma = variant >= kMatchVariants;
  if (wgmma) {
    check_wgmma_variant(wgmma_matching_built(), metric.get_device(), "cosine_matches", kMatchVariants,
                        kMatchVariants + kWgmmaMatchVariants - 1);
  }

  const c10::cuda::CUDAGuard guard(metric.device());
  at::Tensor inv_src = at::empty({B, n_src}, metric.options().dtype(at::kFloat));
  at::Tensor inv_dst = at::empty({B, n_dst}, metric.options().dtype(at::kFloat));
  MatchParams p{};
  p.x = metric.data_ptr();
  p.sb = sb, p.sh = sh, p.sn = sn;
  p.head_dim = static_cast<int>(D);
  p.channels = static_cast<int>(H * D);
  p.src_index = src_index.data_ptr<int64_t>();
  p.n_src = n_src;
  p.dst_index = dst_index.data_ptr<int64_t>();
  p.n_dst = n_dst;
  p.tiles = tiles.data_ptr<int64_t>();
  p.inv_src = inv_src.data_ptr<float>();
  p.inv_dst = inv_dst.data_ptr<float>();
  p.scores = scores.data_ptr<float>();
  p.best = best.data_ptr<int64_t>();
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream().stream();
  const int batch = static_cast<int>(B), var = static_cast<int>(variant);
  cudaError_t err;
  if (wgmma) {
    err = dtype == at::kHalf
              ? cosine_matches_wgmma<__half>(p, batch, tiles.size(0), var - kMatchVariants, stream)
              : cosine_matches_wgmma<__nv_bfloat16>(p, batch, tiles.size(0), var - kMatchVariants, stream);
  } else {
    err = dtype == at::kHalf ? cosine_matches<__half>(p, batch, tiles.size(0), var, stream)
                             : cosine_matches<__nv_bfloat16>(p, batch, tiles.size(0), var, stream);
  }
  TORCH_CHECK(err == cudaSuccess, "spark3r_cuda.cosine_matches: CUDA error: ", cudaGetErrorString(err));
  return {scores, best};
}

std::tuple<at::Tensor, at::Tensor> cosine_matches(const at::Tensor& metric, const at::Tensor& src_index,
                                                  const at::Tensor& dst_index, const at::Tensor& tiles,
                                                  int64_t variant) {
  const int64_t B = metric.size(0), n_src = src_index.size(0);
  at::Tensor scores = at::empty({B, n_src}, metric.options().dtype(at::kFloat));
  at::Tensor best = at::empty({B, n_src}, metric.options().dtype(at::kLong));
  cosine_matches_out(metric, src_index, dst_index, tiles, variant, scores, best);
  return {scores, best};
}

}  // namespace spark3r
