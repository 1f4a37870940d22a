"""Differentiable fused path: ``torch.autograd.Function``s tying the Triton forward kernels to their backward.

``asym_sdpa_fused_train(q, k, v, plan, ...)`` = ``unmerge(frame_stride_attention(merge(q, plan), k, v), plan)``
with every step a fused kernel forward and backward:

- merge: Triton segment mean; backward ``grad_x[n] = grad_y[row(n)] / count[row(n)]`` (a scaled gather).
- frame-stride attention: the Triton forward, which also yields the row log-sum-exp the backward needs;
  backward: FlashAttention-2 style kernels writing dQ and the full-size dK/dV (zeros on pruned frames).
- unmerge: Triton gather; backward: segment sum over each row's members (CSR order, fp32, deterministic).

The merge plan is a constant of the step: it is built without gradients (the matching is an argmax, it has
no useful derivative) and the gradient flows through the means and gathers it prescribes, exactly as
autograd through the reference ops with the same plan. Saved for the backward: the merged queries, k and v
(views, no copies), the attention output and its log-sum-exp ((B, H, R) fp32).

Nothing here imports Triton until a function is called.
"""

from __future__ import annotations

import functools
import inspect
import math

import torch

from .plan import MergePlan

__all__ = [
    "FusedFrameStrideAttention",
    "attention_backward_for_op",
    "attention_setup_context",
    "FusedMerge",
    "FusedUnmerge",
    "asym_sdpa_fused_train",
    "frame_stride_attention_fused_train",
    "fused_train_supported",
]

_HEAD_DIMS = (32, 64, 128)
_DTYPES = (torch.float16, torch.bfloat16, torch.float32)


