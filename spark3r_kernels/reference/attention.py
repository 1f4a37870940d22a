"""Frame-stride attention, reference: gather the kept frames, then SDPA (SPEC sections 2, 3)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def kept_frames(x: torch.Tensor, num_frames: int, r_kv: int) -> torch.Tensor:
    """Rows of frames ``f % r_kv == 0``: (B, H, N, D) -> (B, H, ceil(S / r_kv) * P, D) (a copy)."""
    if r_kv == 1:
        return x
    B, H, N, D = x.shape
    P = N // num_frames
    return x.unflatten(2, (num_frames, P))[:, :, ::r_kv].flatten(2, 3)


def sdpa_fp32(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float | None = None) -> torch.Tensor:
    """SDPA computed on fp32 copies, returned in ``q``'s dtype (the high-precision yardstick)."""
    return F.scaled_dot_product_attention(q.float(), k.float(), v.float(), scale=scale).to(q.dtype)


def frame_stride_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, *, num_frames: int, r_kv: int, scale: float | None = None
) -> torch.Tensor:
    """``softmax(q k_kept^T * scale) v_kept``.

    q: (B, H, Lq, D); k, v: (B, H, N, D) with N = num_frames * P. Returns (B, H, Lq, D) in q's dtype.
    On CUDA, SDPA's own kernels run in the input dtype (they accumulate in fp32); on CPU, half
    inputs are computed in fp32 and rounded once, since CPU half matmuls are slow and lossy.
    """
    k_kept, v_kept = kept_frames(k, num_frames, r_kv), kept_frames(v, num_frames, r_kv)
    if q.device.type == "cpu" and q.dtype in (torch.float16, torch.bfloat16):
        return sdpa_fp32(q, k_kept, v_kept, scale)
    return F.scaled_dot_product_attention(q, k_kept, v_kept, scale=scale)
