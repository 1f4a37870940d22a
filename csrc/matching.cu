// Adapter: grouped cosine matching (kernels in matching.cuh and matching_wgmma.cuh). Checks what keeps the
// kernels inside their tensors, runs the norm pass over every token (inverse norms, finite flags), gathers the
// sources' and destinations' inverse norms, and picks the GEMM: wgmma on an sm_90a build and a compute
// capability 9.0 device, mma.sync elsewhere.
#include <ATen/ops/empty.h>
#include <ATen/ops/index_select.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/util/Exception.h>

#include <climits>

#include "matching.cuh"
#include "matching_wgmma.cuh"
#include "ops.h"

namespace spark3r {

namespace {

void check_index(const at::Tensor& t, const char* name, int dim) {
  check_cuda_tensor(t, "cosine_matches", name);
  TORCH_CHECK(t.scalar_type() == at::kLong && t.is_contiguous() && t.dim() == dim, "spark3r_cuda.cosine_matches: ",
              name, " must be a contiguous ", dim, "-D int64 tensor, got ", t.scalar_type(), " ", t.sizes());
}

void check_result(const at::Tensor& t, const char* name, at::ScalarType dtype, int64_t rows, int64_t cols) {
  check_cuda_tensor(t, "cosine_matches", name);
  TORCH_CHECK(t.scalar_type() == dtype && t.is_contiguous() && t.dim() == 2 && t.size(0) == rows && t.size(1) == cols,
              "spark3r_cuda.cosine_matches: ", name, " must be contiguous ", dtype, " (", rows, ", ", cols, "), got ",
              t.scalar_type(), " ", t.sizes());
}

int64_t num_tokens_of(const at::Tensor& metric) { return metric.size(-2); }

void matches_into(const at::Tensor& metric, const at::Tensor& src_index, const at::Tensor& dst_index,
                  const at::Tensor& tiles, const at::Tensor& scores, const at::Tensor& best, const at::Tensor& finite,
                  bool allow_wgmma) {
  check_cuda_tensor(metric, "cosine_matches", "metric");
  const auto dtype = metric.scalar_type();
  TORCH_CHECK(dtype == at::kHalf || dtype == at::kBFloat16,
              "spark3r_cuda.cosine_matches runs float16 or bfloat16 metrics (tensor cores); got ", dtype);
  TORCH_CHECK(metric.dim() == 3 || metric.dim() == 4,
              "spark3r_cuda.cosine_matches: metric must be (B, N, C) or (B, H, N, D), got ", metric.sizes());
  check_index(src_index, "src_index", 1);
  check_index(dst_index, "dst_index", 1);
  check_index(tiles, "tiles", 2);
  TORCH_CHECK(tiles.size(1) == 4, "spark3r_cuda.cosine_matches: tiles must be (T, 4), got ", tiles.sizes());
  const bool heads_first = metric.dim() == 4;
  const int64_t B = metric.size(0);
  const int64_t H = heads_first ? metric.size(1) : 1;
  const int64_t D = metric.size(-1);
  const int64_t N = num_tokens_of(metric);
  const int64_t sb = metric.stride(0);
  const int64_t sh = heads_first ? metric.stride(1) : 0;
  const int64_t sn = metric.stride(-2);
  TORCH_CHECK(D > 0 && D % 8 == 0 && metric.stride(-1) == 1 &&
                  reinterpret_cast<uintptr_t>(metric.data_ptr()) % 16 == 0 && sb % 8 == 0 && sh % 8 == 0 &&
                  sn % 8 == 0,
              "spark3r_cuda.cosine_matches: metric needs a last axis of a positive multiple of 8 channels with "
              "stride 1, a 16-byte aligned start and strides that are multiples of 8 elements (the Python wrapper "
              "pads and copies); got ", metric.sizes(), " with strides ", metric.strides());
  TORCH_CHECK(H * D <= INT_MAX && tiles.size(0) <= INT_MAX, "spark3r_cuda.cosine_matches: sizes must fit in int32");
  const int64_t n_src = src_index.size(0), n_dst = dst_index.size(0);
  check_result(scores, "scores", at::kFloat, B, n_src);
  check_result(best, "best", at::kLong, B, n_src);
  check_result(finite, "finite", at::kBool, B, N);
  if (B == 0) return;

  const c10::cuda::CUDAGuard guard(metric.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream().stream();
  MatchParams p{};
  p.x = metric.data_ptr();
  p.sb = sb, p.sh = sh, p.sn = sn;
  p.head_dim = static_cast<int>(D);
  p.channels = static_cast<int>(H * D);
  at::Tensor inv = at::empty({B, N}, metric.options().dtype(at::kFloat));
  const int batch = static_cast<int>(B);
  float* inv_all = inv.data_ptr<float>();
  bool* finite_all = finite.data_ptr<bool>();
  cudaError_t err = dtype == at::kHalf ? inverse_norms<__half>(p, batch, N, inv_all, finite_all, stream)
                                       : inverse_norms<__nv_bfloat16>(p, batch, N, inv_all, finite_all, stream);
  TORCH_CHECK(err == cudaSuccess, "spark3r_cuda.cosine_matches: CUDA error: ", cudaGetErrorString(err));
  const int64_t num_tiles = tiles.size(0);
  if (n_src == 0 || num_tiles == 0) return;

  // (B, n) gathers of 4-byte values: a few MB against the GB of metric rows the norm pass reads.
  const at::Tensor inv_src = at::index_select(inv, 1, src_index);
  const at::Tensor inv_dst = at::index_select(inv, 1, dst_index);
  p.src_index = src_index.data_ptr<int64_t>();
  p.n_src = n_src;
  p.dst_index = dst_index.data_ptr<int64_t>();
  p.n_dst = n_dst;
  p.tiles = tiles.data_ptr<int64_t>();
  p.inv_src = inv_src.data_ptr<float>();
  p.inv_dst = inv_dst.data_ptr<float>();
  p.scores = scores.data_ptr<float>();
  p.best = best.data_ptr<int64_t>();
  if (allow_wgmma && sm90a_built() && is_sm90(metric.get_device())) {
    err = dtype == at::kHalf ? cosine_match_gemm_wgmma<__half>(p, batch, num_tiles, stream)
                             : cosine_match_gemm_wgmma<__nv_bfloat16>(p, batch, num_tiles, stream);
  } else {
    err = dtype == at::kHalf ? cosine_match_gemm<__half>(p, batch, num_tiles, stream)
                             : cosine_match_gemm<__nv_bfloat16>(p, batch, num_tiles, stream);
  }
  TORCH_CHECK(err == cudaSuccess, "spark3r_cuda.cosine_matches: CUDA error: ", cudaGetErrorString(err));
}

}  // namespace

std::tuple<at::Tensor&, at::Tensor&, at::Tensor&> cosine_matches_out(const at::Tensor& metric,
                                                                     const at::Tensor& src_index,
                                                                     const at::Tensor& dst_index,
                                                                     const at::Tensor& tiles, at::Tensor& scores,
                                                                     at::Tensor& best, at::Tensor& finite) {
  matches_into(metric, src_index, dst_index, tiles, scores, best, finite, /*allow_wgmma=*/true);
  return {scores, best, finite};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> cosine_matches(const at::Tensor& metric, const at::Tensor& src_index,
                                                              const at::Tensor& dst_index, const at::Tensor& tiles) {
  const int64_t B = metric.size(0), n_src = src_index.size(0);
  at::Tensor scores = at::empty({B, n_src}, metric.options().dtype(at::kFloat));
  at::Tensor best = at::empty({B, n_src}, metric.options().dtype(at::kLong));
  at::Tensor finite = at::empty({B, num_tokens_of(metric)}, metric.options().dtype(at::kBool));
  cosine_matches_out(metric, src_index, dst_index, tiles, scores, best, finite);
  return {scores, best, finite};
}

void cosine_matches_fallback(const at::Tensor& metric, const at::Tensor& src_index, const at::Tensor& dst_index,
                             const at::Tensor& tiles, at::Tensor& scores, at::Tensor& best, at::Tensor& finite) {
  matches_into(metric, src_index, dst_index, tiles, scores, best, finite, /*allow_wgmma=*/false);
}

}  // namespace spark3r
