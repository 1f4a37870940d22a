"""Grouped cosine bipartite matching on chip (SPEC section 1), Triton.

Two launches:

1. ``_inv_norm_kernel``: one fp32 ``1 / max(|x|, 1e-6)`` per token (a single read of the metric).
2. ``_match_kernel``: one program per (source tile of one group, batch element). It loops over the
   group's destination tiles; each similarity tile is a tensor-core GEMM over ``C = H * D`` channels,
   accumulated head by head from ``D``-wide slices read straight from ``q[b, h, n, :]`` with the
   tensor's own strides (no permuted copy, no gathered copy), then scaled by the two inverse norms.
   A running (max, argmax) per source row is all that survives a tile: no sources x destinations
   buffer ever exists, and only ``(score fp32, dst int64)`` per source is written.

Ties go to the smaller destination token index: destinations are listed in ascending token order,
``tl.argmax`` returns the first maximal column of a tile, and a later tile replaces the running best
only when strictly larger.
"""

from __future__ import annotations

import weakref

import torch
import triton
import triton.language as tl

from ..plan import MergeLayout

__all__ = ["cosine_matches", "inverse_norms"]

_EPS = 1e-6


@triton.jit
def _inv_norm_kernel(
    x_ptr,
    inv_ptr,
    N,
    H: tl.constexpr,
    D,
    C,
    stride_b,
    stride_h,
    stride_n,
    stride_d,
    BLOCK_T: tl.constexpr,
    BLOCK_D: tl.constexpr,
    EVEN_D: tl.constexpr,
):
    pid = tl.program_id(0)
    b = tl.program_id(1)
    tok = pid * BLOCK_T + tl.arange(0, BLOCK_T)
    tok_ok = tok < N
    offs_d = tl.arange(0, BLOCK_D)
    ptrs = x_ptr + b.to(tl.int64) * stride_b + tok.to(tl.int64)[:, None] * stride_n + offs_d[None, :] * stride_d
    ssq = tl.zeros([BLOCK_T], dtype=tl.float32)
    for h in range(H):
        d_ok = ((offs_d < D) & (h * D + offs_d < C)) | EVEN_D
        x = tl.load(ptrs, mask=tok_ok[:, None] & d_ok[None, :], other=0.0).to(tl.float32)
        ssq += tl.sum(x * x, axis=1)
        ptrs += stride_h
    inv = 1.0 / tl.maximum(tl.sqrt(ssq), 1e-6)
    tl.store(inv_ptr + b.to(tl.int64) * N + tok, inv, mask=tok_ok)


@triton.jit
def _flat_step(
    it,
    acc,
    best_val,
    best_pos,
    x_b,
    inv_b,
    dst_idx_ptr,
    src_base,
    inv_src,
    row_ok,
    offs_d,
    d_begin,
    d_end,
    D,
    C,
    stride_h,
    stride_n,
    stride_d,
    H: tl.constexpr,
    BLOCK_N: tl.constexpr,
    PRECISION: tl.constexpr,
    EVEN_D: tl.constexpr,
):
    jt = it // H
    h = it - jt * H
    j0 = d_begin + jt * BLOCK_N
    cols = j0 + tl.arange(0, BLOCK_N)
    col_ok = cols < d_end
    dst_tok = tl.load(dst_idx_ptr + cols, mask=col_ok, other=0)
    d_ok = ((offs_d < D) & (h * D + offs_d < C)) | EVEN_D
    h_off = h.to(tl.int64) * stride_h
    a = tl.load(src_base + h_off, mask=row_ok[:, None] & d_ok[None, :], other=0.0)
    bt = tl.load(
        x_b + h_off + dst_tok[:, None] * stride_n + offs_d[None, :] * stride_d,
        mask=col_ok[:, None] & d_ok[None, :],
        other=0.0,
    )
    acc = tl.dot(a, tl.trans(bt), acc, input_precision=PRECISION)
    if h == H - 1:
        inv_dst = tl.load(inv_b + dst_tok, mask=col_ok, other=0.0)
        sim = acc * inv_src[:, None] * inv_dst[None, :]
        sim = tl.where(col_ok[None, :], sim, float("-inf"))
        tile_max = tl.max(sim, axis=1)
        tile_arg = tl.argmax(sim, axis=1, tie_break_left=True)
        better = tile_max > best_val
        best_val = tl.where(better, tile_max, best_val)
        best_pos = tl.where(better, j0 + tile_arg.to(tl.int64), best_pos)
        acc = tl.zeros_like(acc)
    return acc, best_val, best_pos


