// Adapter: merge (segment mean by CSR offsets) and unmerge (gather), kernels in merge.cuh; shared checks.
#include <ATen/ops/empty.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/util/Exception.h>

#include <mutex>
#include <vector>

#include "merge.cuh"
#include "ops.h"

namespace spark3r {

void check_cuda_tensor(const at::Tensor& t, const char* op, const char* name) {
  TORCH_CHECK(t.defined(), "spark3r_cuda.", op, ": ", name, " is undefined");
  TORCH_CHECK(t.is_cuda(), "spark3r_cuda.", op, ": ", name, " must be a CUDA tensor, got one on ", t.device());
}

namespace {

// One cached device attribute per (device, attribute): the adapters ask on every call.
int device_attribute(int device, cudaDeviceAttr attr, std::vector<int>& cache) {
  static std::mutex mutex;
  const std::lock_guard<std::mutex> lock(mutex);
  if (device >= static_cast<int>(cache.size())) cache.resize(device + 1, -1);
  if (cache[device] < 0) {
    int n = 0;
    const cudaError_t err = cudaDeviceGetAttribute(&n, attr, device);
    TORCH_CHECK(err == cudaSuccess, "spark3r_cuda: cudaDeviceGetAttribute failed: ", cudaGetErrorString(err));
    cache[device] = n;
  }
  return cache[device];
}

}  // namespace

bool is_sm90(int device) {
  static std::vector<int> major, minor;
  return device_attribute(device, cudaDevAttrComputeCapabilityMajor, major) == 9 &&
         device_attribute(device, cudaDevAttrComputeCapabilityMinor, minor) == 0;
}

int multiprocessor_count(int device) {
  static std::vector<int> counts;
  return device_attribute(device, cudaDevAttrMultiProcessorCount, counts);
}

namespace {

// 16-byte vectors when D, the strides and both base pointers allow it; element-wise otherwise.
int vector_width(const at::Tensor& in, const at::Tensor& out) {
  const int wide = static_cast<int>(16 / in.element_size());
  const bool ok = in.size(3) % wide == 0 && in.stride(0) % wide == 0 && in.stride(1) % wide == 0 &&
                  in.stride(2) % wide == 0 && reinterpret_cast<uintptr_t>(in.data_ptr()) % 16 == 0 &&
                  reinterpret_cast<uintptr_t>(out.data_ptr()) % 16 == 0;
  return ok ? wide : 1;
}

void check_rows_input(const at::Tensor& t, const char* op, const char* name) {
  check_cuda_tensor(t, op, name);
  TORCH_CHECK(t.dim() == 4, "spark3r_cuda.", op, ": ", name, " must be (B, H, L, D), got ", t.sizes());
  const auto dtype = t.scalar_type();
  TORCH_CHECK(dtype == at::kFloat || dtype == at::kHalf || dtype == at::kBFloat16, "spark3r_cuda.", op, ": ", name,
              " must be float32, float16 or bfloat16, got ", dtype);
  TORCH_CHECK(t.stride(3) == 1 || t.size(3) == 1, "spark3r_cuda.", op, ": ", name,
              " needs stride(-1) == 1 (the Python wrapper copies otherwise)");
}

void check_index(const at::Tensor& t, const char* op, const char* name, int64_t B, int64_t L) {
  check_cuda_tensor(t, op, name);
  TORCH_CHECK(t.scalar_type() == at::kLong && t.is_contiguous() && t.dim() == 2 && t.size(0) == B && t.size(1) == L,
              "spark3r_cuda.", op, ": ", name, " must be contiguous int64 (", B, ", ", L, "), got ", t.scalar_type(),
              " ", t.sizes());
}

template <typename F>
void dispatch_float(at::ScalarType dtype, F&& f) {
  switch (dtype) {
    case at::kFloat:
      f(float{});
      break;
    case at::kHalf:
      f(__half{});
      break;
    default:
      f(__nv_bfloat16{});
      break;
  }
}

}  // namespace

at::Tensor& merge_out(const at::Tensor& x, const at::Tensor& members, const at::Tensor& offsets, int64_t num_rows,
                      at::Tensor& out) {
  check_rows_input(x, "merge", "x");
  const int64_t B = x.size(0), H = x.size(1), N = x.size(2), D = x.size(3);
  check_index(members, "merge", "members", B, N);
  check_index(offsets, "merge", "offsets", B, num_rows + 1);
  check_cuda_tensor(out, "merge", "out");
  TORCH_CHECK(out.scalar_type() == x.scalar_type() && out.is_contiguous() && out.dim() == 4 && out.size(0) == B &&
                  out.size(1) == H && out.size(2) == num_rows && out.size(3) == D,
              "spark3r_cuda.merge: out must be contiguous (B, H, R, D) in x's dtype");
  TORCH_CHECK(num_rows * D < (int64_t{1} << 31) && B * H < (int64_t{1} << 31),
              "spark3r_cuda.merge: rows * D must fit in int32");
  if (out.numel() == 0) return out;
  MergeParams p{};
  p.x = x.data_ptr();
  p.x_sb = x.stride(0), p.x_sh = x.stride(1), p.x_sn = x.stride(2);
  p.out = out.data_ptr();
  p.members = members.data_ptr<int64_t>();
  p.offsets = offsets.data_ptr<int64_t>();
  p.heads = static_cast<int>(H);
  p.num_tokens = N;
  p.num_rows = num_rows;
  p.head_dim = static_cast<int>(D);
  const c10::cuda::CUDAGuard guard(x.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream().stream();
  const int vec = vector_width(x, out);
  const int sms = multiprocessor_count(x.get_device());
  cudaError_t err = cudaSuccess;
  dispatch_float(x.scalar_type(), [&](auto tag) {
    using T = decltype(tag);
    err = merge_rows<T>(p, static_cast<int>(B), vec, sms, stream);
  });
  TORCH_CHECK(err == cudaSuccess, "spark3r_cuda.merge: CUDA error: ", cudaGetErrorString(err));
  return out;
}

at::Tensor merge(const at::Tensor& x, const at::Tensor& members, const at::Tensor& offsets, int64_t num_rows) {
  at::Tensor out = at::empty({x.size(0), x.size(1), num_rows, x.size(3)}, x.options());
  merge_out(x, members, offsets, num_rows, out);
  return out;
}

at::Tensor& unmerge_out(const at::Tensor& y, const at::Tensor& token_to_row, at::Tensor& out) {
  check_rows_input(y, "unmerge", "y");
  const int64_t B = y.size(0), H = y.size(1), R = y.size(2), D = y.size(3);
  TORCH_CHECK(token_to_row.dim() == 2, "spark3r_cuda.unmerge: token_to_row must be (B, N)");
  const int64_t N = token_to_row.size(1);
  check_index(token_to_row, "unmerge", "token_to_row", B, N);
  check_cuda_tensor(out, "unmerge", "out");
  TORCH_CHECK(out.scalar_type() == y.scalar_type() && out.is_contiguous() && out.dim() == 4 && out.size(0) == B &&
                  out.size(1) == H && out.size(2) == N && out.size(3) == D,
              "spark3r_cuda.unmerge: out must be contiguous (B, H, N, D) in y's dtype");
  TORCH_CHECK(N * D < (int64_t{1} << 31) && B * H < (int64_t{1} << 31),
              "spark3r_cuda.unmerge: tokens * D must fit in int32");
  if (out.numel() == 0) return out;
  TORCH_CHECK(R > 0, "spark3r_cuda.unmerge: y holds no row");
  UnmergeParams p{};
  p.y = y.data_ptr();
  p.y_sb = y.stride(0), p.y_sh = y.stride(1), p.y_sn = y.stride(2);
  p.out = out.data_ptr();
  p.token_to_row = token_to_row.data_ptr<int64_t>();
  p.heads = static_cast<int>(H);
  p.num_tokens = N;
  p.num_rows = R;
  p.head_dim = static_cast<int>(D);
  const c10::cuda::CUDAGuard guard(y.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream().stream();
  const int vec = vector_width(y, out);
  const int sms = multiprocessor_count(y.get_device());
  cudaError_t err = cudaSuccess;
  dispatch_float(y.scalar_type(), [&](auto tag) {
    using T = decltype(tag);
    err = unmerge_rows<T>(p, static_cast<int>(B), vec, sms, stream);
  });
  TORCH_CHECK(err == cudaSuccess, "spark3r_cuda.unmerge: CUDA error: ", cudaGetErrorString(err));
  return out;
}

at::Tensor unmerge(const at::Tensor& y, const at::Tensor& token_to_row) {
  at::Tensor out = at::empty({y.size(0), y.size(1), token_to_row.size(1), y.size(3)}, y.options());
  unmerge_out(y, token_to_row, out);
  return out;
}

}  // namespace spark3r
