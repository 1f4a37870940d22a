"""Merge (deterministic segment mean) and unmerge (row gather), and their backward, Triton.

Both view their tensor as (B, H, L, D) with its own strides ((B, L, C) is H = 1, D = C) and put
``D``-chunks of every head on grid axis 1, so each program moves a (rows x chunk) tile whose rows are
contiguous ``D``-vectors: 16-byte vector loads whenever the last stride is 1.

``merge`` reads the plan's CSR (``plan.row_offsets``, ``plan.members_by_row``, built once per plan and
cached on it) and sums each row's members in their CSR order in fp32: the same order every run, so the
result is bitwise reproducible (no atomics). A program handles ``BLOCK_R`` consecutive rows and loops
up to the largest member count among them; rows with fewer members mask their tail, and a row without
members (the trailing rows of a batch element with fewer rows than ``plan.num_rows``) is written as 0.
Neither kernel specializes on the token or row count, so a new frame count compiles nothing.

The backward of each is the other's kernel: merge's (``grad_x[n] = grad_y[row(n)] / count[row(n)]``) is the
gather with each row scaled by 1 / its member count, unmerge's (``grad_y[r] = sum of grad_out[n] over row r``)
the segment sum without the division, in the same CSR order (bitwise reproducible). The plan is a constant of
the step: no gradient flows into it.
"""

from __future__ import annotations

import functools

import torch
import triton
import triton.language as tl

from ..plan import MergePlan
from . import _interpreter

__all__ = ["merge", "merge_backward", "unmerge", "unmerge_backward"]

_interpreter.install()


