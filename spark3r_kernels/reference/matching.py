"""Grouped cosine bipartite matching, reference (docs/spec.md, sections 1 and 3b)."""

from __future__ import annotations

import math

import torch

from ..plan import MergeLayout


def metric_from_q(q: torch.Tensor) -> torch.Tensor:
    """(B, H, N, D) -> (B, N, H*D): heads concatenated, the default matching metric."""
    B, H, N, D = q.shape
    return q.permute(0, 2, 1, 3).reshape(B, N, H * D)


# The 8-bit matching metric (docs/spec.md, section 1b): float8 e4m3 ("fn": no infinities, NaN kept), whose largest
# finite value is 448. Rows are scaled to norm sqrt(C), so a value is about 1 in size: within e4m3's normal range
# (down to 2^-6), where its 3 mantissa bits give 2^-4 relative rounding at most.
FP8_METRIC_DTYPE = torch.float8_e4m3fn
FP8_METRIC_MAX = 448.0


@torch.no_grad()
def quantize_metric(metric: torch.Tensor) -> torch.Tensor:
    """The 8-bit matching metric of ``metric``: each row scaled to norm ``sqrt(C)``, rounded to float8 e4m3.

    metric: (B, N, C) or (B, H, N, D) (heads concatenated), any float dtype. Returns (B, N, C) float8_e4m3fn,
    contiguous. A row holding a NaN or an Inf becomes all NaN (a non-finite row, as it was); a zero row stays zero.
    """
    if metric.dim() == 4:
        metric = metric_from_q(metric)
    x = metric.float()
    finite = torch.isfinite(x).all(dim=-1, keepdim=True)
    scale = math.sqrt(max(x.shape[-1], 1)) / x.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    y = torch.where(finite, (x * scale).clamp(-FP8_METRIC_MAX, FP8_METRIC_MAX), float("nan"))
    return y.to(FP8_METRIC_DTYPE).contiguous()


@torch.no_grad()
def cosine_matches(metric: torch.Tensor, layout: MergeLayout) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each source's best destination inside its group.

    metric: (B, N, C) any float dtype (fp32 accumulation), or (B, H, N, D) with heads concatenated.
    Returns ``scores`` (B, n_src) float32 and ``best_dst`` (B, n_src) int64 token indices, sources in
    ``layout.src_index`` order, and ``finite`` (B, N) bool: whether each token's metric row is finite.
    Ties go to the smallest destination token index. A destination whose row is not finite is never
    chosen; a source whose row is not finite, or whose group has no (finite) destination, gets score
    ``-inf`` and destination ``-1``.
    """
    if metric.dim() == 4:
        metric = metric_from_q(metric)
    B = metric.shape[0]
    device = metric.device
    n_src = layout.num_sources
    scores = torch.full((B, n_src), float("-inf"), dtype=torch.float32, device=device)
    best = torch.full((B, n_src), -1, dtype=torch.int64, device=device)
    x = metric.float()
    finite = torch.isfinite(x).all(dim=-1)
    # Non-finite rows are zeroed so that they cannot spread NaN; they are masked out below.
    unit = torch.where(finite[..., None], x / x.norm(dim=-1, keepdim=True).clamp_min(1e-6), 0.0)
    so, do = layout.src_offsets_host, layout.dst_offsets_host
    for g in range(layout.num_groups):
        if so[g] == so[g + 1] or do[g] == do[g + 1]:
            continue
        src_tok = layout.src_index[so[g] : so[g + 1]]
        dst_tok = layout.dst_index[do[g] : do[g + 1]]
        sim = unit[:, src_tok] @ unit[:, dst_tok].transpose(1, 2)
        sim = sim.masked_fill(~finite[:, None, dst_tok], float("-inf"))
        val, arg = sim.max(dim=-1)  # first maximal index on ties: the smallest destination
        ok = finite[:, src_tok] & (val > float("-inf"))
        scores[:, so[g] : so[g + 1]] = torch.where(ok, val, float("-inf"))
        best[:, so[g] : so[g + 1]] = torch.where(ok, dst_tok[arg], -1)
    return scores, best, finite
