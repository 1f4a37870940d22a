"""Shapes-only structure of intra-group query merging (SPEC section 1), and the merge plan.

Nothing here looks at token values except :func:`plan_from_matches`, which turns each source's
(best score, best destination) into the plan with vectorised torch ops (no host sync, any device).

Layout of a sequence: ``N = S * P`` tokens, frame-major; each frame holds ``num_special`` special
tokens, then an ``h x w`` patch grid in row-major order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import torch

__all__ = [
    "MergeLayout",
    "MergePlan",
    "cell_size",
    "identity_plan",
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
        side = math.isqrt(num_patches)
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


@dataclass(frozen=True, eq=False)
class MergeLayout:
    """Roles of every token and per-group counts; depends on shapes only.

    Index tensors live on ``device``. Sources and destinations are listed in ascending token order;
    since groups are runs of consecutive frames, both lists are also grouped (group-major).

    Attributes
    ----------
    src_index : (n_src,) int64   token index of each source
    src_group : (n_src,) int64   group of each source
    src_offsets : (G+1,) int64   sources of group g are ``src_index[src_offsets[g]:src_offsets[g+1]]``
    dst_index : (n_dst,) int64   token index of each destination
    dst_offsets : (G+1,) int64   destinations of group g, as for sources
    merge_counts : (G,) int64    ``m_g``, sources merged in group g
    frame_offset : int           global index of this sequence's first frame (0 unless the sequence is
                                 one chunk of a longer video, as in ``spark3r_kernels.distributed``)
    """

    num_frames: int
    tokens_per_frame: int
    patch_hw: tuple[int, int]
    num_special: int
    r_q: int
    group_size: int
    protect_first_frame: bool
    cell: int
    num_groups: int
    num_rows: int
    src_index: torch.Tensor
    src_group: torch.Tensor
    src_offsets: torch.Tensor
    dst_index: torch.Tensor
    dst_offsets: torch.Tensor
    merge_counts: torch.Tensor
    # Host copies of the offsets, for launchers that size grids without a device sync.
    src_offsets_host: tuple[int, ...] = field(repr=False)
    dst_offsets_host: tuple[int, ...] = field(repr=False)
    merge_counts_host: tuple[int, ...] = field(repr=False)
    frame_offset: int = 0

    @property
    def num_tokens(self) -> int:
        return self.num_frames * self.tokens_per_frame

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


@lru_cache(maxsize=64)
def _layout_host(
    num_frames: int,
    tokens_per_frame: int,
    patch_hw: tuple[int, int],
    num_special: int,
    r_q: int,
    group_size: int,
    protect_first_frame: bool,
    frame_offset: int = 0,
) -> tuple:
    h, w = patch_hw
    P = tokens_per_frame
    cell = cell_size(r_q)
    # Groups are global ([g*G, (g+1)*G) of the whole video) clipped to this chunk's frames
    # [frame_offset, frame_offset + num_frames); with frame_offset = 0 that is the plain grouping.
    first_group = frame_offset // group_size
    num_groups = -(-(frame_offset + num_frames) // group_size) - first_group
    src_parts, dst_parts = [], []
    src_off, dst_off, counts = [0], [0], []
    cache: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
    for g in range(num_groups):
        g0 = (first_group + g) * group_size
        f0 = max(g0, frame_offset) - frame_offset
        f1 = min(g0 + group_size, frame_offset + num_frames) - frame_offset
        g_src, g_dst = [], []
        for f in range(f0, f1):
            f_global = f + frame_offset  # cyclic offsets and frame-0 protection use global indices
            if protect_first_frame and f_global == 0:
                continue
            o = f_global % (cell * cell)
            if o not in cache:
                s, d = _frame_roles(h, w, num_special, cell, f_global)
                cache[o] = (torch.tensor(s, dtype=torch.int64), torch.tensor(d, dtype=torch.int64))
            s, d = cache[o]
            g_src.append(s + f * P)
            g_dst.append(d + f * P)
        s_cat = torch.cat(g_src) if g_src else torch.empty(0, dtype=torch.int64)
        d_cat = torch.cat(g_dst) if g_dst else torch.empty(0, dtype=torch.int64)
        n_g = (f1 - f0) * P
        t_g = -(-n_g // r_q)
        m_g = 0 if d_cat.numel() == 0 else min(max(n_g - t_g, 0), s_cat.numel())
        src_parts.append(s_cat)
        dst_parts.append(d_cat)
        src_off.append(src_off[-1] + s_cat.numel())
        dst_off.append(dst_off[-1] + d_cat.numel())
        counts.append(m_g)
    src_index = torch.cat(src_parts) if src_parts else torch.empty(0, dtype=torch.int64)
    dst_index = torch.cat(dst_parts) if dst_parts else torch.empty(0, dtype=torch.int64)
    src_group = torch.repeat_interleave(
        torch.arange(num_groups, dtype=torch.int64), torch.tensor(src_off[1:]) - torch.tensor(src_off[:-1])
    )
    num_rows = num_frames * P - sum(counts)
    return cell, num_groups, num_rows, src_index, src_group, src_off, dst_index, dst_off, counts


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
    """Build (or fetch from cache) the shapes-only layout of SPEC section 1.

    Arguments are assumed validated by the caller (see ``spark3r_kernels.api``) except the grid,
    which is resolved here. ``frame_offset > 0`` describes frames ``[frame_offset, frame_offset +
    num_frames)`` of a longer video (token indices stay local): groups, the cyclic destination offset
    ``f % s^2`` and frame-0 protection use global frame indices, and a group straddling either end of
    the chunk is clipped to it. The result is the global layout restricted to the chunk whenever the
    chunk's ends are multiples of ``group_size`` (or the video's end).
    """
    hw = resolve_patch_hw(tokens_per_frame, num_special, patch_hw)
    return _layout_on_device(
        num_frames,
        tokens_per_frame,
        hw,
        num_special,
        int(r_q),
        int(group_size),
        bool(protect_first_frame),
        torch.device(device),
        int(frame_offset),
    )


@lru_cache(maxsize=64)
def _layout_on_device(
    num_frames: int,
    tokens_per_frame: int,
    patch_hw: tuple[int, int],
    num_special: int,
    r_q: int,
    group_size: int,
    protect_first_frame: bool,
    device: torch.device,
    frame_offset: int = 0,
) -> MergeLayout:
    cell, num_groups, num_rows, src_index, src_group, src_off, dst_index, dst_off, counts = _layout_host(
        num_frames, tokens_per_frame, patch_hw, num_special, r_q, group_size, protect_first_frame, frame_offset
    )

    def dev(x):
        return x.to(device) if isinstance(x, torch.Tensor) else torch.tensor(x, dtype=torch.int64, device=device)

    return MergeLayout(
        num_frames=num_frames,
        tokens_per_frame=tokens_per_frame,
        patch_hw=patch_hw,
        num_special=num_special,
        r_q=r_q,
        group_size=group_size,
        protect_first_frame=protect_first_frame,
        cell=cell,
        num_groups=num_groups,
        num_rows=num_rows,
        src_index=dev(src_index),
        src_group=dev(src_group),
        src_offsets=dev(src_off),
        dst_index=dev(dst_index),
        dst_offsets=dev(dst_off),
        merge_counts=dev(counts),
        src_offsets_host=tuple(src_off),
        dst_offsets_host=tuple(dst_off),
        merge_counts_host=tuple(counts),
        frame_offset=frame_offset,
    )


@dataclass(eq=False)
class MergePlan:
    """Which row of the merged sequence each token belongs to.

    Attributes
    ----------
    token_to_row : (B, N) int64
        Row of token ``n`` in the merged sequence (a merged source maps to its destination's row).
        Rows keep the original order of their representative tokens (SPEC: canonical order).
    num_rows : int
        ``R``, the same for every batch element.
    layout : MergeLayout or None
        The shapes-only structure it was built from (``None`` for the identity plan).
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
        """Achieved reduction factor ``N / R``."""
        return self.num_tokens / self.num_rows

    @property
    def is_identity(self) -> bool:
        return self.num_rows == self.num_tokens

    @property
    def row_counts(self) -> torch.Tensor:
        """(B, R) int64: number of tokens averaged into each row."""
        if "row_counts" not in self._cache:
            t2r = self.token_to_row
            counts = torch.zeros(t2r.shape[0], self.num_rows, dtype=torch.int64, device=t2r.device)
            counts.scatter_add_(1, t2r, torch.ones_like(t2r))
            self._cache["row_counts"] = counts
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
        layout = self.layout
        if layout is not None:
            layout = _layout_on_device(
                layout.num_frames,
                layout.tokens_per_frame,
                layout.patch_hw,
                layout.num_special,
                layout.r_q,
                layout.group_size,
                layout.protect_first_frame,
                torch.device(device),
                layout.frame_offset,
            )
        return MergePlan(self.token_to_row.to(device), self.num_rows, layout)

    def __repr__(self) -> str:
        return (
            f"MergePlan(batch={self.batch_size}, tokens={self.num_tokens}, rows={self.num_rows}, "
            f"factor={self.factor:.3f})"
        )


def identity_plan(batch_size: int, num_tokens: int, device: torch.device | str = "cpu") -> MergePlan:
    """The plan of ``r_q == 1``: every token is its own row."""
    t2r = torch.arange(num_tokens, device=device, dtype=torch.int64).expand(batch_size, num_tokens).contiguous()
    return MergePlan(t2r, num_tokens, None)


def plan_from_matches(scores: torch.Tensor, best_dst: torch.Tensor, layout: MergeLayout) -> MergePlan:
    """Pick the top-``m_g`` sources of every group and build ``token_to_row``.

    Parameters
    ----------
    scores : (B, n_src) float32
        Each source's best cosine similarity, sources in ``layout.src_index`` order.
    best_dst : (B, n_src) int64 (or int32)
        Token index of each source's best destination (inside its group).
    layout : MergeLayout

    Ties in the score go to the smaller token index first (SPEC). Vectorised, no host sync.
    """
    B = scores.shape[0]
    device = scores.device
    N = layout.num_tokens
    n_src = layout.num_sources
    src_group = layout.src_group
    # Rank sources inside their group by descending score: a stable sort by score, then a stable
    # sort by group, keeps ascending token order among equal scores (sources are listed ascending).
    order = torch.sort(scores.float(), dim=1, descending=True, stable=True).indices
    order = torch.gather(order, 1, torch.sort(src_group[order], dim=1, stable=True).indices)
    position = torch.arange(n_src, device=device, dtype=torch.int64)
    rank_in_group = position - layout.src_offsets[src_group]  # sorted order is group-major again
    merged_sorted = rank_in_group < layout.merge_counts[src_group]
    merged = torch.zeros(B, n_src, dtype=torch.bool, device=device)
    merged.scatter_(1, order, merged_sorted.expand(B, n_src))

    is_merged_token = torch.zeros(B, N, dtype=torch.bool, device=device)
    is_merged_token[:, layout.src_index] = merged
    row_of_kept = torch.cumsum((~is_merged_token).to(torch.int64), dim=1) - 1
    # best_dst is -1 in groups without destinations; those sources never merge, any index will do
    src_row = torch.gather(row_of_kept, 1, best_dst.to(torch.int64).clamp_min(0).expand(B, n_src))
    token_to_row = row_of_kept
    src_rows_now = token_to_row[:, layout.src_index]
    token_to_row[:, layout.src_index] = torch.where(merged, src_row, src_rows_now)
    return MergePlan(token_to_row, layout.num_rows, layout)