@triton.jit
def _program_tile(L, D, BLOCK_L: tl.constexpr, NUM_CHUNKS: tl.constexpr, BLOCK_D: tl.constexpr, EVEN_D: tl.constexpr):
    """``(b, h, row offsets, their mask, channel offsets, their mask)`` of a program: ``BLOCK_L`` of the ``L``
    rows (merge) or tokens (unmerge) on grid axis 0, (head, D-chunk) on axis 1, batch on axis 2."""
    offs_l = tl.program_id(0) * BLOCK_L + tl.arange(0, BLOCK_L)
    pid_c = tl.program_id(1)
    offs_d = (pid_c % NUM_CHUNKS) * BLOCK_D + tl.arange(0, BLOCK_D)
    # constant along D when chunks tile it exactly: a mask varying along D would split 16-byte accesses
    d_ok = (offs_d < D) | EVEN_D
    return tl.program_id(2).to(tl.int64), (pid_c // NUM_CHUNKS).to(tl.int64), offs_l, offs_l < L, offs_d, d_ok


@triton.jit
def _merge_step(j, acc, count, m_ptrs, d_ok, x_bh, xs_n):
    m_ok = j < count  # rows past R have count 0 (and start 0)
    # An unmasked load of a clamped, always valid index: a masked one trips Triton 3.6's layout pass
    # ("'tt.load' op failed to verify that mask type matches ptr type").
    tok = tl.load(m_ptrs + tl.maximum(tl.minimum(j, count - 1), 0))
    x = tl.load(x_bh + tok[:, None] * xs_n, mask=m_ok[:, None] & d_ok[None, :], other=0.0)
    return acc + x.to(tl.float32)


@triton.jit(do_not_specialize=["N", "R"])
def _merge_kernel(
    x_ptr,
    out_ptr,
    members_ptr,
    offsets_ptr,
    N,
    R,
    D,
    NUM_CHUNKS: tl.constexpr,
    xs_b: tl.int64,
    xs_h,
    xs_n,
    xs_d,
    os_b: tl.int64,
    os_h,
    os_r,
    os_d,
    BLOCK_R: tl.constexpr,
    BLOCK_D: tl.constexpr,
    EVEN_D: tl.constexpr,
    MEAN: tl.constexpr,
):
    b, h, rows, row_ok, offs_d, d_ok = _program_tile(R, D, BLOCK_R, NUM_CHUNKS, BLOCK_D, EVEN_D)
    off_b = offsets_ptr + b * (R + 1)
    start = tl.load(off_b + rows, mask=row_ok, other=0)
    count = tl.load(off_b + rows + 1, mask=row_ok, other=0) - start
    max_count = tl.max(count, axis=0)
    m_ptrs = members_ptr + b * N + start
    x_bh = x_ptr + b * xs_b + h * xs_h + offs_d[None, :] * xs_d
    acc = tl.zeros([BLOCK_R, BLOCK_D], dtype=tl.float32)
    for j in range(0, max_count):
        acc = _merge_step(j, acc, count, m_ptrs, d_ok, x_bh, xs_n)
    if MEAN:
        # A row without members has acc = 0 and count 0: 0 / 1 = 0, never 0 / 0.
        acc = acc / tl.maximum(count, 1).to(tl.float32)[:, None]
    o_ptrs = out_ptr + b * os_b + h * os_h + rows.to(tl.int64)[:, None] * os_r + offs_d[None, :] * os_d
    tl.store(o_ptrs, acc.to(out_ptr.dtype.element_ty), mask=row_ok[:, None] & d_ok[None, :])


@triton.jit(do_not_specialize=["N", "R"])
def _unmerge_kernel(
    y_ptr,
    out_ptr,
    t2r_ptr,
    counts_ptr,
    N,
    R,
    D,
    NUM_CHUNKS: tl.constexpr,
    ys_b: tl.int64,
    ys_h,
    ys_r,
    ys_d,
    os_b: tl.int64,
    os_h,
    os_n,
    os_d,
    BLOCK_T: tl.constexpr,
    BLOCK_D: tl.constexpr,
    EVEN_D: tl.constexpr,
    DIVIDE: tl.constexpr,
):
    b, h, tok, tok_ok, offs_d, d_ok = _program_tile(N, D, BLOCK_T, NUM_CHUNKS, BLOCK_D, EVEN_D)
    row = tl.load(t2r_ptr + b * N + tok, mask=tok_ok, other=0)
    mask = tok_ok[:, None] & d_ok[None, :]
    v = tl.load(y_ptr + b * ys_b + h * ys_h + row[:, None] * ys_r + offs_d[None, :] * ys_d, mask=mask)
    if DIVIDE:
        count = tl.load(counts_ptr + b * R + row, mask=tok_ok, other=1)
        v = (v.to(tl.float32) / tl.maximum(count, 1).to(tl.float32)[:, None]).to(out_ptr.dtype.element_ty)
    o_ptrs = out_ptr + b * os_b + h * os_h + tok.to(tl.int64)[:, None] * os_n + offs_d[None, :] * os_d
    tl.store(o_ptrs, v, mask=mask)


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


def _check_out(out: torch.Tensor, shape: tuple[int, ...], like: torch.Tensor) -> None:
    if out.shape != shape or out.dtype != like.dtype or out.device != like.device:
        raise ValueError(
            f"out must be {shape} {like.dtype} on {like.device}, got {tuple(out.shape)} {out.dtype} on {out.device}"
        )


def _rows_per_program(block_d: int, device: torch.device, most: int, budget: int) -> int:
    """Rows (merge) or tokens (unmerge) per program: ``budget`` elements per tile, between 16 and ``most``,
    so a tile's registers stay bounded whatever the channel chunk; 32 under the interpreter (fast in NumPy,
    and the tests cross several programs)."""
    if device.type != "cuda":
        return 32
    return max(16, min(most, budget // block_d))


def _launch(x: torch.Tensor, out: torch.Tensor, length: int, block: int | None, most: int, budget: int):
    """What both launches share: ``(grid, (D, chunks, x's and out's strides), block, keyword args)`` for programs
    of ``block`` of the ``length`` rows or tokens (see :func:`_program_tile`)."""
    H, D = (x.shape[1], x.shape[3]) if x.dim() == 4 else (1, x.shape[2])
    block_d, chunks = _chunking(D)
    block = block or _rows_per_program(block_d, x.device, most, budget)
    grid = (triton.cdiv(length, block), H * chunks, x.shape[0])
    shape_args = (D, chunks, *_heads_strides(x), *_heads_strides(out))
    return grid, shape_args, block, {"BLOCK_D": block_d, "EVEN_D": D % block_d == 0, "num_warps": 4}


def _merge_launch(x: torch.Tensor, plan: MergePlan, out: torch.Tensor, block_r: int | None = None, mean: bool = True):
    """``(grid, positional args, keyword args)`` of the merge kernel's launch (``mean=False``: the segment sum)."""
    R, N = plan.num_rows, plan.num_tokens
    grid, shape_args, block_r, kwargs = _launch(x, out, R, block_r, 128, 4096)
    # The plan caches its CSR, so a plan merged several times (q of every layer) builds it once.
    args = (x, out, plan.members_by_row.contiguous(), plan.row_offsets.contiguous(), N, R, *shape_args)
    return grid, args, {"BLOCK_R": block_r, "MEAN": mean, **kwargs}


def _unmerge_launch(
    y: torch.Tensor, plan: MergePlan, out: torch.Tensor, block_t: int | None = None, divide: bool = False
):
    """``(grid, positional args, keyword args)`` of the unmerge kernel's launch (``divide``: each row scaled by
    1 / its member count, merge's backward)."""
    grid, shape_args, block_t, kwargs = _launch(y, out, plan.num_tokens, block_t, 256, 8192)
    t2r = plan.token_to_row.contiguous()
    counts = plan.row_counts.contiguous() if divide else t2r  # never read without divide
    args = (y, out, t2r, counts, plan.num_tokens, plan.num_rows, *shape_args)
    return grid, args, {"BLOCK_T": block_t, "DIVIDE": divide, **kwargs}


def _merged_shape(x: torch.Tensor, rows: int) -> tuple[int, ...]:
    return (x.shape[0], x.shape[1], rows, x.shape[3]) if x.dim() == 4 else (x.shape[0], rows, x.shape[2])


# What each op launches, and the plan's length of its output's token axis. The backward of each op is the other
# op's kernel: merge's is the gather scaled by 1 / count, unmerge's the segment sum (the mean without division).
_OPS = {
    "merge": (_merge_kernel, _merge_launch, "num_rows"),
    "unmerge": (_unmerge_kernel, _unmerge_launch, "num_tokens"),
    "merge_backward": (_unmerge_kernel, functools.partial(_unmerge_launch, divide=True), "num_tokens"),
    "unmerge_backward": (_merge_kernel, functools.partial(_merge_launch, mean=False), "num_rows"),
}


@torch.no_grad()
def _run(op: str, x: torch.Tensor, plan: MergePlan, out: torch.Tensor | None = None, block: int | None = None):
    """Launch ``op`` writing ``out`` (allocated when None, checked otherwise); ``block`` overrides the rows or
    tokens per program (tests)."""
    kernel, launch, length = _OPS[op]
    shape = _merged_shape(x, getattr(plan, length))
    if out is None:
        out = torch.empty(shape, dtype=x.dtype, device=x.device)
    else:
        _check_out(out, shape, x)
    if out.numel() > 0:
        grid, args, kwargs = launch(x, plan, out, block)
        kernel[grid](*args, **kwargs)
    return out


# x, y and the gradients: (B, H, L, D) or (B, L, C), float32/float16/bfloat16, any strides; ``out``: a
# preallocated result in their dtype (any strides), every element of it written.
def merge(x: torch.Tensor, plan: MergePlan, *, out: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of every row's member tokens, fp32 accumulation, deterministic; 0 for a row without members:
    (B, H, N, D) -> (B, H, R, D), or (B, N, C) -> (B, R, C)."""
    return _run("merge", x, plan, out)


def unmerge(y: torch.Tensor, plan: MergePlan, *, out: torch.Tensor | None = None) -> torch.Tensor:
    """Copy each row back to all its tokens, ``out[b, :, n] = y[b, :, token_to_row[b, n]]``:
    (B, H, R, D) -> (B, H, N, D), or (B, R, C) -> (B, N, C)."""
    return _run("unmerge", y, plan, out)


def merge_backward(grad_y: torch.Tensor, plan: MergePlan, *, out: torch.Tensor | None = None) -> torch.Tensor:
    """Gradient of :func:`merge`, ``grad_x[b, :, n] = grad_y[b, :, row] / count[b, row]`` with
    ``row = plan.token_to_row[b, n]`` (fp32 division): (B, H, R, D) -> (B, H, N, D), or (B, R, C) -> (B, N, C)."""
    return _run("merge_backward", grad_y, plan, out)


def unmerge_backward(grad_out: torch.Tensor, plan: MergePlan, *, out: torch.Tensor | None = None) -> torch.Tensor:
    """Gradient of :func:`unmerge`, ``grad_y[b, :, r] = sum(grad_out[b, :, n])`` over the members ``n`` of row
    ``r`` in the plan's CSR order (fp32, deterministic; 0 for a row without members): (B, H, N, D) ->
    (B, H, R, D), or (B, N, C) -> (B, R, C)."""
    return _run("unmerge_backward", grad_out, plan, out)
