"""Grouped cosine bipartite matching on chip (intra-group bipartite matching of query tokens), Triton.

Each source's similarities to its group's destinations form a GEMM over ``C = H * D`` channels whose
output is reduced at once to one (max, argmax) per source: no sources x destinations buffer ever exists.
The GEMM's two operands are not alike. The sources of a tile are read once per destination tile, by index,
straight from ``q[b, h, n, :]`` with the tensor's own strides (no permuted or gathered copy of q). The
destinations are the operand streamed through the loop: they come from a dense copy, so every destination
tile is one rectangular block that the Hopper tensor-memory accelerator (TMA) loads into shared memory
without address registers, which leaves the registers to a 128 x 256 fp32 accumulator (85 FLOP per byte
read) and lets four pipeline stages hide the loads behind the MMAs. The copy is small: about one token in
``r_q`` is a destination, and they are packed a chunk of groups at a time within a fixed fraction of the
metric's bytes. Two launches per chunk of groups, then one decode:

1. ``_prep_kernel``: one read of the metric rows gives each token's fp32 ``1 / max(|x|, 1e-6)`` and whether
   its row is finite (``sum(x * 0)`` is 0 exactly when every value is finite: one FMA per value on data
   already in registers; a non-finite row gets inverse norm ``-1``), and writes the rows of the chunk's
   destinations, heads concatenated, into the packed buffer, in the metric's dtype, unscaled.
2. ``_match_packed_kernel``: one program per (source tile, range of destination tiles of its group). One flat
   loop over every (destination tile, channel slice) pair accumulates a similarity tile on tensor cores; its
   epilogue (the two inverse norms, the running max/argmax) runs on the tile's last slice, so the software
   pipeline runs across tile boundaries. A group's destination tiles are split into ranges only as far as
   that fills the last wave of programs; the ranges of one source combine through a 64-bit ``atomic_max`` of
   ``(order-preserving score bits, ~destination position)``, which keeps the larger score and, among equal
   scores, the smaller destination position, whatever order the programs run in.
3. ``_decode_kernel``: those keys back into ``(score, best token)``.

On Hopper, step 2 can run the warp-specialized Gluon kernel of :mod:`.matching_ws` instead (``kernel=``,
``SPARK3R_MATCHING_KERNEL``): the same units, keys and products, its epilogue under the other warpgroup's MMAs.

A layout without sources has nothing to match, only finite flags to give: ``_prep_kernel`` without packing
(behind :func:`inverse_norms`) reads the metric once for them.

Non-finite rows: a destination whose row is not finite never wins (its similarity counts as ``-inf``); a
source whose row is not finite, or that has no finite destination in its group, gets ``(-inf, -1)``.
Ties go to the smaller destination token index: destinations are listed in ascending token order, each
tile takes the first column holding its maximum, a later tile replaces the running best only when strictly
larger, and the keys order equal scores by position.
"""

from __future__ import annotations

import weakref

import torch
import triton
import triton.language as tl

from ..plan import MergeLayout
from . import _gluon, _interpreter
from . import matching_ws as _ws
from ._launch import on_device
from .attention import (
    KERNELS,
    _arch,
    _ensure_allocator,
    _tma_available,
    choose_warp_specialized,
    hopper_gluon_unsupported,
    resolve_kernel,
)

__all__ = ["KERNELS", "cosine_matches", "inverse_norms", "packed_match_config", "quantize_metric"]

# Overrides ``kernel="auto"`` for every call (read per call), as SPARK3R_ATTENTION_KERNEL does for the attention.
KERNEL_VARIABLE = "SPARK3R_MATCHING_KERNEL"
# Whether ``kernel="auto"`` runs the warp-specialized Gluon kernel (matching_ws.py) where it can run.
WARP_SPECIALIZED_BY_DEFAULT = False

_interpreter.install()


@triton.jit
def _nonfinite_count(x, xf):
    """Per row of a tile: 0 exactly when every value is finite (``sum(x * 0)``: one FMA per value on data already in
    registers). A float8 e4m3 value has no infinity and is NaN exactly when its low 7 bits are all set: tested on the
    bits, since converting that NaN to fp32 is only defined on the GPU (Triton's CPU interpreter gives a number)."""
    if x.dtype == tl.float8e4nv:
        return tl.sum(((x.to(tl.uint8, bitcast=True) & 0x7F) == 0x7F).to(tl.float32), axis=1)
    else:
        return tl.sum(xf * 0.0, axis=1)


@triton.jit
def _store_inverse_norms(ssq, zero, inv_ptr, finite_ptr, b, N, tok, tok_ok):
    """From a row's sum of squares and its ``sum(x * 0)`` (0 exactly when the row is finite): store
    ``1 / max(|x|, 1e-6)``, or -1 for a row that is not finite, and the finite flag; return the former."""
    finite = zero == 0.0
    inv = tl.where(finite, 1.0 / tl.maximum(tl.sqrt(ssq), 1e-6), -1.0)
    out = b.to(tl.int64) * N + tok
    tl.store(inv_ptr + out, inv, mask=tok_ok)
    tl.store(finite_ptr + out, finite, mask=tok_ok)
    return inv


