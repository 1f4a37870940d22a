// Registers the ops under torch.ops.spark3r_cuda: schemas, CUDA kernels (adapters in *.cu) and Meta kernels
// (shapes only, symbolic sizes) so that torch.compile / FakeTensor tracing and torch.library.opcheck work.
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include "ops.h"

namespace spark3r {
namespace {

std::tuple<at::Tensor, at::Tensor, at::Tensor> cosine_matches_meta(const at::Tensor& metric,
                                                                   const at::Tensor& src_index,
                                                                   const at::Tensor& /*dst_index*/,
                                                                   const at::Tensor& /*tiles*/) {
  const c10::SymInt B = metric.sym_size(0);
  const c10::SymInt n = src_index.sym_size(0);
  const c10::SymInt N = metric.sym_size(-2);
  return {at::empty_symint({B, n}, metric.options().dtype(at::kFloat)),
          at::empty_symint({B, n}, metric.options().dtype(at::kLong)),
          at::empty_symint({B, N}, metric.options().dtype(at::kBool))};
}

at::Tensor merge_meta(const at::Tensor& x, const at::Tensor& /*members*/, const at::Tensor& /*offsets*/,
                      int64_t num_rows) {
  return at::empty_symint({x.sym_size(0), x.sym_size(1), c10::SymInt(num_rows), x.sym_size(3)}, x.options());
}

at::Tensor unmerge_meta(const at::Tensor& y, const at::Tensor& token_to_row) {
  return at::empty_symint({y.sym_size(0), y.sym_size(1), token_to_row.sym_size(1), y.sym_size(3)}, y.options());
}

}  // namespace
}  // namespace spark3r

TORCH_LIBRARY(spark3r_cuda, m) {
  m.def("cosine_matches(Tensor metric, Tensor src_index, Tensor dst_index, Tensor tiles) -> (Tensor, Tensor, Tensor)");
  m.def("cosine_matches.out(Tensor metric, Tensor src_index, Tensor dst_index, Tensor tiles, *, Tensor(a!) scores, "
        "Tensor(b!) best, Tensor(c!) finite) -> (Tensor(a!), Tensor(b!), Tensor(c!))");
  // Test hook (leading underscore: not part of the backend's interface): the mma.sync fallback on any device.
  m.def("_cosine_matches_fallback(Tensor metric, Tensor src_index, Tensor dst_index, Tensor tiles, "
        "Tensor(a!) scores, Tensor(b!) best, Tensor(c!) finite) -> ()");
  m.def("merge(Tensor x, Tensor members, Tensor offsets, int num_rows) -> Tensor");
  m.def("merge.out(Tensor x, Tensor members, Tensor offsets, int num_rows, *, Tensor(a!) out) -> Tensor(a!)");
  m.def("unmerge(Tensor y, Tensor token_to_row) -> Tensor");
  m.def("unmerge.out(Tensor y, Tensor token_to_row, *, Tensor(a!) out) -> Tensor(a!)");
}

TORCH_LIBRARY_IMPL(spark3r_cuda, CUDA, m) {
  m.impl("cosine_matches", &spark3r::cosine_matches);
  m.impl("cosine_matches.out", &spark3r::cosine_matches_out);
  m.impl("_cosine_matches_fallback", &spark3r::cosine_matches_fallback);
  m.impl("merge", &spark3r::merge);
  m.impl("merge.out", &spark3r::merge_out);
  m.impl("unmerge", &spark3r::unmerge);
  m.impl("unmerge.out", &spark3r::unmerge_out);
}

TORCH_LIBRARY_IMPL(spark3r_cuda, Meta, m) {
  m.impl("cosine_matches", &spark3r::cosine_matches_meta);
  m.impl("merge", &spark3r::merge_meta);
  m.impl("unmerge", &spark3r::unmerge_meta);
}
