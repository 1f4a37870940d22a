"""Grouped cosine bipartite matching, reference (SPEC section 1)."""

from __future__ import annotations

import torch

from ..plan import MergeLayout


def metric_from_q(q: torch.Tensor) -> torch.Tensor:
    """(B, H, N, D) -> (B, N, H*D): heads concatenated, the default matching metric."""
    B, H, N, D = q.shape
    return q.permute(0, 2, 1, 3).reshape(B, N, H * D)


def _normalized(x: torch.Tensor) -> torch.Tensor:
    x = x.float()
    return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-6)


@torch.no_grad()
def cosine_matches(metric: torch.Tensor, layout: MergeLayout) -> tuple[torch.Tensor, torch.Tensor]:
    """Each source's best destination inside its group.

    metric: (B, N, C) any float dtype (fp32 accumulation), or (B, H, N, D) with heads concatenated.
    Returns ``scores`` (B, n_src) float32 and ``best_dst`` (B, n_src) int64 token indices, sources in
    ``layout.src_index`` order. Ties go to the smallest destination token index. Sources of a group
    without destinations get score ``-inf`` and destination ``-1`` (they never merge: ``m_g == 0``).
    """
    if metric.dim() == 4:
        metric = metric_from_q(metric)
    B = metric.shape[0]
    device = metric.device
    n_src = layout.num_sources
    scores = torch.full((B, n_src), float("-inf"), dtype=torch.float32, device=device)
    best = torch.full((B, n_src), -1, dtype=torch.int64, device=device)
    unit = _normalized(metric)
    so, do = layout.src_offsets_host, layout.dst_offsets_host
    for g in range(layout.num_groups):
        if so[g] == so[g + 1] or do[g] == do[g + 1]:
            continue
        src_tok = layout.src_index[so[g] : so[g + 1]]
        dst_tok = layout.dst_index[do[g] : do[g + 1]]
        sim = unit[:, src_tok] @ unit[:, dst_tok].transpose(1, 2)
        val, arg = sim.max(dim=-1)  # first maximal index on ties: the smallest destination
        scores[:, so[g] : so[g + 1]] = val
        best[:, so[g] : so[g + 1]] = dst_tok[arg]
    return scores, best
