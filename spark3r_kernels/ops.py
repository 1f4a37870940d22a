"""The operators, registered in ``torch.library`` (namespace ``spark3r``):

- ``spark3r::plan(metric, num_frames, tokens_per_frame, patch_h, patch_w, num_special, r_q, group_size,
  protect_first_frame, frame_offset, backend) -> (token_to_row (B, N) int64, row_counts (B, R) int64)``
- ``spark3r::quantize_metric(metric, backend) -> (B, N, C) float8_e4m3fn``, the 8-bit matching metric
- ``spark3r::merge(x, token_to_row, row_counts, backend) -> (B, H, R, D) or (B, R, C)``
- ``spark3r::unmerge(y, token_to_row, backend) -> (B, H, N, D) or (B, N, C)``
- ``spark3r::frame_stride_attention(q, k, v, num_frames, r_kv, scale, backend) -> (B, H, Lq, D)``
- ``spark3r::frame_stride_attention_lse(q, k, v, num_frames, r_kv, scale, backend) -> (out, lse (B, H, Lq) fp32)``,
  the same attention also returning each row's log-sum-exp: the forward of training on a fused backend
- ``spark3r::frame_stride_attention_backward(grad, q, k, v, out, lse, num_frames, r_kv, scale, backend)
  -> (dq, dk, dv)``, the attention's backward (``lse`` optional); ``spark3r::merge_backward(grad, token_to_row,
  row_counts, backend)`` and ``spark3r::unmerge_backward(grad, token_to_row, num_rows, backend)``

Each has a fake (meta) implementation, so ``torch.compile`` traces through them without a graph break,
and kernels per device type: CPU runs the reference, or the Triton kernels under ``TRITON_INTERPRET=1``
when ``backend="triton"``; CUDA runs the Triton or CUDA modules (or the reference for ``"torch"``); any
other device runs the reference. ``backend`` is always a concrete name ("torch", "triton", "cuda") chosen
by :mod:`spark3r_kernels.problem`, which also checked that it can run the inputs: nothing here re-checks.
The ops hold no tuning knobs: each backend picks its own tiles.

Autograd: merge, unmerge and both attention forwards are differentiable through the formulas registered at
the end of this module with ``register_autograd``. Each backward looks up
:data:`spark3r_kernels.backends.BACKWARD` for the (op, backend) of the forward (:func:`register_backward`):

- ``"torch"``: the reference formulas (the ground truth; float64 included, for ``gradcheck``);
- ``"triton"`` and ``"cuda"``: the fused Triton backward kernels. Merge backward is a scaled gather (each
  member gets its row's gradient over the row's size), unmerge backward a segment sum in CSR order (fp32,
  deterministic), the attention backward FlashAttention-2 style kernels that write dQ of the merged rows and
  dK/dV into the kept frames' rows of the full-size gradients, zeros into the pruned frames' rows (no
  gathered copy of K/V or of their gradients). csrc has no backward of its own: ``"cuda"`` trains with it
  (and its attention forward is the Triton kernel itself).

The fused attention backward reads the row log-sum-exp of the forward. :func:`attention` (what the API calls)
therefore runs ``frame_stride_attention_lse`` when an input requires grad on a fused backend, whose LSE
((B, H, Lq) fp32, 1/D of the output's size) is saved with ``(q, k, v, out)``: the Triton forward stores it in
the same pass (``"cuda"``'s attention is that kernel too). The plain ``frame_stride_attention``
saves ``(q, k, v, out)`` only, and its fused backward reruns the Triton forward for the LSE.

The plan is not differentiable (integer outputs; the API passes a detached metric): it is a constant of the
training step, and gradients flow through the means and copies it prescribes.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from . import backends, reference
from .plan import LayoutKey, MergePlan, layout_num_rows, layout_on_device, plan_from_matches

__all__ = [
    "attention",
    "frame_stride_attention",
    "frame_stride_attention_backward",
    "frame_stride_attention_lse",
    "merge",
    "merge_backward",
    "plan",
    "quantize_metric",
    "register_backward",
    "unmerge",
    "unmerge_backward",
]

# Device types with kernels of their own; others run the reference (the default kernel).
_DEVICE_TYPES = ("cpu", "cuda")


def _fresh(out: Tensor, source: Tensor) -> Tensor:
    # An operator's output may neither alias its inputs nor differ in layout from its fake (dense): a backend
    # that returns its input (a merge where every token is alone) or a strided result gets a dense copy.
    return out.clone(memory_format=torch.contiguous_format) if out is source else out.contiguous()


def _register_kernels(op, kernel: Callable) -> None:
    """The default kernel runs the reference; CPU and CUDA run the backend the problem chose."""
    op.register_kernel(_DEVICE_TYPES)(kernel)


# ----------------------------------------------------------------------------- plan
@torch.library.custom_op("spark3r::plan", mutates_args=())
def plan(
    metric: Tensor,
    num_frames: int,
    tokens_per_frame: int,
    patch_h: int,
    patch_w: int,
    num_special: int,
    r_q: int,
    group_size: int,
    protect_first_frame: bool,
    frame_offset: int,
    backend: str,
) -> tuple[Tensor, Tensor]:
    """Merge plan of ``metric`` ((B, N, C), or (B, H, N, D) with heads concatenated) for the layout of
    these :class:`LayoutKey` fields: ``token_to_row`` (B, N) int64 and ``row_counts`` (B, R) int64 (``R``
    from the data, see ``plan_from_matches``)."""
    key = (num_frames, tokens_per_frame, patch_h, patch_w, num_special, r_q, group_size, protect_first_frame)
    return _plan(metric, *key, frame_offset, "torch")


def _plan(metric: Tensor, *args) -> tuple[Tensor, Tensor]:
    *key, backend = args
    layout = layout_on_device(LayoutKey(*key), metric.device)
    p = plan_from_matches(*backends.function(backend, "cosine_matches")(metric, layout), layout)
    return p.token_to_row, p.row_counts


@plan.register_fake
def _(metric: Tensor, *args) -> tuple[Tensor, Tensor]:
    B, N = metric.shape[0], metric.shape[-2]
    key = LayoutKey(*args[:-1])
    # R of all-finite rows, the fewest any input gives (computable from static shapes only)
    rows = layout_num_rows(key) if all(isinstance(x, int) for x in (*key, N)) else None
    if metric.device.type == "meta":
        # Meta tensors carry no data, and no shape environment for a data-dependent size: the plan of
        # all-finite rows stands in (its row count never reaches an output of asym_sdpa).
        R = rows
    else:
        # R depends on the data: a token whose metric row is not finite keeps a row of its own and its group
        # merges fewer (docs/spec.md, section 3b). An unbacked size keeps torch.compile honest about it at no
        # cost, since nothing downstream branches on R (merge, attention and unmerge take their sizes from
        # their inputs).
        ctx = torch.library.get_ctx()
        R = ctx.new_dynamic_size() if rows is None else ctx.new_dynamic_size(min=rows, max=N)
    return metric.new_empty((B, N), dtype=torch.int64), metric.new_empty((B, R), dtype=torch.int64)


_register_kernels(plan, _plan)


@torch.library.custom_op("spark3r::quantize_metric", mutates_args=())
def quantize_metric(metric: Tensor, backend: str) -> Tensor:
    """The 8-bit matching metric of ``metric`` ((B, N, C) or (B, H, N, D)): (B, N, C) float8_e4m3fn."""
    return reference.quantize_metric(metric)


def _quantize_metric(metric: Tensor, backend: str) -> Tensor:
    return backends.function(backend, "quantize_metric")(metric)


@quantize_metric.register_fake
def _(metric, backend):
    B, N = metric.shape[0], metric.shape[-2]
    C = metric.shape[1] * metric.shape[3] if metric.dim() == 4 else metric.shape[2]
    return metric.new_empty((B, N, C), dtype=torch.float8_e4m3fn)


_register_kernels(quantize_metric, _quantize_metric)


# ----------------------------------------------------------------------------- merge / unmerge
@torch.library.custom_op("spark3r::merge", mutates_args=())
def merge(x: Tensor, token_to_row: Tensor, row_counts: Tensor, backend: str) -> Tensor:
    """Mean of every row's members: x (B, H, N, D) or (B, N, C) -> (B, H, R, D) or (B, R, C),
    ``R = row_counts.shape[1]``; 0 in rows without members."""
    return _merge(x, token_to_row, row_counts, "torch")


def _merge(x: Tensor, token_to_row: Tensor, row_counts: Tensor, backend: str) -> Tensor:
    p = MergePlan(token_to_row, row_counts.shape[1], None, {"row_counts": row_counts})
    return _fresh(backends.function(backend, "merge")(x, p), x)


@merge.register_fake
def _(x, token_to_row, row_counts, backend):
    R = row_counts.shape[1]
    return x.new_empty((*x.shape[:-2], R, x.shape[-1]))


_register_kernels(merge, _merge)


@torch.library.custom_op("spark3r::unmerge", mutates_args=())
def unmerge(y: Tensor, token_to_row: Tensor, backend: str) -> Tensor:
    """Copy rows back to tokens: y (B, H, R, D) or (B, R, C) -> (B, H, N, D) or (B, N, C)."""
    return _unmerge(y, token_to_row, "torch")


def _unmerge(y: Tensor, token_to_row: Tensor, backend: str) -> Tensor:
    return _fresh(backends.function(backend, "unmerge")(y, MergePlan(token_to_row, y.shape[-2])), y)


@unmerge.register_fake
def _(y, token_to_row, backend):
    return y.new_empty((*y.shape[:-2], token_to_row.shape[1], y.shape[-1]))


_register_kernels(unmerge, _unmerge)


# ----------------------------------------------------------------------------- attention
@torch.library.custom_op("spark3r::frame_stride_attention", mutates_args=())
def frame_stride_attention(
    q: Tensor, k: Tensor, v: Tensor, num_frames: int, r_kv: int, scale: float, backend: str
) -> Tensor:
    """``softmax(q k_kept^T * scale) v_kept`` over frames ``f % r_kv == 0`` of k, v (B, H, N, D)."""
    return _attention(q, k, v, num_frames, r_kv, scale, "torch")


def _attention(q, k, v, num_frames, r_kv, scale, backend):
    out = backends.function(backend, "frame_stride_attention")(q, k, v, num_frames=num_frames, r_kv=r_kv, scale=scale)
    return _fresh(out, q)


@frame_stride_attention.register_fake
def _(q, k, v, num_frames, r_kv, scale, backend):
    return q.new_empty(q.shape)


_register_kernels(frame_stride_attention, _attention)


@torch.library.custom_op("spark3r::frame_stride_attention_lse", mutates_args=())
def frame_stride_attention_lse(
    q: Tensor, k: Tensor, v: Tensor, num_frames: int, r_kv: int, scale: float, backend: str
) -> tuple[Tensor, Tensor]:
    """``(out, lse)``: :func:`frame_stride_attention` and the natural-log log-sum-exp (B, H, Lq) float32 of each
    row's scaled scores over the kept keys. The forward of training on a fused backend: its backward reads the
    saved ``lse`` instead of recomputing it. ``lse`` carries no gradient."""
    return _attention_lse(q, k, v, num_frames, r_kv, scale, "torch")


def _attention_lse(q, k, v, num_frames, r_kv, scale, backend):
    kw = {"num_frames": num_frames, "r_kv": r_kv, "scale": scale}
    if backend in _SAVES_LSE:
        # One pass: the Triton kernel ("cuda"'s attention too) stores each row's LSE beside its output.
        out, lse = _triton_lse(q, k, v, **kw)
    else:
        out = reference.frame_stride_attention(q, k, v, **kw)
        acc = torch.promote_types(q.dtype, torch.float32)
        k_kept = reference.kept_frames(k, num_frames, r_kv).to(acc)
        lse = torch.logsumexp((q.to(acc) @ k_kept.transpose(-1, -2)) * scale, dim=-1).float()
    return _fresh(out, q), lse.contiguous()


def _triton_lse(q, k, v, **kw) -> tuple[Tensor, Tensor]:
    return backends.function("triton", "frame_stride_attention")(q, k, v, **kw, return_lse=True)


@frame_stride_attention_lse.register_fake
def _(q, k, v, num_frames, r_kv, scale, backend):
    return q.new_empty(q.shape), q.new_empty(q.shape[:3], dtype=torch.float32)


_register_kernels(frame_stride_attention_lse, _attention_lse)

# Backends whose attention backward reads the forward's LSE (the reference recomputes the probabilities).
_SAVES_LSE = ("triton", "cuda")


def attention(q: Tensor, k: Tensor, v: Tensor, num_frames: int, r_kv: int, scale: float, backend: str) -> Tensor:
    """The attention operator for these inputs: with grad on a fused backend, :func:`frame_stride_attention_lse`
    (its LSE is saved for the backward), else :func:`frame_stride_attention`."""
    grad = torch.is_grad_enabled() and (q.requires_grad or k.requires_grad or v.requires_grad)
    if grad and backend in _SAVES_LSE:
        return frame_stride_attention_lse(q, k, v, num_frames, r_kv, scale, backend)[0]
    return frame_stride_attention(q, k, v, num_frames, r_kv, scale, backend)


# ----------------------------------------------------------------------------- autograd
def register_backward(op: str, backend: str, fn: Callable) -> None:
    """Give ``backend`` a backward for ``op``; the API then lets it run inputs that require grad.

    Signatures (gradients in the inputs' dtypes; ``grad`` is the output's gradient):

    - ``"attention"``: ``fn(grad, q, k, v, out, lse, *, num_frames, r_kv, scale) -> (dq, dk, dv)``, ``lse`` the
      (B, H, Lq) float32 row log-sum-exp saved by :func:`frame_stride_attention_lse`, or ``None`` after the
      plain :func:`frame_stride_attention` (a backward that needs it recomputes it)
    - ``"merge"``: ``fn(grad, token_to_row, row_counts) -> dx``
    - ``"unmerge"``: ``fn(grad, token_to_row, num_rows) -> dy``

    Registered here: the reference formulas (``spark3r_kernels.reference``: ``frame_stride_attention_backward``,
    ``merge_backward``, ``unmerge_backward``; the ground truth) for ``"torch"``, and the fused Triton backward
    kernels for ``"triton"`` and ``"cuda"``.
    """
    if op not in ("attention", "merge", "unmerge") or backend not in backends.BACKENDS[1:]:
        raise ValueError(f"register_backward: unknown op={op!r} or backend={backend!r}")
    backends.BACKWARD[(op, backend)] = fn


def _backward_of(op: str, backend: str) -> Callable:
    return backends.BACKWARD.get((op, backend), backends.BACKWARD[(op, "torch")])


def _reference_attention_backward(grad, q, k, v, out, lse, *, num_frames, r_kv, scale):
    # The reference recomputes the probabilities from q and k: no use for the LSE.
    return reference.frame_stride_attention_backward(grad, q, k, v, out, num_frames=num_frames, r_kv=r_kv, scale=scale)


def _fused_attention_backward(grad, q, k, v, out, lse, *, num_frames, r_kv, scale):
    """Triton kernels (FlashAttention-2 style, no atomics): dQ of the given rows, dK/dV written into the kept
    frames' rows of the full-size gradients and zeros into the pruned ones; no gathered copy of K/V."""
    from .triton.attention_backward import frame_stride_attention_backward

    kw = {"num_frames": num_frames, "r_kv": r_kv, "scale": scale}
    if lse is None:  # the plain operator saved none: the Triton forward recomputes it
        lse = _triton_lse(q, k, v, **kw)[1]
    return frame_stride_attention_backward(q, k, v, out, grad, lse, **kw)


