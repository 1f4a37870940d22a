// Adapter: torch tensors -> AttnParams, memory-safety checks, kernel choice (kernels in attention.cuh and
// attention_wgmma.cuh). Argument semantics (shapes, N = S * P, factors, scale) are validated once by the Python
// API; what is checked here keeps the kernels inside their tensors.
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/util/Exception.h>

#include <algorithm>
#include <climits>
#include <cmath>

#include "attention.cuh"
#include "attention_wgmma.cuh"
#include "ops.h"

namespace spark3r {

namespace {

void check_operand(const at::Tensor& t, const char* name, at::ScalarType dtype, int64_t head_dim) {
  check_cuda_tensor(t, "frame_stride_attention", name);
  TORCH_CHECK(t.dim() == 4 && t.size(3) == head_dim && t.scalar_type() == dtype,
              "spark3r_cuda.frame_stride_attention: ", name, " must be (B, H, N, ", head_dim, ") in ", dtype, ", got ",
              t.scalar_type(), " ", t.sizes());
  const bool aligned = t.stride(3) == 1 && reinterpret_cast<uintptr_t>(t.data_ptr()) % 16 == 0 &&
                       t.stride(0) % 8 == 0 && t.stride(1) % 8 == 0 && t.stride(2) % 8 == 0;
  TORCH_CHECK(aligned, "spark3r_cuda.frame_stride_attention: ", name,
              " must have stride(-1) == 1, a 16-byte aligned start and strides that are multiples of 8 elements, "
              "got strides ", t.strides(), " (the Python wrapper copies such inputs)");
}

void attention_into(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, int64_t num_frames, int64_t r_kv,
                    double scale, const at::Tensor& out, bool allow_wgmma) {
  const auto dtype = q.scalar_type();
  TORCH_CHECK(dtype == at::kHalf || dtype == at::kBFloat16,
              "spark3r_cuda.frame_stride_attention runs float16 or bfloat16 (tensor cores); got ", dtype);
  const int64_t D = q.size(-1);
  TORCH_CHECK(D == 32 || D == 64 || D == 128, "spark3r_cuda.frame_stride_attention: head dim must be 32, 64 or 128, "
              "got ", D);
  check_operand(q, "q", dtype, D);
  check_operand(k, "k", dtype, D);
  check_operand(v, "v", dtype, D);
  check_operand(out, "out", dtype, D);
  const int64_t B = q.size(0), H = q.size(1), Lq = q.size(2), N = k.size(2);
  TORCH_CHECK(k.sizes() == v.sizes() && k.size(0) == B && k.size(1) == H && out.sizes() == q.sizes(),
              "spark3r_cuda.frame_stride_attention: k, v must be (B, H, N, D) and out q's shape; got q ", q.sizes(),
              ", k ", k.sizes(), ", v ", v.sizes(), ", out ", out.sizes());
  // num_frames, r_kv >= 1 keep the host divisions defined; the int casts below stay exact.
  TORCH_CHECK(num_frames >= 1 && r_kv >= 1 && Lq <= INT_MAX && N / num_frames <= INT_MAX && B * H <= INT_MAX,
              "spark3r_cuda.frame_stride_attention: num_frames and r_kv must be >= 1 and sizes fit in int32");
  TORCH_CHECK(std::isfinite(scale), "spark3r_cuda.frame_stride_attention: scale must be finite, got ", scale);
  if (B == 0 || H == 0 || Lq == 0) return;
  TORCH_CHECK(N >= num_frames, "spark3r_cuda.frame_stride_attention: k and v hold no token per frame");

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
  p.batch_heads = static_cast<int>(B * H);
  p.lq = static_cast<int>(Lq);
  p.tokens_per_frame = static_cast<int>(N / num_frames);
  p.kept_frames = static_cast<int>((num_frames + r_kv - 1) / r_kv);
  p.r_kv = static_cast<int>(r_kv);
  // The scale is applied in fp32 to the fp32 scores, inside the exponent: exp2(s * |scale| log2(e) - max).
  // scale == 0 (uniform attention) becomes 1e-30: every finite score times it is ~0, exp2 gives 1 to fp32
  // precision, and masked keys (-inf) still get probability 0 instead of -inf * 0 = NaN.
  p.scale_log2 = std::max(static_cast<float>(std::fabs(scale) * 1.4426950408889634), 1e-30f);
  p.negate_q = scale < 0;  // softmax(s * scale) == softmax((-s) * |scale|): the sign flip of q is exact

  const c10::cuda::CUDAGuard guard(q.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream().stream();
  // The wgmma kernel where the build carries sm_90a code and the device is compute capability 9.0, at D = 64;
  // the mma.sync kernel everywhere else.
  const bool wgmma = allow_wgmma && D == 64 && sm90a_built() && is_sm90(q.get_device());
  cudaError_t err;
  if (wgmma) {
    err = dtype == at::kHalf ? frame_stride_attention_wgmma<__half>(p, stream)
                             : frame_stride_attention_wgmma<__nv_bfloat16>(p, stream);
  } else {
    const int head_dim = static_cast<int>(D);
    err = dtype == at::kHalf ? frame_stride_attention<__half>(p, head_dim, stream)
                             : frame_stride_attention<__nv_bfloat16>(p, head_dim, stream);
  }
  TORCH_CHECK(err == cudaSuccess, "spark3r_cuda.frame_stride_attention: CUDA error: ", cudaGetErrorString(err));
}

}  // namespace

at::Tensor& frame_stride_attention_out(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                       int64_t num_frames, int64_t r_kv, double scale, at::Tensor& out) {
  attention_into(q, k, v, num_frames, r_kv, scale, out, /*allow_wgmma=*/true);
  return out;
}

at::Tensor frame_stride_attention(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, int64_t num_frames,
                                  int64_t r_kv, double scale) {
  at::Tensor out = at::empty(q.sizes(), q.options());
  frame_stride_attention_out(q, k, v, num_frames, r_kv, scale, out);
  return out;
}

void frame_stride_attention_fallback(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, int64_t num_frames,
                                     int64_t r_kv, double scale, at::Tensor& out) {
  attention_into(q, k, v, num_frames, r_kv, scale, out, /*allow_wgmma=*/false);
}

}  // namespace spark3r
