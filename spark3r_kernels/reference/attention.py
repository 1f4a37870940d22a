"""Frame-stride attention, reference: gather the kept frames, then SDPA; its backward (docs/spec.md, sections 2, 3)."""

from __future__ import annotations

import torch

# torch's own SDPA, never a patched ``F.scaled_dot_product_attention``: while an accelerated model runs, the
# dispatcher owns that symbol, and inside a compiled graph its "this call is ours" flag is not set when an
# operator's kernel runs (Python side effects replay at graph boundaries), so a call through it would recurse.
original_sdpa = torch._C._nn.scaled_dot_product_attention


def kept_frames(x: torch.Tensor, num_frames: int, r_kv: int) -> torch.Tensor:
    """Rows of frames ``f % r_kv == 0``: (B, H, N, D) -> (B, H, ceil(S / r_kv) * P, D) (a copy)."""
    if r_kv == 1:
        return x
    B, H, N, D = x.shape
    P = N // num_frames
    return x.unflatten(2, (num_frames, P))[:, :, ::r_kv].flatten(2, 3)


def sdpa_fp32(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float | None = None) -> torch.Tensor:
    """SDPA computed on fp32 copies, returned in ``q``'s dtype (the high-precision yardstick)."""
    return original_sdpa(q.float(), k.float(), v.float(), scale=scale).to(q.dtype)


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
    return original_sdpa(q, k_kept, v_kept, scale=scale)


def frame_stride_attention_backward(
    grad: torch.Tensor,
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    out: torch.Tensor,
    *,
    num_frames: int,
    r_kv: int,
    scale: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients of :func:`frame_stride_attention` w.r.t. ``q, k, v`` (pruned frames get zero), in fp32.

    grad, out: (B, H, Lq, D); q: (B, H, Lq, D); k, v: (B, H, N, D). Recomputes the probabilities
    ``p = softmax(q k_kept^T * scale)``; with ``delta = rowsum(grad * out)``: ``dv = p^T grad``,
    ``ds = p * (grad v^T - delta)``, ``dq = scale * ds k``, ``dk = scale * ds^T q``. Materializes the
    (B, H, Lq, N_kept) scores, as the reference forward does; returns each gradient in its input's dtype.
    """
    acc = torch.promote_types(q.dtype, torch.float32)
    qf, gf, of = q.to(acc), grad.to(acc), out.to(acc)
    k_kept, v_kept = kept_frames(k, num_frames, r_kv).to(acc), kept_frames(v, num_frames, r_kv).to(acc)
    p = torch.softmax((qf @ k_kept.transpose(-1, -2)) * scale, dim=-1)
    dv_kept = p.transpose(-1, -2) @ gf
    ds = p * (gf @ v_kept.transpose(-1, -2) - (gf * of).sum(-1, keepdim=True))
    dq = (ds @ k_kept) * scale
    dk_kept = (ds.transpose(-1, -2) @ qf) * scale

    def scatter_kept(kept: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        if r_kv == 1:
            return kept.to(like.dtype)
        B, H, N, D = like.shape
        full = torch.zeros(B, H, num_frames, N // num_frames, D, dtype=like.dtype, device=like.device)
        full[:, :, ::r_kv] = kept.view(B, H, -1, N // num_frames, D).to(like.dtype)
        return full.flatten(2, 3)

    return dq.to(q.dtype), scatter_kept(dk_kept, k), scatter_kept(dv_kept, v)
