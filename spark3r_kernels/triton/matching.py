"""Grouped cosine bipartite matching on chip (intra-group bipartite matching of query tokens), Triton.

Two launches:

1. ``_inv_norm_kernel``: one fp32 ``1 / max(|x|, 1e-6)`` per token and whether its row is finite, from a
   single read of the metric (``sum(x * 0)`` is 0 exactly when every value is finite: one FMA per value on
   data already in registers). A non-finite row gets inverse norm ``-1``, so the match kernel tells finite
   rows (``inv >= 0``) from the others without a second load.
2. ``_match_kernel``: one program per (source tile of one group, batch element). One flat loop over every
   (destination tile, head) pair: each similarity tile is a tensor-core GEMM over ``C = H * D`` channels,
   accumulated head by head from ``D``-wide slices read straight from ``q[b, h, n, :]`` with the tensor's
   own strides (no permuted copy, no gathered copy), and a tile's epilogue (scaling by the two inverse
   norms, running max/argmax) runs on its last head, so the software pipeline runs across tile boundaries.
   No sources x destinations buffer ever exists; only ``(score fp32, dst int64)`` per source is written.

Non-finite rows: a destination whose row is not finite never wins (its similarity counts as ``-inf``); a
source whose row is not finite, or that has no finite destination in its group, gets ``(-inf, -1)``.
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
from . import _interpreter

__all__ = ["cosine_matches", "inverse_norms", "match_config"]

_interpreter.install()


@triton.jit(do_not_specialize=["N"])
def _inv_norm_kernel(
    x_ptr,
    inv_ptr,
    finite_ptr,
    N,
    H: tl.constexpr,
    D,
    C,
    stride_b: tl.int64,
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
    zero = tl.zeros([BLOCK_T], dtype=tl.float32)  # stays 0 unless the row holds a NaN or an Inf
    for h in range(H):
        d_ok = ((offs_d < D) & (h * D + offs_d < C)) | EVEN_D
        x = tl.load(ptrs, mask=tok_ok[:, None] & d_ok[None, :], other=0.0).to(tl.float32)
        ssq += tl.sum(x * x, axis=1)
        zero += tl.sum(x * 0.0, axis=1)
        ptrs += stride_h
    finite = zero == 0.0
    inv = tl.where(finite, 1.0 / tl.maximum(tl.sqrt(ssq), 1e-6), -1.0)
    out = b.to(tl.int64) * N + tok
    tl.store(inv_ptr + out, inv, mask=tok_ok)
    tl.store(finite_ptr + out, finite, mask=tok_ok)


@triton.jit(do_not_specialize=["N", "n_src"])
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
    stride_b: tl.int64,
    stride_h,
    stride_n,
    stride_d,
    BLOCK_M: tl.constexpr,
    BLOCK_N: tl.constexpr,
    BLOCK_D: tl.constexpr,
    PRECISION: tl.constexpr,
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
    inv_src = tl.load(inv_b + src_tok, mask=row_ok, other=-1.0)
    offs_d = tl.arange(0, BLOCK_D)
    src_base = x_b + src_tok[:, None] * stride_n + offs_d[None, :] * stride_d

    best_val = tl.full([BLOCK_M], float("-inf"), dtype=tl.float32)
    best_pos = tl.full([BLOCK_M], -1, dtype=tl.int64)
    acc = tl.zeros([BLOCK_M, BLOCK_N], dtype=tl.float32)
    for it in tl.range(0, tl.cdiv(d_end - d_begin, BLOCK_N) * H):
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
        if h == H - 1:  # uniform: the tile's last head, its epilogue
            inv_dst = tl.load(inv_b + dst_tok, mask=col_ok, other=-1.0)
            # Columns past the group and non-finite destinations (inverse norm -1) never win.
            sim = tl.where((inv_dst >= 0.0)[None, :], acc * inv_src[:, None] * inv_dst[None, :], float("-inf"))
            tile_max = tl.max(sim, axis=1)
            tile_arg = tl.argmax(sim, axis=1, tie_break_left=True)
            better = tile_max > best_val
            best_val = tl.where(better, tile_max, best_val)
            best_pos = tl.where(better, j0 + tile_arg.to(tl.int64), best_pos)
            acc = tl.zeros_like(acc)

    found = (best_pos >= 0) & (inv_src >= 0.0)  # a non-finite source merges nowhere
    best_tok = tl.load(dst_idx_ptr + best_pos, mask=row_ok & found, other=-1)
    out_off = b.to(tl.int64) * n_src + rows
    tl.store(score_ptr + out_off, tl.where(found, best_val, float("-inf")), mask=row_ok)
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
    A metric without channels (C = 0) is one fully masked slice: every similarity is 0, as for zero vectors.
    """
    if metric.dim() == 4:
        _, H, _, D = metric.shape
        sb, sh, sn, sd = metric.stride()
        C = H * D
    else:
        _, _, C = metric.shape
        sb, sn, sd = metric.stride()
        D = min(chunk, triton.next_power_of_2(C)) if C else 1
        H = triton.cdiv(C, D)
        sh = D * sd
    if C == 0:
        return 1, 1, 0, (sb, 0, sn, 1)
    return H, D, C, (sb, sh, sn, sd)