@triton.jit
def _match_kernel(
    x_ptr,
    inv_ptr,
    src_idx_ptr,
    dst_idx_ptr,
    tile_group_ptr,
    tile_start_ptr,
    src_off_ptr,
    dst_off_ptr,
    score_ptr,
    best_ptr,
    N,
    n_src,
    H: tl.constexpr,
    D,
    C,
    stride_b,
    stride_h,
    stride_n,
    stride_d,
    BLOCK_M: tl.constexpr,
    BLOCK_N: tl.constexpr,
    BLOCK_D: tl.constexpr,
    PRECISION: tl.constexpr,
    FLAT: tl.constexpr,
    WHILE_LOOP: tl.constexpr,
    EVEN_D: tl.constexpr,
):
    t = tl.program_id(0)
    b = tl.program_id(1)
    g = tl.load(tile_group_ptr + t)
    s0 = tl.load(tile_start_ptr + t)
    s_end = tl.load(src_off_ptr + g + 1)
    d_begin = tl.load(dst_off_ptr + g)
    d_end = tl.load(dst_off_ptr + g + 1)

    rows = s0 + tl.arange(0, BLOCK_M)
    row_ok = rows < s_end
    src_tok = tl.load(src_idx_ptr + rows, mask=row_ok, other=0)
    x_b = x_ptr + b.to(tl.int64) * stride_b
    inv_b = inv_ptr + b.to(tl.int64) * N
    inv_src = tl.load(inv_b + src_tok, mask=row_ok, other=0.0)
    offs_d = tl.arange(0, BLOCK_D)
    src_base = x_b + src_tok[:, None] * stride_n + offs_d[None, :] * stride_d

    best_val = tl.full([BLOCK_M], float("-inf"), dtype=tl.float32)
    best_pos = tl.full([BLOCK_M], -1, dtype=tl.int64)
    if FLAT:
        # One loop over every (destination tile, head) pair, the epilogue on each tile's last head: the
        # software pipeline then runs across tile boundaries instead of draining every H steps.
        total = tl.cdiv(d_end - d_begin, BLOCK_N) * H
        acc = tl.zeros([BLOCK_M, BLOCK_N], dtype=tl.float32)
        if WHILE_LOOP:
            it = total * 0
            while it < total:
                acc, best_val, best_pos = _flat_step(
                    it,
                    acc,
                    best_val,
                    best_pos,
                    x_b,
                    inv_b,
                    dst_idx_ptr,
                    src_base,
                    inv_src,
                    row_ok,
                    offs_d,
                    d_begin,
                    d_end,
                    D,
                    C,
                    stride_h,
                    stride_n,
                    stride_d,
                    H,
                    BLOCK_N,
                    PRECISION,
                    EVEN_D,
                )
                it += 1
        else:
            for it in range(0, total):
                acc, best_val, best_pos = _flat_step(
                    it,
                    acc,
                    best_val,
                    best_pos,
                    x_b,
                    inv_b,
                    dst_idx_ptr,
                    src_base,
                    inv_src,
                    row_ok,
                    offs_d,
                    d_begin,
                    d_end,
                    D,
                    C,
                    stride_h,
                    stride_n,
                    stride_d,
                    H,
                    BLOCK_N,
                    PRECISION,
                    EVEN_D,
                )
    else:
        # A while loop, not range(): runtime bounds in range() break the Triton interpreter under numpy >= 2.4
        # (int() of a 1-element array); the head loop inside has a constexpr trip count and is pipelined.
        j0 = d_begin
        while j0 < d_end:
            cols = j0 + tl.arange(0, BLOCK_N)
            col_ok = cols < d_end
            dst_tok = tl.load(dst_idx_ptr + cols, mask=col_ok, other=0)
            a_ptrs = src_base
            b_ptrs = x_b + dst_tok[:, None] * stride_n + offs_d[None, :] * stride_d
            acc = tl.zeros([BLOCK_M, BLOCK_N], dtype=tl.float32)
            for h in range(H):
                d_ok = ((offs_d < D) & (h * D + offs_d < C)) | EVEN_D
                a = tl.load(a_ptrs, mask=row_ok[:, None] & d_ok[None, :], other=0.0)
                bt = tl.load(b_ptrs, mask=col_ok[:, None] & d_ok[None, :], other=0.0)
                acc = tl.dot(a, tl.trans(bt), acc, input_precision=PRECISION)
                a_ptrs += stride_h
                b_ptrs += stride_h
            inv_dst = tl.load(inv_b + dst_tok, mask=col_ok, other=0.0)
            sim = acc * inv_src[:, None] * inv_dst[None, :]
            sim = tl.where(col_ok[None, :], sim, float("-inf"))
            tile_max = tl.max(sim, axis=1)
            tile_arg = tl.argmax(sim, axis=1, tie_break_left=True)
            better = tile_max > best_val
            best_val = tl.where(better, tile_max, best_val)
            best_pos = tl.where(better, j0 + tile_arg.to(tl.int64), best_pos)
            j0 += BLOCK_N

    found = best_pos >= 0
    best_tok = tl.load(dst_idx_ptr + best_pos, mask=row_ok & found, other=-1)
    out_off = b.to(tl.int64) * n_src + rows
    tl.store(score_ptr + out_off, best_val, mask=row_ok)
    tl.store(best_ptr + out_off, tl.where(found, best_tok, -1), mask=row_ok)