def fused_train_supported(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> bool:
    """Whether the fused differentiable path runs these inputs: one float dtype, head dim 32/64/128, CUDA
    tensors (or CPU under ``TRITON_INTERPRET=1``, where fp16/fp32 are the dtypes the interpreter gets right)."""
    import os

    if not (q.dtype == k.dtype == v.dtype) or q.dtype not in _DTYPES or q.shape[-1] not in _HEAD_DIMS:
        return False
    if q.device.type == "cuda":
        return True
    interp = os.environ.get("TRITON_INTERPRET", "0") not in ("", "0")
    return interp and q.device.type == "cpu" and q.dtype != torch.bfloat16


# ----------------------------------------------------------------------------- forward kernels
def _triton():
    from . import triton as backend

    return backend


@functools.lru_cache(maxsize=1)
def _forward_returns_lse() -> bool:
    """True when the Triton forward takes ``return_lse`` (it then returns ``(out, lse)`` in one pass)."""
    try:
        return "return_lse" in inspect.signature(_triton().frame_stride_attention).parameters
    except (TypeError, ValueError):
        return False


def _attention_forward(q, k, v, num_frames: int, r_kv: int, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(out, lse) of the fused forward. A forward without ``return_lse`` is followed by the fused LSE kernel
    (one more Q K^T pass over the kept rows, still no gathered copy)."""
    fwd = _triton().frame_stride_attention
    if _forward_returns_lse():
        out, lse = fwd(q, k, v, num_frames=num_frames, r_kv=r_kv, scale=scale, return_lse=True)
        return out, lse
    from .triton.attention_backward import frame_stride_lse

    out = fwd(q, k, v, num_frames=num_frames, r_kv=r_kv, scale=scale)
    return out, frame_stride_lse(q, k, num_frames=num_frames, r_kv=r_kv, scale=scale)


# ----------------------------------------------------------------------------- autograd functions
class FusedFrameStrideAttention(torch.autograd.Function):
    """``softmax(scale * q k_kept^T) v_kept`` (fused forward and backward).

    ``apply(q, k, v, num_frames, r_kv, scale)``: q (B, H, Lq, D), k, v (B, H, N, D); returns (B, H, Lq, D).
    Gradients: dq (B, H, Lq, D) and full-size dk, dv (B, H, N, D), zero on pruned frames.
    """

    @staticmethod
    def forward(ctx, q, k, v, num_frames: int, r_kv: int, scale: float):
        out, lse = _attention_forward(q, k, v, num_frames, r_kv, scale)
        ctx.save_for_backward(q, k, v, out, lse)
        ctx.num_frames, ctx.r_kv, ctx.scale = num_frames, r_kv, scale
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, dout):
        from .triton.attention_backward import frame_stride_attention_backward

        q, k, v, out, lse = ctx.saved_tensors
        need_q, need_k, need_v = ctx.needs_input_grad[:3]
        dq, dk, dv = frame_stride_attention_backward(
            q,
            k,
            v,
            out,
            dout,
            lse,
            num_frames=ctx.num_frames,
            r_kv=ctx.r_kv,
            scale=ctx.scale,
            compute_dq=need_q,
            compute_dkdv=need_k or need_v,
        )
        return dq, dk if need_k else None, dv if need_v else None, None, None, None


class FusedMerge(torch.autograd.Function):
    """Segment mean of ``plan``'s rows (fused): ``apply(x, plan)``, x (B, H, N, D) or (B, N, C)."""

    @staticmethod
    def forward(ctx, x, plan: MergePlan):
        ctx.plan = plan
        return _triton().merge(x, plan)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_y):
        from .triton.merge_backward import merge_backward

        return merge_backward(grad_y, ctx.plan), None


class FusedUnmerge(torch.autograd.Function):
    """Row gather back to the tokens (fused): ``apply(y, plan)``, y (B, H, R, D) or (B, R, C)."""

    @staticmethod
    def forward(ctx, y, plan: MergePlan):
        ctx.plan = plan
        return _triton().unmerge(y, plan)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        from .triton.merge_backward import unmerge_backward

        return unmerge_backward(grad_out, ctx.plan), None


# ----------------------------------------------------------------------------- torch.library
def attention_setup_context(ctx, inputs, output) -> None:
    """``setup_context`` for ``torch.library.register_autograd`` on a custom op
    ``(q, k, v, num_frames: int, r_kv: int, scale: float) -> (out, lse)`` whose forward is the fused one.

    Example::

        @torch.library.custom_op("spark3r::frame_stride_attention", mutates_args=())
        def op(q: Tensor, k: Tensor, v: Tensor, num_frames: int, r_kv: int, scale: float) -> tuple[Tensor, Tensor]:
            return _attention_forward(q, k, v, num_frames, r_kv, scale)

        torch.library.register_autograd(
            "spark3r::frame_stride_attention", attention_backward_for_op, setup_context=attention_setup_context
        )
    """
    q, k, v, num_frames, r_kv, scale = inputs
    out, lse = output
    ctx.save_for_backward(q, k, v, out, lse)
    ctx.num_frames, ctx.r_kv, ctx.scale = int(num_frames), int(r_kv), float(scale)


def attention_backward_for_op(ctx, grad_out, grad_lse):
    """``backward`` for ``torch.library.register_autograd`` (see :func:`attention_setup_context`).

    ``lse`` is an auxiliary output for the backward: a gradient flowing into it is not propagated.
    """
    from .triton.attention_backward import frame_stride_attention_backward

    q, k, v, out, lse = ctx.saved_tensors
    need_q, need_k, need_v = ctx.needs_input_grad[:3]
    if grad_out is None:
        return None, None, None, None, None, None
    dq, dk, dv = frame_stride_attention_backward(
        q,
        k,
        v,
        out,
        grad_out,
        lse,
        num_frames=ctx.num_frames,
        r_kv=ctx.r_kv,
        scale=ctx.scale,
        compute_dq=need_q,
        compute_dkdv=need_k or need_v,
    )
    return dq, dk if need_k else None, dv if need_v else None, None, None, None


# ----------------------------------------------------------------------------- entry points
def frame_stride_attention_fused_train(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    num_frames: int,
    r_kv: int,
    scale: float | None = None,
) -> torch.Tensor:
    """Differentiable fused frame-stride attention (validated inputs: one dtype, head dim 32/64/128).

    Parameters
    ----------
    q : (B, H, Lq, D); k, v : (B, H, N, D), ``N = num_frames * P``, any strides.
    num_frames, r_kv : int
    scale : float or None
        ``1/sqrt(D)`` when ``None``.

    Returns
    -------
    (B, H, Lq, D) in q's dtype.
    """
    scale = 1.0 / math.sqrt(q.shape[-1]) if scale is None else float(scale)
    return FusedFrameStrideAttention.apply(q, k, v, int(num_frames), int(r_kv), scale)


def asym_sdpa_fused_train(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    plan: MergePlan,
    *,
    num_frames: int,
    r_kv: int,
    scale: float | None = None,
) -> torch.Tensor:
    """``unmerge(frame_stride_attention(merge(q, plan), k, v), plan)``, differentiable, fused both ways.

    Parameters
    ----------
    q, k, v : (B, H, N, D), ``N = num_frames * P``, one dtype (float16/bfloat16/float32), head dim 32/64/128,
        any strides (VGGT's packed qkv views included).
    plan : MergePlan
        From ``plan_merge`` (built without gradients; a constant of the step), on q's device.
    num_frames, r_kv : int
        ``S`` and the K/V frame stride (layer-adaptive value already applied).
    scale : float or None
        ``1/sqrt(D)`` when ``None``.

    Returns
    -------
    (B, H, N, D) in q's dtype. Gradients reach q (through the merge), k and v (full size, zero on the rows
    of pruned frames).
    """
    scale = 1.0 / math.sqrt(q.shape[-1]) if scale is None else float(scale)
    if plan.is_identity:
        return FusedFrameStrideAttention.apply(q, k, v, int(num_frames), int(r_kv), scale)
    q_merged = FusedMerge.apply(q, plan)
    y = FusedFrameStrideAttention.apply(q_merged, k, v, int(num_frames), int(r_kv), scale)
    return FusedUnmerge.apply(y, plan)