def inverse_norms(metric: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per token: fp32 ``1 / max(|x_n|, 1e-6)`` over all channels (heads concatenated) and finiteness.

    Parameters
    ----------
    metric : (B, H, N, D) or (B, N, C), float32/float16/bfloat16, any strides

    Returns
    -------
    inv : (B, N) float32
        The inverse norm, or ``-1`` where the token's row holds a NaN or an Inf.
    finite : (B, N) bool
        True iff the token's row holds only finite values.
    """
    B = metric.shape[0]
    N = metric.shape[2] if metric.dim() == 4 else metric.shape[1]
    inv = torch.empty(B, N, dtype=torch.float32, device=metric.device)
    finite = torch.empty(B, N, dtype=torch.bool, device=metric.device)
    if N > 0 and B > 0:
        grid, args, kwargs = _inv_norm_launch(metric, inv, finite)
        _inv_norm_kernel[grid](*args, **kwargs)
    return inv, finite


def _inv_norm_launch(metric: torch.Tensor, inv: torch.Tensor, finite: torch.Tensor) -> tuple[tuple, tuple, dict]:
    """``(grid, positional args, keyword args)`` of the inverse-norm kernel's launch."""
    B, N = inv.shape
    H, D, C, (sb, sh, sn, sd) = _as_heads(metric)
    block_d = max(16, triton.next_power_of_2(D))
    block_t = max(16, min(128, 8192 // block_d))
    kwargs = {"BLOCK_T": block_t, "BLOCK_D": block_d, "EVEN_D": block_d == D and C == H * D, "num_warps": 4}
    return (triton.cdiv(N, block_t), B), (metric, inv, finite, N, H, D, C, sb, sh, sn, sd), kwargs


def match_config(dtype: torch.dtype, arch: int) -> dict:
    """Tiles and launch options of the match kernel (no run-time tuning).

    Parameters
    ----------
    dtype : torch.dtype
        The metric's dtype.
    arch : int
        Compute capability ``10 * major + minor``; the interpreter uses 90.

    Returns
    -------
    dict with ``block_m`` (sources per tile), ``block_n`` (destinations per tile), ``num_warps``, ``num_stages``.

    16-bit metrics: 128x256, 8 warps, 3 stages: the 128x256 tile reads 85 FLOP per byte from L2 instead of
    64 for 128x128, which bounds this GEMM (255 registers per thread on sm_90, no spills).
    float32 metrics run full-precision (``ieee``) FMA dots, whose operands live in registers: 64x64 tiles.
    """
    if dtype == torch.float32:
        return {"block_m": 64, "block_n": 64, "num_warps": 4, "num_stages": 2}
    return {"block_m": 128, "block_n": 256, "num_warps": 8, "num_stages": 3}


def _default_config(metric: torch.Tensor) -> dict:
    if metric.device.type != "cuda":
        # The interpreter: same kernel, 32x32 tiles (fast in NumPy; tests cross several tiles per group).
        cfg = match_config(metric.dtype, 90)
        return {**cfg, "block_m": min(cfg["block_m"], 32), "block_n": min(cfg["block_n"], 32), "num_stages": 1}
    major, minor = torch.cuda.get_device_capability(metric.device)
    return match_config(metric.dtype, 10 * major + minor)


def _match_launch(
    metric: torch.Tensor, layout: MergeLayout, inv: torch.Tensor, scores: torch.Tensor, best: torch.Tensor, cfg: dict
) -> tuple[tuple, tuple, dict]:
    """``(grid, positional args, keyword args)`` of the match kernel's launch."""
    B = metric.shape[0]
    N = metric.shape[2] if metric.dim() == 4 else metric.shape[1]
    H, D, C, (sb, sh, sn, sd) = _as_heads(metric)
    block_d = max(16, triton.next_power_of_2(D))
    tile_group, tile_start = _tiles(layout, cfg["block_m"])
    args = (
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
        layout.num_sources,
        H,
        D,
        C,
        sb,
        sh,
        sn,
        sd,
    )
    kwargs = {
        "BLOCK_M": cfg["block_m"],
        "BLOCK_N": cfg["block_n"],
        "BLOCK_D": block_d,
        "PRECISION": "ieee" if metric.dtype == torch.float32 else "tf32",
        # No channel mask when every slice is full: a mask varying along D would split the 16-byte loads.
        "EVEN_D": block_d == D and C == H * D,
        "num_warps": cfg["num_warps"],
        "num_stages": cfg["num_stages"],
    }
    return (tile_group.numel(), B), args, kwargs


def _matches(
    metric: torch.Tensor,
    layout: MergeLayout,
    *,
    out: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    config: dict | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`cosine_matches` with the tile config given explicitly (tests, benches)."""
    B = metric.shape[0]
    N = metric.shape[2] if metric.dim() == 4 else metric.shape[1]
    device = metric.device
    n_src = layout.num_sources
    shapes = ((B, n_src, torch.float32), (B, n_src, torch.int64), (B, N, torch.bool))
    if out is None:
        out = tuple(torch.empty(b, n, dtype=dt, device=device) for b, n, dt in shapes)
    else:
        for t, (b, n, dt) in zip(out, shapes, strict=True):
            if t.shape != (b, n) or t.dtype != dt or t.device != device or not t.is_contiguous():
                raise ValueError(f"out tensors must be contiguous ({b}, {n}) {dt} on {device}, got {t.shape} {t.dtype}")
    scores, best, finite = out
    if B == 0 or N == 0:
        return scores, best, finite
    inv, fin = inverse_norms(metric)
    finite.copy_(fin)
    if n_src == 0:
        return scores, best, finite
    grid, args, kwargs = _match_launch(metric, layout, inv, scores, best, config or _default_config(metric))
    _match_kernel[grid](*args, **kwargs)
    return scores, best, finite


@torch.no_grad()
def cosine_matches(
    metric: torch.Tensor,
    layout: MergeLayout,
    *,
    out: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each source's best destination inside its group, computed tile by tile on chip.

    Parameters
    ----------
    metric : (B, H, N, D) query (heads concatenated) or (B, N, C) metric; any strides, float32/16, bf16.
        Products run on tensor cores with fp32 accumulation (float32 inputs: full-precision ``ieee`` dot).
    layout : MergeLayout
        Shapes-only roles; ``layout.src_offsets_host`` sizes the grid without a device sync.
    out : (scores, best_dst, finite), optional
        Preallocated contiguous (B, n_src) float32, (B, n_src) int64 and (B, N) bool outputs; every element
        is written.

    Returns
    -------
    scores : (B, n_src) float32
        Cosine similarity of each source (``layout.src_index`` order) to its best destination; ``-inf`` in
        groups without (finite) destinations and for sources whose own row is not finite.
    best_dst : (B, n_src) int64
        Token index of that destination (ties: smallest token index); ``-1`` where there is none.
    finite : (B, N) bool
        True iff token ``n``'s metric row holds only finite values.
    """
    return _matches(metric, layout, out=out)
