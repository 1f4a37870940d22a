"""Backward of merge (segment mean) and unmerge (row gather), Triton.

- merge: ``y[r] = mean(x[n] for n in row r)``, so ``grad_x[n] = grad_y[row(n)] / count[row(n)]``: a gather with
  a per-row scale, one program per (token tile, head-chunk, batch element).
- unmerge: ``out[n] = y[row(n)]``, so ``grad_y[r] = sum(grad_out[n] for n in row r)``: a segment sum over the
  plan's CSR (``plan.row_offsets``, ``plan.members_by_row``) in the CSR order with fp32 accumulation, the same
  order every run (bitwise reproducible, no atomics). A row without members (a batch element with fewer rows
  than ``plan.num_rows``) gets 0.

The plan is a constant of the step: no gradient flows into it. Both kernels view their tensors as
(B, H, L, D) with their own strides ((B, L, C) is H = 1, D = C) and put ``D``-chunks of every head on grid
axis 1, as the forward kernels do; offsets are int64.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from ..plan import MergePlan

__all__ = ["merge_backward", "unmerge_backward"]


@triton.jit
def _merge_bwd_kernel(
    gy_ptr,
    gx_ptr,
    t2r_ptr,
    counts_ptr,
    N,
    R,
    D,
    NUM_CHUNKS: tl.constexpr,
    ys_b,
    ys_h,
    ys_r,
    ys_d,
    xs_b,
    xs_h,
    xs_n,
    xs_d,
    BLOCK_T: tl.constexpr,
    BLOCK_D: tl.constexpr,
    EVEN_D: tl.constexpr,
):
    pid_t = tl.program_id(0)
    pid_c = tl.program_id(1)
    b = tl.program_id(2).to(tl.int64)
    h = (pid_c // NUM_CHUNKS).to(tl.int64)
    offs_d = (pid_c % NUM_CHUNKS) * BLOCK_D + tl.arange(0, BLOCK_D)
    # constant along D when chunks tile it exactly: a mask varying along D would split 16-byte accesses
    d_ok = (offs_d < D) | EVEN_D
    tok = pid_t * BLOCK_T + tl.arange(0, BLOCK_T)
    tok_ok = tok < N
    row = tl.load(t2r_ptr + b * N + tok, mask=tok_ok, other=0)
    # Every token's row has at least the token itself as a member: count >= 1.
    count = tl.load(counts_ptr + b * R + row, mask=tok_ok, other=1).to(tl.float32)
    mask = tok_ok[:, None] & d_ok[None, :]
    g = tl.load(gy_ptr + b * ys_b + h * ys_h + row[:, None] * ys_r + offs_d[None, :] * ys_d, mask=mask, other=0.0)
    g = g.to(tl.float32) / count[:, None]
    x_ptrs = gx_ptr + b * xs_b + h * xs_h + tok.to(tl.int64)[:, None] * xs_n + offs_d[None, :] * xs_d
    tl.store(x_ptrs, g.to(gx_ptr.dtype.element_ty), mask=mask)


@triton.jit
def _segment_sum_step(j, acc, count, m_ptrs, d_ok, g_bh, gs_n):
    m_ok = j < count
    # An unmasked load of a clamped, always valid index (a masked index load trips Triton 3.6's layout pass).
    tok = tl.load(m_ptrs + tl.maximum(tl.minimum(j, count - 1), 0))
    g = tl.load(g_bh + tok[:, None] * gs_n, mask=m_ok[:, None] & d_ok[None, :], other=0.0)
    return acc + g.to(tl.float32)


@triton.jit
def _unmerge_bwd_kernel(
    g_ptr,
    gy_ptr,
    members_ptr,
    offsets_ptr,
    N,
    R,
    D,
    NUM_CHUNKS: tl.constexpr,
    gs_b,
    gs_h,
    gs_n,
    gs_d,
    ys_b,
    ys_h,
    ys_r,
    ys_d,
    BLOCK_R: tl.constexpr,
    BLOCK_D: tl.constexpr,
    EVEN_D: tl.constexpr,
    WHILE_LOOP: tl.constexpr,
):
    pid_r = tl.program_id(0)
    pid_c = tl.program_id(1)
    b = tl.program_id(2).to(tl.int64)
    h = pid_c // NUM_CHUNKS
    offs_d = (pid_c % NUM_CHUNKS) * BLOCK_D + tl.arange(0, BLOCK_D)
    d_ok = (offs_d < D) | EVEN_D
    rows = pid_r * BLOCK_R + tl.arange(0, BLOCK_R)
    row_ok = rows < R
    off_b = offsets_ptr + b * (R + 1)
    start = tl.load(off_b + rows, mask=row_ok, other=0)
    count = tl.load(off_b + rows + 1, mask=row_ok, other=0) - start
    max_count = tl.max(count, axis=0)
    m_ptrs = members_ptr + b * N + start
    g_bh = g_ptr + b * gs_b + h.to(tl.int64) * gs_h + offs_d[None, :] * gs_d
    acc = tl.zeros([BLOCK_R, BLOCK_D], dtype=tl.float32)
    if WHILE_LOOP:
        # The interpreter under NumPy >= 2.4 refuses a run-time range() bound (int() of a 1-element array).
        j = max_count * 0
        while j < max_count:
            acc = _segment_sum_step(j, acc, count, m_ptrs, d_ok, g_bh, gs_n)
            j += 1
    else:
        for j in range(0, max_count):
            acc = _segment_sum_step(j, acc, count, m_ptrs, d_ok, g_bh, gs_n)
    y_ptrs = gy_ptr + b * ys_b + h.to(tl.int64) * ys_h + rows.to(tl.int64)[:, None] * ys_r + offs_d[None, :] * ys_d
    tl.store(y_ptrs, acc.to(gy_ptr.dtype.element_ty), mask=row_ok[:, None] & d_ok[None, :])


def _heads_strides(t: torch.Tensor) -> tuple[int, int, int, int]:
    """(B, H, L, D) strides of a 4-D tensor, or of a (B, L, C) tensor seen as H = 1."""
    if t.dim() == 4:
        return t.stride()
    sb, sl, sc = t.stride()
    return sb, 0, sl, sc


def _chunking(D: int) -> tuple[int, int]:
    """(BLOCK_D, chunks per head): chunks of at most 128 channels keep a tile's registers bounded."""
    block_d = min(128, triton.next_power_of_2(max(D, 1)))
    return block_d, triton.cdiv(D, block_d)


