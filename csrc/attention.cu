// Adapter: torch tensors -> AttnParams, argument checks, dtype / head-dim dispatch (kernel in attention.cuh).
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/util/Exception.h>

#include <algorithm>
#include <cmath>

#include "attention.cuh"
#include "attention_wgmma.cuh"
#include "ops.h"

namespace spark3r {

namespace {

void check_operand(const at::Tensor& t, const char* name, int64_t head_dim) {
  check_cuda_tensor(t, "frame_stride_attention", name);
  TORCH_CHECK(t.dim() == 4, "spark3r_cuda.frame_stride_attention: ", name, " must be (B, H, N, D), got ", t.sizes());
  TORCH_CHECK(t.stride(3) == 1, "spark3r_cuda.frame_stride_attention: ", name,
              " needs a contiguous last axis (stride(-1) == 1), got strides ", t.strides(),
              "; the Python wrapper makes that copy");
  TORCH_CHECK(t.size(3) == head_dim, "spark3r_cuda.frame_stride_attention: head dims differ");
  const bool aligned = reinterpret_cast<uintptr_t>(t.data_ptr()) % 16 == 0 && t.stride(0) % 8 == 0 &&
                       t.stride(1) % 8 == 0 && t.stride(2) % 8 == 0;
  TORCH_CHECK(aligned, "spark3r_cuda.frame_stride_attention: ", name,
              " must be 16-byte aligned with strides that are multiples of 8 elements, got strides ", t.strides());
}

}  // namespace

at::Tensor& frame_stride_attention_out(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                       int64_t num_frames, int64_t r_kv, double scale, int64_t variant,
                                       at::Tensor& out) {
  const auto dtype = q.scalar_type();
  TORCH_CHECK(dtype == at::kHalf || dtype == at::kBFloat16,
              "spark3r_cuda.frame_stride_attention runs float16 or bfloat16 (tensor cores); got ", dtype,
              ". Cast q, k, v (e.g. under torch.autocast) or use backend='triton' / 'torch' for float32");
  TORCH_CHECK(k.scalar_type() == dtype && v.scalar_type() == dtype && out.scalar_type() == dtype,
              "spark3r_cuda.frame_stride_attention: q, k, v and out must share one dtype");
  const int64_t D = q.size(-1);
  TORCH_CHECK(D == 32 || D == 64 || D == 128, "spark3r_cuda.frame_stride_attention supports head dims 32, 64 and 128, "
              "got ", D);
  check_operand(q, "q", D);
  check_operand(k, "k", D);
  check_operand(v, "v", D);
  check_operand(out, "out", D);
  TORCH_CHECK(k.sizes() == v.sizes(), "spark3r_cuda.frame_stride_attention: k and v shapes differ: ", k.sizes(), " vs ",
              v.sizes());
  const int64_t B = q.size(0), H = q.size(1), Lq = q.size(2), N = k.size(2);
  TORCH_CHECK(k.size(0) == B && k.size(1) == H, "spark3r_cuda.frame_stride_attention: q and k disagree in batch/heads");
  TORCH_CHECK(out.sizes() == q.sizes(), "spark3r_cuda.frame_stride_attention: out must have q's shape ", q.sizes());
  TORCH_CHECK(num_frames >= 1 && N % num_frames == 0, "spark3r_cuda.frame_stride_attention: N=", N,
              " is not a multiple of num_frames=", num_frames);
  TORCH_CHECK(r_kv >= 1, "spark3r_cuda.frame_stride_attention: r_kv must be >= 1, got ", r_kv);
  TORCH_CHECK(B * H <= 65535, "spark3r_cuda.frame_stride_attention: B * H must be <= 65535, got ", B * H);
  TORCH_CHECK(Lq < (int64_t{1} << 31) && N / num_frames < (int64_t{1} << 30),
              "spark3r_cuda.frame_stride_attention: sequence too long");
  TORCH_CHECK(std::isfinite(scale), "spark3r_cuda.frame_stride_attention: scale must be finite, got ", scale);
  TORCH_CHECK(variant >= 0 && variant < kAttnVariants + kWgmmaAttnVariants,
              "spark3r_cuda.frame_stride_attention: variant must be in [0, ", kAttnVariants + kWgmmaAttnVariants,
              "), got ", variant);
  const bool wgmma = variant >= kAttnVariants;
  if (wgmma) {
    check_wgmma_variant(wgmma_attention_built(), q.get_device(), "frame_stride_attention", kAttnVariants,
                        kAttnVariants + kWgmmaAttnVariants - 1);
    TORCH_CHECK(D == 64 || D == 128, "spark3r_cuda.frame_stride_attention: the wgmma variants cover head dims 64 "
                "and 128, got ", D);
  }
  if (B == 0 || H == 0 || Lq == 0) return out;
  TORCH_CHECK(N > 0, "spark3r_cuda.frame_stride_attention: k and v hold no token");

  AttnParams p{};
  p.q = q.data_ptr();
  p.k = k.data_ptr();
  p.v = v.data_ptr();
  p.o = out.data_ptr();
  p.q_sb = q.stride(0), p.q_sh = q.stride(1), p.q_sn = q.stride(2);
  p.k_sb = k.stride(0), p.k_sh = k.stride(1), p.k_sn = k.stride(2);
  p.v_sb = v.stride(0), p.v_sh = v.stride(1), p.v_sn = v.stride(2);
  p.o_sb = out.stride(0), p.o_sh = out.stride(1), p.o_sn = out.stride(2);
  p.heads = static_cast<int>(H);
  p.lq = static_cast<int>(Lq);
  p.tokens_per_frame = static_cast<int>(N / num_frames);
  p.kept_frames = static_cast<int>((num_frames + r_kv - 1) / r_kv);
  p.r_kv = static_cast<int>(r_kv);
  // scale == 0 (uniform attention) becomes 1e-30: every finite score times it is ~0, exp2 gives 1 to fp32
  // precision, and masked keys (-inf) still get probability 0 instead of -inf * 0 = NaN.
  p.scale_log2 = std::max(static_cast<float>(std::fabs(scale) * 1.4426950408889634), 1e-30f);
  p.negate_q = scale < 0;

  const c10::cuda::CUDAGuard guard(q.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream().stream();
  const int batch = static_cast<int>(B), head_dim = static_cast<int>(D), var = static_cast<int>(variant);
  cudaError_t err;
  if (wgmma) {
    err = dtype == at::kHalf
              ? frame_stride_attention_wgmma<__half>(p, batch, head_dim, var - kAttnVariants, stream)
              : frame_stride_attention_wgmma<__nv_bfloat16>(p, batch, head_dim, var - kAttnVariants, stream);
  } else {
    err = dtype == at::kHalf ? frame_stride_attention<__half>(p, batch, head_dim, var, stream)
                             : frame_stride_attention<__nv_bfloat16>(p, batch, head_dim, var, stream);
  }
  TORCH_CHECK(err == cudaSuccess, "spark3r_cuda.frame_stride_attention: CUDA error: ", cudaGetErrorString(err));
  return out;
}

at::Tensor frame_stride_attention(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, int64_t num_frames,
                                  int64_t r_kv, double scale, int64_t variant) {
  at::Tensor out = at::empty(q.sizes(), q.options());
  frame_stride_attention_out(q, k, v, num_frames, r_kv, scale, variant, out);
  return out;
}

}  // namespace spark3r
