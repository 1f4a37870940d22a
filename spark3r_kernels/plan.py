"""Shapes-only structure of intra-group query merging (docs/spec.md, section 1), and the merge plan.

Nothing here looks at token values except :func:`plan_from_matches`, which turns each source's
(best score, best destination) and each token's finiteness into the plan with vectorised torch ops (any
device; one host sync reads the row count).

Layout of a sequence: ``N = S * P`` tokens, frame-major; each frame holds ``num_special`` special
tokens, then an ``h x w`` patch grid in row-major order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import NamedTuple

import torch
from torch.fx.experimental.symbolic_shapes import guard_or_false

__all__ = [
    "LayoutKey",
    "MergeLayout",
    "MergePlan",
    "cell_size",
    "identity_plan",
    "layout_num_rows",
    "layout_on_device",
    "merge_layout",
    "plan_from_matches",
    "resolve_patch_hw",
]


def cell_size(r_q: int) -> int:
    """Side ``s`` of the destination cells: ``max(2, ceil(sqrt(r_q)))`` (2 for r_q <= 4, 3 for 5..9...)."""
    return max(2, math.isqrt(max(r_q, 1) - 1) + 1)


def resolve_patch_hw(tokens_per_frame: int, num_special: int, patch_hw: tuple[int, int] | None) -> tuple[int, int]:
    """Return ``(h, w)`` of the patch grid; ``None`` means square. Raises ``ValueError`` when impossible."""
    num_patches = tokens_per_frame - num_special
    if num_patches < 0:
        raise ValueError(
            f"num_special={num_special} is larger than the tokens per frame P={tokens_per_frame}; "
            "allowed: 0 <= num_special <= P"
        )
    if patch_hw is None:
        side = round(num_patches**0.5)  # exact for any grid (< 2^52 patches); traceable with symbolic sizes
        if side * side != num_patches:
            raise ValueError(
                f"patch_hw=None means a square grid, but P - num_special = {tokens_per_frame} - {num_special} "
                f"= {num_patches} is not a square; pass patch_hw=(h, w) with h * w == {num_patches}"
            )
        return side, side
    if (
        not isinstance(patch_hw, (tuple, list))
        or len(patch_hw) != 2
        or not all(isinstance(x, int) and not isinstance(x, bool) for x in patch_hw)
    ):
        raise TypeError(f"patch_hw must be a pair of ints (h, w) or None, got {patch_hw!r}")
    h, w = int(patch_hw[0]), int(patch_hw[1])
    if h < 0 or w < 0 or h * w != num_patches:
        raise ValueError(
            f"patch_hw={tuple(patch_hw)} does not fit the frame: P = num_special + h*w must hold, "
            f"but P={tokens_per_frame}, num_special={num_special}, h*w={h * w}"
        )
    return h, w


class LayoutKey(NamedTuple):
    """Everything a merge layout depends on (validated shapes and options); the plan operator's arguments."""

    num_frames: int
    tokens_per_frame: int
    patch_h: int
    patch_w: int
    num_special: int
    r_q: int
    group_size: int
    protect_first_frame: bool
    frame_offset: int = 0


