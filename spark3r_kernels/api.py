"""Public operators: argument checks, the autocast dtype rule, backend choice, then one call per step.

``asym_sdpa`` = ``plan_merge`` -> ``merge`` (queries) -> ``frame_stride_attention`` -> ``unmerge``.
"""

from __future__ import annotations

import contextlib
import math

import torch
import torch.nn.functional as F

from .backends import backend_module, resolve_backend
from .plan import MergePlan, identity_plan, merge_layout, plan_from_matches, resolve_patch_hw
from .schedule import _check_factor, get_preset, layer_r_kv, reduction_factors

__all__ = ["asym_sdpa", "frame_stride_attention", "merge", "plan_merge", "unmerge"]

_FLOAT_DTYPES = (torch.float32, torch.float16, torch.bfloat16)


# ----------------------------------------------------------------------------- argument checks
def _check_tensor(x: object, name: str, ranks: tuple[int, ...]) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() not in ranks:
        shapes = " or ".join({3: "(B, N, C)", 4: "(B, H, N, D)"}[r] for r in ranks)
        raise ValueError(f"{name} must be {shapes}, got a {x.dim()}-D tensor of shape {tuple(x.shape)}")
    if x.dtype not in _FLOAT_DTYPES:
        raise TypeError(f"{name}.dtype must be float32, float16 or bfloat16, got {x.dtype}")
    return x


