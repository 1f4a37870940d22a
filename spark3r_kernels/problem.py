"""Validate once: the public arguments become a frozen :class:`Problem` in the terms of docs/spec.md.

Every entry point (``asym_sdpa``, ``plan_merge``, ``merge``/``unmerge``, ``frame_stride_attention``,
``distributed.asym_sdpa``, the model dispatcher) builds its problem here; the operators and the backends
below them receive only inputs that passed. Each rule has one home: the argument checks, the autocast
dtype rule (:func:`autocast_dtype`), the refusal of SDPA's extras (:func:`sdpa_extras`), the factor
resolution (:func:`spark3r_kernels.schedule.resolve_factors`) and the backend choice per op
(:func:`spark3r_kernels.backends.resolve`).

Degenerate inputs: an empty q, k or v (``B``, ``H``, ``N`` or ``D`` zero) gets SDPA's own behaviour (the
API calls SDPA, or runs the reference, which is SDPA on the kept frames), and a metric with no channels
(``C == 0``) is an error, since cosine similarity needs at least one.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, replace

import torch
from torch.fx.experimental.symbolic_shapes import guard_or_false

from . import backends
from .plan import LayoutKey, MergePlan, resolve_patch_hw
from .schedule import check_factor, resolve_factors

__all__ = [
    "Problem",
    "asym_problem",
    "attention_problem",
    "autocast_dtype",
    "merge_backend",
    "plan_problem",
    "sdpa_extras",
]

# The API takes these; float64 runs only on the reference (``"auto"`` picks it; fused backends refuse it).
FLOAT_DTYPES = (torch.float32, torch.float16, torch.bfloat16, torch.float64)
# A matching metric may also be 8-bit: the output of ``quantize_metric`` (docs/spec.md, section 1b).
METRIC_DTYPES = (*FLOAT_DTYPES, torch.float8_e4m3fn)


# ----------------------------------------------------------------------------- single arguments
def check_tensor(x: object, name: str, ranks: tuple[int, ...], *, metric: bool = False) -> torch.Tensor:
    """``x`` when it is a tensor of one of ``ranks`` in a dtype the API takes (``metric``: also float8 e4m3)."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() not in ranks:
        shapes = " or ".join({3: "(B, N, C)", 4: "(B, H, N, D)"}[r] for r in ranks)
        raise ValueError(f"{name} must be {shapes}, got a {x.dim()}-D tensor of shape {tuple(x.shape)}")
    if x.dtype not in (METRIC_DTYPES if metric else FLOAT_DTYPES):
        extra = " (or float8_e4m3fn, the 8-bit metric of quantize_metric)" if metric else ""
        raise TypeError(f"{name}.dtype must be float32, float16, bfloat16 or float64{extra}, got {x.dtype}")
    return x


