"""Merge (segment mean into rows) and unmerge (copy rows back), reference (SPEC section 1)."""

from __future__ import annotations

import torch

from ..plan import MergePlan


def merge(x: torch.Tensor, plan: MergePlan) -> torch.Tensor:
    """Mean of each row's members, fp32 accumulation, result in ``x``'s dtype.

    x: (B, H, N, D) -> (B, H, R, D), or (B, N, C) -> (B, R, C). Differentiable in ``x``.
    """
    if plan.is_identity:
        return x
    heads_first = x.dim() == 4
    xs = x if heads_first else x.unsqueeze(1)
    B, H, N, D = xs.shape
    t2r = plan.token_to_row.view(B, 1, N, 1).expand(B, H, N, D)
    acc_dtype = torch.promote_types(x.dtype, torch.float32)
    acc = torch.zeros(B, H, plan.num_rows, D, dtype=acc_dtype, device=x.device)
    acc = acc.scatter_add(2, t2r, xs.to(acc_dtype))
    counts = plan.row_counts.to(acc_dtype).view(B, 1, plan.num_rows, 1)
    out = (acc / counts).to(x.dtype)
    return out if heads_first else out.squeeze(1)


def unmerge(y: torch.Tensor, plan: MergePlan) -> torch.Tensor:
    """``out[b, :, n] = y[b, :, token_to_row[b, n]]``: (B, H, R, D) -> (B, H, N, D), or (B, R, C) -> (B, N, C)."""
    if plan.is_identity:
        return y
    heads_first = y.dim() == 4
    ys = y if heads_first else y.unsqueeze(1)
    B, H, R, D = ys.shape
    idx = plan.token_to_row.view(B, 1, plan.num_tokens, 1).expand(B, H, plan.num_tokens, D)
    out = torch.gather(ys, 2, idx)
    return out if heads_first else out.squeeze(1)