# Per layout and BLOCK_M: (tile -> group, tile -> first source position), built once on the host.
_TILE_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _tiles(layout: MergeLayout, block_m: int) -> tuple[torch.Tensor, torch.Tensor]:
    per_layout = _TILE_CACHE.setdefault(layout, {})
    if block_m not in per_layout:
        # Groups without destinations keep their tiles: the kernel writes their (-inf, -1).
        so = layout.src_offsets_host
        groups, starts = [], []
        for g in range(layout.num_groups):
            for s in range(so[g], so[g + 1], block_m):
                groups.append(g)
                starts.append(s)
        dev = layout.device
        per_layout[block_m] = (
            torch.tensor(groups, dtype=torch.int32, device=dev),
            torch.tensor(starts, dtype=torch.int64, device=dev),
        )
    return per_layout[block_m]


def _as_heads(metric: torch.Tensor, chunk: int = 64) -> tuple[int, int, int, tuple[int, int, int, int]]:
    """View a (B, H, N, D) or (B, N, C) metric as H' slices of width D' over the channel axis.

    Returns ``(H', D', C, strides (b, h, n, d))``. A (B, N, C) metric is cut into ``chunk``-wide slices
    (the last one masked when ``chunk`` does not divide C), so the GEMM's K step stays a tensor-core size.
    """
    if metric.dim() == 4:
        _, H, _, D = metric.shape
        sb, sh, sn, sd = metric.stride()
        return H, D, H * D, (sb, sh, sn, sd)
    _, _, C = metric.shape
    sb, sn, sc = metric.stride()
    D = min(chunk, triton.next_power_of_2(C))
    H = triton.cdiv(C, D)
    return H, D, C, (sb, D * sc, sn, sc)


