"""The q/k prologue of DINOv2-style attention (LayerNorm over the head dim, 2-D RoPE, cast), fused in Triton.

``q, k = qk_prologue(qkv_view, ...)`` reads q and k straight from the packed qkv Linear output
(``(B, N, 3, H, D)`` view, any strides), normalises and rotates them in fp32 registers and writes each once as
a contiguous ``(B, H, N, D)`` tensor of the output dtype: one read and one write of q and k, where the models'
own code runs a LayerNorm and about twenty elementwise passes over fp32 copies (and a host sync for the
RoPE table size). The reference is :func:`spark3r_kernels.reference.qk_prologue`.

Design choices (why, not what):

- One program per ``(BLOCK_N tokens, batch element)``, looping over every head for q and k: the RoPE angles
  depend on the token only, so each program computes its ``BLOCK_N x D/2`` cos/sin once and reuses them for
  ``2 H`` rows (per head, the accurate cos/sin would be ``2 H`` times the work, comparable to the memory time).
- A head row is handled as four quarters ``(y1, y2, x1, x2)`` of ``D / 4`` features: RoPE pairs feature ``i``
  with ``i + D/4`` inside each half, so with quarters both partners of a pair sit in registers of the same
  thread and every load and store stays a contiguous vector (no gather of the rotated partner).
- cos/sin are computed from ``position * inv_freq`` in fp32 (one product, as the models' table is), with
  libdevice's accurate ``cosf``/``sinf`` on the GPU (torch's own CUDA cos/sin): no table, so no host sync for
  its size and any position works. ``inv_freq`` itself comes from the reference's torch ops on the device.
- LayerNorm is two-pass in registers (mean, then the centred sum of squares): the row is already loaded.
- 64-bit token offsets: ``B * N * 3 * H * D`` passes 2^31 at 1,000 frames of DA3-Giant. Nothing that changes
  with the frame count is specialized on: not the token count, not the positions' batch stride (``2 N``), and
  the batch and head strides of q/k/v are typed int64 and stay multiples of 16 (their specialization, which
  keeps every row access a 16-byte vector, is the same for every N), so a video of a new length compiles
  nothing.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl
from triton.language.extra import libdevice

from ..reference.norm_rope import rope_inv_freq
from . import _interpreter
from ._launch import on_device

__all__ = ["qk_prologue"]

_interpreter.install()

_INV_FREQ: dict[tuple, torch.Tensor] = {}


# ----------------------------------------------------------------------------- kernel
@triton.jit
def _load_quarters(src, s_d, mask, Q: tl.constexpr, BLOCK_Q: tl.constexpr):
    offs = tl.arange(0, BLOCK_Q)[None, :] * s_d
    x0 = tl.load(src + offs, mask=mask, other=0.0).to(tl.float32)
    x1 = tl.load(src + (offs + Q * s_d), mask=mask, other=0.0).to(tl.float32)
    x2 = tl.load(src + (offs + 2 * Q * s_d), mask=mask, other=0.0).to(tl.float32)
    x3 = tl.load(src + (offs + 3 * Q * s_d), mask=mask, other=0.0).to(tl.float32)
    return x0, x1, x2, x3


@triton.jit
def _layer_norm(x0, x1, x2, x3, w_ptr, b_ptr, eps, j_ok, D: tl.constexpr, Q: tl.constexpr, BLOCK_Q: tl.constexpr,
                EVEN: tl.constexpr, AFFINE_W: tl.constexpr, AFFINE_B: tl.constexpr):  # fmt: skip
    mean = (tl.sum(x0, axis=1) + tl.sum(x1, axis=1) + tl.sum(x2, axis=1) + tl.sum(x3, axis=1)) / D
    c0 = x0 - mean[:, None]
    c1 = x1 - mean[:, None]
    c2 = x2 - mean[:, None]
    c3 = x3 - mean[:, None]
    if not EVEN:  # padding lanes of a quarter (D/4 not a power of two) hold -mean: keep them out of the variance
        c0 = tl.where(j_ok[None, :], c0, 0.0)
        c1 = tl.where(j_ok[None, :], c1, 0.0)
        c2 = tl.where(j_ok[None, :], c2, 0.0)
        c3 = tl.where(j_ok[None, :], c3, 0.0)
    var = (tl.sum(c0 * c0, axis=1) + tl.sum(c1 * c1, axis=1) + tl.sum(c2 * c2, axis=1) + tl.sum(c3 * c3, axis=1)) / D
    rstd = (1.0 / tl.sqrt_rn(var + eps))[:, None]
    c0 = c0 * rstd
    c1 = c1 * rstd
    c2 = c2 * rstd
    c3 = c3 * rstd
    offs = tl.arange(0, BLOCK_Q)
    if AFFINE_W:
        c0 = c0 * tl.load(w_ptr + offs, mask=j_ok, other=0.0).to(tl.float32)[None, :]
        c1 = c1 * tl.load(w_ptr + Q + offs, mask=j_ok, other=0.0).to(tl.float32)[None, :]
        c2 = c2 * tl.load(w_ptr + 2 * Q + offs, mask=j_ok, other=0.0).to(tl.float32)[None, :]
        c3 = c3 * tl.load(w_ptr + 3 * Q + offs, mask=j_ok, other=0.0).to(tl.float32)[None, :]
    if AFFINE_B:
        c0 = c0 + tl.load(b_ptr + offs, mask=j_ok, other=0.0).to(tl.float32)[None, :]
        c1 = c1 + tl.load(b_ptr + Q + offs, mask=j_ok, other=0.0).to(tl.float32)[None, :]
        c2 = c2 + tl.load(b_ptr + 2 * Q + offs, mask=j_ok, other=0.0).to(tl.float32)[None, :]
        c3 = c3 + tl.load(b_ptr + 3 * Q + offs, mask=j_ok, other=0.0).to(tl.float32)[None, :]
    return c0, c1, c2, c3


@triton.jit
def _rounded(x, ty, ROUND: tl.constexpr):
    """``x`` rounded to ``ty`` and back to fp32 when ``ROUND`` (a torch op on ``ty`` tensors rounds its result)."""
    if ROUND:
        x = x.to(ty).to(tl.float32)
    return x


@triton.jit
def _transform(x0, x1, x2, x3, w_ptr, b_ptr, eps, j_ok, cos_y, sin_y, cos_x, sin_x, ty,
               D: tl.constexpr, Q: tl.constexpr, BLOCK_Q: tl.constexpr, EVEN: tl.constexpr, NORM: tl.constexpr,
               AFFINE_W: tl.constexpr, AFFINE_B: tl.constexpr, ROPE: tl.constexpr, R: tl.constexpr):  # fmt: skip
    """LayerNorm then RoPE of one head row tile (``BLOCK_N`` tokens, four quarters) of q or k, in fp32; with ``R``
    (``rope_in_out_dtype``) the norm's result and every product and sum of the RoPE are rounded to ``ty``."""
    if NORM:
        x0, x1, x2, x3 = _layer_norm(x0, x1, x2, x3, w_ptr, b_ptr, eps, j_ok, D, Q, BLOCK_Q, EVEN, AFFINE_W, AFFINE_B)
    x0, x1, x2, x3 = _rounded(x0, ty, R), _rounded(x1, ty, R), _rounded(x2, ty, R), _rounded(x3, ty, R)
    if ROPE:
        # The models' ``t * cos + rotate_half(t) * sin`` per direction, rotate_half(a, b) = (-b, a). With R each
        # product rounds before the sum, as two torch ops do (the rounding also keeps them from contracting into
        # an FMA); -(b * sin) rounds like (-b) * sin.
        y0 = _rounded(_rounded(x0 * cos_y, ty, R) - _rounded(x1 * sin_y, ty, R), ty, R)
        y1 = _rounded(_rounded(x1 * cos_y, ty, R) + _rounded(x0 * sin_y, ty, R), ty, R)
        y2 = _rounded(_rounded(x2 * cos_x, ty, R) - _rounded(x3 * sin_x, ty, R), ty, R)
        y3 = _rounded(_rounded(x3 * cos_x, ty, R) + _rounded(x2 * sin_x, ty, R), ty, R)
        x0, x1, x2, x3 = y0, y1, y2, y3
    return x0, x1, x2, x3