def _fused_merge_backward(grad, token_to_row, row_counts):
    """Triton: each token gets its row's gradient over the row's size (a scaled gather)."""
    from .triton.merge_unmerge import merge_backward

    return merge_backward(grad, MergePlan(token_to_row, row_counts.shape[1], None, {"row_counts": row_counts}))


def _fused_unmerge_backward(grad, token_to_row, num_rows):
    """Triton: each row gets the sum of its tokens' gradients, in CSR order (deterministic, no atomics)."""
    from .triton.merge_unmerge import unmerge_backward

    return unmerge_backward(grad, MergePlan(token_to_row, num_rows))


register_backward("attention", "torch", _reference_attention_backward)
register_backward("merge", "torch", reference.merge_backward)
register_backward("unmerge", "torch", reference.unmerge_backward)
# csrc has no backward: the CUDA backend's forward kernels train with the Triton backward kernels.
for _backend in ("triton", "cuda"):
    register_backward("attention", _backend, _fused_attention_backward)
    register_backward("merge", _backend, _fused_merge_backward)
    register_backward("unmerge", _backend, _fused_unmerge_backward)


def _merge_setup(ctx, inputs, output):
    _, token_to_row, row_counts, ctx.backend = inputs
    ctx.save_for_backward(token_to_row, row_counts)


