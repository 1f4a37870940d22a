"""Backward of merge (segment mean) and unmerge (row gather), Triton: the forward kernels, reused.

- merge: ``y[r] = mean(x[n] for n in row r)``, so ``grad_x[n] = grad_y[row(n)] / count[row(n)]``: the unmerge
  gather with each row scaled by 1 / its member count (fp32 division).
- unmerge: ``out[n] = y[row(n)]``, so ``grad_y[r] = sum(grad_out[n] for n in row r)``: the merge kernel's
  segment sum over the plan's CSR without the division, in the CSR order with fp32 accumulation, the same
  order every run (bitwise reproducible, no atomics). A row without members (a batch element with fewer rows
  than ``plan.num_rows``) gets 0.

The plan is a constant of the step: no gradient flows into it.
"""

from __future__ import annotations

import functools

import torch

from ..plan import MergePlan
from .merge_unmerge import _into, _merge_kernel, _merge_launch, _unmerge_kernel, _unmerge_launch

__all__ = ["merge_backward", "unmerge_backward"]


def _check(t: torch.Tensor, name: str, plan: MergePlan, rows: bool) -> None:
    if not isinstance(plan, MergePlan):
        raise TypeError(f"plan must be a spark3r_kernels.MergePlan, got {type(plan).__name__}")
    length, length_name = (plan.num_rows, "rows (R)") if rows else (plan.num_tokens, "tokens (N)")
    if t.dim() not in (3, 4):
        raise ValueError(f"{name} must be (B, H, L, D) or (B, L, C), got shape {tuple(t.shape)}")
    L = t.shape[2] if t.dim() == 4 else t.shape[1]
    if t.shape[0] != plan.batch_size or length != L:
        raise ValueError(
            f"{name} of shape {tuple(t.shape)} does not fit the plan: expected batch {plan.batch_size} and "
            f"{length} {length_name} on the token axis"
        )
    if t.dtype not in (torch.float16, torch.bfloat16, torch.float32):
        raise TypeError(f"{name}.dtype must be float16, bfloat16 or float32, got {t.dtype}")


@torch.no_grad()
def merge_backward(
    grad_y: torch.Tensor, plan: MergePlan, *, out: torch.Tensor | None = None, block_t: int | None = None
) -> torch.Tensor:
    """Gradient of ``merge`` with respect to its input: ``grad_x[b, :, n] = grad_y[b, :, row] / count[b, row]``
    with ``row = plan.token_to_row[b, n]`` (fp32 division, result in grad_y's dtype).

    Parameters
    ----------
    grad_y : (B, H, R, D) or (B, R, C), float32/float16/bfloat16, any strides
    plan : MergePlan
    out : (B, H, N, D) or (B, N, C) in grad_y's dtype, optional
        Preallocated output (any strides); every element is written.
    block_t : int, optional
        Tokens per program (tuning override).

    Returns
    -------
    (B, H, N, D) or (B, N, C) in grad_y's dtype.
    """
    _check(grad_y, "grad_y", plan, rows=True)
    launch = functools.partial(_unmerge_launch, divide=True)
    return _into(_unmerge_kernel, launch, grad_y, plan, plan.num_tokens, out, block_t)


@torch.no_grad()
def unmerge_backward(
    grad_out: torch.Tensor, plan: MergePlan, *, out: torch.Tensor | None = None, block_r: int | None = None
) -> torch.Tensor:
    """Gradient of ``unmerge`` with respect to its input: ``grad_y[b, :, r] = sum(grad_out[b, :, n])`` over the
    members ``n`` of row ``r``, in the plan's CSR order with fp32 accumulation (deterministic); 0 for a row
    without members.

    Parameters
    ----------
    grad_out : (B, H, N, D) or (B, N, C), float32/float16/bfloat16, any strides
    plan : MergePlan
    out : (B, H, R, D) or (B, R, C) in grad_out's dtype, optional
        Preallocated output (any strides); every element is written.
    block_r : int, optional
        Rows per program (tuning override).

    Returns
    -------
    (B, H, R, D) or (B, R, C) in grad_out's dtype.
    """
    _check(grad_out, "grad_out", plan, rows=False)
    launch = functools.partial(_merge_launch, mean=False)
    return _into(_merge_kernel, launch, grad_out, plan, plan.num_rows, out, block_r)
