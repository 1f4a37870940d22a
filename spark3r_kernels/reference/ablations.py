"""Ablation operators of docs/spec.md, section 5 (reference implementations only).

- :func:`kv_random_sampling_attention`: KV reduced by uniform random token sampling.
- :func:`kv_merge_attention`: KV reduced by ToMe-style averaging onto the kept frames.
- :func:`uniform_reduction_attention`: one merge plan for q, k and v alike (FastVGGT / ToMe).
- Global matching is ``group_size = num_frames`` in any of the merge-based operators.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..plan import MergePlan, merge_layout, plan_from_matches
from .matching import cosine_matches, metric_from_q
from .merge_unmerge import merge, unmerge


def kv_random_indices(num_tokens: int, r_kv: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """``ceil(N / r_kv)`` token indices drawn uniformly without replacement, sorted (CPU int64)."""
    if generator is None:
        generator = torch.Generator().manual_seed(0)
    keep = math.ceil(num_tokens / r_kv)
    return torch.randperm(num_tokens, generator=generator)[:keep].sort().values


def kv_random_sampling_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    r_kv: int,
    scale: float | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Attention of ``q`` over a random ``1/r_kv`` subset of tokens (the same for every head, k and v).

    q: (B, H, Lq, D); k, v: (B, H, N, D). ``generator`` defaults to a CPU generator seeded 0.
    """
    idx = kv_random_indices(k.shape[2], r_kv, generator).to(k.device)
    return F.scaled_dot_product_attention(q, k[:, :, idx], v[:, :, idx], scale=scale)


def _size_bias(plan: MergePlan, dtype: torch.dtype) -> torch.Tensor:
    """(B, 1, 1, R) additive logits ``log(count)`` (ToMe's proportional attention)."""
    return plan.row_counts.to(torch.float32).log().to(dtype)[:, None, None, :]


@torch.no_grad()
def kv_merge_plan(k: torch.Tensor, *, num_frames: int, r_kv: int) -> MergePlan:
    """Plan merging every token of a dropped frame into its most similar kept-frame token (global match)."""
    B, H, N, D = k.shape
    P = N // num_frames
    frame = torch.arange(N, device=k.device) // P
    is_dst = frame % r_kv == 0
    dst_tok, src_tok = is_dst.nonzero().squeeze(1), (~is_dst).nonzero().squeeze(1)
    metric = metric_from_q(k).float()
    metric = metric / metric.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    row_of_dst = torch.cumsum(is_dst.to(torch.int64), 0) - 1
    t2r = row_of_dst.expand(B, N).clone()
    dst_metric = metric[:, dst_tok]
    for start in range(0, src_tok.numel(), 4096):  # bounded memory: 4096 x n_dst similarities at a time
        chunk = src_tok[start : start + 4096]
        best = (metric[:, chunk] @ dst_metric.transpose(1, 2)).argmax(dim=-1)
        t2r[:, chunk] = row_of_dst[dst_tok[best]]
    return MergePlan(t2r, int(dst_tok.numel()), None)


def kv_merge_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    num_frames: int,
    r_kv: int,
    size_bias: bool = False,
    scale: float | None = None,
) -> torch.Tensor:
    """Attention over K/V averaged onto the tokens of the kept frames (``f % r_kv == 0``).

    Every token of a dropped frame is matched globally (any kept frame) by cosine on ``k`` with heads
    concatenated; k and v share the assignment; rows are member means. ``size_bias=True`` adds
    ``log(count)`` of each merged key to the logits.
    """
    plan = kv_merge_plan(k, num_frames=num_frames, r_kv=r_kv)
    k_m, v_m = merge(k, plan), merge(v, plan)
    mask = _size_bias(plan, q.dtype) if size_bias else None
    return F.scaled_dot_product_attention(q, k_m, v_m, attn_mask=mask, scale=scale)


def uniform_reduction_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    num_frames: int,
    r: int,
    metric: torch.Tensor | None = None,
    size_bias: bool = False,
    scale: float | None = None,
    **grouping,
) -> torch.Tensor:
    """FastVGGT/ToMe-style reduction: one plan (docs/spec.md, section 1, with ``r_q = r``) merges q, k and v.

    ``grouping``: ``patch_hw``, ``num_special``, ``group_size``, ``protect_first_frame`` as in ``plan_merge``
    (the same defaults). Attention runs among merged tokens, then the output is unmerged to (B, H, N, D).
    """
    N = q.shape[2]
    layout = merge_layout(num_frames=num_frames, tokens_per_frame=N // num_frames, r_q=r, device=q.device, **grouping)
    plan = plan_from_matches(*cosine_matches(q if metric is None else metric, layout), layout)
    q_m, k_m, v_m = merge(q, plan), merge(k, plan), merge(v, plan)
    mask = _size_bias(plan, q.dtype) if size_bias else None
    return unmerge(F.scaled_dot_product_attention(q_m, k_m, v_m, attn_mask=mask, scale=scale), plan)
