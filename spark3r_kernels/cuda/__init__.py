"""CUDA backend (csrc/): thin wrappers over ``torch.ops.spark3r_cuda``, built ahead of time or on first use.

Importing this module compiles nothing and queries no device: the extension is found or built (see
:mod:`spark3r_kernels.cuda._build`) by the first call of an op, or ahead of time by :func:`build`.

Inputs are validated once by the public API (:mod:`spark3r_kernels.problem`, which also refuses what these
kernels do not run: :func:`spark3r_kernels.backends.unsupported`); these functions take the validated tensors.
The extension's own checks (``TORCH_CHECK``) guard memory only: shapes, dtypes, strides and alignment.

The frame-stride attention of this backend is the Triton kernel (:mod:`spark3r_kernels.triton.attention`):
it was faster than the csrc attention kernels on every card measured (``bench/RESULTS.md``) and runs on every
arch, so csrc holds matching, merge and unmerge only. Matching runs one kernel per architecture, chosen inside
the extension: on compute capability 9.0 (H100 / H200) with an sm_90a build, a Hopper warpgroup-MMA (wgmma)
GEMM; elsewhere (other archs, builds without sm_90a) an mma.sync GEMM (sm_80+).

Dtypes: matching runs float16 / bfloat16 on tensor cores with fp32 accumulation (the API sends float32 to
``backend="triton"`` or ``"torch"``, or refuses it for ``backend="cuda"``); merge, unmerge and the (Triton)
attention take float32 too. Forward kernels only: training runs them with the Triton backward kernels (see
spark3r_kernels.ops).
"""

from __future__ import annotations

import weakref

import torch
import torch.nn.functional as F

from ..plan import MergeLayout, MergePlan
from ._build import BuildError, build, is_loaded, load

__all__ = [
    "BuildError",
    "build",
    "cosine_matches",
    "frame_stride_attention",
    "is_loaded",
    "load",
    "merge",
    "unmerge",
]

# Sources per CTA of the matching kernels (kMatchBlockM in csrc/matching.cuh): the tile table is cut to it.
MATCH_BLOCK_M = 128

_tiles_cache: weakref.WeakKeyDictionary[MergeLayout, torch.Tensor] = weakref.WeakKeyDictionary()


def __getattr__(name: str):
    # Imported on first use: building or loading the extension needs no Triton.
    if name == "frame_stride_attention":
        from ..triton.attention import frame_stride_attention

        return frame_stride_attention
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _ops(t: torch.Tensor):
    load(t.device)
    return torch.ops.spark3r_cuda


def _tile_ready(t: torch.Tensor) -> torch.Tensor:
    """``t`` itself when the kernels can read it in place (stride(-1) == 1, 16-byte aligned rows), else a copy."""
    aligned = t.stride(-1) == 1 and t.data_ptr() % 16 == 0 and all(s % 8 == 0 for s in t.stride()[:-1])
    return t if aligned else t.contiguous()


def match_tiles(layout: MergeLayout) -> torch.Tensor:
    """(T, 4) int64 on the layout's device: ``src_begin, src_end, dst_begin, dst_end`` of each source tile.

    Shapes only (from the layout's host offsets), cached per layout.
    """
    tiles = _tiles_cache.get(layout)
    if tiles is None:
        so, do = layout.src_offsets_host, layout.dst_offsets_host
        rows = [
            (s, min(s + MATCH_BLOCK_M, so[g + 1]), do[g], do[g + 1])
            for g in range(layout.num_groups)
            for s in range(so[g], so[g + 1], MATCH_BLOCK_M)
        ]
        tiles = torch.tensor(rows, dtype=torch.int64).reshape(-1, 4).to(layout.device)
        _tiles_cache[layout] = tiles
    return tiles


def cosine_matches(
    metric: torch.Tensor,
    layout: MergeLayout,
    *,
    out: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each source's best destination in its group, as a tensor-core GEMM with a max/argmax epilogue.

    Parameters
    ----------
    metric : (B, N, C) or (B, H, N, D) (heads concatenated: channel ``h*D + d``), float16 / bfloat16
    layout : MergeLayout
    out : (scores, best, finite) to write into, optional (contiguous, the shapes below)

    Returns
    -------
    scores : (B, n_src) float32
        Cosine similarity of the chosen destination; ``-inf`` when the source's row is not finite or its group
        has no destination with a finite row.
    best : (B, n_src) int64
        The chosen destination's token index (ties: smallest); ``-1`` where the score is ``-inf``.
    finite : (B, N) bool
        Whether each token's metric row holds only finite values; a non-finite destination is never chosen.
    """
    ops = _ops(metric)
    args = _match_args(metric, layout)
    if out is None:
        return ops.cosine_matches(*args)
    return ops.cosine_matches.out(*args, scores=out[0], best=out[1], finite=out[2])


def _match_args(
    metric: torch.Tensor, layout: MergeLayout
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The op's operands: the metric padded to a multiple of 8 channels and tile-ready, the layout's index lists
    and source-tile table on the metric's device."""
    if metric.shape[-1] % 8:
        # 16-byte loads need 8 channels per piece: zero channels change neither dot products, norms nor finiteness.
        if metric.dim() == 4:
            metric = metric.permute(0, 2, 1, 3).flatten(2)
        metric = F.pad(metric, (0, 8 - metric.shape[-1] % 8))
    metric = _tile_ready(metric)
    device = metric.device
    src, dst, tiles = layout.src_index, layout.dst_index, match_tiles(layout)
    if src.device != device:
        src, dst, tiles = src.to(device), dst.to(device), tiles.to(device)
    return metric, src, dst, tiles


def _heads_first(x: torch.Tensor) -> torch.Tensor:
    x4 = x if x.dim() == 4 else x.unsqueeze(1)
    return x4 if x4.stride(-1) == 1 else x4.contiguous()


def _rows_op(name: str, x: torch.Tensor, *args, out: torch.Tensor | None) -> torch.Tensor:
    """The extension's op ``name`` on ``x`` seen as (B, H, L, D) ((B, L, C) is H = 1), into ``out`` when given;
    the result has ``x``'s rank."""
    op = getattr(_ops(x), name)
    x4 = _heads_first(x)
    y = op(x4, *args) if out is None else op.out(x4, *args, out=out if out.dim() == 4 else out.unsqueeze(1))
    return y if x.dim() == 4 else y.squeeze(1)


def merge(x: torch.Tensor, plan: MergePlan, *, out: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of every row's members (fp32 accumulation, fixed order: deterministic); 0 for a row without members.

    x: (B, H, N, D) -> (B, H, R, D), or (B, N, C) -> (B, R, C); float32 / float16 / bfloat16.
    ``out`` (contiguous, the result's shape) is written into when given.
    """
    if plan.is_identity:
        return x
    return _rows_op("merge", x, plan.members_by_row, plan.row_offsets, plan.num_rows, out=out)


def unmerge(y: torch.Tensor, plan: MergePlan, *, out: torch.Tensor | None = None) -> torch.Tensor:
    """``out[b, :, n] = y[b, :, token_to_row[b, n]]``: (B, H, R, D) -> (B, H, N, D), or (B, R, C) -> (B, N, C)."""
    if plan.is_identity:
        return y
    return _rows_op("unmerge", y, plan.token_to_row.contiguous(), out=out)