@triton.jit
def _store_quarters(dst, x0, x1, x2, x3, mask, Q: tl.constexpr, BLOCK_Q: tl.constexpr):
    offs = tl.arange(0, BLOCK_Q)[None, :]
    ty = dst.dtype.element_ty
    tl.store(dst + offs, x0.to(ty), mask=mask)
    tl.store(dst + (offs + Q), x1.to(ty), mask=mask)
    tl.store(dst + (offs + 2 * Q), x2.to(ty), mask=mask)
    tl.store(dst + (offs + 3 * Q), x3.to(ty), mask=mask)


@triton.jit(do_not_specialize=["N", "p_b"])
def _qk_prologue_kernel(
    qkv_ptr,
    q_ptr,
    k_ptr,
    pos_ptr,
    inv_freq_ptr,
    qw_ptr,
    qb_ptr,
    kw_ptr,
    kb_ptr,
    N,
    H,
    s_b: tl.int64,
    s_n: tl.int64,
    s_3,
    s_h,
    s_d,
    p_b: tl.int64,
    p_n,
    p_c,
    o_b: tl.int64,
    o_h: tl.int64,
    o_n,
    q_eps,
    k_eps,
    D: tl.constexpr,
    BLOCK_Q: tl.constexpr,
    BLOCK_N: tl.constexpr,
    Q_NORM: tl.constexpr,
    Q_W: tl.constexpr,
    Q_B: tl.constexpr,
    K_NORM: tl.constexpr,
    K_W: tl.constexpr,
    K_B: tl.constexpr,
    ROPE: tl.constexpr,
    ROPE_IN_OUT_DTYPE: tl.constexpr,
    ACCURATE_TRIG: tl.constexpr,
):
    Q: tl.constexpr = D // 4
    EVEN: tl.constexpr = BLOCK_Q == Q
    b = tl.program_id(1).to(tl.int64)
    tok = tl.program_id(0) * BLOCK_N + tl.arange(0, BLOCK_N)
    n_ok = tok < N
    tok = tok.to(tl.int64)
    offs_j = tl.arange(0, BLOCK_Q)
    j_ok = offs_j < Q
    mask = n_ok[:, None] & j_ok[None, :]
    ty = q_ptr.dtype.element_ty
    R: tl.constexpr = ROPE_IN_OUT_DTYPE

    cos_y = tl.zeros([BLOCK_N, BLOCK_Q], dtype=tl.float32)
    sin_y = cos_y
    cos_x = cos_y
    sin_x = cos_y
    if ROPE:
        p = pos_ptr + b * p_b + tok * p_n
        py = tl.load(p, mask=n_ok, other=0).to(tl.float32)
        px = tl.load(p + p_c, mask=n_ok, other=0).to(tl.float32)
        inv = tl.load(inv_freq_ptr + offs_j, mask=j_ok, other=0.0)
        # With R, pi3's table: angles cast to the output dtype, then cos/sin of those in it.
        ay = _rounded(py[:, None] * inv[None, :], ty, R)
        ax = _rounded(px[:, None] * inv[None, :], ty, R)
        if ACCURATE_TRIG:
            cos_y = libdevice.cos(ay)
            sin_y = libdevice.sin(ay)
            cos_x = libdevice.cos(ax)
            sin_x = libdevice.sin(ax)
        else:  # the interpreter (NumPy) has no libdevice
            cos_y = tl.cos(ay)
            sin_y = tl.sin(ay)
            cos_x = tl.cos(ax)
            sin_x = tl.sin(ax)
        cos_y, sin_y = _rounded(cos_y, ty, R), _rounded(sin_y, ty, R)
        cos_x, sin_x = _rounded(cos_x, ty, R), _rounded(sin_x, ty, R)

    src = qkv_ptr + b * s_b + tok[:, None] * s_n
    dst = b * o_b + tok[:, None] * o_n
    for h in range(0, H):
        src_h = src + h * s_h
        dst_h = dst + h * o_h
        # Both rows are loaded before either is stored: the stores could alias the loads as far as the compiler
        # knows, so this order is what keeps two head rows of reads in flight.
        q0, q1, q2, q3 = _load_quarters(src_h, s_d, mask, Q, BLOCK_Q)
        k0, k1, k2, k3 = _load_quarters(src_h + s_3, s_d, mask, Q, BLOCK_Q)
        q0, q1, q2, q3 = _transform(q0, q1, q2, q3, qw_ptr, qb_ptr, q_eps, j_ok, cos_y, sin_y, cos_x, sin_x, ty,
                                    D, Q, BLOCK_Q, EVEN, Q_NORM, Q_W, Q_B, ROPE, R)  # fmt: skip
        _store_quarters(q_ptr + dst_h, q0, q1, q2, q3, mask, Q, BLOCK_Q)
        k0, k1, k2, k3 = _transform(k0, k1, k2, k3, kw_ptr, kb_ptr, k_eps, j_ok, cos_y, sin_y, cos_x, sin_x, ty,
                                    D, Q, BLOCK_Q, EVEN, K_NORM, K_W, K_B, ROPE, R)  # fmt: skip
        _store_quarters(k_ptr + dst_h, k0, k1, k2, k3, mask, Q, BLOCK_Q)