def _check(t: torch.Tensor, name: str, plan: MergePlan, rows: bool) -> tuple[int, int]:
    if not isinstance(plan, MergePlan):
        raise TypeError(f"plan must be a spark3r_kernels.MergePlan, got {type(plan).__name__}")
    length, length_name = (plan.num_rows, "rows (R)") if rows else (plan.num_tokens, "tokens (N)")
    if t.dim() not in (3, 4):
        raise ValueError(f"{name} must be (B, H, L, D) or (B, L, C), got shape {tuple(t.shape)}")
    L = t.shape[2] if t.dim() == 4 else t.shape[1]
    if t.shape[0] != plan.batch_size or length != L:
        raise ValueError(
            f"{name} of shape {tuple(t.shape)} does not fit the plan: expected batch {plan.batch_size} and "
            f"{length} {length_name} on the token axis"
        )
    if t.dtype not in (torch.float16, torch.bfloat16, torch.float32):
        raise TypeError(f"{name}.dtype must be float16, bfloat16 or float32, got {t.dtype}")
    return (t.shape[1], t.shape[3]) if t.dim() == 4 else (1, t.shape[2])


def _check_out(out: torch.Tensor, shape: tuple[int, ...], like: torch.Tensor) -> None:
    if out.shape != shape or out.dtype != like.dtype or out.device != like.device:
        raise ValueError(
            f"out must be {shape} {like.dtype} on {like.device}, got {tuple(out.shape)} {out.dtype} on {out.device}"
        )


