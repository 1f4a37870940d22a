"""Warp-specialized grouped cosine matching for Hopper (sm_90), written in Gluon.

The same units, keys and numerics as ``_match_packed_kernel`` in :mod:`.matching` (which launches it: see
:func:`~spark3r_kernels.triton.matching._matches`), with the schedule that hides the max/argmax epilogue of
one tile under the MMAs of another:

- One CTA per unit ``(s0, s_end, d0, d1)``: 128 sources against the destination tiles of ``[d0, d1)``, the
  ``C = H' * 64`` channels of a tile in ``H'`` K steps, one (max, argmax) epilogue per tile.
- A producer warpgroup fills a ring of ``STAGES`` buffers, each one K step of both operands: the 128 source
  rows gathered by index straight from the metric with ``cp.async`` (Hopper's TMA cannot gather rows, and a
  packed copy of every source would cost a full extra pass over the metric), and the destination tile from
  the packed rows by TMA. Each buffer has a "ready" mbarrier (the producer's 128 ``cp.async`` arrivals and the
  TMA's bytes) and an "empty" one (one arrival per consumer).
- Two consumer warpgroups of 64 sources each share every buffer. They run a few K steps apart (the second
  starts when the first has issued ``STAGGER`` steps), so while one runs its epilogue (about as long as two
  K steps of MMAs) the other keeps the tensor cores busy: FlashAttention-3's ping-pong without a barrier per
  step. The ring allows a lead of ``STAGES - 1`` steps.
- Inside a warpgroup the K steps of a tile are unrolled (``H'`` is a compile-time constant) with one MMA group
  left in flight between steps, and nothing in flight at a loop's back edge (which would make ptxas serialize
  every wgmma of the kernel).
- The destination tile's inverse norms are loaded at the start of the tile, two per thread, and spread to the
  accumulator's columns only in the epilogue: 2 registers held across the tile instead of ``BLOCK_N / 4``.
"""

from __future__ import annotations

import torch
import triton

from ._gluon import (
    GLUON_AVAILABLE,
    async_copy,
    fence_async_shared,
    gl,
    gluon,
    mbarrier,
    tma,
    warpgroup_mma,
    warpgroup_mma_wait,
)
from ._launch import ensure_tma_allocator, on_device

__all__ = ["GLUON_AVAILABLE", "launch_match_ws", "match_ws_config"]

# Channels per K step: one 128-byte row of 16-bit values, the TMA and wgmma swizzle width.
SLICE = gl.constexpr(64) if GLUON_AVAILABLE else 64


def match_ws_config() -> dict:
    """Tiles of the warp-specialized match kernel.

    128 sources x 256 destinations per CTA (85 FLOP per byte brought on chip, as the Triton kernel); each
    consumer warpgroup holds a 64 x 256 fp32 accumulator (128 registers per thread). Four 48 KiB buffers
    (192 KiB) let one consumer lead the other by up to three K steps.
    """
    return {
        "BLOCK_M": 128, "BLOCK_N": 256, "STAGES": 4, "STAGGER": 2, "CONSUMER_REGS": 232, "PRODUCER_REGS": 48,
        "num_warps": 4, "maxnreg": 168,
    }  # fmt: skip


