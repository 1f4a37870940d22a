"""Public operators: validate once (:mod:`.problem`), then one registered operator per step (:mod:`.ops`).

``asym_sdpa`` = ``plan_merge`` -> ``merge`` (queries) -> ``frame_stride_attention`` -> ``unmerge``.

Training: every operator but the plan is differentiable on every backend (the fused backends through the
Triton backward kernels, see :mod:`spark3r_kernels.ops`), so ``backend="auto"`` picks the same kernels with
or without grad. The merge plan is a constant of the step: it is built from the detached metric (the
matching is an argmax, with no useful derivative), and gradients flow through the row means, the attention
over the kept frames and the copy back that it prescribes.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable

import torch

from . import ops, reference
from .plan import MergePlan, identity_plan, layout_on_device
from .problem import (
    Problem,
    asym_problem,
    attention_problem,
    autocast_enabled,
    merge_backend,
    plan_problem,
    quantize_backend,
)

__all__ = ["asym_sdpa", "frame_stride_attention", "merge", "plan_merge", "quantize_metric", "unmerge"]


def _no_autocast(device: torch.device):
    # The operators compute in the dtype the problem fixed; autocast would recast inside the reference.
    if autocast_enabled(device.type):
        return torch.autocast(device.type, enabled=False)
    return contextlib.nullcontext()


# ----------------------------------------------------------------------------- the validated pipeline
def _plan(p: Problem, x: torch.Tensor) -> MergePlan:
    if p.r_q == 1 or p.empty:
        return identity_plan(x.shape[0], x.shape[-2], x.device)
    with _no_autocast(x.device):
        token_to_row, row_counts = ops.plan(x.detach(), *p.layout, p.backends["plan"])
    # Inside torch.compile the layout (host index lists made into tensors) stays out of the graph.
    layout = None if torch.compiler.is_compiling() else layout_on_device(p.layout, x.device)
    return MergePlan(token_to_row, row_counts.shape[1], layout, {"row_counts": row_counts})


def _attention(p: Problem, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    if p.empty:  # SDPA's own behaviour on the kept frames (e.g. no keys: zeros, as SDPA gives)
        return reference.frame_stride_attention(q, k, v, num_frames=p.num_frames, r_kv=p.r_kv, scale=p.scale)
    return ops.attention(q, k, v, p.num_frames, p.r_kv, p.scale, p.backends["attention"])


def run_asym(
    p: Problem,
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    metric: torch.Tensor | None = None,
    plan: MergePlan | None = None,
) -> torch.Tensor:
    """``asym_sdpa`` of a validated problem (q, k, v after the autocast rule); ``plan`` reuses a plan."""
    if p.empty or not p.accelerated:
        return reference.original_sdpa(q, k, v, scale=p.scale)
    with _no_autocast(q.device):
        return merged_attention(p, q, lambda x: _attention(p, x, k, v), metric, plan)


def merged_attention(
    p: Problem,
    q: torch.Tensor,
    attend: Callable[[torch.Tensor], torch.Tensor],
    metric: torch.Tensor | None = None,
    plan: MergePlan | None = None,
) -> torch.Tensor:
    """``unmerge(attend(merge(q)))`` with the plan of ``metric`` (default ``q``), or ``attend(q)`` at ``r_q == 1``.

    ``attend`` maps queries (B, H, L, D) to their attention output; the single-process and the frame-parallel
    ``asym_sdpa`` differ only in it (which K/V it reads). Called with autocast off.
    """
    if p.r_q == 1:
        return attend(q)
    if plan is None:
        plan = _plan(p, q if metric is None else metric)
    q_merged = ops.merge(q, plan.token_to_row, plan.row_counts, p.backends["merge"])
    return ops.unmerge(attend(q_merged), plan.token_to_row, p.backends["unmerge"])


# ----------------------------------------------------------------------------- operators
def plan_merge(
    metric_or_q: torch.Tensor,
    *,
    num_frames: int,
    r_q: int | None,
    patch_hw: tuple[int, int] | None = None,
    num_special: int = 5,
    group_size: int = 20,
    protect_first_frame: bool = True,
    backend: str = "auto",
    frame_offset: int = 0,
) -> MergePlan:
    """Intra-group cosine bipartite matching of queries (docs/spec.md, section 1).

    Parameters
    ----------
    metric_or_q : (B, H, N, D) query (heads concatenated as the metric) or (B, N, C) metric; also the 8-bit
        metric of :func:`quantize_metric`
    num_frames : int
        ``S``; ``N = S * P`` tokens, frame-major.
    r_q : int or None
        Requested query reduction factor (``None``: ``reduction_factors(num_frames)[0]``). When the grid,
        special tokens or frame 0 make it unreachable, fewer tokens merge: see ``plan.factor``.
    patch_hw : (h, w) or None
        Patch grid of a frame; ``None`` means square (``h = w = sqrt(P - num_special)``).
    num_special : int
        Special tokens at the start of each frame (VGGT: 5); never merged.
    group_size : int
        ``G`` consecutive frames per matching group (``num_frames`` for global matching).
    protect_first_frame : bool
        Never merge frame 0 (the reference frame of VGGT-like models).
    backend : {"auto", "torch", "triton", "cuda"}
    frame_offset : int
        Global index of the first frame when the tokens are one chunk of a longer video (frame-parallel
        use, see ``spark3r_kernels.distributed``): groups, destination offsets and frame-0 protection
        then use global frame indices, and groups straddling the chunk's ends are clipped to it.

    Returns
    -------
    MergePlan with ``token_to_row`` (B, N) int64 in the canonical row order, ``num_rows`` and ``factor``.
    The plan is built without gradients (from the detached metric): in training it is a constant of the step,
    and no gradient flows through the matching. A token whose metric row is not finite keeps a row of its own and
    its group is planned without it, so ``num_rows`` is the largest row count over the batch.
    """
    # Arguments by name, not **locals(): Dynamo in torch 2.11 cannot trace locals(), and fullgraph must hold.
    p, x = plan_problem(
        metric_or_q,
        num_frames=num_frames,
        r_q=r_q,
        patch_hw=patch_hw,
        num_special=num_special,
        group_size=group_size,
        protect_first_frame=protect_first_frame,
        backend=backend,
        frame_offset=frame_offset,
    )
    return _plan(p, x)


def quantize_metric(metric_or_q: torch.Tensor, *, backend: str = "auto") -> torch.Tensor:
    """The 8-bit matching metric (docs/spec.md, section 1b): a speed option for the matching.

    Each token's row (heads concatenated) is scaled to norm ``sqrt(C)`` and rounded to float8 e4m3. Passed as
    ``metric`` to :func:`asym_sdpa` or to :func:`plan_merge`, the matching reads 1 byte per value instead of 2 and
    runs on the 8-bit tensor cores (Ada, Hopper and newer; earlier GPUs run it in float16, exactly) with fp32
    accumulation, as any metric. Cosine similarities then carry about 1e-3 of rounding (1.4e-4 with the 16-bit
    q), so near-ties resolve differently than from ``q``; docs/spec.md, section 1b, gives what that does to the
    attention output.

    Parameters
    ----------
    metric_or_q : (B, H, N, D) query (heads concatenated) or (B, N, C) metric; float32/16, bf16, float64
    backend : {"auto", "torch", "triton", "cuda"}
        ``"cuda"`` runs the Triton kernel (one pass: 2 reads of the metric, 1 byte written per value).

    Returns
    -------
    (B, N, C) float8_e4m3fn, contiguous: half the bytes of a 16-bit q, live until the plan is built. A row
    holding a NaN or an Inf is all NaN, so that token stays unmerged as it would from ``q``.
    """
    name, x = quantize_backend(metric_or_q, backend)
    with _no_autocast(x.device):
        return ops.quantize_metric(x.detach(), name)


def merge(x: torch.Tensor, plan: MergePlan, *, backend: str = "auto") -> torch.Tensor:
    """Mean of every row's member tokens (fp32 accumulation, result in ``x``'s dtype).

    x: (B, H, N, D) -> (B, H, R, D), or (B, N, C) -> (B, R, C). A row without members (the trailing rows of
    a batch element that needs fewer than ``plan.num_rows``) is 0.

    Differentiable in ``x`` on every backend: each member gets its row's gradient over the row's size (the
    fused backends run a Triton kernel). The plan is a constant (no gradient).
    """
    name = merge_backend(x, plan, backend, "x")
    if plan.is_identity:
        return x
    with _no_autocast(x.device):
        return ops.merge(x, plan.token_to_row, plan.row_counts, name)


def unmerge(y: torch.Tensor, plan: MergePlan, *, backend: str = "auto") -> torch.Tensor:
    """Copy each row back to all its tokens: (B, H, R, D) -> (B, H, N, D), or (B, R, C) -> (B, N, C).

    Differentiable in ``y`` on every backend: each row gets the sum of its tokens' gradients (the fused backends
    run a deterministic Triton segment sum). The plan is a constant (no gradient).
    """
    name = merge_backend(y, plan, backend, "y")
    if plan.is_identity:
        return y
    return ops.unmerge(y, plan.token_to_row, name)


def frame_stride_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    num_frames: int,
    r_kv: int,
    scale: float | None = None,
    backend: str = "auto",
) -> torch.Tensor:
    """Attention of ``q`` over the kept frames (``f % r_kv == 0``) of the full ``k``, ``v``.

    Parameters
    ----------
    q : (B, H, Lq, D), any query length (e.g. merged queries)
    k, v : (B, H, N, D), ``N = num_frames * P``, any strides
    num_frames : int
    r_kv : int
        Keep every ``r_kv``-th frame (frame 0 always); 1 is plain attention.
    scale : float or None
        Logit scale, ``1/sqrt(D)`` when ``None``.

    Returns
    -------
    (B, H, Lq, D) in q's dtype (after the autocast rule).

    Notes
    -----
    Differentiable on every backend. On a fused one (``"triton"``, ``"cuda"``, or ``"auto"`` on a GPU for
    head dims 32/64/128 in float16/bfloat16/float32) the forward also saves each row's log-sum-exp and the
    Triton backward kernels write ``dq`` and the full-size ``dk``/``dv`` (zeros on the pruned frames' rows).
    float64 runs the reference (``"auto"``; explicit fused backends raise ``TypeError``).
    """
    p, q, k, v = attention_problem(q, k, v, num_frames=num_frames, r_kv=r_kv, scale=scale, backend=backend)
    with _no_autocast(q.device):
        return _attention(p, q, k, v)


def asym_sdpa(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    num_frames: int,
    patch_hw: tuple[int, int] | None = None,
    num_special: int = 5,
    r_q: int | None = None,
    r_kv: int | None = None,
    preset: str | object | None = None,
    layer: int | None = None,
    multiplier: int | None = None,
    group_size: int = 20,
    protect_first_frame: bool = True,
    metric: torch.Tensor | None = None,
    scale: float | None = None,
    backend: str = "auto",
    attn_mask: torch.Tensor | None = None,
    dropout_p: float = 0.0,
    is_causal: bool = False,
    enable_gqa: bool = False,
) -> torch.Tensor:
    """Drop-in for ``F.scaled_dot_product_attention`` on global attention, with Spark3R reduction.

    Queries are merged inside groups of ``group_size`` frames, keys/values are pruned to every
    ``r_kv``-th frame, attention runs on the reduced problem and its output is copied back.

    Parameters
    ----------
    q, k, v : (B, H, N, D), ``N = num_frames * P``; any strides. Mixed dtypes only inside autocast.
    num_frames : int
        ``S``.
    patch_hw, num_special, group_size, protect_first_frame :
        As in :func:`plan_merge`.
    r_q, r_kv : int or None
        Reduction factors; ``None`` takes ``reduction_factors(num_frames)``. With ``preset`` and
        ``layer`` they are the base values and ``r_kv`` becomes the layer-adaptive value.
    preset : {"vggt", "pi3", "da3", "vggt_omega"} or Preset, optional
    layer : int, optional
        Index among the preset's global layers; required with ``preset``. A skipped layer
        (``layer_r_kv(...) is None``) runs plain SDPA.
    multiplier : int, optional
        ``l`` of the layer rule; ``None`` uses the preset's (3).
    metric : (B, N, C), optional
        Matching metric; default: ``q`` with heads concatenated. :func:`quantize_metric` of ``q`` matches in
        8 bits (a speed option, see there).
    scale : float, optional
        ``1/sqrt(D)`` when ``None``.
    backend : {"auto", "torch", "triton", "cuda"}
    attn_mask, dropout_p, is_causal, enable_gqa :
        Accepted only at their defaults (not part of the method): anything else raises ``ValueError``.

    Returns
    -------
    (B, H, N, D) in q's dtype (after the autocast rule).

    Notes
    -----
    Differentiable in q, k, v (and ``metric`` gets no gradient) on every backend: ``"auto"`` on a GPU trains
    through the fused kernels wherever they run the inputs (head dims 32/64/128; float16, bfloat16, float32)
    and elsewhere through the reference (CPU, other head dims, float64; explicit ``"triton"``/``"cuda"`` raise
    instead). The merge plan is a constant of the step: built from the detached metric, no gradient through
    the matching; gradients flow through the merge means, the attention over the kept frames (``dk``, ``dv``
    zero on the pruned frames' rows) and the copy back.
    Every argument is checked, also on a layer the preset skips. A token whose metric row holds a NaN or
    Inf is never merged and its group is planned as if it were absent (docs/spec.md, section 3b), so a NaN
    in ``q`` reaches no more outputs than in SDPA. Empty inputs (``B``, ``H``, ``N`` or ``D`` zero) give SDPA's result.
    Traceable by ``torch.compile(fullgraph=True)``: each step is a ``spark3r::`` operator.
    """
    p, q, k, v, metric = asym_problem(
        q,
        k,
        v,
        num_frames=num_frames,
        patch_hw=patch_hw,
        num_special=num_special,
        r_q=r_q,
        r_kv=r_kv,
        preset=preset,
        layer=layer,
        multiplier=multiplier,
        group_size=group_size,
        protect_first_frame=protect_first_frame,
        metric=metric,
        scale=scale,
        backend=backend,
        attn_mask=attn_mask,
        dropout_p=dropout_p,
        is_causal=is_causal,
        enable_gqa=enable_gqa,
    )  # by name, not **locals(): see plan_merge
    return run_asym(p, q, k, v, metric)