@torch.no_grad()
def merge_backward(
    grad_y: torch.Tensor, plan: MergePlan, *, out: torch.Tensor | None = None, block_t: int | None = None
) -> torch.Tensor:
    """Gradient of ``merge`` with respect to its input: ``grad_x[b, :, n] = grad_y[b, :, row] / count[b, row]``
    with ``row = plan.token_to_row[b, n]`` (fp32 division, result in grad_y's dtype).

    Parameters
    ----------
    grad_y : (B, H, R, D) or (B, R, C), float32/float16/bfloat16, any strides
    plan : MergePlan
    out : (B, H, N, D) or (B, N, C) in grad_y's dtype, optional
        Preallocated output (any strides); every element is written.
    block_t : int, optional
        Tokens per program (tuning override).

    Returns
    -------
    (B, H, N, D) or (B, N, C) in grad_y's dtype.
    """
    H, D = _check(grad_y, "grad_y", plan, rows=True)
    B, N, R = plan.batch_size, plan.num_tokens, plan.num_rows
    shape = (B, H, N, D) if grad_y.dim() == 4 else (B, N, D)
    if out is None:
        out = torch.empty(shape, dtype=grad_y.dtype, device=grad_y.device)
    else:
        _check_out(out, shape, grad_y)
    if out.numel() == 0:
        return out
    t2r = plan.token_to_row.contiguous()
    counts = plan.row_counts.contiguous()
    ys = _heads_strides(grad_y)
    xs = _heads_strides(out)
    block_d, chunks = _chunking(D)
    if block_t is None:
        block_t = 32 if grad_y.device.type != "cuda" else max(16, min(256, 8192 // block_d))
    grid = (triton.cdiv(N, block_t), H * chunks, B)
    _merge_bwd_kernel[grid](
        grad_y,
        out,
        t2r,
        counts,
        N,
        R,
        D,
        chunks,
        *ys,
        *xs,
        BLOCK_T=block_t,
        BLOCK_D=block_d,
        EVEN_D=D % block_d == 0,
        num_warps=4,
    )
    return out


@torch.no_grad()
def unmerge_backward(
    grad_out: torch.Tensor, plan: MergePlan, *, out: torch.Tensor | None = None, block_r: int | None = None
) -> torch.Tensor:
    """Gradient of ``unmerge`` with respect to its input: ``grad_y[b, :, r] = sum(grad_out[b, :, n])`` over the
    members ``n`` of row ``r``, in the plan's CSR order with fp32 accumulation (deterministic); 0 for a row
    without members.

    Parameters
    ----------
    grad_out : (B, H, N, D) or (B, N, C), float32/float16/bfloat16, any strides
    plan : MergePlan
    out : (B, H, R, D) or (B, R, C) in grad_out's dtype, optional
        Preallocated output (any strides); every element is written.
    block_r : int, optional
        Rows per program (tuning override).

    Returns
    -------
    (B, H, R, D) or (B, R, C) in grad_out's dtype.
    """
    H, D = _check(grad_out, "grad_out", plan, rows=False)
    B, N, R = plan.batch_size, plan.num_tokens, plan.num_rows
    shape = (B, H, R, D) if grad_out.dim() == 4 else (B, R, D)
    if out is None:
        out = torch.empty(shape, dtype=grad_out.dtype, device=grad_out.device)
    else:
        _check_out(out, shape, grad_out)
    if out.numel() == 0:
        return out
    offsets, members = plan.row_offsets.contiguous(), plan.members_by_row.contiguous()
    gs = _heads_strides(grad_out)
    ys = _heads_strides(out)
    block_d, chunks = _chunking(D)
    if block_r is None:
        block_r = 32 if grad_out.device.type != "cuda" else max(16, min(128, 4096 // block_d))
    grid = (triton.cdiv(R, block_r), H * chunks, B)
    _unmerge_bwd_kernel[grid](
        grad_out,
        out,
        members,
        offsets,
        N,
        R,
        D,
        chunks,
        *gs,
        *ys,
        BLOCK_R=block_r,
        BLOCK_D=block_d,
        EVEN_D=D % block_d == 0,
        WHILE_LOOP=grad_out.device.type != "cuda",
        num_warps=4,
    )
    return out
