// Declarations of the torch-facing adapters (one per op, in matching.cu and merge.cu) that
// bindings.cpp registers under torch.ops.spark3r_cuda. Each checks what keeps its kernels inside their
// tensors, picks the kernel for the device, and launches it on the current stream.
#pragma once

#include <ATen/core/Tensor.h>

#include <tuple>

namespace spark3r {

std::tuple<at::Tensor&, at::Tensor&, at::Tensor&> cosine_matches_out(const at::Tensor& metric,
                                                                     const at::Tensor& src_index,
                                                                     const at::Tensor& dst_index,
                                                                     const at::Tensor& tiles, at::Tensor& scores,
                                                                     at::Tensor& best, at::Tensor& finite);
std::tuple<at::Tensor, at::Tensor, at::Tensor> cosine_matches(const at::Tensor& metric, const at::Tensor& src_index,
                                                              const at::Tensor& dst_index, const at::Tensor& tiles);

// Test hook: the mma.sync matching GEMM (the fallback of builds without sm_90a) on any device, written into the
// given outputs, so that the GPU suite checks the fallback on the H100 / H200 where the wgmma GEMM is the default.
void cosine_matches_fallback(const at::Tensor& metric, const at::Tensor& src_index, const at::Tensor& dst_index,
                             const at::Tensor& tiles, at::Tensor& scores, at::Tensor& best, at::Tensor& finite);

at::Tensor& merge_out(const at::Tensor& x, const at::Tensor& members, const at::Tensor& offsets, int64_t num_rows,
                      at::Tensor& out);
at::Tensor merge(const at::Tensor& x, const at::Tensor& members, const at::Tensor& offsets, int64_t num_rows);

at::Tensor& unmerge_out(const at::Tensor& y, const at::Tensor& token_to_row, at::Tensor& out);
at::Tensor unmerge(const at::Tensor& y, const at::Tensor& token_to_row);

// Shared helpers (defined in merge.cu).
void check_cuda_tensor(const at::Tensor& t, const char* op, const char* name);
// Compute capability 9.0 (H100 / H200), where sm_90a code (the wgmma matching GEMM) runs; cached per device.
bool is_sm90(int device);
int multiprocessor_count(int device);

}  // namespace spark3r
