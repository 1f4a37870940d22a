"""CUDA backend (csrc/): thin wrappers over ``torch.ops.spark3r_cuda``, built ahead of time or on first use.

Importing this module compiles nothing and queries no device: the extension is found or built (see
:mod:`spark3r_kernels.cuda._build`) by the first call of an op.

Dtypes: attention and matching run float16 / bfloat16 on tensor cores with fp32 accumulation; float32 inputs
are rejected with a ``TypeError`` (use ``backend="triton"`` or ``"torch"``, or autocast). Merge and unmerge
take float32 too. Inference only (the caller, ``spark3r_kernels.api``, routes inputs that require grad away).
"""

from __future__ import annotations

import math
import weakref

import torch
import torch.nn.functional as F

from ..plan import MergeLayout, MergePlan
from ._build import BuildError, is_loaded, load

__all__ = [
    "BuildError",
    "cosine_matches",
    "frame_stride_attention",
    "is_loaded",
    "load",
    "merge",
    "unmerge",
]

# Sources per CTA of the matching kernel (kMatchBlockM in csrc/matching.cuh): the tile table is cut to it.
MATCH_BLOCK_M = 128
ATTENTION_HEAD_DIMS = (32, 64, 128)
_HALF_DTYPES = (torch.float16, torch.bfloat16)

_tiles_cache: weakref.WeakKeyDictionary[MergeLayout, torch.Tensor] = weakref.WeakKeyDictionary()


def _ops(*tensors: torch.Tensor):
    for t in tensors:
        if t.device.type != "cuda":
            raise BuildError(
                f"spark3r_kernels' cuda backend runs CUDA tensors only, got one on {t.device}. "
                + ("" if torch.cuda.is_available() else "torch.cuda.is_available() is False here. ")
                + "Use backend='torch' on CPU; on a GPU machine the extension compiles on first use (nvcc + ninja) "
                "or ahead of time with `SPARK3R_BUILD_CUDA=1 pip install --no-build-isolation .`"
            )
    load(tensors[0].device)
    return torch.ops.spark3r_cuda


def _check_half(op: str, **named: torch.Tensor) -> None:
    for name, t in named.items():
        if t.dtype not in _HALF_DTYPES:
            raise TypeError(
                f"spark3r_kernels cuda backend: {op} runs float16 or bfloat16 on tensor cores, got {name}.dtype = "
                f"{t.dtype}; cast (e.g. under torch.autocast) or use backend='triton' / 'torch' for float32"
            )


# Default kernels per (compute capability, head dim), from bench/gpu_cuda.py on an NVIDIA H200 (2026-12-15):
# attention variant 10 (wgmma, 3 warpgroups) 356-363 TF/s against 283-294 for the mma.sync variant 0;
# matching variant 3 (wgmma 128x256) 30.9 ms / 448 TF/s at S=1000 against 68.0 ms for variant 0.
_DEFAULT_ATTENTION_VARIANT = {((9, 0), 64): 10}
_DEFAULT_MATCH_VARIANT = {(9, 0): 3}
_NO_SM90A = "built for sm_90a"  # in the op's error when the loaded build has no wgmma code
_wgmma_unavailable = False  # set once an ahead-of-time build without sm_90a code said so


def _with_wgmma_fallback(call, variant: int | None, default: int, fallback: int = 0):
    """Run ``call(variant)``; the per-arch default falls back to the mma.sync kernel when the loaded build
    lacks sm_90a code (an ahead-of-time build for 9.0 rather than 9.0a). An explicit variant never does."""
    global _wgmma_unavailable
    if variant is not None:
        return call(variant)
    if default == fallback or _wgmma_unavailable:
        return call(fallback)
    try:
        return call(default)
    except RuntimeError as exc:
        if _NO_SM90A not in str(exc):
            raise
        _wgmma_unavailable = True
        return call(fallback)


def _tile_ready(t: torch.Tensor) -> torch.Tensor:
    """``t`` itself when the kernels can read it in place (stride(-1) == 1, 16-byte aligned rows), else a copy."""
    aligned = t.stride(-1) == 1 and t.data_ptr() % 16 == 0 and all(s % 8 == 0 for s in t.stride()[:-1])
    return t if aligned else t.contiguous()