def _merge_backward(ctx, grad):
    token_to_row, row_counts = ctx.saved_tensors
    return merge_backward(grad, token_to_row, row_counts, ctx.backend), None, None, None


def _unmerge_setup(ctx, inputs, output):
    y, token_to_row, ctx.backend = inputs
    ctx.num_rows = y.shape[-2]
    ctx.save_for_backward(token_to_row)


def _unmerge_backward(ctx, grad):
    (token_to_row,) = ctx.saved_tensors
    return unmerge_backward(grad, token_to_row, ctx.num_rows, ctx.backend), None, None


def _attention_setup(ctx, inputs, output):
    q, k, v, ctx.num_frames, ctx.r_kv, ctx.scale, ctx.backend = inputs
    ctx.save_for_backward(q, k, v, output, None)


def _attention_lse_setup(ctx, inputs, output):
    q, k, v, ctx.num_frames, ctx.r_kv, ctx.scale, ctx.backend = inputs
    out, lse = output
    ctx.mark_non_differentiable(lse)
    ctx.save_for_backward(q, k, v, out, lse)


def _attention_backward(ctx, grad, *_):  # the LSE's gradient (the training forward's second output): none
    q, k, v, out, lse = ctx.saved_tensors
    args = (ctx.num_frames, ctx.r_kv, ctx.scale, ctx.backend)
    dq, dk, dv = frame_stride_attention_backward(grad, q, k, v, out, lse, *args)
    return dq, dk, dv, None, None, None, None