# ----------------------------------------------------------------------------- launcher
def _inv_freq(head_dim: int, base: float, device: torch.device) -> torch.Tensor:
    """The reference's ``inv_freq`` on ``device``, cached (it is a handful of floats per head dim and base)."""
    key = (head_dim, float(base), device)
    table = _INV_FREQ.get(key)
    if table is None:
        table = _INV_FREQ[key] = rope_inv_freq(head_dim, base, device).contiguous()
    return table


def default_config(head_dim: int) -> dict:
    """``BLOCK_N`` (tokens per program) and ``num_warps``: about 4,096 elements per head row tile (64 tokens at
    D = 64), so that a tile's q and k quarters and the program's cos/sin stay in registers (154 registers a
    thread, no spills, on sm_90 at D = 64). Under the interpreter, whose cost is per program and per operation
    rather than per element, 128 tokens."""
    if _interpreter.interpreting():
        return {"BLOCK_N": 128, "num_warps": 4}
    return {"BLOCK_N": max(8, min(128, 4096 // triton.next_power_of_2(head_dim))), "num_warps": 4}


def _check_param(t: torch.Tensor | None, name: str, D: int, device: torch.device) -> None:
    if t is not None and (t.shape != (D,) or t.device != device or not t.is_floating_point()):
        raise ValueError(
            f"{name} must be a floating ({D},) tensor on {device}, got {tuple(t.shape)} {t.dtype} on {t.device}"
        )


def _launch_args(
    qkv, q_out, k_out, norms: tuple, pos, rope_base, config: dict | None, rope_in_out_dtype: bool = False
) -> tuple[tuple, tuple, dict]:
    """``(grid, positional args, keyword args)`` of one launch on checked inputs (also what the cold-start test binds);
    ``pos=None``: no rotation."""
    B, N, _, H, D = qkv.shape
    q_weight, q_bias, q_eps, k_weight, k_bias, k_eps = norms
    rope = pos is not None
    if rope:
        pos = pos.expand(B, N, 2)
        inv_freq = _inv_freq(D, rope_base, qkv.device)
        p_b, p_n, p_c = pos.stride()
    else:
        pos, inv_freq, (p_b, p_n, p_c) = qkv, qkv, (0, 0, 0)  # never read
    cfg = config or default_config(D)
    dummy = q_out  # pointer arguments that a constexpr flag keeps from being read
    args = (
        qkv,
        q_out,
        k_out,
        pos,
        inv_freq,
        dummy if q_weight is None else q_weight,
        dummy if q_bias is None else q_bias,
        dummy if k_weight is None else k_weight,
        dummy if k_bias is None else k_bias,
        N,
        H,
        *qkv.stride(),
        p_b,
        p_n,
        p_c,
        *q_out.stride()[:3],
        0.0 if q_eps is None else float(q_eps),
        0.0 if k_eps is None else float(k_eps),
    )
    kwargs = dict(
        D=D,
        BLOCK_Q=triton.next_power_of_2(D // 4),
        BLOCK_N=cfg["BLOCK_N"],
        Q_NORM=q_eps is not None,
        Q_W=q_eps is not None and q_weight is not None,
        Q_B=q_eps is not None and q_bias is not None,
        K_NORM=k_eps is not None,
        K_W=k_eps is not None and k_weight is not None,
        K_B=k_eps is not None and k_bias is not None,
        ROPE=rope,
        # Rounding to fp32 is the identity: an fp32 output compiles the same kernel with or without it.
        ROPE_IN_OUT_DTYPE=rope_in_out_dtype and q_out.dtype != torch.float32,
        # libdevice's cosf/sinf (torch's own on CUDA); the interpreter's NumPy has no libdevice
        ACCURATE_TRIG=not _interpreter.interpreting(),
        num_warps=cfg["num_warps"],
    )
    if kwargs["ROPE_IN_OUT_DTYPE"]:
        # torch rounds each product before the sum; an FMA would round once (and LLVM narrows the rounded fp32
        # products and sums into exact bf16/fp16 ones, which it would then contract).
        kwargs["enable_fp_fusion"] = False
    return (triton.cdiv(N, cfg["BLOCK_N"]), B), args, kwargs


@torch.no_grad()
def qk_prologue(
    qkv: torch.Tensor,
    *,
    q_weight: torch.Tensor | None = None,
    q_bias: torch.Tensor | None = None,
    q_eps: float | None = None,
    k_weight: torch.Tensor | None = None,
    k_bias: torch.Tensor | None = None,
    k_eps: float | None = None,
    pos: torch.Tensor | None = None,
    rope_base: float | None = None,
    out_dtype: torch.dtype | None = None,
    out: tuple[torch.Tensor, torch.Tensor] | None = None,
    config: dict | None = None,
    rope_in_out_dtype: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """q and k of a packed qkv projection after LayerNorm over the head dim and 2-D RoPE (fp32), cast; fused.

    Same arguments and result as :func:`spark3r_kernels.reference.qk_prologue`, whose docstring has the math.

    Parameters
    ----------
    qkv : (B, N, 3, H, D) tensor
        float32, float16 or bfloat16, any strides (``linear(x).reshape(B, N, 3, H, D)`` of the packed projection,
        or any other view); ``D`` a multiple of 4.
    q_weight, q_bias, k_weight, k_bias : (D,) tensors, optional
        LayerNorm affine parameters, any floating dtype (read as fp32).
    q_eps, k_eps : float, optional
        LayerNorm epsilon, ``None`` for no norm.
    pos : (B, N, 2) integer tensor, optional
        ``(y, x)`` per token, any strides (a batch stride of 0 broadcasts one set of positions).
    rope_base : float, optional
        RoPE frequency base; ``None`` or ``pos=None``: no rotation.
    out_dtype : torch.dtype, optional
        float32, float16 or bfloat16 (default ``qkv.dtype``).
    out : (q, k), optional
        Preallocated results, each ``(B, H, N, D)`` of ``out_dtype`` on qkv's device with ``stride(-1) == 1``;
        every element is written.
    config : dict, optional
        Benchmarks only: ``{"BLOCK_N": ..., "num_warps": ...}`` instead of :func:`default_config`.
    rope_in_out_dtype : bool
        pi3's order: the norm's result rounded to ``out_dtype`` and the RoPE (its angles, cos/sin, every
        product and sum) rounded to it at each step, as torch ops on tensors of that dtype compute.

    Returns
    -------
    q, k : (B, H, N, D) tensors of ``out_dtype`` (contiguous unless ``out`` was given)
    """
    if qkv.dim() != 5 or qkv.shape[2] != 3:
        raise ValueError(f"qkv must be (B, N, 3, H, D), got shape {tuple(qkv.shape)}")
    B, N, _, H, D = qkv.shape
    if D % 4 or D == 0:
        raise ValueError(f"qk_prologue needs a head dim that is a positive multiple of 4, got D={D}")
    kernel_dtypes = (torch.float32, torch.float16, torch.bfloat16)
    out_dtype = qkv.dtype if out_dtype is None else out_dtype
    if qkv.dtype not in kernel_dtypes or out_dtype not in kernel_dtypes:
        raise TypeError(f"qk_prologue runs float32, float16 or bfloat16, got qkv {qkv.dtype}, out_dtype {out_dtype}")
    device = qkv.device
    for t, name in ((q_weight, "q_weight"), (q_bias, "q_bias"), (k_weight, "k_weight"), (k_bias, "k_bias")):
        _check_param(t, name, D, device)
    q_weight, q_bias, k_weight, k_bias = (
        None if t is None else t.contiguous() for t in (q_weight, q_bias, k_weight, k_bias)
    )
    rope = rope_base is not None and pos is not None
    if rope and (
        tuple(pos.shape) not in ((B, N, 2), (1, N, 2))
        or pos.dtype not in (torch.int32, torch.int64)
        or pos.device != device
    ):
        raise ValueError(
            f"pos must be a (B, N, 2) = ({B}, {N}, 2) int32/int64 tensor on {device}, got {tuple(pos.shape)} "
            f"{pos.dtype} on {pos.device}"
        )
    if out is None:
        q_out = torch.empty((B, H, N, D), dtype=out_dtype, device=device)
        k_out = torch.empty((B, H, N, D), dtype=out_dtype, device=device)
    else:
        q_out, k_out = out
        for t, name in ((q_out, "out[0]"), (k_out, "out[1]")):
            if t.shape != (B, H, N, D) or t.dtype != out_dtype or t.device != device or t.stride(-1) != 1:
                raise ValueError(
                    f"{name} must be a ({B}, {H}, {N}, {D}) {out_dtype} tensor on {device} with stride(-1) == 1, "
                    f"got {tuple(t.shape)} {t.dtype} on {t.device}, strides {t.stride()}"
                )
        if q_out.stride() != k_out.stride():
            raise ValueError(f"out tensors must share strides, got {q_out.stride()} and {k_out.stride()}")
    if q_out.numel() == 0:
        return q_out, k_out
    norms = (q_weight, q_bias, q_eps, k_weight, k_bias, k_eps)
    grid, args, kwargs = _launch_args(
        qkv, q_out, k_out, norms, pos if rope else None, rope_base, config, rope_in_out_dtype
    )
    with on_device(qkv):
        _qk_prologue_kernel[grid](*args, **kwargs)
    return q_out, k_out
