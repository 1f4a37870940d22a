"""Merge (segment mean into rows) and unmerge (copy rows back), reference (docs/spec.md, section 1), and their
backward formulas (the ``spark3r::merge`` / ``spark3r::unmerge`` operators' reference autograd)."""

from __future__ import annotations

import torch

from ..plan import MergePlan


def _heads_first(x: torch.Tensor) -> torch.Tensor:
    return x if x.dim() == 4 else x.unsqueeze(1)


def _scatter_rows(x: torch.Tensor, token_to_row: torch.Tensor, num_rows: int) -> torch.Tensor:
    """(B, H, N, D) -> fp32 (or wider) row sums (B, H, R, D)."""
    B, H, N, D = x.shape
    acc_dtype = torch.promote_types(x.dtype, torch.float32)
    acc = torch.zeros(B, H, num_rows, D, dtype=acc_dtype, device=x.device)
    return acc.scatter_add(2, token_to_row.view(B, 1, N, 1).expand(B, H, N, D), x.to(acc_dtype))


def _gather_rows(y: torch.Tensor, token_to_row: torch.Tensor) -> torch.Tensor:
    """(B, H, R, D) -> (B, H, N, D): row ``token_to_row[b, n]`` for every token."""
    B, H, _, D = y.shape
    N = token_to_row.shape[1]
    return torch.gather(y, 2, token_to_row.view(B, 1, N, 1).expand(B, H, N, D))


def merge(x: torch.Tensor, plan: MergePlan) -> torch.Tensor:
    """Mean of each row's members, fp32 accumulation, result in ``x``'s dtype; 0 in a row without members.

    x: (B, H, N, D) -> (B, H, R, D), or (B, N, C) -> (B, R, C). Differentiable in ``x``.
    """
    acc = _scatter_rows(_heads_first(x), plan.token_to_row, plan.num_rows)
    counts = plan.row_counts.to(acc.dtype).clamp_min(1)[:, None, :, None]  # an empty row: 0 / 1, not 0 / 0
    out = (acc / counts).to(x.dtype)
    return out if x.dim() == 4 else out.squeeze(1)


def unmerge(y: torch.Tensor, plan: MergePlan) -> torch.Tensor:
    """``out[b, :, n] = y[b, :, token_to_row[b, n]]``: (B, H, R, D) -> (B, H, N, D), or (B, R, C) -> (B, N, C)."""
    out = _gather_rows(_heads_first(y), plan.token_to_row)
    return out if y.dim() == 4 else out.squeeze(1)


def merge_backward(grad: torch.Tensor, token_to_row: torch.Tensor, row_counts: torch.Tensor) -> torch.Tensor:
    """Gradient of :func:`merge` w.r.t. ``x``: each token gets its row's gradient over the row's size.

    grad: (B, H, R, D) or (B, R, C) -> (B, H, N, D) or (B, N, C), in grad's dtype (fp32 arithmetic).
    """
    g = _heads_first(grad)
    scaled = g.to(torch.promote_types(g.dtype, torch.float32)) / row_counts.clamp_min(1)[:, None, :, None]
    out = _gather_rows(scaled, token_to_row).to(grad.dtype)
    return out if grad.dim() == 4 else out.squeeze(1)


def unmerge_backward(grad: torch.Tensor, token_to_row: torch.Tensor, num_rows: int) -> torch.Tensor:
    """Gradient of :func:`unmerge` w.r.t. ``y``: each row gets the sum of its tokens' gradients.

    grad: (B, H, N, D) or (B, N, C) -> (B, H, R, D) or (B, R, C), in grad's dtype (fp32 accumulation).
    """
    out = _scatter_rows(_heads_first(grad), token_to_row, num_rows).to(grad.dtype)
    return out if grad.dim() == 4 else out.squeeze(1)