def check_int(value: object, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {type(value).__name__} ({value!r})")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value


def check_bool(value: object, name: str) -> bool:
    if not isinstance(value, bool):
        raise TypeError(f"{name} must be a bool, got {value!r}")
    return value


def check_frames(num_tokens: int, num_frames: object, name: str = "q") -> int:
    S = check_int(num_frames, "num_frames", 1)
    if num_tokens % S:
        raise ValueError(
            f"{name} has N={num_tokens} tokens, not a multiple of num_frames={S}; tokens must be "
            "frame-major with the same count P per frame (N = num_frames * P)"
        )
    return S


def check_scale(scale: object, head_dim: int) -> float | None:
    """The logit scale: ``1/sqrt(D)`` for ``None`` (``None`` stays when ``D == 0``: SDPA's own default)."""
    if scale is None:
        return 1.0 / math.sqrt(head_dim) if head_dim else None
    if isinstance(scale, bool) or not isinstance(scale, numbers.Real):
        raise TypeError(f"scale must be a real number or None, got {type(scale).__name__} ({scale!r})")
    return float(scale)


def same_device(named: dict[str, torch.Tensor]) -> None:
    devices = {n: t.device for n, t in named.items()}
    if len(set(devices.values())) > 1:
        raise ValueError(f"tensors must be on one device, got {', '.join(f'{n}: {d}' for n, d in devices.items())}")


def is_empty(*tensors: torch.Tensor) -> bool:
    # guard_or_false: a data-dependent size (the merged rows inside torch.compile) is taken as non-empty.
    return any(guard_or_false(t.numel() == 0) for t in tensors)


def needs_grad(*tensors: torch.Tensor) -> bool:
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


# ----------------------------------------------------------------------------- the SDPA rules
def autocast_enabled(device_type: str) -> bool:
    # Devices without autocast (meta) cannot even be asked. Dynamo (torch 2.11) cannot trace the availability
    # query, and every device a compiled graph runs on has autocast, so a compiled call skips it.
    if device_type == "meta":
        return False
    if not torch.compiler.is_compiling() and not torch.amp.is_autocast_available(device_type):
        return False
    return torch.is_autocast_enabled(device_type)


def autocast_dtype(device_type: str, dtype: torch.dtype) -> torch.dtype:
    """The dtype SDPA computes in for inputs of ``dtype``: the autocast dtype inside ``torch.autocast``."""
    return torch.get_autocast_dtype(device_type) if autocast_enabled(device_type) else dtype


def autocast_qkv(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor):
    """Cast the way autocast casts SDPA; outside autocast, mixed dtypes are an error."""
    if autocast_enabled(q.device.type):
        dtype = autocast_dtype(q.device.type, q.dtype)
        return q.to(dtype), k.to(dtype), v.to(dtype)
    if not (q.dtype == k.dtype == v.dtype):
        raise TypeError(
            f"q, k, v must share one dtype outside torch.autocast, got q: {q.dtype}, k: {k.dtype}, "
            f"v: {v.dtype}; cast them, or call inside torch.autocast as models do"
        )
    return q, k, v


def sdpa_extras(attn_mask: object, dropout_p: float, is_causal: bool, enable_gqa: bool) -> dict[str, str]:
    """The SDPA options a call sets away from their defaults (Spark3R covers none of them): name -> shown."""
    extras = {}
    if attn_mask is not None:
        extras["attn_mask"] = "attn_mask"
    if dropout_p:
        extras["dropout_p"] = f"dropout_p={dropout_p}"
    if is_causal:
        extras["is_causal"] = "is_causal=True"
    if enable_gqa:
        extras["enable_gqa"] = "enable_gqa=True"
    return extras


def reject_sdpa_extras(attn_mask: object, dropout_p: float, is_causal: bool, enable_gqa: bool) -> None:
    extras = sdpa_extras(attn_mask, dropout_p, is_causal, enable_gqa)
    if extras:
        raise ValueError(
            f"asym_sdpa does not support {', '.join(extras.values())}: Spark3R reduces plain bidirectional global "
            "attention without masks or dropout; call torch.nn.functional.scaled_dot_product_attention for these"
        )


def check_qkv(q: object, k: object, v: object, *, query_length_free: bool):
    """Shapes, dtypes and device of q, k, v; returns them after the autocast rule."""
    q = check_tensor(q, "q", (4,))
    k = check_tensor(k, "k", (4,))
    v = check_tensor(v, "v", (4,))
    same_device({"q": q, "k": k, "v": v})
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
    return autocast_qkv(q, k, v)


# ----------------------------------------------------------------------------- the problem
@dataclass(frozen=True)
class Problem:
    """One validated call, in the terms of docs/spec.md.

    Attributes
    ----------
    num_frames : int
        ``S`` of k and v (attention keeps frames ``f % r_kv == 0``).
    r_kv : int
        After the length rule, the preset and the layer rule.
    layout : LayoutKey or None
        The sequence (``S, P``, patch grid, special tokens) and the merge options (``r_q`` after the length
        rule, groups, frame-0 protection, frame offset); ``None`` for attention alone or no tokens.
    scale : float or None
        The logit scale (``None`` only where SDPA's default applies: ``D == 0``).
    dtype : torch.dtype or None
        The compute dtype after the autocast rule.
    backends : dict
        Op (``"plan"``, ``"merge"``, ``"attention"``, ``"unmerge"``) -> concrete backend, for the ops that run.
    accelerated : bool
        False for a layer the preset leaves alone: plain SDPA runs.
    empty : bool
        Some input has no elements: SDPA's own behaviour, no kernel runs.
    """

    num_frames: int
    r_kv: int = 1
    layout: LayoutKey | None = None
    scale: float | None = None
    dtype: torch.dtype | None = None
    backends: dict = field(default_factory=dict)
    accelerated: bool = True
    empty: bool = False

    @property
    def r_q(self) -> int:
        return 1 if self.layout is None else self.layout.r_q

    def with_factors(self, r_q: int, r_kv: int, accelerated: bool = True) -> Problem:
        layout = None if self.layout is None else self.layout._replace(r_q=r_q)
        return replace(self, layout=layout, r_kv=r_kv, accelerated=accelerated)


def _layout(N, S, num_special, patch_hw, r_q, group_size, protect_first_frame, frame_offset, name, note=""):
    """The validated :class:`LayoutKey` (``None`` without tokens); ``note`` is added to frame and grid errors."""
    try:
        check_frames(N, S, name)
        check_int(num_special, "num_special", 0)
        # A sequence without tokens has no frame to check the grid against (SDPA's behaviour follows).
        hw = resolve_patch_hw(N // S, num_special, patch_hw) if N else None
    except ValueError as exc:
        raise ValueError(f"{exc}{note}") from None
    check_int(group_size, "group_size", 1)
    check_int(frame_offset, "frame_offset", 0)
    check_bool(protect_first_frame, "protect_first_frame")
    if hw is None:
        return None
    return LayoutKey(S, N // S, *hw, num_special, r_q, group_size, protect_first_frame, frame_offset)


def _check_metric(metric: object, B: int, N: int, q: torch.Tensor) -> torch.Tensor:
    metric = check_tensor(metric, "metric", (3,), metric=True)
    if metric.shape[:2] != (B, N):
        raise ValueError(f"metric must be (B, N, C) = ({B}, {N}, C), got {tuple(metric.shape)}")
    same_device({"q": q, "metric": metric})
    return _check_channels(metric, "metric")


def _check_channels(x: torch.Tensor, name: str) -> torch.Tensor:
    if x.shape[-1] * (x.shape[1] if x.dim() == 4 else 1) == 0:
        raise ValueError(f"{name} of shape {tuple(x.shape)} has C = 0 channels: cosine matching needs at least one")
    return x


def _attention_backend(backend: str, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> str:
    B, H, _, D = k.shape
    grad = needs_grad(q, k, v)
    return backends.resolve(backend, "attention", q.device, q.dtype, head_dim=D, batch_heads=B * H, needs_grad=grad)


def asym_problem(
    q: object,
    k: object,
    v: object,
    *,
    num_frames: object,
    patch_hw: object = None,
    num_special: object = 5,
    r_q: object = None,
    r_kv: object = None,
    preset: object = None,
    layer: object = None,
    multiplier: object = None,
    group_size: object = 20,
    protect_first_frame: object = True,
    metric: object = None,
    scale: object = None,
    backend: object = "auto",
    attn_mask: object = None,
    dropout_p: float = 0.0,
    is_causal: bool = False,
    enable_gqa: bool = False,
    frame_offset: object = 0,
    frames_note: str = "",
) -> tuple[Problem, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Validate ``asym_sdpa``'s arguments: ``(problem, q, k, v, metric)`` with q, k, v after the autocast
    rule. Every argument is checked, also for a layer the preset leaves alone, and the backend of every op
    is resolved whenever the inputs are not empty. ``frame_offset`` places the sequence in a longer video
    (whose factors then replace these through :meth:`Problem.with_factors`); ``frames_note`` is added to
    errors about the frame count or grid."""
    reject_sdpa_extras(attn_mask, dropout_p, is_causal, enable_gqa)
    q, k, v = check_qkv(q, k, v, query_length_free=False)
    B, H, N, D = k.shape
    r_q, r_kv, accelerated = resolve_factors(
        check_int(num_frames, "num_frames", 1), r_q, r_kv, preset=preset, layer=layer, multiplier=multiplier
    )
    args = (num_special, patch_hw, r_q, group_size, protect_first_frame, frame_offset, "q", frames_note)
    layout = _layout(N, num_frames, *args)
    backend = backends.requested(backends.check_name(backend))
    metric = None if metric is None else _check_metric(metric, B, N, q)
    scale = check_scale(scale, D)
    empty = is_empty(q, k)
    chosen = {}
    if not empty:
        chosen["attention"] = _attention_backend(backend, q, k, v)
        chosen["plan"] = backends.resolve(backend, "plan", q.device, q.dtype if metric is None else metric.dtype)
        chosen["merge"] = backends.resolve(backend, "merge", q.device, q.dtype, needs_grad=needs_grad(q))
        chosen["unmerge"] = backends.resolve(backend, "unmerge", q.device, q.dtype, needs_grad=needs_grad(q, k, v))
    return Problem(num_frames, r_kv, layout, scale, q.dtype, chosen, accelerated, empty), q, k, v, metric


def attention_problem(
    q: object, k: object, v: object, *, num_frames: object, r_kv: object, scale: object, backend: object
) -> tuple[Problem, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Validate ``frame_stride_attention``'s arguments (any query length)."""
    q, k, v = check_qkv(q, k, v, query_length_free=True)
    S = check_frames(k.shape[2], num_frames, "k")
    r_kv = check_factor(r_kv, "r_kv")
    backend = backends.requested(backends.check_name(backend))
    scale = check_scale(scale, k.shape[-1])
    if is_empty(q, k):  # the reference: SDPA's own behaviour on the kept frames
        return Problem(S, r_kv, None, scale, q.dtype, {"attention": "torch"}, empty=True), q, k, v
    return Problem(S, r_kv, None, scale, q.dtype, {"attention": _attention_backend(backend, q, k, v)}), q, k, v


def plan_problem(
    metric_or_q: object,
    *,
    num_frames: object,
    r_q: object,
    patch_hw: object,
    num_special: object,
    group_size: object,
    protect_first_frame: object,
    backend: object,
    frame_offset: object,
) -> tuple[Problem, torch.Tensor]:
    """Validate ``plan_merge``'s arguments; ``r_q=None`` takes the length rule of ``num_frames``."""
    x = check_tensor(metric_or_q, "metric_or_q", (3, 4), metric=True)
    N = x.shape[-2]
    r_q, _, _ = resolve_factors(check_int(num_frames, "num_frames", 1), r_q, None)
    args = (num_special, patch_hw, r_q, group_size, protect_first_frame, frame_offset, "metric_or_q")
    layout = _layout(N, num_frames, *args)
    backend = backends.requested(backends.check_name(backend))
    _check_channels(x, "metric_or_q")
    chosen = {}
    if layout is not None and r_q > 1:
        chosen["plan"] = "torch" if x.shape[0] == 0 else backends.resolve(backend, "plan", x.device, x.dtype)
    return Problem(num_frames, 1, layout, None, x.dtype, chosen, empty=layout is None), x


def quantize_backend(metric_or_q: object, backend: object) -> tuple[str, torch.Tensor]:
    """Validate ``quantize_metric``'s arguments: ``(concrete backend, metric_or_q)``. ``"cuda"`` runs the Triton
    kernel (csrc has no quantizer), as it runs Triton's attention."""
    x = check_tensor(metric_or_q, "metric_or_q", (3, 4))
    _check_channels(x, "metric_or_q")
    backend = backends.requested(backends.check_name(backend))
    if is_empty(x):
        return "torch", x
    name = backends.resolve(backend, "merge", x.device, x.dtype)
    return ("triton" if name == "cuda" else name), x


def merge_backend(x: object, plan: object, backend: object, name: str) -> str:
    """Validate ``merge(x, plan)`` (``name="x"``) or ``unmerge(y, plan)`` (``name="y"``); the concrete backend."""
    x = check_tensor(x, name, (3, 4))
    if not isinstance(plan, MergePlan):
        raise TypeError(f"plan must be a spark3r_kernels.MergePlan (from plan_merge), got {type(plan).__name__}")
    rows = name == "y"
    length, length_name = (plan.num_rows, "rows (R)") if rows else (plan.num_tokens, "tokens (N)")
    L = x.shape[2] if x.dim() == 4 else x.shape[1]
    if plan.batch_size != x.shape[0] or length != L:
        raise ValueError(
            f"{name} of shape {tuple(x.shape)} does not fit the plan: expected batch {plan.batch_size} and "
            f"{length} {length_name} on the token axis"
        )
    if x.device != plan.token_to_row.device:
        raise ValueError(f"{name} is on {x.device} but the plan is on {plan.token_to_row.device}; use plan.to()")
    backend = backends.requested(backends.check_name(backend))
    if is_empty(x):
        return "torch"
    return backends.resolve(backend, "unmerge" if rows else "merge", x.device, x.dtype, needs_grad=needs_grad(x))