# Every backward is an operator of its own: compiled graphs keep it opaque, as they keep the forward (tracing
# cannot run a Triton kernel on fake tensors, and inductor would otherwise lower the reference's matmuls over the
# data-dependent row count R, and guard on it).
@torch.library.custom_op("spark3r::merge_backward", mutates_args=())
def merge_backward(grad: Tensor, token_to_row: Tensor, row_counts: Tensor, backend: str) -> Tensor:
    """``dx`` of ``spark3r::merge``: (B, H, R, D) or (B, R, C) -> (B, H, N, D) or (B, N, C)."""
    return _fresh(_backward_of("merge", backend)(grad, token_to_row, row_counts), grad)


@merge_backward.register_fake
def _(grad, token_to_row, row_counts, backend):
    return grad.new_empty((*grad.shape[:-2], token_to_row.shape[1], grad.shape[-1]))


@torch.library.custom_op("spark3r::unmerge_backward", mutates_args=())
def unmerge_backward(grad: Tensor, token_to_row: Tensor, num_rows: int, backend: str) -> Tensor:
    """``dy`` of ``spark3r::unmerge``: (B, H, N, D) or (B, N, C) -> (B, H, R, D) or (B, R, C), ``R = num_rows``."""
    return _fresh(_backward_of("unmerge", backend)(grad, token_to_row, num_rows), grad)