if GLUON_AVAILABLE:

    @gluon.jit
    def _ws_load_partition(
        args,
        WG: gl.constexpr,
        H: gl.constexpr,
        BLOCK_M: gl.constexpr,
        BLOCK_N: gl.constexpr,
        STAGES: gl.constexpr,
        STAGGER: gl.constexpr,
    ):
        """The producer warpgroup: per (destination tile, channel slice), the sources by cp.async and the
        destinations by TMA into the next ring buffer."""
        (x_ptr, inv_ptr, src_idx_ptr, pk_desc, pk_inv_ptr, key_ptr, a_bufs, b_bufs, ready, empty, go) = args[:11]
        (s0, s_end, d0, d1, b, N, n_src, rows_pk, dst_row0, stride_b, stride_h, stride_n) = args[11:]
        gather: gl.constexpr = gl.BlockedLayout([1, 8], [4, 8], [4, 1], [1, 0])
        rows = s0 + gl.arange(0, BLOCK_M, layout=gl.SliceLayout(1, gather))
        # Rows past the unit's sources read source 0's row instead: valid memory, and their keys are never written.
        tok = gl.load(src_idx_ptr + rows, mask=rows < s_end, other=0)
        # The launcher checks every stride is a multiple of 8 elements (16 bytes): one cp.async per 8 channels.
        row_off = gl.multiple_of(b * stride_b + tok * stride_n, 8)
        offs_d = gl.arange(0, SLICE, layout=gl.SliceLayout(0, gather))
        # One flat loop (the consumers unroll the K steps, the producer need not: its addresses stay in registers).
        for t in range(gl.cdiv(d1 - d0, BLOCK_N) * H):
            jt = t // H
            h = t - jt * H
            stage = t % STAGES
            # A buffer's "empty" barrier starts in the completed phase: the first pass waits on nothing.
            mbarrier.wait(empty.index(stage), ((t // STAGES) & 1) ^ 1)
            bar = ready.index(stage)
            # h * stride_h in 32 bits (the launcher checks it fits): in 64 bits, ptxas spills in the consumers.
            ptrs = x_ptr + gl.multiple_of(row_off + h * stride_h, 8)[:, None] + offs_d[None, :]
            async_copy.async_copy_global_to_shared(a_bufs.index(stage), ptrs)
            # One arrival per producer thread once its copies land (counted in the barrier's 129).
            async_copy.mbarrier_arrive(bar, increment_count=False)
            mbarrier.expect(bar, pk_desc.block_type.nbytes)
            row = d0 + jt * BLOCK_N - dst_row0
            tma.async_copy_global_to_shared(pk_desc, [row, h * SLICE], bar, b_bufs.index(stage))

    @gluon.jit
    def _ws_k_steps(
        jt, acc, a_bufs, b_bufs, ready, empty, go, WG: gl.constexpr, H: gl.constexpr, STAGGER_AT: gl.constexpr
    ):
        """The ``H`` K steps of tile ``jt`` into ``acc``, one MMA group in flight between steps, none after."""
        STAGES: gl.constexpr = a_bufs.type.shape[0]
        for h in gl.static_range(H):
            t = jt * H + h
            stage = t % STAGES
            mbarrier.wait(ready.index(stage), (t // STAGES) & 1)
            # The sources came through cp.async (the generic proxy), the wgmma reads through the async proxy.
            fence_async_shared()
            a = a_bufs.index(stage).slice(WG * 64, 64)
            acc = warpgroup_mma(a, b_bufs.index(stage).permute((1, 0)), acc, use_acc=h > 0, is_async=True)
            if h > 0:
                acc = warpgroup_mma_wait(1, deps=(acc,))
                mbarrier.arrive(empty.index((t - 1) % STAGES), count=1)
            if h == STAGGER_AT:
                mbarrier.arrive(go, count=1)  # the other consumer may start: it runs STAGGER_AT + 1 steps behind
        acc = warpgroup_mma_wait(0, deps=(acc,))
        mbarrier.arrive(empty.index((jt * H + H - 1) % STAGES), count=1)
        return acc

    @gluon.jit
    def _ws_column_scale(pk_inv_b, j0, d1, dst_row0, offs_c):
        """The tile's per-column scale, two columns per thread: the destination's inverse norm, or NaN for a
        column past ``d1`` or a non-finite destination (inverse norm -1). Spread to the accumulator's layout
        only in the epilogue, so a tile holds 2 registers for it instead of ``BLOCK_N / 4``."""
        inv_dst = gl.load(pk_inv_b + (j0 - dst_row0 + offs_c), mask=j0 + offs_c < d1, other=-1.0)
        return gl.where(inv_dst >= 0.0, inv_dst, float("nan"))

    @gluon.jit
    def _ws_epilogue(acc, inv_src, scale, best_val, best_pos, j0, BLOCK_N: gl.constexpr):
        """Similarities of one tile and the running (max, first argmax) per source.

        ``(dot * inv_src) * inv_dst`` rounds as the Triton kernel's ``fma(dot * inv_src, inv_dst, 0)``. A NaN
        scale drops its column without a bias register per column: the max (``maxnum``) ignores NaN, a NaN
        never equals the max, and a tile whose columns are all NaN has a NaN max, never larger than the best
        so far (the Triton kernel's ``-inf`` columns give the same choices)."""
        cols: gl.constexpr = gl.SliceLayout(0, acc.type.layout)
        offs_n = gl.arange(0, BLOCK_N, layout=cols)
        sim = (acc * inv_src[:, None]) * gl.convert_layout(scale, cols)[None, :]
        tile_max = gl.max(sim, 1)
        tile_arg = gl.min(gl.where(sim == tile_max[:, None], offs_n[None, :], BLOCK_N), 1)
        better = tile_max > best_val
        best_val = gl.where(better, tile_max, best_val)
        best_pos = gl.where(better, j0 + tile_arg, best_pos)
        return best_val, best_pos

    @gluon.jit
    def _ws_consumer_partition(
        args,
        WG: gl.constexpr,
        H: gl.constexpr,
        BLOCK_M: gl.constexpr,
        BLOCK_N: gl.constexpr,
        STAGES: gl.constexpr,
        STAGGER: gl.constexpr,
    ):
        """Consumer warpgroup ``WG``: sources ``s0 + 64 WG + [0, 64)`` against every destination tile."""
        (x_ptr, inv_ptr, src_idx_ptr, pk_desc, pk_inv_ptr, key_ptr, a_bufs, b_bufs, ready, empty, go) = args[:11]
        (s0, s_end, d0, d1, b, N, n_src, rows_pk, dst_row0, stride_b, stride_h, stride_n) = args[11:]
        acc_layout: gl.constexpr = gl.NVMMADistributedLayout(
            version=[3, 0], warps_per_cta=[4, 1], instr_shape=[16, BLOCK_N, 16]
        )
        rows_l: gl.constexpr = gl.SliceLayout(1, acc_layout)
        # The tile's inverse norms while its MMAs run: two per thread, spread to the columns in the epilogue.
        compact: gl.constexpr = gl.BlockedLayout([BLOCK_N // 128], [32], [4], [0])
        offs_c = gl.arange(0, BLOCK_N, layout=compact)
        rows = s0 + WG * 64 + gl.arange(0, 64, layout=rows_l)
        row_ok = rows < s_end
        src_tok = gl.load(src_idx_ptr + rows, mask=row_ok, other=0)
        inv_src = gl.load(inv_ptr + b * N + src_tok, mask=row_ok, other=-1.0)
        best_val = gl.full([64], float("-inf"), gl.float32, rows_l)
        best_pos = gl.full([64], -1, gl.int32, rows_l)
        pk_inv_b = pk_inv_ptr + b * rows_pk
        acc = gl.zeros([64, BLOCK_N], gl.float32, acc_layout)
        n_tiles = gl.cdiv(d1 - d0, BLOCK_N)
        # The first tile on its own: the leading consumer signals the other after STAGGER steps.
        if WG == 1:
            mbarrier.wait(go, 0)
        scale = _ws_column_scale(pk_inv_b, d0, d1, dst_row0, offs_c)
        # The signal must come at a step that exists, before the leader needs a buffer only the other can free.
        gl.static_assert(STAGGER >= 1 and STAGGER <= H and STAGGER <= STAGES, "STAGGER must be in [1, min(H, STAGES)]")
        GO_AT: gl.constexpr = (STAGGER - 1) * (1 - WG) - WG  # WG 0: its step STAGGER - 1; WG 1: never
        acc = _ws_k_steps(0, acc, a_bufs, b_bufs, ready, empty, go, WG, H, GO_AT)
        best_val, best_pos = _ws_epilogue(acc, inv_src, scale, best_val, best_pos, d0, BLOCK_N)
        for jt in range(1, n_tiles):
            j0 = d0 + jt * BLOCK_N
            scale = _ws_column_scale(pk_inv_b, j0, d1, dst_row0, offs_c)
            acc = _ws_k_steps(jt, acc, a_bufs, b_bufs, ready, empty, go, WG, H, -1)
            best_val, best_pos = _ws_epilogue(acc, inv_src, scale, best_val, best_pos, j0, BLOCK_N)
        # The key of (score, position), as the Triton kernel: larger score wins, then the smaller position.
        val = gl.where(best_val == 0.0, 0.0, best_val)
        bits = val.to(gl.int32, bitcast=True)
        ordered = bits ^ ((bits >> 31) & 0x7FFFFFFF)
        key = (ordered.to(gl.int64) << 32) | (0xFFFFFFFF - best_pos.to(gl.int64))
        found = (best_pos >= 0) & (inv_src >= 0.0)
        gl.atomic_max(key_ptr + b * n_src + rows, key, mask=row_ok & found, sem="relaxed")

    @gluon.jit(do_not_specialize=["N", "n_src", "rows", "dst_row0"])
    def _match_ws_kernel(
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
        stride_b: gl.int64,
        stride_h,
        stride_n,
        H: gl.constexpr,
        BLOCK_M: gl.constexpr,
        BLOCK_N: gl.constexpr,
        STAGES: gl.constexpr,
        STAGGER: gl.constexpr,
        CONSUMER_REGS: gl.constexpr,
        PRODUCER_REGS: gl.constexpr,
    ):
        gl.static_assert(BLOCK_M == 128, "two consumer warpgroups of 64 sources")
        u = gl.program_id(0)
        b = gl.program_id(1).to(gl.int64)
        s0 = gl.load(unit_ptr + 4 * u).to(gl.int32)
        s_end = gl.load(unit_ptr + 4 * u + 1).to(gl.int32)
        d0 = gl.load(unit_ptr + 4 * u + 2).to(gl.int32)
        d1 = gl.load(unit_ptr + 4 * u + 3).to(gl.int32)
        dtype: gl.constexpr = x_ptr.dtype.element_ty
        C_PAD: gl.constexpr = H * SLICE
        a_layout: gl.constexpr = gl.NVMMASharedLayout.get_default_for([BLOCK_M, SLICE], dtype)
        b_layout: gl.constexpr = gl.NVMMASharedLayout.get_default_for([BLOCK_N, SLICE], dtype)
        pk_desc = tma.make_tensor_descriptor(
            pk_ptr + b * rows * C_PAD, [rows, C_PAD], [C_PAD, 1], [BLOCK_N, SLICE], b_layout
        )
        a_bufs = gl.allocate_shared_memory(dtype, [STAGES, BLOCK_M, SLICE], a_layout)
        b_bufs = gl.allocate_shared_memory(dtype, [STAGES, BLOCK_N, SLICE], b_layout)
        ready = gl.allocate_shared_memory(gl.int64, [STAGES, 1], mbarrier.MBarrierLayout())
        empty = gl.allocate_shared_memory(gl.int64, [STAGES, 1], mbarrier.MBarrierLayout())
        go = gl.allocate_shared_memory(gl.int64, [1], mbarrier.MBarrierLayout())
        for i in gl.static_range(STAGES):
            mbarrier.init(ready.index(i), count=129)  # 128 producer threads' cp.async arrivals + the TMA's expect
            mbarrier.init(empty.index(i), count=2)  # one per consumer warpgroup
        mbarrier.init(go, count=1)
        args = (x_ptr, inv_ptr, src_idx_ptr, pk_desc, pk_inv_ptr, key_ptr, a_bufs, b_bufs, ready, empty, go)
        args = args + (s0, s_end, d0, d1, b, N, n_src, rows, dst_row0, stride_b, stride_h, stride_n)
        gl.warp_specialize(
            [
                (_ws_consumer_partition, (args, 0, H, BLOCK_M, BLOCK_N, STAGES, STAGGER)),
                (_ws_consumer_partition, (args, 1, H, BLOCK_M, BLOCK_N, STAGES, STAGGER)),
                (_ws_load_partition, (args, 0, H, BLOCK_M, BLOCK_N, STAGES, STAGGER)),
            ],
            [4, 4],
            [CONSUMER_REGS, PRODUCER_REGS],
        )


def launch_match_ws(
    metric: torch.Tensor,
    inv: torch.Tensor,
    pk: torch.Tensor,
    pk_inv: torch.Tensor,
    src_index: torch.Tensor,
    units: torch.Tensor,
    keys: torch.Tensor,
    *,
    dst_row0: int,
    strides: tuple[int, int, int],
    num_slices: int,
) -> None:
    """One chunk's match launch (the launcher of :mod:`.matching` has checked the inputs).

    metric: (B, H, N, 64) or (B, N, 64 * num_slices), 16-bit, unit channel stride; ``strides`` its batch, slice
    and token strides, multiples of 8 elements. inv: (B, N) fp32; pk: (B, rows, 64 * num_slices) packed
    destinations, pk_inv: (B, rows); units: (U, 4) int64; keys: (B, n_src) int64, combined by ``atomic_max``.
    """
    if not GLUON_AVAILABLE:
        raise RuntimeError(f"the warp-specialized match kernel needs Gluon (Triton >= 3.5), not {triton.__version__}")
    cfg = match_ws_config()
    B, N = inv.shape
    sb, sh, sn = strides
    ensure_tma_allocator()  # the descriptors are built on the device
    with on_device(metric):
        _match_ws_kernel[(units.shape[0], B)](
            metric, inv, pk, pk_inv, src_index, units, keys,
            N, keys.shape[1], pk.shape[1], dst_row0, sb, sh, sn,
            # The leading consumer signals the other at its step STAGGER - 1 of the first tile: a step that exists.
            H=num_slices, BLOCK_M=cfg["BLOCK_M"], BLOCK_N=cfg["BLOCK_N"], STAGES=cfg["STAGES"],
            STAGGER=min(cfg["STAGGER"], num_slices),
            CONSUMER_REGS=cfg["CONSUMER_REGS"], PRODUCER_REGS=cfg["PRODUCER_REGS"],
            num_warps=cfg["num_warps"], maxnreg=cfg["maxnreg"],
        )  # fmt: skip