def inverse_norms(metric: torch.Tensor) -> torch.Tensor:
    """(B, N) float32 ``1 / max(|x_n|, 1e-6)`` over all channels of each token (heads concatenated).

    Parameters
    ----------
    metric : (B, H, N, D) or (B, N, C), float32/float16/bfloat16, any strides
    """
    B = metric.shape[0]
    N = metric.shape[2] if metric.dim() == 4 else metric.shape[1]
    H, D, C, (sb, sh, sn, sd) = _as_heads(metric)
    inv = torch.empty(B, N, dtype=torch.float32, device=metric.device)
    if N == 0 or B == 0:
        return inv
    block_d = max(16, triton.next_power_of_2(D))
    block_t = max(16, min(128, 8192 // block_d))
    grid = (triton.cdiv(N, block_t), B)
    even = block_d == D and C == H * D
    _inv_norm_kernel[grid](
        metric, inv, N, H, D, C, sb, sh, sn, sd, BLOCK_T=block_t, BLOCK_D=block_d, EVEN_D=even, num_warps=4
    )
    return inv


def _default_config(device: torch.device) -> dict:
    if device.type != "cuda":
        # Interpreter: small tiles keep numpy fast and make tests cross several tiles.
        return {"block_m": 32, "block_n": 32, "num_warps": 4, "num_stages": 1, "flat": False}
    # Fastest of bench/gpu_matching.py's sweep (NVIDIA H200, 2026-12-15): 41.0 ms / 338 TF/s at S=1000, against
    # 52.6 ms for the 128x128 nested loop. The 128x256 tile reads 85 FLOP per byte from L2 instead of 64.
    return {"block_m": 128, "block_n": 256, "num_warps": 8, "num_stages": 3, "flat": True}


@torch.no_grad()
def cosine_matches(
    metric: torch.Tensor,
    layout: MergeLayout,
    *,
    block_m: int | None = None,
    block_n: int | None = None,
    num_warps: int | None = None,
    num_stages: int | None = None,
    flat: bool | None = None,
    out: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each source's best destination inside its group, computed tile by tile on chip.

    Parameters
    ----------
    metric : (B, H, N, D) query (heads concatenated) or (B, N, C) metric; any strides, float32/16, bf16.
        Products run on tensor cores with fp32 accumulation (float32 inputs: full-precision ``ieee`` dot).
    layout : MergeLayout
        Shapes-only roles; ``layout.src_offsets_host`` sizes the grid without a device sync.
    block_m, block_n, num_warps, num_stages : int, optional
        Tuning overrides (sources per tile, destinations per tile, Triton launch options).
    flat : bool, optional
        One flattened (destination tile, head) loop instead of two nested loops (tuning override).
    out : (scores, best_dst), optional
        Preallocated contiguous (B, n_src) float32 and int64 outputs; every element is written.

    Returns
    -------
    scores : (B, n_src) float32
        Cosine similarity of each source (``layout.src_index`` order) to its best destination;
        ``-inf`` in groups without destinations.
    best_dst : (B, n_src) int64
        Token index of that destination (ties: smallest token index); ``-1`` where there is none.
    """
    B = metric.shape[0]
    N = metric.shape[2] if metric.dim() == 4 else metric.shape[1]
    device = metric.device
    n_src = layout.num_sources
    if out is None:
        scores = torch.empty(B, n_src, dtype=torch.float32, device=device)
        best = torch.empty(B, n_src, dtype=torch.int64, device=device)
    else:
        scores, best = out
        for t, dt in ((scores, torch.float32), (best, torch.int64)):
            if t.shape != (B, n_src) or t.dtype != dt or t.device != device or not t.is_contiguous():
                raise ValueError(f"out tensors must be contiguous ({B}, {n_src}) {dt} on {device}")
    if n_src == 0 or B == 0:
        return scores, best
    cfg = _default_config(device)
    for key, val in (
        ("block_m", block_m),
        ("block_n", block_n),
        ("num_warps", num_warps),
        ("num_stages", num_stages),
        ("flat", flat),
    ):
        if val is not None:
            cfg[key] = val
    inv = inverse_norms(metric)
    H, D, C, (sb, sh, sn, sd) = _as_heads(metric)
    block_d = max(16, triton.next_power_of_2(D))
    tile_group, tile_start = _tiles(layout, cfg["block_m"])
    precision = "ieee" if metric.dtype == torch.float32 else "tf32"
    grid = (tile_group.numel(), B)
    _match_kernel[grid](
        metric,
        inv,
        layout.src_index,
        layout.dst_index,
        tile_group,
        tile_start,
        layout.src_offsets,
        layout.dst_offsets,
        scores,
        best,
        N,
        n_src,
        H,
        D,
        C,
        sb,
        sh,
        sn,
        sd,
        BLOCK_M=cfg["block_m"],
        BLOCK_N=cfg["block_n"],
        BLOCK_D=block_d,
        PRECISION=precision,
        # No channel mask when every slice is full: a mask varying along D would split the 16-byte loads.
        EVEN_D=block_d == D and C == H * D,
        FLAT=bool(cfg["flat"]),
        # Runtime-bounded range() breaks the interpreter under numpy >= 2.4; compiled code wants range()
        WHILE_LOOP=device.type != "cuda",
        num_warps=cfg["num_warps"],
        num_stages=cfg["num_stages"],
    )
    return scores, best