def _as_heads(metric: torch.Tensor, chunk: int | None = None) -> tuple[int, int, int, tuple[int, int, int, int]]:
    """View a (B, H, N, D) or (B, N, C) metric as H' slices of width D' over the channel axis.

    Returns ``(H', D', C, strides (b, h, n, d))``. A (B, N, C) metric is cut into ``chunk``-wide slices
    (the last one masked when ``chunk`` does not divide C), so the GEMM's K step stays a tensor-core size:
    128 bytes of a row per slice by default (64 channels of a 16-bit metric, 128 of an 8-bit one), the width of
    a 128-byte swizzled TMA box. A metric without channels (C = 0) is one fully masked slice: every similarity
    is 0, as for zero vectors.
    """
    if chunk is None:
        chunk = 128 if metric.element_size() == 1 else 64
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
        _prep_kernel[grid](*args, **kwargs)
    return inv, finite


def _inv_norm_launch(metric: torch.Tensor, inv: torch.Tensor, finite: torch.Tensor) -> tuple[tuple, tuple, dict]:
    """``(grid, positional args, keyword args)`` of the inverse-norm launch (:func:`_prep_kernel` without packing)."""
    B, N = inv.shape
    H, D, C, (sb, sh, sn, sd), block_d, even_d = _packed_layout(metric)
    block_t = max(16, min(128, 8192 // block_d))
    kwargs = {"BLOCK_T": block_t, "BLOCK_D": block_d, "EVEN_D": even_d, "PACK": False, "num_warps": 4}
    # The packing operands are not read without PACK: inv stands in for their pointers, 0 for their scalars.
    args = (metric, inv, finite, inv, inv, inv, inv, N, 0, 0, 0, 0, H, D, C, sb, sh, sn, sd)
    return (triton.cdiv(N, block_t), B), args, kwargs


@triton.jit
def _round_to_e4m3(y):
    """``y`` (fp32, ``|y| <= 448``) rounded to the nearest float8 e4m3 value, ties to even, as an fp32 value.

    The cast to e4m3 that follows is then exact. Rounding here rather than in the cast gives the same bits on the
    GPU and in Triton's CPU interpreter, whose cast drops the carry when rounding up crosses a power of two (it
    turns 1.94 into 1.0). Normal values (``|y| >= 2^-6``) keep 3 mantissa bits: add half a step (less one ulp,
    plus the kept lowest bit: ties to even) and clear the 20 dropped bits; the carry moves into the exponent by
    itself. Subnormals are multiples of 2^-9: adding and subtracting 1.5 * 2^14 (whose fp32 ulp is 2^-9) rounds
    to them."""
    bits = y.to(tl.int32, bitcast=True)
    normal = ((bits + 0x7FFFF + ((bits >> 20) & 1)) & -1048576).to(tl.float32, bitcast=True)
    subnormal = (y + 24576.0) - 24576.0
    subnormal = tl.where(subnormal == 0.0, y * 0.0, subnormal)  # a negative value rounded to zero is -0
    return tl.where(tl.abs(y) < 0.015625, subnormal, normal)


@triton.jit(do_not_specialize=["N"])
def _quantize_kernel(
    x_ptr,
    out_ptr,
    N,
    H: tl.constexpr,
    D,
    C,
    stride_b: tl.int64,
    stride_h,
    stride_n,
    stride_d,
    SQRT_C: tl.constexpr,
    BLOCK_T: tl.constexpr,
    BLOCK_D: tl.constexpr,
    EVEN_D: tl.constexpr,
):
    """The 8-bit metric of ``BLOCK_T`` tokens: each row times ``sqrt(C) / max(|x|, 1e-6)`` (fp32), clamped to
    e4m3's +-448 and rounded to float8 e4m3; a row that is not finite is written as NaN. Two reads of the row (its
    norm, then its values: the second read of ``BLOCK_T`` rows comes from L1/L2), one 8-bit write."""
    pid = tl.program_id(0)
    b = tl.program_id(1)
    tok = pid * BLOCK_T + tl.arange(0, BLOCK_T)
    tok_ok = tok < N
    offs_d = tl.arange(0, BLOCK_D)
    base = x_ptr + b.to(tl.int64) * stride_b + tok.to(tl.int64)[:, None] * stride_n + offs_d[None, :] * stride_d
    ssq = tl.zeros([BLOCK_T], dtype=tl.float32)
    zero = tl.zeros([BLOCK_T], dtype=tl.float32)
    ptrs = base
    for h in range(H):
        d_ok = ((offs_d < D) & (h * D + offs_d < C)) | EVEN_D
        x = tl.load(ptrs, mask=tok_ok[:, None] & d_ok[None, :], other=0.0).to(tl.float32)
        ssq += tl.sum(x * x, axis=1)
        zero += tl.sum(x * 0.0, axis=1)
        ptrs += stride_h
    finite = zero == 0.0
    scale = SQRT_C / tl.maximum(tl.sqrt(ssq), 1e-6)
    out = out_ptr + (b.to(tl.int64) * N + tok.to(tl.int64))[:, None] * C + offs_d[None, :]
    ptrs = base
    for h in range(H):
        d_ok = ((offs_d < D) & (h * D + offs_d < C)) | EVEN_D
        ok = tok_ok[:, None] & d_ok[None, :]
        x = tl.load(ptrs, mask=ok, other=0.0).to(tl.float32)
        y = _round_to_e4m3(tl.minimum(tl.maximum(x * scale[:, None], -448.0), 448.0))
        # NaN as its bits (0x7F), not by a cast: the interpreter's cast of a NaN gives a number.
        y = tl.where(finite[:, None], y.to(tl.float8e4nv).to(tl.uint8, bitcast=True), 0x7F)
        tl.store(out + h * D, y, mask=ok)
        ptrs += stride_h


@torch.no_grad()
def quantize_metric(metric: torch.Tensor) -> torch.Tensor:
    """The 8-bit matching metric, as :func:`spark3r_kernels.reference.quantize_metric` computes it (rows scaled to
    norm ``sqrt(C)``, float8 e4m3; non-finite rows NaN), in one kernel: reads the metric twice, writes 1 byte per
    value.

    metric: (B, N, C) or (B, H, N, D) (heads concatenated), float32/16, bf16, any strides. Returns (B, N, C)
    float8_e4m3fn, contiguous. Values may differ from the reference's in the last bit where the fp32 norms do
    (another summation order), i.e. by one e4m3 step at a rounding boundary.
    """
    B = metric.shape[0]
    N = metric.shape[2] if metric.dim() == 4 else metric.shape[1]
    H, D, C, (sb, sh, sn, sd), block_d, even_d = _packed_layout(metric)
    out = torch.empty(B, N, C, dtype=torch.float8_e4m3fn, device=metric.device)
    if B == 0 or N == 0 or C == 0:
        return out
    block_t = max(16, min(128, 8192 // block_d))
    with on_device(metric):
        _quantize_kernel[(triton.cdiv(N, block_t), B)](
            metric, out.view(torch.uint8), N, H, D, C, sb, sh, sn, sd,
            SQRT_C=float(C) ** 0.5, BLOCK_T=block_t, BLOCK_D=block_d, EVEN_D=even_d, num_warps=4,
        )  # fmt: skip
    return out


# Bytes of packed rows allowed at once, as a fraction of the metric's own bytes: groups are packed and matched a
# chunk at a time within it (at least one group per chunk), so the copy holds about 1% of the metric's bytes
# instead of every destination (about 1 / r_q of them); the chunk's extra launches cost no measurable time.
_PACK_BUDGET = 0.01
# Cost of a program beyond its destination tiles (pipeline fill and drain, final epilogue), in tiles: used only
# to choose how many destination ranges a group's tiles are split into (see _split_parts).
_UNIT_OVERHEAD_TILES = 0.5
_KEY_NONE = tl.constexpr(-(2**63))  # the key of "no destination": below every real key


@triton.jit(do_not_specialize=["N", "g0", "g1", "rows", "dst_row0"])
def _prep_kernel(
    x_ptr,
    inv_ptr,
    finite_ptr,
    tok_off_ptr,
    rowmap_ptr,
    pk_ptr,
    pk_inv_ptr,
    N,
    g0,
    g1,
    rows,
    dst_row0,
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
    PACK: tl.constexpr,
):
    """Inverse norms and finite flags of the tokens of groups ``[g0, g1)``, and their destinations' rows packed.

    ``rowmap[t]`` is ``q`` for the destination at position ``q`` (packed row ``q - dst_row0``), ``-1`` otherwise.
    A packed row holds the ``H`` slices of ``BLOCK_D`` channels back to back, zero past ``D`` (and ``C``).
    Without ``PACK`` (:func:`inverse_norms`): every token ``[0, N)``, and nothing is packed (the pointers
    ``tok_off_ptr`` to ``pk_inv_ptr`` are not read)."""
    pid = tl.program_id(0)
    b = tl.program_id(1)
    if PACK:
        t_end = tl.load(tok_off_ptr + g1)
        tok = tl.load(tok_off_ptr + g0) + pid * BLOCK_T + tl.arange(0, BLOCK_T)
    else:
        t_end = N
        tok = pid * BLOCK_T + tl.arange(0, BLOCK_T)
    tok_ok = tok < t_end
    offs_d = tl.arange(0, BLOCK_D)
    ptrs = x_ptr + b.to(tl.int64) * stride_b + tok.to(tl.int64)[:, None] * stride_n + offs_d[None, :] * stride_d
    if PACK:
        code = tl.load(rowmap_ptr + tok, mask=tok_ok, other=-1)
        pack_ok = tok_ok & (code >= 0)
        prow = (code - dst_row0).to(tl.int64)
        pk_ptrs = pk_ptr + (b.to(tl.int64) * rows + prow)[:, None] * (H * BLOCK_D) + offs_d[None, :]
    ssq = tl.zeros([BLOCK_T], dtype=tl.float32)
    zero = tl.zeros([BLOCK_T], dtype=tl.float32)  # stays 0 unless the row holds a NaN or an Inf
    for h in range(H):
        d_ok = ((offs_d < D) & (h * D + offs_d < C)) | EVEN_D
        x = tl.load(ptrs, mask=tok_ok[:, None] & d_ok[None, :], other=0.0)
        if PACK:
            tl.store(pk_ptrs, x, mask=pack_ok[:, None])  # the values as they are: a copy, no rounding
            pk_ptrs += BLOCK_D
        xf = x.to(tl.float32)
        ssq += tl.sum(xf * xf, axis=1)
        zero += _nonfinite_count(x, xf)
        ptrs += stride_h
    inv = _store_inverse_norms(ssq, zero, inv_ptr, finite_ptr, b, N, tok, tok_ok)
    if PACK:
        tl.store(pk_inv_ptr + b.to(tl.int64) * rows + prow, inv, mask=pack_ok)
        # A packed row that is not finite is stored as zeros instead: its products are then finite, and the match
        # epilogue drops it by adding -inf (a NaN product would stay NaN). Predicated off for finite rows.
        bad = pack_ok & (zero != 0.0)
        pk_ptrs -= H * BLOCK_D
        for _ in range(H):
            tl.store(pk_ptrs, tl.zeros([BLOCK_T, BLOCK_D], dtype=pk_ptr.dtype.element_ty), mask=bad[:, None])
            pk_ptrs += BLOCK_D


@triton.jit(do_not_specialize=["N", "n_src", "rows", "dst_row0"])
def _match_packed_kernel(
    x_ptr,
    inv_ptr,
    pk_ptr,
    pk_inv_ptr,
    src_idx_ptr,
    unit_ptr,
    key_ptr,
    N,
    n_src,
    rows,
    dst_row0,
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
    USE_TMA: tl.constexpr,
    IMPRECISE_ACC: tl.constexpr = None,
):
    """One program per (unit, batch element); a unit is ``(s0, s_end, d0, d1)``: the sources ``[s0, s0 +
    BLOCK_M)`` (clipped to their group's end ``s_end``) against the destination positions ``[d0, d1)``.

    Sources are gathered by index from the metric: a source tile is reloaded with every destination tile (a third
    of the tile traffic, from L2), so packing sources too would copy most of the metric for no gain. Destinations
    come from the packed rows (``dst_row0``: the position of the chunk's first packed row)."""
    u = tl.program_id(0)
    b = tl.program_id(1)
    # Positions fit int32 (the launcher checks): 32-bit loop counters and descriptor coordinates.
    s0 = tl.load(unit_ptr + 4 * u).to(tl.int32)
    s_end = tl.load(unit_ptr + 4 * u + 1).to(tl.int32)
    d0 = tl.load(unit_ptr + 4 * u + 2).to(tl.int32)
    d1 = tl.load(unit_ptr + 4 * u + 3).to(tl.int32)

    offs_m = tl.arange(0, BLOCK_M)
    offs_n = tl.arange(0, BLOCK_N)
    offs_d = tl.arange(0, BLOCK_D)
    rows_m = s0 + offs_m
    row_ok = rows_m < s_end
    src_tok = tl.load(src_idx_ptr + rows_m, mask=row_ok, other=0)
    inv_src = tl.load(inv_ptr + b.to(tl.int64) * N + src_tok, mask=row_ok, other=-1.0)
    C_PAD: tl.constexpr = H * BLOCK_D
    pk_b = pk_ptr + b.to(tl.int64) * rows * C_PAD
    pk_inv_b = pk_inv_ptr + b.to(tl.int64) * rows
    # Rows past the buffer read as 0; rows past d1 inside it are other destinations: masked below.
    b_desc = tl.make_tensor_descriptor(pk_b, [rows, C_PAD], [C_PAD, 1], [BLOCK_N, BLOCK_D]) if USE_TMA else None
    src_base = x_ptr + b.to(tl.int64) * stride_b + src_tok[:, None] * stride_n + offs_d[None, :] * stride_d

    best_val = tl.full([BLOCK_M], float("-inf"), dtype=tl.float32)
    best_pos = tl.full([BLOCK_M], -1, dtype=tl.int32)
    # Resetting the accumulator after each epilogue costs a register move per element: Triton 3.6 turns such a
    # reset into the MMA's "ignore the accumulator" flag only on Blackwell, and a tile's first dot without an
    # accumulator (a nested loop) makes the compiled loop wait for every MMA and spill. The flat loop stays.
    zero_acc = tl.zeros([BLOCK_M, BLOCK_N], dtype=tl.float32)
    acc = zero_acc
    for it in tl.range(0, tl.cdiv(d1 - d0, BLOCK_N) * H):
        jt = it // H
        h = it - jt * H
        j0 = d0 + jt * BLOCK_N
        k0 = h * BLOCK_D
        # No channel mask when every slice is full: a mask varying along D would split the 16-byte loads.
        d_ok = ((offs_d < D) & (h * D + offs_d < C)) | EVEN_D
        a = tl.load(src_base + h.to(tl.int64) * stride_h, mask=row_ok[:, None] & d_ok[None, :], other=0.0)
        if USE_TMA:
            bt = b_desc.load([j0 - dst_row0, k0])
        else:
            b_ptrs = pk_b + (j0 - dst_row0 + offs_n).to(tl.int64)[:, None] * C_PAD + (k0 + offs_d)[None, :]
            bt = tl.load(b_ptrs, mask=(j0 + offs_n < d1)[:, None], other=0.0)
        acc = tl.dot(a, tl.trans(bt), acc, input_precision=PRECISION, max_num_imprecise_acc=IMPRECISE_ACC)
        if h == H - 1:  # uniform: the tile's last channel slice, its epilogue
            inv_dst = tl.load(pk_inv_b + (j0 - dst_row0 + offs_n), mask=j0 + offs_n < d1, other=-1.0)
            # Columns past the range and non-finite destinations (inverse norm -1) never win: their products are
            # finite (rows past the buffer read as 0, non-finite rows were packed as 0; only a dot that overflows
            # fp32 is not, and that one is garbage anyway), so a per-column bias of -inf drops them in the fused
            # multiply-add that applies the destination's inverse norm (fma(x, y, 0) rounds once, as x * y: the
            # similarity is (dot * inv_src) * inv_dst, rounded as two products, whatever the column).
            col_ok = inv_dst >= 0.0
            scale = tl.where(col_ok, inv_dst, 0.0)
            bias = tl.where(col_ok, 0.0, float("-inf"))
            sim = tl.fma(acc * inv_src[:, None], scale[None, :], bias[None, :])
            # The first column holding the row's maximum: a max, then the smallest column equal to it (four
            # operations per similarity; a (value, index) argmax reduction costs about twice that).
            tile_max = tl.max(sim, axis=1)
            tile_arg = tl.min(tl.where(sim == tile_max[:, None], offs_n[None, :], BLOCK_N), axis=1)
            better = tile_max > best_val
            best_val = tl.where(better, tile_max, best_val)
            best_pos = tl.where(better, j0 + tile_arg, best_pos)
            acc = zero_acc

    # Key: high word the score's bits made monotonic as a signed int (x >= 0 keeps its bits, x < 0 flips all
    # but the sign), low word ~position, so the larger score wins and equal scores keep the smaller position.
    # -0.0 becomes +0.0 first: the keys then order exactly as the float comparison (which calls them equal).
    val = tl.where(best_val == 0.0, 0.0, best_val)
    bits = val.to(tl.int32, bitcast=True)
    ordered = bits ^ ((bits >> 31) & 0x7FFFFFFF)
    key = (ordered.to(tl.int64) << 32) | (0xFFFFFFFF - best_pos.to(tl.int64))
    found = (best_pos >= 0) & (inv_src >= 0.0)  # a non-finite source merges nowhere: its key stays "none"
    tl.atomic_max(key_ptr + b.to(tl.int64) * n_src + rows_m, key, mask=row_ok & found, sem="relaxed")


@triton.jit(do_not_specialize=["total"])
def _decode_kernel(key_ptr, score_ptr, dst_idx_ptr, total, BLOCK: tl.constexpr):
    """``(score, best token)`` of each key, in place of the keys (``(-inf, -1)`` where none was written)."""
    offs = tl.program_id(0).to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
    ok = offs < total
    key = tl.load(key_ptr + offs, mask=ok, other=_KEY_NONE)
    has = key != _KEY_NONE
    hi = (key >> 32).to(tl.int32)
    score = (hi ^ ((hi >> 31) & 0x7FFFFFFF)).to(tl.float32, bitcast=True)
    tok = tl.load(dst_idx_ptr + (0xFFFFFFFF - (key & 0xFFFFFFFF)), mask=ok & has, other=-1)
    tl.store(score_ptr + offs, tl.where(has, score, float("-inf")), mask=ok)
    tl.store(key_ptr + offs, tl.where(has, tok, -1), mask=ok)


def packed_match_config(dtype: torch.dtype, arch: int) -> dict:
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

    16-bit metrics: 128 sources x 256 destinations (85 FLOP per byte read, the most a 128x256 fp32 accumulator
    in 8 warps allows), 64-channel K steps; destination tiles come by TMA (no address registers), so four
    48 KB stages fit (192 KB shared memory). 8-bit (float8 e4m3) metrics: the same tiles with 128-channel K
    steps, the same 48 KB a stage, so each byte read feeds twice the FLOPs (170 per byte) and the tensor cores
    run them at twice the 16-bit rate. On sm_90 they keep Triton's default of adding every MMA into the fp32
    accumulator at the tensor cores' reduced precision (about 14 mantissa bits): promoting each K step to a full
    fp32 add needs a second 128x256 accumulator, past the 255 registers a thread has here. float32 metrics run
    full-precision (``ieee``) FMA dots, whose operands live in registers: 64x64 tiles.
    """
    if dtype == torch.float32:
        return {"block_m": 64, "block_n": 64, "num_warps": 4, "num_stages": 2}
    return {"block_m": 128, "block_n": 256, "num_warps": 8, "num_stages": 4}


# The 8-bit matching with every K step's MMA result added to the accumulator in full fp32 (Triton's
# ``max_num_imprecise_acc`` at one K step): the added accumulator fits the registers at 128 x 128 tiles (210 per
# thread on sm_90, no spills), 128 FLOP per byte read. A config for ``config=`` of :func:`_matches`, which
# ``bench/gpu_matching.py`` times against the default to price the precision.
FP8_PROMOTED_CONFIG = {"block_m": 128, "block_n": 128, "num_warps": 8, "num_stages": 4, "imprecise_acc": 128}


def _default_config(metric: torch.Tensor) -> dict:
    cfg = packed_match_config(metric.dtype, _arch(metric.device))
    if metric.device.type != "cuda":
        # The interpreter: same kernel, 32x32 tiles (fast in NumPy; tests cross several tiles per group).
        return {**cfg, "block_m": min(cfg["block_m"], 32), "block_n": min(cfg["block_n"], 32), "num_stages": 1}
    return cfg


# Per layout: the token -> packed-row map and group token offsets (device), and unit tables.
_PACK_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _pack_tables(layout: MergeLayout) -> dict:
    """``rowmap`` (N,) int32 (see :func:`_prep_kernel`) and ``tok_off`` (G+1,) int64, built on the device once."""
    per = _PACK_CACHE.setdefault(layout, {})
    if "rowmap" not in per:
        dev = layout.device
        rowmap = torch.full((layout.num_tokens,), -1, dtype=torch.int32, device=dev)
        rowmap[layout.dst_index] = torch.arange(layout.num_destinations, dtype=torch.int32, device=dev)
        tok_off = torch.zeros(layout.num_groups + 1, dtype=torch.int64, device=dev)
        torch.cumsum(layout.group_tokens, 0, out=tok_off[1:])
        per["rowmap"], per["tok_off"] = rowmap, tok_off
    return per


def _pack_chunks(layout: MergeLayout, row_bytes: int, budget_bytes: float) -> list:
    """Consecutive groups ``[(g0, g1), ...]`` whose packed destination rows (``row_bytes`` each, all batch
    elements) fit ``budget_bytes`` together; a chunk holds at least one group."""
    do = layout.dst_offsets_host
    G = layout.num_groups
    chunks, g0, rows = [], 0, 0
    for g in range(G):
        r = do[g + 1] - do[g]
        if g > g0 and (rows + r) * row_bytes > budget_bytes:
            chunks.append((g0, g))
            g0, rows = g, 0
        rows += r
    chunks.append((g0, G))
    return chunks


def _split_parts(n_src_tiles: list, n_dst_tiles: list, num_sms: int) -> int:
    """How many destination ranges to split each group's destination tiles into, for one launch.

    A program runs one (source tile, range) unit; programs of a launch run ``num_sms`` at a time, so a launch
    lasts about ``ceil(units / num_sms)`` units. Few units per SM leave SMs idle in the last wave; small ranges
    pay the per-unit overhead more often. Pick the split with the smallest estimate."""
    best, best_est = 1, None
    for p in range(1, max(n_dst_tiles) + 1):
        units = sum(s * min(p, d) for s, d in zip(n_src_tiles, n_dst_tiles, strict=True))
        longest = max(-(-d // min(p, d)) for d in n_dst_tiles)
        est = -(-units // num_sms) * (longest + _UNIT_OVERHEAD_TILES)
        if best_est is None or est < best_est:
            best, best_est = p, est
    return best


def _units(layout: MergeLayout, g0: int, g1: int, block_m: int, block_n: int, parts: int | None, num_sms: int):
    """(U, 4) int64 device table of the units of groups ``[g0, g1)``: ``(s0, s_end, d0, d1)`` source-tile major,
    so the programs running together share source rows (and the whole group's destination rows) in L2."""
    per = _PACK_CACHE.setdefault(layout, {})
    key = ("units", g0, g1, block_m, block_n, parts, num_sms)
    if key not in per:
        so, do = layout.src_offsets_host, layout.dst_offsets_host
        groups = [g for g in range(g0, g1) if so[g + 1] > so[g] and do[g + 1] > do[g]]
        n_s = [-(-(so[g + 1] - so[g]) // block_m) for g in groups]
        n_d = [-(-(do[g + 1] - do[g]) // block_n) for g in groups]
        p = parts if parts is not None else (_split_parts(n_s, n_d, num_sms) if groups else 1)
        table = []
        for g, nd in zip(groups, n_d, strict=True):
            k = min(p, nd)
            # k ranges of whole tiles, sizes differing by at most one
            edges = [do[g] + block_n * (i * (nd // k) + min(i, nd % k)) for i in range(k + 1)]
            edges[-1] = do[g + 1]
            for s in range(so[g], so[g + 1], block_m):
                table.extend((s, so[g + 1], edges[i], edges[i + 1]) for i in range(k))
        t = torch.tensor(table, dtype=torch.int64).reshape(-1, 4)
        per[key] = t.to(layout.device)
    return per[key]


def _num_sms(device: torch.device) -> int:
    if device.type != "cuda":
        return 1  # the interpreter runs one program at a time
    return torch.cuda.get_device_properties(device).multi_processor_count


def _programs_per_sm(cfg: dict, block_d: int, elem_bytes: int) -> int:
    """Programs of the match kernel resident on one SM: by shared memory (the pipeline's stages, of 228 KB) and
    by registers (the tiles are sized to use all 255 per thread, of 64K per SM)."""
    stage = (cfg["block_m"] + cfg["block_n"]) * block_d * elem_bytes
    by_smem = (228 * 1024) // max(1, cfg["num_stages"] * stage + 1024)
    by_regs = 65536 // (cfg["num_warps"] * 32 * 256)
    return max(1, min(by_smem, by_regs))


def _packed_layout(metric: torch.Tensor) -> tuple[int, int, int, tuple, int, bool]:
    """``(H', D', C, strides, BLOCK_D, EVEN_D)`` of the metric's channel slices (see :func:`_as_heads`)."""
    H, D, C, strides = _as_heads(metric)
    # An 8-bit tensor-core MMA's K step is 32 channels.
    block_d = max(32 if metric.element_size() == 1 else 16, triton.next_power_of_2(D))
    return H, D, C, strides, block_d, block_d == D and C == H * D


def _packed_buffers(metric: torch.Tensor, layout: MergeLayout, budget: float):
    """The chunks and the packed buffers ``(B, rows, H' * BLOCK_D)`` (metric dtype) and ``(B, rows)`` fp32."""
    B = metric.shape[0]
    H, _, C, _, block_d, _ = _packed_layout(metric)
    row_bytes = B * H * block_d * metric.element_size()
    metric_bytes = B * layout.num_tokens * max(C, 1) * metric.element_size()
    chunks = _pack_chunks(layout, row_bytes, budget * metric_bytes)
    do = layout.dst_offsets_host
    rows = max(do[g1] - do[g0] for g0, g1 in chunks)
    pk = torch.empty(B, max(rows, 1), H * block_d, dtype=metric.dtype, device=metric.device)
    pk_inv = torch.empty(B, max(rows, 1), dtype=torch.float32, device=metric.device)
    return chunks, pk, pk_inv


def _out_tensors(metric: torch.Tensor, layout: MergeLayout, out) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    B = metric.shape[0]
    N = metric.shape[2] if metric.dim() == 4 else metric.shape[1]
    device = metric.device
    shapes = ((B, layout.num_sources, torch.float32), (B, layout.num_sources, torch.int64), (B, N, torch.bool))
    if out is None:
        return tuple(torch.empty(b, n, dtype=dt, device=device) for b, n, dt in shapes)
    for t, (b, n, dt) in zip(out, shapes, strict=True):
        if t.shape != (b, n) or t.dtype != dt or t.device != device or not t.is_contiguous():
            raise ValueError(f"out tensors must be contiguous ({b}, {n}) {dt} on {device}, got {t.shape} {t.dtype}")
    return out


def _packed_launches(
    metric: torch.Tensor,
    layout: MergeLayout,
    out: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    *,
    config: dict | None = None,
    budget: float = _PACK_BUDGET,
    parts: int | None = None,
    use_tma: bool | None = None,
    kernel: str = "auto",
) -> list[tuple]:
    """The launches of :func:`_matches` as ``[(kernel, grid, args, kwargs), ...]``, in order; the packed
    buffers they use are allocated here. Needs ``B > 0``, ``N > 0``, ``n_src > 0``. A warp-specialized match
    launch is ``(launch_match_ws, None, args, kwargs)``: a function to call, not a kernel to index by a grid."""
    scores, best, finite = out
    B = metric.shape[0]
    N = finite.shape[1]
    n_src = layout.num_sources
    assert n_src < 2**31 and layout.num_destinations < 2**31, "positions must fit int32"
    cfg = config or _default_config(metric)
    if use_tma is None:
        # float32 runs FMA dots, whose operands go from shared memory to registers: with TMA-loaded (swizzled)
        # tiles the sm_90 compile spills 5 KB per thread, with pointer loads it does not.
        use_tma = metric.is_cuda and metric.dtype != torch.float32 and _tma_available(metric.device)
    H, D, C, (sb, sh, sn, sd), block_d, even_d = _packed_layout(metric)
    ws = _runs_warp_specialized(_resolve_kernel(kernel), metric, config, use_tma)
    if ws:  # its units are of its own tiles
        ws_cfg = _ws.match_ws_config()
        cfg = {**cfg, "block_m": ws_cfg["BLOCK_M"], "block_n": ws_cfg["BLOCK_N"]}
    tables = _pack_tables(layout)
    chunks, pk, pk_inv = _packed_buffers(metric, layout, budget)
    inv = torch.empty(B, N, dtype=torch.float32, device=metric.device)
    do = layout.dst_offsets_host
    block_t = max(16, min(128, 8192 // block_d))
    # "SMs" for the split: program slots running at once
    num_sms = _num_sms(metric.device) * _programs_per_sm(cfg, block_d, metric.element_size())
    precision = "ieee" if metric.dtype == torch.float32 else "tf32"
    fp8 = metric.dtype == torch.float8_e4m3fn
    rows = pk.shape[1]
    launches = []
    for g0, g1 in chunks:
        dst_row0 = do[g0]
        max_tokens = (g1 - g0) * layout.group_size * layout.tokens_per_frame
        prep_args = (metric, inv, finite, tables["tok_off"], tables["rowmap"], pk, pk_inv)
        prep_args += (N, g0, g1, rows, dst_row0, H, D, C, sb, sh, sn, sd)
        prep_kw = dict(BLOCK_T=block_t, BLOCK_D=block_d, EVEN_D=even_d, PACK=True, num_warps=4)
        launches.append((_prep_kernel, (triton.cdiv(max_tokens, block_t), B), prep_args, prep_kw))
        units = _units(layout, g0, g1, cfg["block_m"], cfg["block_n"], parts, num_sms)
        if units.shape[0] == 0:
            continue
        if ws:
            ws_args = (metric, inv, pk, pk_inv, layout.src_index, units, best)
            ws_kw = dict(dst_row0=dst_row0, strides=(sb, sh, sn), num_slices=H)
            launches.append((_ws.launch_match_ws, None, ws_args, ws_kw))
            continue
        match_args = (metric, inv, pk, pk_inv, layout.src_index, units, best)
        match_args += (N, n_src, rows, dst_row0, H, D, C, sb, sh, sn, sd)
        match_kw = dict(
            BLOCK_M=cfg["block_m"], BLOCK_N=cfg["block_n"], BLOCK_D=block_d, PRECISION=precision, EVEN_D=even_d,
            USE_TMA=bool(use_tma), num_warps=cfg["num_warps"], num_stages=cfg["num_stages"],
            IMPRECISE_ACC=min(cfg["imprecise_acc"], block_d) if fp8 and cfg.get("imprecise_acc") else None,
        )  # fmt: skip
        launches.append((_match_packed_kernel, (units.shape[0], B), match_args, match_kw))
    total = B * n_src
    launches.append(
        (_decode_kernel, (triton.cdiv(total, 1024),), (best, scores, layout.dst_index, total), dict(BLOCK=1024))
    )
    return launches


def _matches(
    metric: torch.Tensor,
    layout: MergeLayout,
    *,
    out: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    config: dict | None = None,
    budget: float = _PACK_BUDGET,
    parts: int | None = None,
    use_tma: bool | None = None,
    kernel: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`cosine_matches` with the launch choices given explicitly (tests, benches).

    ``config``: tiles (default: :func:`packed_match_config`). ``budget``: packed bytes at once as a fraction of
    the metric's bytes. ``parts``: destination ranges per group (default: chosen per launch for the SM count).
    ``use_tma``: tensor descriptors for the packed tiles (default: 16-bit metrics on Hopper and newer).
    ``kernel``: as in :func:`cosine_matches`.
    ``budget``, ``parts`` and ``use_tma`` change no bit of the result (each similarity sums the same products
    in the same order); other tiles may sum an MMA's K step in another order on a GPU.

    Values are packed as they are, not normalised: the products are those of the metric's own values (fp32
    accumulation) and the fp32 inverse norms scale the fp32 dot in the epilogue. Pre-normalised rows would save
    that scaling (two multiplies per similarity, about a fifth of the epilogue) at the price of rounding every
    normalised value to the metric's dtype: up to 2^-8 relative per bf16 value (8 significant bits), i.e. a
    cosine error of about 1e-4 (one standard deviation) on rows of 1024 channels, as large as the tolerance
    that separates near-ties in the parity checks and some hundred times the fp32 error of scaling after the dot.
    """
    kernel = _resolve_kernel(kernel)
    if metric.dtype == torch.float8_e4m3fn and metric.is_cuda and _arch(metric.device) < 89:
        # No 8-bit tensor-core MMA before Ada/Hopper: every e4m3 value is exact in float16, so the 16-bit kernel
        # computes the same products.
        metric = metric.to(torch.float16)
    scores, best, finite = out = _out_tensors(metric, layout, out)
    B = metric.shape[0]
    N = finite.shape[1]
    if B == 0 or N == 0:
        return scores, best, finite
    if layout.num_sources == 0:
        finite.copy_(inverse_norms(metric)[1])
        return scores, best, finite
    launches = _packed_launches(
        metric, layout, out, config=config, budget=budget, parts=parts, use_tma=use_tma, kernel=kernel
    )
    try:
        _run_launches(metric, best, launches)
    except _GluonLaunchError as failure:  # a compile failure of a preferred/default Gluon kernel: Triton's
        exc = failure.__cause__
        if kernel == "warp_specialized" or not _gluon.fall_back("matching", exc):
            raise exc from exc.__cause__
        launches = _packed_launches(
            metric, layout, out, config=config, budget=budget, parts=parts, use_tma=use_tma, kernel="triton"
        )
        _run_launches(metric, best, launches)
    return scores, best, finite


class _GluonLaunchError(Exception):
    """Carries (as ``__cause__``) what the warp-specialized launch raised, told apart from the Triton launches'."""


def _run_launches(metric: torch.Tensor, best: torch.Tensor, launches: list[tuple]) -> None:
    best.fill_(-(2**63))  # "no destination" until a unit writes a key
    if metric.is_cuda and any(kw.get("USE_TMA") or grid is None for _, grid, _, kw in launches):
        _ensure_allocator()
    with on_device(metric):
        for fn, grid, args, kwargs in launches:
            if grid is None:
                try:
                    fn(*args, **kwargs)
                except Exception as exc:
                    raise _GluonLaunchError() from exc
            else:
                fn[grid](*args, **kwargs)


@torch.no_grad()
def cosine_matches(
    metric: torch.Tensor,
    layout: MergeLayout,
    *,
    out: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    kernel: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each source's best destination inside its group, computed tile by tile on chip.

    Parameters
    ----------
    metric : (B, H, N, D) query (heads concatenated) or (B, N, C) metric; any strides, float32/16, bf16, or
        float8_e4m3fn (the 8-bit metric of :func:`quantize_metric`). Products run on tensor cores with fp32
        accumulation (float32 inputs: full-precision ``ieee`` dot).
    layout : MergeLayout
        Shapes-only roles; ``layout.src_offsets_host`` sizes the grid without a device sync.
    out : (scores, best_dst, finite), optional
        Preallocated contiguous (B, n_src) float32, (B, n_src) int64 and (B, N) bool outputs; every element
        is written.
    kernel : {"auto", "triton", "warp_specialized"}
        ``"warp_specialized"``: the Gluon kernel of :mod:`.matching_ws` (Hopper, 16-bit metric in 64-channel
        slices with 16-byte aligned rows; a ``ValueError`` says why not otherwise); it gives the Triton kernel's
        choices. ``"auto"``: the Triton kernel, or the Gluon one where ``WARP_SPECIALIZED_BY_DEFAULT`` is set;
        the environment variable ``SPARK3R_MATCHING_KERNEL`` replaces ``"auto"``.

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
    return _matches(metric, layout, out=out, kernel=kernel)


def _resolve_kernel(kernel: str) -> str:
    return resolve_kernel(kernel, KERNEL_VARIABLE)


def _warp_specialized_unsupported(metric: torch.Tensor, config: dict | None, use_tma: bool | None) -> str | None:
    """Why the warp-specialized match kernel cannot run this metric (None: it can)."""
    why_not = hopper_gluon_unsupported(metric)
    if why_not is not None:
        return why_not
    if metric.dtype not in (torch.float16, torch.bfloat16):  # its rows, vectors and MMAs are 16-bit throughout
        return f"it runs float16/bfloat16 metrics, got {metric.dtype}"
    H, D, C, (sb, sh, sn, sd), block_d, even_d = _packed_layout(metric)
    if not (even_d and D == _ws.SLICE):
        return f"it reads 64-channel slices: heads of D = 64 or C a multiple of 64, got {H} x {D} (C = {C})"
    if sd != 1 or any(st % 8 for st in (sb, sh, sn)) or metric.data_ptr() % 16:
        return "it gathers 16-byte vectors: the channel stride must be 1, the others multiples of 8, the base aligned"
    if (H - 1) * sh >= 2**31:
        return f"its channel-slice offsets are 32-bit: {H} slices {sh} elements apart pass 2**31"
    if config is not None and (config["block_m"], config["block_n"]) != (128, 256):
        return "config= names tiles of the Triton kernel"
    if use_tma is False:
        return "its destination tiles come by TMA (use_tma=False asks for pointer loads)"
    return None


def _runs_warp_specialized(kernel: str, metric: torch.Tensor, config: dict | None, use_tma: bool | None) -> bool:
    why_not = None if kernel == "triton" else _warp_specialized_unsupported(metric, config, use_tma)
    return choose_warp_specialized(kernel, why_not, WARP_SPECIALIZED_BY_DEFAULT, family="matching")
