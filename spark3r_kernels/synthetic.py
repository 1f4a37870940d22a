"""Structured, video-like synthetic tokens for demos, tests and benchmarks (never white noise).

A scene is two random token fields ``a, b`` of shape (P, C); frame ``f`` sees
``a cos(f * drift) + b sin(f * drift) + noise``, so neighbouring frames are redundant as real video is.
q, k, v are three fixed random projections of the same frames (like a transformer block's qkv).
"""

from __future__ import annotations

import torch


def video_like_tokens(
    batch: int,
    num_frames: int,
    tokens_per_frame: int,
    channels: int,
    *,
    drift: float = 0.05,
    noise: float = 0.1,
    seed: int = 0,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """(B, S*P, C) tokens of a smoothly drifting scene."""
    gen = torch.Generator(device=device).manual_seed(seed)
    shape = (batch, 1, tokens_per_frame, channels)
    a = torch.randn(shape, generator=gen, device=device)
    b = torch.randn(shape, generator=gen, device=device)
    t = (torch.arange(num_frames, device=device, dtype=torch.float32) * drift).view(1, -1, 1, 1)
    x = a * torch.cos(t) + b * torch.sin(t)
    x = x + noise * torch.randn(x.shape, generator=gen, device=device)
    return x.reshape(batch, num_frames * tokens_per_frame, channels).to(dtype)


def video_like_qkv(
    batch: int, heads: int, num_frames: int, tokens_per_frame: int, head_dim: int, *, packed: bool = False, **scene
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """q, k, v of shape (B, H, N, D) projected from :func:`video_like_tokens`.

    ``scene``: the keyword arguments of :func:`video_like_tokens` (``drift``, ``noise``, ``seed``, ``device``,
    ``dtype``: that of q, k and v). ``packed=True`` returns strided views of one ``(B, N, 3, H, D)`` buffer, the
    layout VGGT's fused qkv linear produces (token stride ``3*H*D``).
    """
    C = heads * head_dim
    dtype = scene.pop("dtype", torch.float32)
    x = video_like_tokens(batch, num_frames, tokens_per_frame, C, **scene)  # float32: projected, then cast
    device, seed = x.device, scene.get("seed", 0)
    gen = torch.Generator(device=device).manual_seed(seed + 1)
    w = torch.randn(C, 3 * C, generator=gen, device=device) / C**0.5
    qkv = (x @ w).to(dtype).view(batch, num_frames * tokens_per_frame, 3, heads, head_dim)
    q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)
    if packed:
        return q, k, v
    return q.contiguous(), k.contiguous(), v.contiguous()


def rope_positions(
    batch: int,
    num_frames: int,
    patch_hw: tuple[int, int],
    num_special: int,
    *,
    same_position: bool = False,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """DA3's / VGGT's 2-D RoPE positions ``(batch, num_frames * P, 2)`` int64 (y, x), P = special + h * w.

    Special tokens sit at (0, 0) and patches at their (y, x) + 1; ``same_position`` puts every patch at (1, 1),
    what DA3's global layers get.
    """
    h, w = patch_hw
    grid = torch.cartesian_prod(torch.arange(h), torch.arange(w)) + 1
    if same_position:
        grid = torch.ones_like(grid)
    frame = torch.cat([torch.zeros(num_special, 2, dtype=grid.dtype), grid])
    return frame.repeat(batch, num_frames, 1).to(device)