@unmerge_backward.register_fake
def _(grad, token_to_row, num_rows, backend):
    return grad.new_empty((*grad.shape[:-2], num_rows, grad.shape[-1]))


@torch.library.custom_op("spark3r::frame_stride_attention_backward", mutates_args=())
def frame_stride_attention_backward(
    grad: Tensor,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    out: Tensor,
    lse: Tensor | None,
    num_frames: int,
    r_kv: int,
    scale: float,
    backend: str,
) -> tuple[Tensor, Tensor, Tensor]:
    """``(dq, dk, dv)`` of ``spark3r::frame_stride_attention`` (the backward registered for ``backend``);
    ``lse`` is the forward's (B, H, Lq) float32 row log-sum-exp, or ``None`` when it was not saved."""
    fn = _backward_of("attention", backend)
    dq, dk, dv = fn(grad, q, k, v, out, lse, num_frames=num_frames, r_kv=r_kv, scale=scale)
    return dq.contiguous(), dk.contiguous(), dv.contiguous()


@frame_stride_attention_backward.register_fake
def _(grad, q, k, v, out, lse, num_frames, r_kv, scale, backend):
    return q.new_empty(q.shape), k.new_empty(k.shape), v.new_empty(v.shape)


merge.register_autograd(_merge_backward, setup_context=_merge_setup)
unmerge.register_autograd(_unmerge_backward, setup_context=_unmerge_setup)
frame_stride_attention.register_autograd(_attention_backward, setup_context=_attention_setup)
frame_stride_attention_lse.register_autograd(_attention_backward, setup_context=_attention_lse_setup)


