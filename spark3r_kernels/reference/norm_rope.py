"""The q/k prologue of DINOv2-style attention with 2-D RoPE (Depth-Anything-3, VGGT), in PyTorch.

What those models compute between their packed ``qkv`` Linear and SDPA::

    qkv = linear(x).reshape(B, N, 3, H, D).permute(2, 0, 3, 1, 4)
    q, k = q_norm(qkv[0]), k_norm(qkv[1])          # LayerNorm over D (fp32 under CUDA autocast) or Identity
    q, k = rope(q, pos), rope(k, pos)               # RotaryPositionEmbedding2D, pos (B, N, 2) = (y, x)
    sdpa(q, k, v)                                   # autocast casts q, k to its dtype

:func:`qk_prologue` is that, with every step in float32 and one cast at the end. :func:`rope2d` is the models'
RoPE formula exactly (its frequency table built the way ``_compute_frequency_components`` builds it, looked up
by position), so on float32 inputs this equals the models' own modules; the fused kernel
(``spark3r_kernels.triton.qk_prologue``) is compared against it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["qk_prologue", "rope2d", "rope_frequency_table", "rope_inv_freq"]


def rope_inv_freq(head_dim: int, base: float, device: torch.device | str | None = None) -> Tensor:
    """The ``D / 4`` inverse frequencies of a 2-D RoPE over head dim ``D``, float32: ``1 / base ** (2i / (D/2))``.

    Computed with the ops, order and dtype of the models' ``_compute_frequency_components`` (each spatial
    direction rotates ``D / 2`` features, in pairs ``(i, i + D/4)``), on ``device``.
    """
    feature_dim = head_dim // 2
    exponents = torch.arange(0, feature_dim, 2, device=device).float() / feature_dim
    return 1.0 / (base**exponents)


def rope_frequency_table(
    head_dim: int, base: float, seq_len: int, device: torch.device | str | None, dtype: torch.dtype
) -> tuple[Tensor, Tensor]:
    """``(cos, sin)``, each ``(seq_len, D / 2)`` in ``dtype``: the models' table for positions ``0 .. seq_len - 1``
    (angles ``position * inv_freq`` in float32, cast to ``dtype``, duplicated over both halves of a direction)."""
    inv_freq = rope_inv_freq(head_dim, base, device)
    positions = torch.arange(seq_len, device=device, dtype=inv_freq.dtype)
    angles = torch.einsum("i,j->ij", positions, inv_freq).to(dtype)
    angles = torch.cat((angles, angles), dim=-1)
    return angles.cos().to(dtype), angles.sin().to(dtype)


def _rotate(x: Tensor) -> Tensor:
    half = x.shape[-1] // 2
    return torch.cat((-x[..., half:], x[..., :half]), dim=-1)


def _rope1d(tokens: Tensor, positions: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    cos = F.embedding(positions, cos)[:, None, :, :]
    sin = F.embedding(positions, sin)[:, None, :, :]
    return tokens * cos + _rotate(tokens) * sin


def rope2d(tokens: Tensor, pos: Tensor, base: float) -> Tensor:
    """2-D rotary embedding of ``tokens`` at integer positions ``pos``, computed in ``tokens.dtype``.

    Parameters
    ----------
    tokens : (B, H, N, D) tensor
        ``D`` a multiple of 4: the first ``D / 2`` features rotate with the y position, the rest with x.
    pos : (B, N, 2) integer tensor
        ``(y, x)`` of every token, non-negative (special tokens have their own, e.g. 0).
    base : float
        The frequency base (``RotaryPositionEmbedding2D.base_frequency``, 100 in DA3 and VGGT).

    Returns
    -------
    (B, H, N, D) tensor in ``tokens.dtype``
    """
    if tokens.shape[-1] % 4:
        raise ValueError(f"rope2d needs a head dim that is a multiple of 4, got D={tokens.shape[-1]}")
    feature_dim = tokens.shape[-1] // 2
    cos, sin = rope_frequency_table(feature_dim * 2, base, int(pos.max()) + 1, tokens.device, tokens.dtype)
    vertical, horizontal = tokens.chunk(2, dim=-1)
    vertical = _rope1d(vertical, pos[..., 0], cos, sin)
    horizontal = _rope1d(horizontal, pos[..., 1], cos, sin)
    return torch.cat((vertical, horizontal), dim=-1)


def _norm(x: Tensor, weight: Tensor | None, bias: Tensor | None, eps: float | None) -> Tensor:
    if eps is None:
        return x
    w = None if weight is None else weight.float()
    b = None if bias is None else bias.float()
    return F.layer_norm(x, (x.shape[-1],), w, b, eps)


def qk_prologue(
    qkv: Tensor,
    *,
    q_weight: Tensor | None = None,
    q_bias: Tensor | None = None,
    q_eps: float | None = None,
    k_weight: Tensor | None = None,
    k_bias: Tensor | None = None,
    k_eps: float | None = None,
    pos: Tensor | None = None,
    rope_base: float | None = None,
    out_dtype: torch.dtype | None = None,
    rope_in_out_dtype: bool = False,
) -> tuple[Tensor, Tensor]:
    """q and k of a packed qkv projection after LayerNorm over the head dim and 2-D RoPE, in float32, then cast
    (or, with ``rope_in_out_dtype``, cast after the norm and rotated in ``out_dtype``).

    Parameters
    ----------
    qkv : (B, N, 3, H, D) tensor
        The qkv Linear's output viewed per head (``linear(x).reshape(B, N, 3, H, D)``); any strides, any float
        dtype. Index 0 of dim 2 is q, 1 is k (v is not read).
    q_weight, q_bias, k_weight, k_bias : (D,) tensors, optional
        LayerNorm affine parameters (``None``: no scale / no shift).
    q_eps, k_eps : float, optional
        LayerNorm epsilon; ``None`` means no norm at all (``nn.Identity``).
    pos : (B, N, 2) integer tensor, optional
        ``(y, x)`` position of each token; with ``rope_base`` it applies :func:`rope2d`.
    rope_base : float, optional
        RoPE frequency base; ``None`` (or ``pos=None``) means no rotation.
    out_dtype : torch.dtype, optional
        Dtype of the results (default ``qkv.dtype``).
    rope_in_out_dtype : bool
        pi3's order: the norm's result is cast to ``out_dtype`` and :func:`rope2d` runs in ``out_dtype`` (its
        frequency table too), each elementwise op rounding to it, as pi3's ``q_norm(q).to(v.dtype)`` then
        ``RoPE2D`` compute under autocast. ``False``: every step in float32, one cast at the end (DA3, VGGT).

    Returns
    -------
    q, k : (B, H, N, D) contiguous tensors of ``out_dtype``
    """
    if qkv.dim() != 5 or qkv.shape[2] != 3:
        raise ValueError(f"qkv must be (B, N, 3, H, D), got shape {tuple(qkv.shape)}")
    out_dtype = qkv.dtype if out_dtype is None else out_dtype
    rope = rope_base is not None and pos is not None
    outs = []
    with torch.autocast(qkv.device.type, enabled=False):
        for i, (w, b, eps) in enumerate(((q_weight, q_bias, q_eps), (k_weight, k_bias, k_eps))):
            x = qkv[:, :, i].permute(0, 2, 1, 3).float()
            x = _norm(x, w, b, eps)
            if rope_in_out_dtype:
                x = x.to(out_dtype)
            if rope:
                x = rope2d(x, pos, rope_base)
            outs.append(x.to(out_dtype).contiguous())
    return outs[0], outs[1]
