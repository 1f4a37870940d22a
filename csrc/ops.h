// Declarations of the torch-facing adapters (one per op, in attention.cu, matching.cu, merge.cu) that
// bindings.cpp registers under torch.ops.spark3r_cuda. Each checks its arguments, then dispatches to the
// framework-free kernels of the matching *.cuh.
#pragma once

#include <ATen/core/Tensor.h>

#include <tuple>

namespace spark3r {

at::Tensor& frame_stride_attention_out(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                       int64_t num_frames, int64_t r_kv, double scale, int64_t variant,
                                       at::Tensor& out);
at::Tensor frame_stride_attention(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, int64_t num_frames,
                                  int64_t r_kv, double scale, int64_t variant);

std::tuple<at::Tensor&, at::Tensor&> cosine_matches_out(const at::Tensor& metric, const at::Tensor& src_index,
                                                        const at::Tensor& dst_index, const at::Tensor& tiles,
                                                        int64_t variant, at::Tensor& scores, at::Tensor& best);
std::tuple<at::Tensor, at::Tensor> cosine_matches(const at::Tensor& metric, const at::Tensor& src_index,
                                                  const at::Tensor& dst_index, const at::Tensor& tiles,
                                                  int64_t variant);

at::Tensor& merge_out(const at::Tensor& x, const at::Tensor& members, const at::Tensor& offsets, int64_t num_rows,
                      at::Tensor& out);
at::Tensor merge(const at::Tensor& x, const at::Tensor& members, const at::Tensor& offsets, int64_t num_rows);

at::Tensor& unmerge_out(const at::Tensor& y, const at::Tensor& token_to_row, at::Tensor& out);
at::Tensor unmerge(const at::Tensor& y, const at::Tensor& token_to_row);

// Shared argument checks (defined in merge.cu).
void check_cuda_tensor(const at::Tensor& t, const char* op, const char* name);
// The wgmma kernels' preconditions: the build carries sm_90a code and `device` has compute capability 9.0.
void check_wgmma_variant(bool built, int device, const char* op, int first_variant, int last_variant);
int multiprocessor_count(int device);

}  // namespace spark3r
