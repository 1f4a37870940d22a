"""Frame-parallel Spark3R attention over a ``torch.distributed`` process group (NCCL on GPUs, gloo on CPU).

Each rank holds a contiguous chunk of frames of one video: frames ``[frame_offset, frame_offset +
num_frames)``, all tokens of each (``N_local = num_frames * P``). Everything a global layer needs from
other frames is the pruned K/V (frames ``f % r_kv == 0`` in GLOBAL indices), so that is all that crosses
the wire: one all-gather of every rank's kept frames. Queries are merged rank-locally, which reproduces the
single-process plan exactly when every chunk boundary is a multiple of ``group_size`` (or the video's end):
matching groups, the cyclic destination offset ``f % s^2`` and frame-0 protection all use global frame
indices (``plan_merge(..., frame_offset=...)``).

``num_frames`` is the rank's LOCAL frame count, so that ``N = num_frames * P`` holds for the tensors a rank
passes, as in the single-process :func:`spark3r_kernels.asym_sdpa`; the global count is the sum over ranks.
The chunk layout is checked once per call by a small all-gather (a few ints per rank, one host sync), or
once per forward pass by :func:`frame_chunks`, whose result passed as ``chunks=`` skips that exchange.

Training: :func:`asym_sdpa` is differentiable in this rank's ``q``, ``k``, ``v``. The K/V exchange is an
autograd function: its backward sums every rank's gradient of each rank's kept K/V onto the owner with one
reduce-scatter (the inverse of the all-gather) and writes it into the kept frames of the full-size ``dk``,
``dv`` (zeros in the pruned frames' rows); the rest (merge, attention over the kept K/V, unmerge) runs
the single-GPU operators and their backward. The plan is a constant of the step (no gradient through the
matching, as in :func:`spark3r_kernels.asym_sdpa`). The backward is a collective too: every rank must
backpropagate through every call (as with DDP), and parameters shared by the ranks need their gradients
summed over the group (DDP, or ``all_reduce``), since each rank's loss covers its own frames only.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, replace
from functools import lru_cache

import torch
import torch.distributed as dist
from torch.autograd.function import once_differentiable

from . import api
from .problem import asym_problem, check_int, needs_grad
from .schedule import check_factor, resolve_factors

__all__ = ["FrameChunks", "all_gather_frames", "asym_sdpa", "frame_chunks", "gather_kept_kv", "kept_frame_count"]

_DTYPE_CODE = {torch.float32: 0, torch.float16: 1, torch.bfloat16: 2, torch.float64: 3}
_NONE = -1  # stands for an option left at None in the exchanged metadata


# ----------------------------------------------------------------------------- chunk layout
def kept_frame_count(frame_offset: int, num_frames: int, r_kv: int) -> int:
    """Number of frames ``f`` in ``[frame_offset, frame_offset + num_frames)`` with ``f % r_kv == 0``."""
    return -(-(frame_offset + num_frames) // r_kv) - -(-frame_offset // r_kv)


@dataclass(frozen=True)
class FrameChunks:
    """Which frames each rank of a process group holds (from :func:`frame_chunks`).

    Attributes
    ----------
    offsets : tuple of int
        First global frame of each rank, in rank order.
    counts : tuple of int
        Number of frames of each rank, in rank order.
    rank : int
        This process's rank in the group.
    """

    offsets: tuple[int, ...]
    counts: tuple[int, ...]
    rank: int

    @property
    def world_size(self) -> int:
        return len(self.offsets)

    @property
    def num_frames(self) -> int:
        """Global frame count ``S`` (the sum over ranks)."""
        return sum(self.counts)

    @property
    def frame_offset(self) -> int:
        return self.offsets[self.rank]

    @property
    def local_frames(self) -> int:
        return self.counts[self.rank]

    def kept_counts(self, r_kv: int) -> tuple[int, ...]:
        """Kept frames (``f % r_kv == 0``) of each rank, in rank order."""
        return tuple(kept_frame_count(o, n, r_kv) for o, n in zip(self.offsets, self.counts, strict=True))

    def split_group_ranks(self, group_size: int) -> list[int]:
        """Ranks whose chunk starts or ends inside a merge group of ``group_size`` frames."""
        S = self.num_frames
        return [
            r
            for r, (o, n) in enumerate(zip(self.offsets, self.counts, strict=True))
            if o % group_size or ((o + n) % group_size and o + n != S)
        ]

    def describe(self) -> str:
        return ", ".join(
            f"rank {r}: frames [{o}, {o + n})" for r, (o, n) in enumerate(zip(self.offsets, self.counts, strict=True))
        )


def _group_info(group) -> tuple[int, int, str]:
    if not dist.is_available() or not dist.is_initialized():
        raise RuntimeError(
            "spark3r_kernels.distributed needs an initialized torch.distributed process group: call "
            "torch.distributed.init_process_group('nccl' on GPUs, 'gloo' on CPU) on every rank first"
        )
    return dist.get_rank(group), dist.get_world_size(group), str(dist.get_backend(group))


def _exchange_device(backend: str, like: torch.Tensor | None) -> torch.device:
    if "nccl" in backend:
        if like is not None and like.is_cuda:
            return like.device
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def _all_gather_ints(values: list[int], group, device: torch.device, world: int) -> list[list[int]]:
    """All-gather a short list of ints from every rank (one host sync)."""
    mine = torch.tensor(values, dtype=torch.int64, device=device)
    out = torch.empty(world * len(values), dtype=torch.int64, device=device)
    _all_gather_flat(out, mine, group)
    flat = out.tolist()
    return [flat[r * len(values) : (r + 1) * len(values)] for r in range(world)]


def _all_gather_flat(out: torch.Tensor, inp: torch.Tensor, group, async_op: bool = False):
    # all_gather_single is the name torch >= 2.12 prefers; older versions only have all_gather_into_tensor.
    fn = getattr(dist, "all_gather_single", None) or dist.all_gather_into_tensor
    return fn(out, inp, group=group, async_op=async_op)


def _reduce_scatter_flat(out: torch.Tensor, inp: torch.Tensor, group) -> None:
    # reduce_scatter_single is the name torch >= 2.12 prefers; older versions only have reduce_scatter_tensor.
    fn = getattr(dist, "reduce_scatter_single", None) or dist.reduce_scatter_tensor
    fn(out, inp, group=group)


def _chunks_from_rows(rows: list[list[int]], rank: int) -> FrameChunks:
    chunks = FrameChunks(tuple(r[0] for r in rows), tuple(r[1] for r in rows), rank)
    order = sorted(range(chunks.world_size), key=lambda r: chunks.offsets[r])
    expected = 0
    for r in order:
        if chunks.offsets[r] != expected:
            hint = (
                " (num_frames is each rank's LOCAL frame count, frame_offset its first GLOBAL frame)"
                if chunks.offsets[r] < expected
                else ""
            )
            raise ValueError(
                f"the ranks' frame chunks must tile frames [0, S) without gaps or overlaps, got "
                f"{chunks.describe()}{hint}"
            )
        expected += chunks.counts[r]
    return chunks


def frame_chunks(num_frames: int, frame_offset: int, *, group=None) -> FrameChunks:
    """Collect every rank's chunk of frames (a collective: every rank of ``group`` must call it).

    Parameters
    ----------
    num_frames : int
        This rank's LOCAL frame count (>= 1).
    frame_offset : int
        Global index of this rank's first frame.
    group : ProcessGroup, optional
        Default: the default (world) group.

    Returns
    -------
    FrameChunks, identical on every rank. Raises ``ValueError`` on every rank when the chunks do not tile
    ``[0, S)`` (gaps, overlaps, or a rank passing the global count as ``num_frames``).
    Pass the result as ``chunks=`` to :func:`asym_sdpa` to skip the per-call check (no host sync).
    """
    rank, world, backend = _group_info(group)
    error = None
    try:
        check_int(num_frames, "num_frames", 1)
        check_int(frame_offset, "frame_offset", 0)
    except (TypeError, ValueError) as exc:
        error = exc
    ok = error is None
    rows = _all_gather_ints(
        [int(ok), frame_offset if ok else 0, num_frames if ok else 0], group, _exchange_device(backend, None), world
    )
    _raise_if_any_failed(rows, rank, error)
    return _chunks_from_rows([row[1:] for row in rows], rank)


def _raise_if_any_failed(rows: list[list[int]], rank: int, error: Exception | None) -> None:
    # Every rank takes part in the exchange before raising, so a bad argument on one rank gives an
    # error on all of them instead of a hang in the next collective.
    if error is not None:
        raise error
    failed = [r for r, row in enumerate(rows) if not row[0]]
    if failed:
        raise ValueError(
            f"rank(s) {failed} failed their local argument checks (see their error); rank {rank} stops too"
        )


# ----------------------------------------------------------------------------- the K/V exchange
@lru_cache(maxsize=32)
def _compaction_index(world: int, n_max: int, kept: tuple[int, ...], order: tuple[int, ...], device: torch.device):
    idx = [r * n_max + i for r in order for i in range(kept[r])]
    return torch.tensor(idx, dtype=torch.int64, device=device)


def gather_kept_kv(
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    chunks: FrameChunks,
    r_kv: int,
    group=None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """All-gather every rank's kept frames (``f % r_kv == 0``, global ``f``) of ``k`` and ``v``.

    A collective. One all-gather moves k and v together; ranks with fewer kept frames pad up to the
    largest count, and the padding is dropped afterwards (one copy, only when counts differ or ranks are
    not in frame order).

    Parameters
    ----------
    k, v : (B, H, N_local, D), ``N_local = chunks.local_frames * P``, any strides, same dtype
    chunks : FrameChunks
    r_kv : int
    group : ProcessGroup, optional

    Returns
    -------
    k_kept, v_kept : (B, H, K * P, D) with ``K = ceil(S / r_kv)`` kept frames in global frame order; views
    of one token-major buffer (token stride ``2 * B * H * D``, last-dim stride 1). Differentiable in ``k``
    and ``v``: the backward is a collective (a reduce-scatter, see :class:`_KeptKV`), so every rank must
    backpropagate through it.
    """
    return _KeptKV.apply(k, v, _start_gather(k, v, chunks, r_kv, group, async_op=False), chunks, r_kv, group)


def _start_gather(k, v, chunks: FrameChunks, r_kv: int, group, async_op: bool):
    """Pack this rank's kept frames and start the all-gather; returns ``finish() -> (k_kept, v_kept)``.

    With ``async_op`` the collective runs while the caller does other work (NCCL: on its own stream;
    ``finish`` makes the current stream wait for it, without a host sync).
    """
    B, H, N, D = k.shape
    P = N // chunks.local_frames
    world = chunks.world_size
    kept = chunks.kept_counts(r_kv)
    n_max = max(kept)
    # Token-major (token, k|v, B, H, D): the gathered buffer is then already (B, H, tokens, D) through a
    # strided view, so no copy is needed after the collective when every rank sends the same count.
    send = torch.empty(n_max * P, 2, B, H, D, dtype=k.dtype, device=k.device)
    mine = kept[chunks.rank]
    if mine:
        dst = send[: mine * P].view(mine, P, 2, B, H, D)
        for i, x in enumerate((k, v)):
            # detached: the gradient goes back through _KeptKV's backward, not through this copy
            dst[:, :, i].copy_(_local_kept(x.detach(), chunks, r_kv).permute(2, 3, 0, 1, 4))
    recv = torch.empty(world * n_max * P, 2, B, H, D, dtype=k.dtype, device=k.device)
    work = _all_gather_flat(recv, send, group, async_op=async_op)
    order = tuple(sorted(range(world), key=lambda r: chunks.offsets[r]))

    def finish() -> tuple[torch.Tensor, torch.Tensor]:
        out = recv
        if work is not None:
            work.wait()
        del send_alive[:]
        if any(c != n_max for c in kept) or order != tuple(range(world)):
            idx = _compaction_index(world, n_max, kept, order, recv.device)
            out = recv.view(world * n_max, P * 2 * B * H * D).index_select(0, idx).view(-1, 2, B, H, D)
        return out[:, 0].permute(1, 2, 0, 3), out[:, 1].permute(1, 2, 0, 3)

    send_alive = [send]  # the send buffer must outlive the collective
    return finish


class _KeptKV(torch.autograd.Function):
    """The K/V exchange as an autograd function: ``(k, v) -> (k_kept, v_kept)`` of every rank.

    Forward: ``finish()`` of :func:`_start_gather` (the all-gather, started earlier so that it overlaps the
    query merging). Backward: each rank holds the gradient of EVERY rank's kept K/V (its queries attended to
    all of them); the owner's gradient is the sum over ranks, so one reduce-scatter (the inverse collective of
    the all-gather) moves each rank's share to its owner, which writes it into the kept frames' rows of the
    full-size ``dk``, ``dv`` (zeros in the pruned frames' rows). Nothing is saved for the backward: the kept
    K/V the attention needs are saved by the attention operator.
    """

    @staticmethod
    def forward(ctx, k, v, finish, chunks, r_kv, group):
        ctx.chunks, ctx.r_kv, ctx.group, ctx.num_tokens = chunks, r_kv, group, k.shape[2]
        return finish()

    @staticmethod
    @once_differentiable
    def backward(ctx, dk_kept, dv_kept):
        dk, dv = _return_kept_grads(dk_kept, dv_kept, ctx.chunks, ctx.r_kv, ctx.group, ctx.num_tokens)
        return dk, dv, None, None, None, None


def _return_kept_grads(
    dk_kept: torch.Tensor, dv_kept: torch.Tensor, chunks: FrameChunks, r_kv: int, group, num_tokens: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sum the gradients of every rank's kept K/V onto their owners: (B, H, K * P, D) each, global frame
    order -> this rank's full-size ``dk``, ``dv`` (B, H, N_local, D), zeros in the pruned frames' rows.

    The gradients keep their dtype on the wire (the forward's K/V traffic, as DDP reduces gradients).
    """
    B, H, _, D = dk_kept.shape
    P = num_tokens // chunks.local_frames
    world, kept = chunks.world_size, chunks.kept_counts(r_kv)
    rows = max(kept) * P
    # Rank-major (rank, k|v, B, H, rows, D): reduce-scatter hands slot r to rank r; each slot is rank r's kept
    # frames in order, padded to the largest count (the padding's sums are discarded by the owner).
    send = torch.empty(world, 2, B, H, rows, D, dtype=dk_kept.dtype, device=dk_kept.device)
    start = 0
    for r in sorted(range(world), key=lambda r: chunks.offsets[r]):
        n = kept[r] * P
        for i, g in enumerate((dk_kept, dv_kept)):
            send[r, i, :, :, :n].copy_(g[:, :, start : start + n])
        send[r, :, :, :, n:].zero_()
        start += n
    recv = torch.empty(2, B, H, rows, D, dtype=send.dtype, device=send.device)
    _reduce_scatter_flat(recv.view(-1), send.view(-1), group)
    del send
    dk = torch.zeros(B, H, num_tokens, D, dtype=dk_kept.dtype, device=dk_kept.device)
    dv = torch.zeros_like(dk)
    mine = kept[chunks.rank]
    if mine:
        for i, g in enumerate((dk, dv)):
            _local_kept(g, chunks, r_kv).copy_(recv[i, :, :, : mine * P].unflatten(2, (mine, P)))
    return dk, dv


def _local_kept(x: torch.Tensor, chunks: FrameChunks, r_kv: int) -> torch.Tensor:
    """The kept frames (``f % r_kv == 0``, global ``f``) of this rank's x (B, H, N_local, D), as a strided view
    (B, H, kept frames, P, D)."""
    n_loc = chunks.local_frames
    first = -(-chunks.frame_offset // r_kv) * r_kv - chunks.frame_offset  # first kept local frame
    return x.unflatten(2, (n_loc, x.shape[2] // n_loc))[:, :, first::r_kv]


def all_gather_frames(x: torch.Tensor, *, chunks: FrameChunks, dim: int = 1, group=None) -> torch.Tensor:
    """All-gather a per-frame tensor (this rank's frames along ``dim``) into all S frames in global order.

    For the small cross-frame parts of a model that frame-parallel mode does not run rank-locally (e.g.
    VGGT's camera head over the camera tokens): gather their inputs, then run them on the whole video.
    A collective; uneven chunks are padded to the largest and the padding dropped.

    Parameters
    ----------
    x : tensor with ``x.shape[dim] == chunks.local_frames``, same shape elsewhere on every rank
    chunks : FrameChunks
    dim : int
        The frame axis.
    group : ProcessGroup, optional

    Returns
    -------
    Tensor like ``x`` with ``chunks.num_frames`` frames along ``dim``.
    """
    if x.shape[dim] != chunks.local_frames:
        raise ValueError(f"x has {x.shape[dim]} frames along dim {dim}, but this rank holds {chunks.local_frames}")
    n_max = max(chunks.counts)
    xf = x.movedim(dim, 0)
    send = torch.zeros((n_max, *xf.shape[1:]), dtype=x.dtype, device=x.device)
    send[: xf.shape[0]] = xf
    recv = torch.empty((chunks.world_size * n_max, *xf.shape[1:]), dtype=x.dtype, device=x.device)
    _all_gather_flat(recv, send, group)
    order = sorted(range(chunks.world_size), key=lambda r: chunks.offsets[r])
    parts = [recv[r * n_max : r * n_max + chunks.counts[r]] for r in order]
    return torch.cat(parts, 0).movedim(0, dim)


# ----------------------------------------------------------------------------- the operator
def _encode(value: object) -> int:
    """An option as one int of the metadata exchange (a float by its bits: ranks must agree exactly)."""
    if value is None:
        return _NONE
    return struct.unpack("<q", struct.pack("<d", value))[0] if isinstance(value, float) else int(value)


_OPTIONS = ("r_q", "r_kv", "group_size", "num_special", "protect_first_frame", "layer", "multiplier", "scale")
_OPTIONS += ("allow_split_groups",)
_FIELDS = ("ok", "frame_offset", "num_frames", "tokens per frame P", "batch B", "heads H", "head dim D", "dtype")
_FIELDS += ("patch h", "patch w", *_OPTIONS, "metric given", "k or v requiring grad")


def asym_sdpa(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    num_frames: int,
    frame_offset: int,
    group=None,
    chunks: FrameChunks | None = None,
    allow_split_groups: bool = False,
    patch_hw: tuple[int, int] | None = None,
    num_special: int = 5,
    r_q: int | None = None,
    r_kv: int | None = None,
    preset: str | object | None = None,
    layer: int | None = None,
    multiplier: int | None = None,
    group_size: int = 20,
    protect_first_frame: bool = True,
    metric: torch.Tensor | None = None,
    scale: float | None = None,
    backend: str = "auto",
    attn_mask: torch.Tensor | None = None,
    dropout_p: float = 0.0,
    is_causal: bool = False,
    enable_gqa: bool = False,
) -> torch.Tensor:
    """Frame-parallel :func:`spark3r_kernels.asym_sdpa`: this rank's frames attend to every rank's kept K/V.

    A collective: every rank of ``group`` calls it with its own chunk. The result on each rank equals the
    single-process ``asym_sdpa`` of the whole video restricted to the rank's tokens (same plan, same kept
    K/V) when every chunk boundary is a multiple of ``group_size``.

    Parameters
    ----------
    q, k, v : (B, H, N_local, D), ``N_local = num_frames * P``; any strides. Mixed dtypes only inside autocast.
    num_frames : int
        This rank's LOCAL frame count; the global count ``S`` is the sum over the ranks.
    frame_offset : int
        Global index of this rank's first frame. The chunks must tile ``[0, S)``; rank order need not
        follow frame order.
    group : ProcessGroup, optional
        Default: the default (world) group. NCCL for CUDA tensors, gloo for CPU tensors.
    chunks : FrameChunks, optional
        From :func:`frame_chunks`, computed once per forward pass: skips the per-call check of chunk layout,
        shapes and options across ranks (which costs a small all-gather and a host sync). The caller then
        guarantees that every rank passes the same B, H, P, D, dtype and options; a bad argument on one rank
        then raises there only, and the others wait in the all-gather until the process group's timeout.
    allow_split_groups : bool
        A chunk boundary inside a merge group is an error unless this is True: then that group is matched
        separately on each side of the boundary, a plan that differs from the single-process one.
    patch_hw, num_special, group_size, protect_first_frame, metric, scale, backend :
        As in :func:`spark3r_kernels.asym_sdpa`; ``metric`` is this rank's (B, N_local, C).
    r_q, r_kv, preset, layer, multiplier :
        As in :func:`spark3r_kernels.asym_sdpa`; ``None`` factors come from the GLOBAL frame count. A layer
        the preset skips runs plain attention, which gathers every frame's K/V (the full cost).
    attn_mask, dropout_p, is_causal, enable_gqa :
        Accepted only at their defaults.

    Returns
    -------
    (B, H, N_local, D) in q's dtype (after the autocast rule).

    Notes
    -----
    Differentiable in this rank's ``q``, ``k``, ``v`` (``metric`` gets no gradient: the plan is a constant of
    the step), on the backends that train single-GPU (``"auto"`` on a GPU: the fused Triton backward). The
    gradients equal those of the single-process ``asym_sdpa`` of the whole video, restricted to this rank's
    tokens, for the sum of every rank's loss. The kept K/V each rank received get their gradients summed
    back onto their owner by one reduce-scatter in the backward (the all-gather's size, in the gradients'
    dtype), written into the kept frames' rows of ``dk``, ``dv`` (zeros in the pruned frames' rows). The
    backward is a collective: every rank must backpropagate through every call, and all ranks must agree on
    whether k or v require grad (checked by the per-call exchange; with ``chunks=`` the caller guarantees
    it). Double backward is not supported (raises).
    """
    arguments = {name: x for name, x in locals().items() if name not in ("group", "chunks", "allow_split_groups")}
    rank, world, pg_backend = _group_info(group)
    error: Exception | None = None
    meta = [0] * len(_FIELDS)
    try:
        note = " (num_frames is this rank's LOCAL frame count: N_local = num_frames * P)"
        p, q, k, v, metric = asym_problem(**arguments, frames_note=note)
        if not isinstance(allow_split_groups, bool):
            raise TypeError(f"allow_split_groups must be a bool, got {allow_split_groups!r}")
        if chunks is not None:
            if not isinstance(chunks, FrameChunks):
                raise TypeError(f"chunks must be a FrameChunks (from frame_chunks), got {type(chunks).__name__}")
            here = (rank, world, frame_offset, p.num_frames)
            if (chunks.rank, chunks.world_size, chunks.frame_offset, chunks.local_frames) != here:
                raise ValueError(
                    f"chunks ({chunks.describe()}) do not describe this call on rank {rank} of {world}: "
                    f"frame_offset={frame_offset}, num_frames={p.num_frames}"
                )
        B, H, N, D = q.shape
        h, w = p.layout[2:4] if p.layout else (0, 0)
        factors = [None if x is None else check_factor(x, name) for x, name in ((r_q, "r_q"), (r_kv, "r_kv"))]
        options = (*factors, group_size, num_special, protect_first_frame, layer, multiplier)
        # Ranks must agree on whether the K/V exchange gets a backward: it is a collective (a reduce-scatter).
        options += (None if scale is None else float(scale), allow_split_groups, metric is not None, needs_grad(k, v))
        meta = [1, frame_offset, num_frames, N // num_frames, B, H, D, _DTYPE_CODE[q.dtype], h, w]
        meta += [_encode(x) for x in options]
    except (TypeError, ValueError) as exc:
        if chunks is not None:
            # No metadata exchange to carry the failure: the other ranks wait in the K/V all-gather until
            # the process group's timeout. The price of skipping the per-call check (see ``chunks``).
            raise
        error = exc

    if chunks is None:
        rows = _all_gather_ints(meta, group, _exchange_device(pg_backend, q if error is None else None), world)
        _raise_if_any_failed(rows, rank, error)
        for i, name in enumerate(_FIELDS[3:], start=3):
            values = [row[i] for row in rows]
            if len(set(values)) > 1:
                shown = ", ".join(f"rank {r}: {_show(name, x)}" for r, x in enumerate(values))
                raise ValueError(f"the ranks disagree on {name} ({shown}); every rank must pass the same")
        chunks = _chunks_from_rows([row[1:3] for row in rows], rank)

    S = chunks.num_frames
    # The factors follow the whole video's frame count; a layer left unaccelerated attends to every frame.
    r_q, r_kv, accelerated = resolve_factors(S, r_q, r_kv, preset=preset, layer=layer, multiplier=multiplier)
    p = p.with_factors(r_q, r_kv, True) if accelerated else p.with_factors(1, 1, True)
    if p.r_q > 1 and not allow_split_groups:
        split = chunks.split_group_ranks(group_size)
        if split:
            raise ValueError(
                f"frame chunks split merge groups of group_size={group_size} frames at rank(s) {split} "
                f"({chunks.describe()}): query merging is then no longer rank-local. Make every chunk boundary "
                f"a multiple of {group_size}, or pass allow_split_groups=True to match each side of a split "
                "group separately (a plan that differs from the single-process one)"
            )

    # The all-gather runs while this rank matches and merges its queries, which need no other rank.
    finish_gather = _start_gather(k, v, chunks, p.r_kv, group, async_op=True)

    def kept_kv():  # differentiable: the backward returns dk, dv of the kept frames to their owners
        return _KeptKV.apply(k, v, finish_gather, chunks, p.r_kv, group)

    # Attention over the gathered kept frames: every one of them is kept.
    kept = replace(p, num_frames=math.ceil(S / p.r_kv), r_kv=1)
    with api._no_autocast(q.device):
        return api.merged_attention(p, q, lambda x: api._attention(kept, x, *kept_kv()), metric)


def _show(name: str, value: int) -> str:
    if name == "dtype":
        return {c: str(d) for d, c in _DTYPE_CODE.items()}[value]
    if value == _NONE:
        return "None"
    if name == "scale":
        return repr(struct.unpack("<d", struct.pack("<q", value))[0])
    return str(value)