# ----------------------------------------------------------------------------- q/k prologue
# ``spark3r::qk_prologue(qkv, q_weight, q_bias, q_eps, k_weight, k_bias, k_eps, pos, rope_base, out_dtype,
# backend) -> (q, k)``: LayerNorm over the head dim and 2-D RoPE of q and k read from the packed qkv projection
# (B, N, 3, H, D), in fp32, written (B, H, N, D) in ``out_dtype`` (spark3r_kernels.reference.qk_prologue).
# An operator so that accelerated models trace through the fused attention forward under torch.compile; it has
# no autograd formula: spark3r_kernels.integrations.prologue calls it only when no gradient is needed.
@torch.library.custom_op("spark3r::qk_prologue", mutates_args=())
def qk_prologue(
    qkv: Tensor,
    q_weight: Tensor | None,
    q_bias: Tensor | None,
    q_eps: float | None,
    k_weight: Tensor | None,
    k_bias: Tensor | None,
    k_eps: float | None,
    pos: Tensor | None,
    rope_base: float | None,
    out_dtype: torch.dtype,
    backend: str,
    rope_in_out_dtype: bool = False,
) -> tuple[Tensor, Tensor]:
    """``(q, k)``, each (B, H, N, D) of ``out_dtype``, contiguous; ``backend`` is ``"torch"`` or ``"triton"``;
    ``rope_in_out_dtype``: the norm's result cast, then the RoPE in ``out_dtype`` (pi3's order)."""
    return _qk_prologue(
        qkv, q_weight, q_bias, q_eps, k_weight, k_bias, k_eps, pos, rope_base, out_dtype, "torch", rope_in_out_dtype
    )