@dataclass(frozen=True, eq=False)
class MergeLayout:
    """Roles of every token and per-group counts; depends on shapes only (its :class:`LayoutKey`).

    Index tensors live on ``device``. Sources and destinations are listed in ascending token order;
    since groups are runs of consecutive frames, both lists are also grouped (group-major).

    Attributes
    ----------
    src_index : (n_src,) int64   token index of each source
    src_group : (n_src,) int64   group of each source
    src_offsets : (G+1,) int64   sources of group g are ``src_index[src_offsets[g]:src_offsets[g+1]]``
    dst_index : (n_dst,) int64   token index of each destination
    dst_offsets : (G+1,) int64   destinations of group g, as for sources
    merge_counts : (G,) int64    ``m_g``, sources merged in group g when every metric row is finite
    frame_group : (S,) int64     group of each frame
    group_tokens : (G,) int64    ``n_g``, tokens of group g (all tokens of its frames)
    frame_offset : int           global index of this sequence's first frame (0 unless the sequence is
                                 one chunk of a longer video, as in ``spark3r_kernels.distributed``)
    """

    key: LayoutKey
    cell: int
    num_groups: int
    num_rows: int
    src_index: torch.Tensor
    src_group: torch.Tensor
    src_offsets: torch.Tensor
    dst_index: torch.Tensor
    dst_offsets: torch.Tensor
    merge_counts: torch.Tensor
    frame_group: torch.Tensor
    group_tokens: torch.Tensor
    # Host copies of the offsets, for launchers that size grids without a device sync.
    src_offsets_host: tuple[int, ...] = field(repr=False)
    dst_offsets_host: tuple[int, ...] = field(repr=False)
    merge_counts_host: tuple[int, ...] = field(repr=False)

    def __getattr__(self, name: str):  # num_frames, tokens_per_frame, num_special, r_q, ...: the key's fields
        if name in LayoutKey._fields:
            return getattr(self.key, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @property
    def patch_hw(self) -> tuple[int, int]:
        return self.key.patch_h, self.key.patch_w

    @property
    def num_tokens(self) -> int:
        return self.key.num_frames * self.key.tokens_per_frame

    @property
    def num_sources(self) -> int:
        return self.src_offsets_host[-1]

    @property
    def num_destinations(self) -> int:
        return self.dst_offsets_host[-1]

    @property
    def factor(self) -> float:
        """Achieved reduction factor ``N / R`` (may be below the requested ``r_q``)."""
        return self.num_tokens / self.num_rows

    @property
    def device(self) -> torch.device:
        return self.src_index.device


def _frame_roles(h: int, w: int, num_special: int, cell: int, frame: int) -> tuple[list[int], list[int]]:
    """In-frame offsets of (sources, destinations) of one mergeable frame."""
    o = frame % (cell * cell)
    oy, ox = divmod(o, cell)
    dst = [num_special + (cell * cy + oy) * w + (cell * cx + ox) for cy in range(h // cell) for cx in range(w // cell)]
    dst_set = set(dst)
    src = [num_special + i for i in range(h * w) if num_special + i not in dst_set]
    return src, dst


_HOST_LISTS = ("src_index", "src_group", "src_offsets", "dst_index", "dst_offsets", "merge_counts")
_HOST_LISTS += ("frame_group", "group_tokens")


@lru_cache(maxsize=64)
def _layout_host(key: LayoutKey) -> dict:
    """The layout as Python ints and lists only: safe to build while tracing (no tensor is created)."""
    S, P, h, w, num_special, r_q, group_size, protect, frame_offset = key
    cell = cell_size(r_q)
    # Groups are global ([g*G, (g+1)*G) of the whole video) clipped to this chunk's frames
    # [frame_offset, frame_offset + S); with frame_offset = 0 that is the plain grouping.
    first_group = frame_offset // group_size
    num_groups = -(-(frame_offset + S) // group_size) - first_group
    out = {name: [] for name in _HOST_LISTS}
    out["src_offsets"], out["dst_offsets"] = [0], [0]
    roles: dict[int, tuple[list[int], list[int]]] = {}
    for g in range(num_groups):
        g0 = (first_group + g) * group_size
        f0, f1 = max(g0, frame_offset) - frame_offset, min(g0 + group_size, frame_offset + S) - frame_offset
        for f in range(f0, f1):
            out["frame_group"].append(g)
            f_global = f + frame_offset  # cyclic offsets and frame-0 protection use global indices
            if protect and f_global == 0:
                continue
            o = f_global % (cell * cell)
            if o not in roles:
                roles[o] = _frame_roles(h, w, num_special, cell, f_global)
            out["src_index"].extend(i + f * P for i in roles[o][0])
            out["dst_index"].extend(i + f * P for i in roles[o][1])
        n_src = len(out["src_index"]) - out["src_offsets"][-1]
        n_dst = len(out["dst_index"]) - out["dst_offsets"][-1]
        n_g = (f1 - f0) * P
        t_g = -(-n_g // r_q)
        out["merge_counts"].append(0 if n_dst == 0 else min(max(n_g - t_g, 0), n_src))
        out["src_group"].extend([g] * n_src)
        out["src_offsets"].append(len(out["src_index"]))
        out["dst_offsets"].append(len(out["dst_index"]))
        out["group_tokens"].append(n_g)
    out.update(cell=cell, num_groups=num_groups, num_rows=S * P - sum(out["merge_counts"]))
    return out


def layout_num_rows(key: LayoutKey) -> int:
    """``R`` of a plan whose metric rows are all finite (the fewest rows any input gives); no tensors."""
    return _layout_host(key)["num_rows"]


def merge_layout(
    *,
    num_frames: int,
    tokens_per_frame: int,
    patch_hw: tuple[int, int] | None = None,
    num_special: int = 5,
    r_q: int,
    group_size: int = 20,
    protect_first_frame: bool = True,
    device: torch.device | str = "cpu",
    frame_offset: int = 0,
) -> MergeLayout:
    """Build (or fetch from cache) the shapes-only layout of docs/spec.md, section 1.

    Arguments are assumed validated by the caller (see ``spark3r_kernels.problem``) except the grid,
    which is resolved here. ``frame_offset > 0`` describes frames ``[frame_offset, frame_offset +
    num_frames)`` of a longer video (token indices stay local): groups, the cyclic destination offset
    ``f % s^2`` and frame-0 protection use global frame indices, and a group straddling either end of
    the chunk is clipped to it. The result is the global layout restricted to the chunk whenever the
    chunk's ends are multiples of ``group_size`` (or the video's end).
    """
    h, w = resolve_patch_hw(tokens_per_frame, num_special, patch_hw)
    key = LayoutKey(num_frames, tokens_per_frame, h, w, num_special, r_q, group_size, protect_first_frame, frame_offset)
    return layout_on_device(key, device)


@lru_cache(maxsize=64)
def _layout_on_device(key: LayoutKey, device: torch.device) -> MergeLayout:
    host = _layout_host(key)
    lists = {name: torch.tensor(host[name], dtype=torch.int64, device=device) for name in _HOST_LISTS}
    return MergeLayout(
        key=key,
        cell=host["cell"],
        num_groups=host["num_groups"],
        num_rows=host["num_rows"],
        **lists,
        src_offsets_host=tuple(host["src_offsets"]),
        dst_offsets_host=tuple(host["dst_offsets"]),
        merge_counts_host=tuple(host["merge_counts"]),
    )


def layout_on_device(key: LayoutKey, device: torch.device | str) -> MergeLayout:
    """The (cached) layout of ``key`` with its index tensors on ``device``."""
    return _layout_on_device(LayoutKey(*(int(x) for x in key[:7]), bool(key[7]), int(key[8])), torch.device(device))


@dataclass(eq=False)
class MergePlan:
    """Which row of the merged sequence each token belongs to.

    Attributes
    ----------
    token_to_row : (B, N) int64
        Row of token ``n`` in the merged sequence (a merged source maps to its destination's row).
        Rows keep the original order of their representative tokens (docs/spec.md, section 1, "Row order").
    num_rows : int
        ``R``, the largest row count over the batch. It is the layout's ``num_rows`` when every metric row
        is finite; a token with a non-finite metric row keeps a row of its own and its group merges fewer,
        so a batch element may need fewer rows than ``R``: its trailing rows are empty (no member; merge
        writes 0 there, unmerge never reads them).
    layout : MergeLayout or None
        The shapes-only structure it was built from (``None`` for the identity plan, and inside
        ``torch.compile``, where the plan is the output of the ``spark3r::plan`` operator).
    """

    token_to_row: torch.Tensor
    num_rows: int
    layout: MergeLayout | None = None
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def batch_size(self) -> int:
        return self.token_to_row.shape[0]

    @property
    def num_tokens(self) -> int:
        return self.token_to_row.shape[1]

    @property
    def factor(self) -> float:
        """Achieved reduction factor ``N / R`` (1.0 for an empty sequence)."""
        return self.num_tokens / self.num_rows if self.num_rows else 1.0

    @property
    def is_identity(self) -> bool:
        """Every token is its own row. False where that cannot be told without the data: inside
        ``torch.compile`` the row count of a computed plan is a data-dependent size."""
        return guard_or_false(self.num_rows == self.num_tokens)

    @property
    def row_counts(self) -> torch.Tensor:
        """(B, R) int64: number of tokens averaged into each row (0 for an empty trailing row)."""
        if "row_counts" not in self._cache:
            self._cache["row_counts"] = _row_counts(self.token_to_row, self.num_rows)
        return self._cache["row_counts"]

    @property
    def row_offsets(self) -> torch.Tensor:
        """(B, R+1) int64 CSR offsets into :attr:`members_by_row`."""
        if "row_offsets" not in self._cache:
            counts = self.row_counts
            offsets = torch.zeros(counts.shape[0], self.num_rows + 1, dtype=torch.int64, device=counts.device)
            torch.cumsum(counts, dim=1, out=offsets[:, 1:])
            self._cache["row_offsets"] = offsets
        return self._cache["row_offsets"]

    @property
    def members_by_row(self) -> torch.Tensor:
        """(B, N) int64: token indices sorted by row (stable: ascending token index inside a row)."""
        if "members_by_row" not in self._cache:
            self._cache["members_by_row"] = torch.sort(self.token_to_row, dim=1, stable=True).indices
        return self._cache["members_by_row"]

    def to(self, device: torch.device | str) -> MergePlan:
        layout = None if self.layout is None else layout_on_device(self.layout.key, device)
        return MergePlan(self.token_to_row.to(device), self.num_rows, layout)

    def __repr__(self) -> str:
        return (
            f"MergePlan(batch={self.batch_size}, tokens={self.num_tokens}, rows={self.num_rows}, "
            f"factor={self.factor:.3f})"
        )


def _row_counts(token_to_row: torch.Tensor, num_rows: int) -> torch.Tensor:
    counts = torch.zeros(token_to_row.shape[0], num_rows, dtype=torch.int64, device=token_to_row.device)
    return counts.scatter_add_(1, token_to_row, torch.ones_like(token_to_row))


def identity_plan(batch_size: int, num_tokens: int, device: torch.device | str = "cpu") -> MergePlan:
    """The plan of ``r_q == 1``: every token is its own row."""
    t2r = torch.arange(num_tokens, device=device, dtype=torch.int64).expand(batch_size, num_tokens).contiguous()
    return MergePlan(t2r, num_tokens, None)


def plan_from_matches(
    scores: torch.Tensor, best_dst: torch.Tensor, finite: torch.Tensor, layout: MergeLayout
) -> MergePlan:
    """Pick the top-``m_g`` sources of every group and build ``token_to_row`` (docs/spec.md, sections 1 and 3b).

    Parameters
    ----------
    scores : (B, n_src) float32
        Each source's best cosine similarity, sources in ``layout.src_index`` order; ``-inf`` for a source
        that cannot merge (its metric row is not finite, or its group has no finite destination).
    best_dst : (B, n_src) int64 (or int32)
        Token index of each source's best destination (inside its group, never a non-finite one).
    finite : (B, N) bool
        Whether each token's metric row holds only finite values.
    layout : MergeLayout

    Returns
    -------
    MergePlan with ``num_rows`` the largest row count over the batch.

    A token whose metric row is not finite is planned as if absent: its group's ``n_g`` does not count
    it, so ``t_g = ceil(n_g / r_q)`` and ``m_g = clamp(n_g - t_g, 0, sources with a finite score)``; it
    keeps a row of its own. Ties in the score go to the smaller token index first (docs/spec.md, section 1). Vectorised;
    the one host sync reads ``R`` (the merged tensor's size depends on the data once a row is not finite).
    """
    B = scores.shape[0]
    device = scores.device
    N = layout.num_tokens
    n_src = layout.num_sources
    src_group = layout.src_group
    # Per (batch, group): tokens present (finite rows) and sources able to merge (a finite score).
    absent = (~finite).view(B, layout.num_frames, layout.tokens_per_frame).sum(-1)
    n_g = layout.group_tokens - torch.zeros(B, layout.num_groups, dtype=torch.int64, device=device).index_add_(
        1, layout.frame_group, absent
    )
    eligible = torch.zeros(B, layout.num_groups, dtype=torch.int64, device=device).index_add_(
        1, src_group, (scores > float("-inf")).to(torch.int64)
    )
    t_g = torch.div(n_g + layout.r_q - 1, layout.r_q, rounding_mode="floor")
    merge_counts = torch.minimum((n_g - t_g).clamp_min(0), eligible)  # (B, G)
    # Rank sources inside their group by descending score: a stable sort by score, then a stable
    # sort by group, keeps ascending token order among equal scores (sources are listed ascending).
    # Sources that cannot merge (-inf) rank last, and m_g never exceeds the ones that can.
    order = torch.sort(scores.float(), dim=1, descending=True, stable=True).indices
    order = torch.gather(order, 1, torch.sort(src_group[order], dim=1, stable=True).indices)
    position = torch.arange(n_src, device=device, dtype=torch.int64)
    rank_in_group = position - layout.src_offsets[src_group]  # sorted order is group-major again
    merged_sorted = rank_in_group < torch.gather(merge_counts, 1, src_group.expand(B, n_src))
    merged = torch.zeros(B, n_src, dtype=torch.bool, device=device)
    merged.scatter_(1, order, merged_sorted)

    is_merged_token = torch.zeros(B, N, dtype=torch.bool, device=device)
    is_merged_token[:, layout.src_index] = merged
    row_of_kept = torch.cumsum((~is_merged_token).to(torch.int64), dim=1) - 1
    # best_dst is -1 for sources that cannot merge; those never do, any index will do
    src_row = torch.gather(row_of_kept, 1, best_dst.to(torch.int64).clamp_min(0).expand(B, n_src))
    token_to_row = row_of_kept
    src_rows_now = token_to_row[:, layout.src_index]
    token_to_row[:, layout.src_index] = torch.where(merged, src_row, src_rows_now)
    num_rows = layout.num_rows if B == 0 else N - int(merge_counts.sum(1).min())
    return MergePlan(token_to_row, num_rows, layout)