def frame_stride_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    num_frames: int,
    r_kv: int,
    scale: float | None = None,
    out: torch.Tensor | None = None,
    variant: int | None = None,
) -> torch.Tensor:
    """``softmax(q k_kept^T * scale) v_kept`` over frames ``f % r_kv == 0``, read in place from the full k, v.

    Parameters
    ----------
    q : (B, H, Lq, D) float16 / bfloat16, any Lq; D in {32, 64, 128}
    k, v : (B, H, N, D), ``N = num_frames * P``; any strides (copied only when stride(-1) != 1 or misaligned)
    num_frames, r_kv : int
    scale : float or None
        ``1/sqrt(D)`` when ``None``.
    out : (B, H, Lq, D) contiguous tensor to write into, optional
    variant : int, optional
        Kernel and tile shape. ``None``: the fastest measured for the GPU and head dim (wgmma variant 10 on
        compute capability 9.0 at D = 64, else 0). 0: the mma.sync default; 1-8: other mma.sync tiles at D = 64
        (csrc/attention.cuh); 9-13: Hopper wgmma kernels for D = 64 / 128 (csrc/attention_wgmma.cuh; compute
        capability 9.0 and an sm_90a build, which the JIT build of a 9.0 GPU is). ``bench/gpu_cuda.py`` times them.

    Returns
    -------
    (B, H, Lq, D) in q's dtype.
    """
    _check_half("frame_stride_attention", q=q, k=k, v=v)
    if q.shape[-1] not in ATTENTION_HEAD_DIMS:
        raise ValueError(f"the cuda attention supports head dims {ATTENTION_HEAD_DIMS}, got D={q.shape[-1]}")
    ops = _ops(q, k, v)
    scale = 1.0 / math.sqrt(q.shape[-1]) if scale is None else float(scale)
    q, k, v = _tile_ready(q), _tile_ready(k), _tile_ready(v)
    default = _DEFAULT_ATTENTION_VARIANT.get((torch.cuda.get_device_capability(q.device), q.shape[-1]), 0)

    def call(var: int) -> torch.Tensor:
        if out is None:
            return ops.frame_stride_attention(q, k, v, num_frames, r_kv, scale, var)
        return ops.frame_stride_attention.out(q, k, v, num_frames, r_kv, scale, var, out=out)

    return _with_wgmma_fallback(call, variant, default)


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
    out: tuple[torch.Tensor, torch.Tensor] | None = None,
    variant: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each source's best destination in its group, as a tensor-core GEMM with a max/argmax epilogue.

    Parameters
    ----------
    metric : (B, N, C) or (B, H, N, D) (heads concatenated: channel ``h*D + d``), float16 / bfloat16
    layout : MergeLayout
    out : (scores, best) to write into, optional
    variant : int, optional
        GEMM kernel and tile. ``None``: the fastest measured for the GPU (wgmma variant 3 on compute capability
        9.0, else 0). 0: the mma.sync default, 1-2: other mma.sync tiles (csrc/matching.cuh); 3-4: Hopper wgmma
        GEMMs (csrc/matching_wgmma.cuh; compute capability 9.0 and an sm_90a build).

    Returns
    -------
    scores : (B, n_src) float32, cosine similarity of the chosen destination (``-inf`` without destinations)
    best_dst : (B, n_src) int64, its token index (ties: smallest; ``-1`` without destinations)
    """
    _check_half("cosine_matches", metric=metric)
    ops = _ops(metric)
    if metric.shape[-1] % 8:
        # 16-byte loads need 8 channels per piece: zero channels change neither dot products nor norms.
        if metric.dim() == 4:
            metric = metric.permute(0, 2, 1, 3).flatten(2)
        metric = F.pad(metric, (0, 8 - metric.shape[-1] % 8))
    metric = _tile_ready(metric)
    device = metric.device
    src, dst = layout.src_index, layout.dst_index
    if src.device != device:
        src, dst = src.to(device), dst.to(device)
    tiles = match_tiles(layout)
    if tiles.device != device:
        tiles = tiles.to(device)
    default = _DEFAULT_MATCH_VARIANT.get(torch.cuda.get_device_capability(device), 0)

    def call(var: int) -> tuple[torch.Tensor, torch.Tensor]:
        if out is None:
            return ops.cosine_matches(metric, src, dst, tiles, var)
        return ops.cosine_matches.out(metric, src, dst, tiles, var, scores=out[0], best=out[1])

    return _with_wgmma_fallback(call, variant, default)


def _heads_first(x: torch.Tensor) -> torch.Tensor:
    x4 = x if x.dim() == 4 else x.unsqueeze(1)
    return x4 if x4.stride(-1) == 1 else x4.contiguous()


def merge(x: torch.Tensor, plan: MergePlan, *, out: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of every row's members (fp32 accumulation, fixed order: deterministic).

    x: (B, H, N, D) -> (B, H, R, D), or (B, N, C) -> (B, R, C); float32 / float16 / bfloat16.
    ``out`` (contiguous, the result's shape) is written into when given.
    """
    if plan.is_identity:
        return x
    ops = _ops(x)
    x4 = _heads_first(x)
    members, offsets = plan.members_by_row, plan.row_offsets
    if out is None:
        y = ops.merge(x4, members, offsets, plan.num_rows)
    else:
        y = ops.merge.out(x4, members, offsets, plan.num_rows, out=out if out.dim() == 4 else out.unsqueeze(1))
    return y if x.dim() == 4 else y.squeeze(1)


def unmerge(y: torch.Tensor, plan: MergePlan, *, out: torch.Tensor | None = None) -> torch.Tensor:
    """``out[b, :, n] = y[b, :, token_to_row[b, n]]``: (B, H, R, D) -> (B, H, N, D), or (B, R, C) -> (B, N, C)."""
    if plan.is_identity:
        return y
    ops = _ops(y)
    y4 = _heads_first(y)
    t2r = plan.token_to_row.contiguous()
    if out is None:
        x = ops.unmerge(y4, t2r)
    else:
        x = ops.unmerge.out(y4, t2r, out=out if out.dim() == 4 else out.unsqueeze(1))
    return x if y.dim() == 4 else x.squeeze(1)