def _qk_prologue(
    qkv, q_weight, q_bias, q_eps, k_weight, k_bias, k_eps, pos, rope_base, out_dtype, backend, rope_in_out_dtype=False
):
    fn = backends.function(backend, "qk_prologue")
    q, k = fn(
        qkv,
        q_weight=q_weight,
        q_bias=q_bias,
        q_eps=q_eps,
        k_weight=k_weight,
        k_bias=k_bias,
        k_eps=k_eps,
        pos=pos,
        rope_base=rope_base,
        out_dtype=out_dtype,
        rope_in_out_dtype=rope_in_out_dtype,
    )
    return q.contiguous(), k.contiguous()


@qk_prologue.register_fake
def _(
    qkv, q_weight, q_bias, q_eps, k_weight, k_bias, k_eps, pos, rope_base, out_dtype, backend, rope_in_out_dtype=False
):
    B, N, _, H, D = qkv.shape
    return qkv.new_empty((B, H, N, D), dtype=out_dtype), qkv.new_empty((B, H, N, D), dtype=out_dtype)


_register_kernels(qk_prologue, _qk_prologue)
__all__ += ["qk_prologue"]


# ``spark3r::norm_rope(x, weight, bias, eps, pos, rope_base, out_dtype, backend) -> (B, H, N, D)``: the prologue of
# one tensor, ``x`` a (B, N, H, D) view of q (or of k) alone, for the fused module forward of a reduced global
# layer, whose queries cover every token while its keys cover the kept frames only (two token counts, so not one
# qk_prologue launch).
@torch.library.custom_op("spark3r::norm_rope", mutates_args=())
def norm_rope(
    x: Tensor,
    weight: Tensor | None,
    bias: Tensor | None,
    eps: float | None,
    pos: Tensor | None,
    rope_base: float | None,
    out_dtype: torch.dtype,
    backend: str,
    rope_in_out_dtype: bool = False,
) -> Tensor:
    """LayerNorm over the head dim (``eps=None``: none) and 2-D RoPE (``pos=None``: none) of ``x`` (B, N, H, D),
    any strides, in fp32 (``rope_in_out_dtype``: the RoPE in ``out_dtype``, as in :func:`qk_prologue`):
    (B, H, N, D) of ``out_dtype``, contiguous; ``backend`` is ``"torch"`` or ``"triton"``."""
    return _norm_rope(x, weight, bias, eps, pos, rope_base, out_dtype, "torch", rope_in_out_dtype)


def _norm_rope(x, weight, bias, eps, pos, rope_base, out_dtype, backend, rope_in_out_dtype=False):
    # x in both slots of the q/k prologue (slot stride 0), with the same norm in both: the two rows it computes of
    # each token are the same values, so the fused kernel writes them into one output (the second store rewrites
    # identical bits), and the read of the second slot hits the cache lines of the first. No second buffer.
    B, N, H, D = x.shape
    packed = x.unsqueeze(2).expand(B, N, 3, H, D)
    norm = dict(q_weight=weight, q_bias=bias, q_eps=eps, k_weight=weight, k_bias=bias, k_eps=eps)
    kw = dict(norm, pos=pos, rope_base=rope_base, out_dtype=out_dtype, rope_in_out_dtype=rope_in_out_dtype)
    if backend == "triton":
        out = torch.empty((B, H, N, D), dtype=out_dtype, device=x.device)
        return backends.function(backend, "qk_prologue")(packed, **kw, out=(out, out))[0]
    return backends.function(backend, "qk_prologue")(packed, **kw)[0].contiguous()


@norm_rope.register_fake
def _(x, weight, bias, eps, pos, rope_base, out_dtype, backend, rope_in_out_dtype=False):
    B, N, H, D = x.shape
    return x.new_empty((B, H, N, D), dtype=out_dtype)


_register_kernels(norm_rope, _norm_rope)
__all__ += ["norm_rope"]