def _check_int(value: object, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {type(value).__name__} ({value!r})")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value


def _check_frames(num_tokens: int, num_frames: object, name: str = "q") -> int:
    S = _check_int(num_frames, "num_frames", 1)
    if num_tokens % S:
        raise ValueError(
            f"{name} has N={num_tokens} tokens, not a multiple of num_frames={S}; tokens must be "
            "frame-major with the same count P per frame (N = num_frames * P)"
        )
    return S


def _same_device(named: dict[str, torch.Tensor]) -> None:
    devices = {n: t.device for n, t in named.items()}
    if len(set(devices.values())) > 1:
        raise ValueError(f"tensors must be on one device, got {', '.join(f'{n}: {d}' for n, d in devices.items())}")


def _autocast_qkv(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor):
    """Cast the way autocast casts SDPA; outside autocast, mixed dtypes are an error."""
    device_type = q.device.type
    if torch.is_autocast_enabled(device_type):
        dtype = torch.get_autocast_dtype(device_type)
        return q.to(dtype), k.to(dtype), v.to(dtype)
    if not (q.dtype == k.dtype == v.dtype):
        raise TypeError(
            f"q, k, v must share one dtype outside torch.autocast, got q: {q.dtype}, k: {k.dtype}, "
            f"v: {v.dtype}; cast them, or call inside torch.autocast as models do"
        )
    return q, k, v


def _check_qkv(q, k, v, *, query_length_free: bool):
    q = _check_tensor(q, "q", (4,))
    k = _check_tensor(k, "k", (4,))
    v = _check_tensor(v, "v", (4,))
    _same_device({"q": q, "k": k, "v": v})
    if k.shape != v.shape:
        raise ValueError(f"k and v must have the same shape (B, H, N, D), got k: {tuple(k.shape)}, v: {tuple(v.shape)}")
    Bq, Hq, Lq, Dq = q.shape
    B, H, N, D = k.shape
    for label, got, want in (("batch", Bq, B), ("heads", Hq, H), ("head dim", Dq, D)):
        if got != want:
            raise ValueError(
                f"q and k disagree in {label}: q: {tuple(q.shape)}, k: {tuple(k.shape)} "
                "(grouped-query attention is not supported: repeat k and v to q's heads)"
            )
    if not query_length_free and Lq != N:
        raise ValueError(f"q and k must have the same number of tokens N, got q: {Lq}, k: {N}")
    return _autocast_qkv(q, k, v)


def _reject_sdpa_extras(attn_mask, dropout_p, is_causal, enable_gqa) -> None:
    unsupported = []
    if attn_mask is not None:
        unsupported.append("attn_mask")
    if dropout_p:
        unsupported.append(f"dropout_p={dropout_p}")
    if is_causal:
        unsupported.append("is_causal=True")
    if enable_gqa:
        unsupported.append("enable_gqa=True")
    if unsupported:
        raise ValueError(
            f"asym_sdpa does not support {', '.join(unsupported)}: Spark3R reduces plain bidirectional global "
            "attention without masks or dropout; call torch.nn.functional.scaled_dot_product_attention for these"
        )


def _no_autocast(device: torch.device):
    return (
        torch.autocast(device.type, enabled=False)
        if torch.is_autocast_enabled(device.type)
        else (contextlib.nullcontext())
    )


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
    """Intra-group cosine bipartite matching of queries (SPEC section 1).

    Parameters
    ----------
    metric_or_q : (B, H, N, D) query (heads concatenated as the metric) or (B, N, C) metric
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
    The plan is built without gradients.
    """
    x = _check_tensor(metric_or_q, "metric_or_q", (3, 4))
    N = x.shape[2] if x.dim() == 4 else x.shape[1]
    S = _check_frames(N, num_frames, "metric_or_q")
    r_q = reduction_factors(S)[0] if r_q is None else _check_factor(r_q, "r_q")
    _check_int(num_special, "num_special", 0)
    _check_int(group_size, "group_size", 1)
    _check_int(frame_offset, "frame_offset", 0)
    if not isinstance(protect_first_frame, bool):
        raise TypeError(f"protect_first_frame must be a bool, got {protect_first_frame!r}")
    hw = resolve_patch_hw(N // S, num_special, patch_hw)
    if r_q == 1:
        return identity_plan(x.shape[0], N, x.device)
    layout = merge_layout(
        num_frames=S,
        tokens_per_frame=N // S,
        patch_hw=hw,
        num_special=num_special,
        r_q=r_q,
        group_size=group_size,
        protect_first_frame=protect_first_frame,
        device=x.device,
        frame_offset=frame_offset,
    )
    name = resolve_backend(backend, "match", x.detach())
    with torch.no_grad(), _no_autocast(x.device):
        scores, best = backend_module(name).cosine_matches(x.detach(), layout)
        return plan_from_matches(scores, best, layout)


def _check_plan_input(x: torch.Tensor, plan: MergePlan, name: str, rows: bool) -> None:
    if not isinstance(plan, MergePlan):
        raise TypeError(f"plan must be a spark3r_kernels.MergePlan (from plan_merge), got {type(plan).__name__}")
    length, length_name = (plan.num_rows, "rows (R)") if rows else (plan.num_tokens, "tokens (N)")
    B = x.shape[0]
    L = x.shape[2] if x.dim() == 4 else x.shape[1]
    if plan.batch_size != B or length != L:
        raise ValueError(
            f"{name} of shape {tuple(x.shape)} does not fit the plan: expected batch {plan.batch_size} and "
            f"{length} {length_name} on the token axis"
        )
    if x.device != plan.token_to_row.device:
        raise ValueError(f"{name} is on {x.device} but the plan is on {plan.token_to_row.device}; use plan.to()")


def merge(x: torch.Tensor, plan: MergePlan, *, backend: str = "auto") -> torch.Tensor:
    """Mean of every row's member tokens (fp32 accumulation, result in ``x``'s dtype).

    x: (B, H, N, D) -> (B, H, R, D), or (B, N, C) -> (B, R, C).
    """
    x = _check_tensor(x, "x", (3, 4))
    _check_plan_input(x, plan, "x", rows=False)
    if plan.is_identity:
        return x
    name = resolve_backend(backend, "merge", x)
    with _no_autocast(x.device):
        return backend_module(name).merge(x, plan)


def unmerge(y: torch.Tensor, plan: MergePlan, *, backend: str = "auto") -> torch.Tensor:
    """Copy each row back to all its tokens: (B, H, R, D) -> (B, H, N, D), or (B, R, C) -> (B, N, C)."""
    y = _check_tensor(y, "y", (3, 4))
    _check_plan_input(y, plan, "y", rows=True)
    if plan.is_identity:
        return y
    name = resolve_backend(backend, "unmerge", y)
    return backend_module(name).unmerge(y, plan)


def _attention(q, k, v, S: int, r_kv: int, scale: float, backend: str) -> torch.Tensor:
    name = resolve_backend(backend, "attention", q, k, v)
    return backend_module(name).frame_stride_attention(q, k, v, num_frames=S, r_kv=r_kv, scale=scale)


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
    """
    q, k, v = _check_qkv(q, k, v, query_length_free=True)
    S = _check_frames(k.shape[2], num_frames, "k")
    r_kv = _check_factor(r_kv, "r_kv")
    scale = 1.0 / math.sqrt(q.shape[-1]) if scale is None else float(scale)
    with _no_autocast(q.device):
        return _attention(q, k, v, S, r_kv, scale, backend)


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
        Matching metric; default: ``q`` with heads concatenated.
    scale : float, optional
        ``1/sqrt(D)`` when ``None``.
    backend : {"auto", "torch", "triton", "cuda"}
    attn_mask, dropout_p, is_causal, enable_gqa :
        Accepted only at their defaults (not part of the method): anything else raises ``ValueError``.

    Returns
    -------
    (B, H, N, D) in q's dtype (after the autocast rule). Differentiable with ``backend="torch"``.
    """
    _reject_sdpa_extras(attn_mask, dropout_p, is_causal, enable_gqa)
    q, k, v = _check_qkv(q, k, v, query_length_free=False)
    B, H, N, D = q.shape
    S = _check_frames(N, num_frames)
    auto_rq, auto_rkv = reduction_factors(S)
    r_q = auto_rq if r_q is None else _check_factor(r_q, "r_q")
    r_kv = auto_rkv if r_kv is None else _check_factor(r_kv, "r_kv")
    if (preset is None) != (layer is None):
        raise ValueError(
            f"preset and layer go together (got preset={preset!r}, layer={layer!r}): the layer-adaptive "
            "rule needs the layer's index among the preset's global layers"
        )
    if preset is not None:
        layer_kv = layer_r_kv(get_preset(preset), layer, r_kv, multiplier)
        if layer_kv is None:
            return F.scaled_dot_product_attention(q, k, v, scale=scale)
        r_kv = layer_kv
    if metric is not None:
        metric = _check_tensor(metric, "metric", (3,))
        if metric.shape[:2] != (B, N):
            raise ValueError(f"metric must be (B, N, C) = ({B}, {N}, C), got {tuple(metric.shape)}")
        _same_device({"q": q, "metric": metric})
    scale = 1.0 / math.sqrt(D) if scale is None else float(scale)

    plan = plan_merge(
        q if metric is None else metric,
        num_frames=S,
        r_q=r_q,
        patch_hw=patch_hw,
        num_special=num_special,
        group_size=group_size,
        protect_first_frame=protect_first_frame,
        backend=backend,
    )
    with _no_autocast(q.device):
        if plan.is_identity:
            return _attention(q, k, v, S, r_kv, scale, backend)
        q_merged = backend_module(resolve_backend(backend, "merge", q)).merge(q, plan)
        y = _attention(q_merged, k, v, S, r_kv, scale, backend)
        return backend_module(resolve_backend(backend, "unmerge", y)).unmerge(y, plan)
