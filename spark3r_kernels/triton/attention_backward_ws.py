"""Warp-specialized backward of frame-stride attention for Hopper (sm_90), written in Gluon: dK/dV and dQ.

Both kernels keep the contract of :mod:`.attention_backward` (the kept frames' rows of the full-size ``dK``,
``dV``, zeros on the pruned frames' rows, ``lse * log2(e)`` and ``delta`` from its preprocess kernel in rows
padded to a multiple of 128 with zeros) and use FlashAttention-3's division of labour: a producer warp issuing
TMA loads into a ring of buffers, two consumer warpgroups of 64 rows sharing every buffer, the second started
when the first has its first scores so that from then on one's exponentials run under the other's GEMMs.

dK/dV, one CTA per (kept frame, 128-key block, batch x head):

- its K and V rows stay in shared memory; the producer streams every 64-row query tile (``q``, ``dO`` and the
  two row statistics);
- per query tile a consumer issues ``S^T = K Q^T`` and ``dP^T = V dO^T``, computes ``P^T = exp2(S^T c - lse2)``
  and ``dS^T = P^T (dP^T - delta)`` in registers, and issues ``dV += P^T dO`` and ``dK += dS^T Q`` with ``P^T``
  and ``dS^T`` as register A operands (their accumulator layout is the operand layout: no data moves);
- no masks: TMA zero-fills the query rows past ``Lq`` (whose statistics are zero: they add exactly 0) and the
  key rows past a frame's end (their rows of dK/dV are never stored: the (S, P, D) store box clips them);
- the results go out through shared memory by TMA, then a zero tile to the same rows of the ``r_kv - 1``
  pruned frames that follow, so every row of the gradients is written exactly once, as in the Triton kernel.

dQ, one CTA per (128 query rows, batch x head): ``q`` and ``dO`` stay in shared memory, the producer streams
every kept (frame, key tile) K and V as the forward's does; per tile ``S``, ``dP``, then ``dS`` and
``dQ += dS K``. A frame's last tile is a step of its own whose columns past the frame's end get ``P = 0``.

D = 64 only: at D = 128 the dK/dV kernel's four 64-row accumulators and two operand tiles do not fit a
consumer's registers.
"""

from __future__ import annotations

import torch
import triton

from ._gluon import GLUON_AVAILABLE, fence_async_shared, gl, gluon, mbarrier, tma, warpgroup_mma, warpgroup_mma_wait
from ._launch import ensure_tma_allocator, on_device

if GLUON_AVAILABLE:
    from .attention_ws import frames_desc, load_kept_tiles, rows_desc

__all__ = ["GLUON_AVAILABLE", "SUPPORTED_HEAD_DIMS", "dkdv_ws", "dkdv_ws_config", "dq_ws", "dq_ws_config"]

SUPPORTED_HEAD_DIMS = (64,)


def dkdv_ws_config() -> dict:
    """128 keys per CTA (two consumer warpgroups of 64), 64-row query tiles, four buffers of 16.5 KiB."""
    return {"BLOCK_M": 64, "BLOCK_N": 128, "STAGES": 4, "num_warps": 4, "maxnreg": 168}


if GLUON_AVAILABLE:

    @gluon.jit
    def _dkdv_load_partition(
        args, WG: gl.constexpr, BLOCK_M: gl.constexpr, BLOCK_N: gl.constexpr, HEAD_DIM: gl.constexpr
    ):
        """The producer warp: this CTA's K and V rows once, then every query tile's q, dO and statistics."""
        (q_desc, do_desc, k_desc, v_desc, lse_desc, delta_desc, dk_desc, dv_desc) = args[:8]
        (q_bufs, do_bufs, lse_bufs, delta_bufs, k_smem, v_smem, kv_bar, ready, empty, go) = args[8:18]
        (frame, j0, bh, num_m, num_frames, r_kv, scale, c) = args[18:]
        mbarrier.expect(kv_bar, 2 * (k_desc.block_type.nbytes + v_desc.block_type.nbytes))
        for i in gl.static_range(2):
            tma.async_copy_global_to_shared(k_desc, [frame, j0 + i * 64, 0], kv_bar, k_smem.index(i))
            tma.async_copy_global_to_shared(v_desc, [frame, j0 + i * 64, 0], kv_bar, v_smem.index(i))
        STAGES: gl.constexpr = q_bufs.type.shape[0]
        nbytes: gl.constexpr = q_desc.block_type.nbytes + do_desc.block_type.nbytes + 2 * lse_desc.block_type.nbytes
        for mt in range(num_m):
            stage = mt % STAGES
            # A buffer's "empty" barrier starts in the completed phase: the first pass waits on nothing.
            mbarrier.wait(empty.index(stage), ((mt // STAGES) & 1) ^ 1)
            bar = ready.index(stage)
            mbarrier.expect(bar, nbytes)
            m0 = mt * BLOCK_M
            tma.async_copy_global_to_shared(q_desc, [m0, 0], bar, q_bufs.index(stage))
            tma.async_copy_global_to_shared(do_desc, [m0, 0], bar, do_bufs.index(stage))
            tma.async_copy_global_to_shared(lse_desc, [m0], bar, lse_bufs.index(stage))
            tma.async_copy_global_to_shared(delta_desc, [m0], bar, delta_bufs.index(stage))

    @gluon.jit
    def _dkdv_consumer_partition(
        args, WG: gl.constexpr, BLOCK_M: gl.constexpr, BLOCK_N: gl.constexpr, HEAD_DIM: gl.constexpr
    ):
        """Warpgroup ``WG``: the 64 keys ``j0 + 64 WG + [0, 64)`` of the CTA against every query tile."""
        (q_desc, do_desc, k_desc, v_desc, lse_desc, delta_desc, dk_desc, dv_desc) = args[:8]
        (q_bufs, do_bufs, lse_bufs, delta_bufs, k_smem, v_smem, kv_bar, ready, empty, go) = args[8:18]
        (frame, j0, bh, num_m, num_frames, r_kv, scale, c) = args[18:]
        STAGES: gl.constexpr = q_bufs.type.shape[0]
        # Scores (64 keys, BLOCK_M queries) and the (64 keys, D) accumulators: with BLOCK_M == D one layout, so
        # P^T and dS^T become the A operands of the dV and dK GEMMs without moving data.
        s_layout: gl.constexpr = gl.NVMMADistributedLayout(
            version=[3, 0], warps_per_cta=[4, 1], instr_shape=[16, BLOCK_M, 16]
        )
        o_layout: gl.constexpr = gl.NVMMADistributedLayout(
            version=[3, 0], warps_per_cta=[4, 1], instr_shape=[16, HEAD_DIM, 16]
        )
        a_layout: gl.constexpr = gl.DotOperandLayout(operand_index=0, parent=o_layout, k_width=2)
        cols: gl.constexpr = gl.SliceLayout(0, s_layout)
        dtype: gl.constexpr = q_bufs.dtype
        mbarrier.wait(kv_bar, 0)
        k = k_smem.index(WG).reshape([64, HEAD_DIM])
        v = v_smem.index(WG).reshape([64, HEAD_DIM])
        dk = gl.zeros([64, HEAD_DIM], gl.float32, o_layout)
        dv = gl.zeros([64, HEAD_DIM], gl.float32, o_layout)
        # Loop-carried so that each tile's scores GEMM writes the last tile's dead registers (use_acc=False):
        # no zeroing moves.
        s = gl.zeros([64, BLOCK_M], gl.float32, s_layout)
        dp = gl.zeros([64, BLOCK_M], gl.float32, s_layout)
        if WG == 1:
            mbarrier.wait(go, 0)
        for mt in range(num_m):
            stage = mt % STAGES
            mbarrier.wait(ready.index(stage), (mt // STAGES) & 1)
            q_t = q_bufs.index(stage)
            do_t = do_bufs.index(stage)
            s = warpgroup_mma(k, q_t.permute((1, 0)), s, use_acc=False, is_async=True)
            dp = warpgroup_mma(v, do_t.permute((1, 0)), dp, use_acc=False, is_async=True)
            lse2 = lse_bufs.index(stage).load(cols)
            delta = delta_bufs.index(stage).load(cols)
            s, dp = warpgroup_mma_wait(0, deps=(s, dp))
            if WG == 0:
                # The other consumer's first GEMMs now run under this one's exponentials (a no-op after that).
                mbarrier.arrive(go, count=1, pred=mt == 0)
            p = gl.exp2(s * c - lse2[None, :])
            ds = p * (dp - delta[None, :])
            dv = warpgroup_mma(gl.convert_layout(p.to(dtype), a_layout), do_t, dv, is_async=True)
            dk = warpgroup_mma(gl.convert_layout(ds.to(dtype), a_layout), q_t, dk, is_async=True)
            dv, dk = warpgroup_mma_wait(0, deps=(dv, dk))
            mbarrier.arrive(empty.index(stage), count=1)  # q, dO and statistics of the tile are read

        # Out through this warpgroup's own K/V buffers (read for the last time above).
        k_out = k_smem.index(WG)
        v_out = v_smem.index(WG)
        k_out.reshape([64, HEAD_DIM]).store((dk * scale).to(dtype))
        v_out.reshape([64, HEAD_DIM]).store(dv.to(dtype))
        fence_async_shared()
        row = j0 + WG * 64
        tma.async_copy_shared_to_global(dk_desc, [frame, row, 0], k_out)
        tma.async_copy_shared_to_global(dv_desc, [frame, row, 0], v_out)
        tma.store_wait(0)
        # The pruned frames frame + 1 .. frame + r_kv - 1 (those < S): zeros at the same in-frame rows.
        k_out.reshape([64, HEAD_DIM]).store(gl.zeros([64, HEAD_DIM], dtype, o_layout))
        fence_async_shared()
        for g in range(1, r_kv):
            if frame + g < num_frames:
                tma.async_copy_shared_to_global(dk_desc, [frame + g, row, 0], k_out)
                tma.async_copy_shared_to_global(dv_desc, [frame + g, row, 0], k_out)
        tma.store_wait(0)

    @gluon.jit(do_not_specialize=["LQ", "NUM_FRAMES", "R_KV", "STATS_STRIDE"])
    def _dkdv_ws_kernel(
        Q,
        K,
        V,
        DOut,
        LSE2,
        Delta,
        DK,
        DV,
        stride_qb: gl.int64,
        stride_qh,
        stride_qm,
        stride_kb: gl.int64,
        stride_kh,
        stride_kn,
        stride_vb: gl.int64,
        stride_vh,
        stride_vn,
        stride_dob: gl.int64,
        stride_doh,
        stride_dom,
        stride_dkb: gl.int64,  # dK and dV share their strides
        stride_dkh,
        stride_dkn,
        H,
        LQ,
        STATS_STRIDE,
        NUM_FRAMES,
        R_KV,
        SCALE,
        SCALE_LOG2E,
        P: gl.constexpr,
        HEAD_DIM: gl.constexpr,
        BLOCK_M: gl.constexpr,
        BLOCK_N: gl.constexpr,
        STAGES: gl.constexpr,
    ):
        gl.static_assert(BLOCK_N == 128, "two consumer warpgroups of 64 keys")
        gl.static_assert(BLOCK_M == HEAD_DIM, "the scores' layout is the dV/dK A operand's")
        TILES: gl.constexpr = (P + BLOCK_N - 1) // BLOCK_N
        pid = gl.program_id(0)
        bh = gl.program_id(1)
        b = (bh // H).to(gl.int64)
        h = (bh % H).to(gl.int64)
        f = pid // TILES
        j0 = (pid - f * TILES) * BLOCK_N
        frame = f * R_KV
        dtype: gl.constexpr = Q.dtype.element_ty
        rows_layout: gl.constexpr = gl.NVMMASharedLayout.get_default_for([BLOCK_M, HEAD_DIM], dtype)
        kv_layout: gl.constexpr = gl.NVMMASharedLayout.get_default_for([1, 64, HEAD_DIM], dtype)
        stats_layout: gl.constexpr = gl.NVMMASharedLayout(swizzle_byte_width=0, element_bitwidth=32, rank=1)
        # 64-row query tiles (BLOCK_M == HEAD_DIM == 64)
        q_desc = rows_desc(Q + b * stride_qb + h * stride_qh, stride_qm, LQ, HEAD_DIM, rows_layout)
        do_desc = rows_desc(DOut + b * stride_dob + h * stride_doh, stride_dom, LQ, HEAD_DIM, rows_layout)
        # (S, P, D) views: a box never crosses a frame's end; loads zero-fill past it, stores clip there.
        k_desc = frames_desc(K + b * stride_kb + h * stride_kh, stride_kn, NUM_FRAMES, P, HEAD_DIM, 64, kv_layout)
        v_desc = frames_desc(V + b * stride_vb + h * stride_vh, stride_vn, NUM_FRAMES, P, HEAD_DIM, 64, kv_layout)
        dk_desc = frames_desc(DK + b * stride_dkb + h * stride_dkh, stride_dkn, NUM_FRAMES, P, HEAD_DIM, 64, kv_layout)
        dv_desc = frames_desc(DV + b * stride_dkb + h * stride_dkh, stride_dkn, NUM_FRAMES, P, HEAD_DIM, 64, kv_layout)
        # This head's row statistics (padded Lq): one BLOCK_M box per query tile
        stats = bh.to(gl.int64) * STATS_STRIDE
        lse_desc = tma.make_tensor_descriptor(LSE2 + stats, [STATS_STRIDE], [1], [BLOCK_M], stats_layout)
        delta_desc = tma.make_tensor_descriptor(Delta + stats, [STATS_STRIDE], [1], [BLOCK_M], stats_layout)
        q_bufs = gl.allocate_shared_memory(dtype, [STAGES, BLOCK_M, HEAD_DIM], rows_layout)
        do_bufs = gl.allocate_shared_memory(dtype, [STAGES, BLOCK_M, HEAD_DIM], rows_layout)
        lse_bufs = gl.allocate_shared_memory(gl.float32, [STAGES, BLOCK_M], stats_layout)
        delta_bufs = gl.allocate_shared_memory(gl.float32, [STAGES, BLOCK_M], stats_layout)
        k_smem = gl.allocate_shared_memory(dtype, [2, 1, 64, HEAD_DIM], kv_layout)
        v_smem = gl.allocate_shared_memory(dtype, [2, 1, 64, HEAD_DIM], kv_layout)
        kv_bar = gl.allocate_shared_memory(gl.int64, [1], mbarrier.MBarrierLayout())
        go = gl.allocate_shared_memory(gl.int64, [1], mbarrier.MBarrierLayout())
        ready = gl.allocate_shared_memory(gl.int64, [STAGES, 1], mbarrier.MBarrierLayout())
        empty = gl.allocate_shared_memory(gl.int64, [STAGES, 1], mbarrier.MBarrierLayout())
        mbarrier.init(kv_bar, count=1)
        mbarrier.init(go, count=1)
        for i in gl.static_range(STAGES):
            mbarrier.init(ready.index(i), count=1)
            mbarrier.init(empty.index(i), count=2)  # one arrival per consumer warpgroup
        num_m = gl.cdiv(LQ, BLOCK_M)
        args = (q_desc, do_desc, k_desc, v_desc, lse_desc, delta_desc, dk_desc, dv_desc)
        args = args + (q_bufs, do_bufs, lse_bufs, delta_bufs, k_smem, v_smem, kv_bar, ready, empty, go)
        args = args + (frame, j0, bh, num_m, NUM_FRAMES, R_KV, SCALE, SCALE_LOG2E)
        gl.warp_specialize(
            [
                (_dkdv_consumer_partition, (args, 0, BLOCK_M, BLOCK_N, HEAD_DIM)),
                (_dkdv_consumer_partition, (args, 1, BLOCK_M, BLOCK_N, HEAD_DIM)),
                (_dkdv_load_partition, (args, 0, BLOCK_M, BLOCK_N, HEAD_DIM)),
            ],
            [4, 1],
            [240, 24],
        )

    # ------------------------------------------------------------------------------------------------ dQ
    @gluon.jit
    def _dq_load_partition(
        args,
        WG: gl.constexpr,
        P: gl.constexpr,
        TILES: gl.constexpr,
        BLOCK_M: gl.constexpr,
        BLOCK_N: gl.constexpr,
        HEAD_DIM: gl.constexpr,
    ):
        """The producer warp: this CTA's q and dO rows once, then every (kept frame, key tile) K and V."""
        (q_desc, do_desc, k_desc, v_desc, dq_desc, q_smem, do_smem, k_bufs, v_bufs, rows_bar, ready, empty) = args[:12]
        (go, start_m, num_tiles, r_kv) = args[12:16]
        mbarrier.expect(rows_bar, 2 * (q_desc.block_type.nbytes + do_desc.block_type.nbytes))
        for i in gl.static_range(2):
            tma.async_copy_global_to_shared(q_desc, [start_m + i * 64, 0], rows_bar, q_smem.index(i))
            tma.async_copy_global_to_shared(do_desc, [start_m + i * 64, 0], rows_bar, do_smem.index(i))
        load_kept_tiles(k_desc, v_desc, k_bufs, v_bufs, ready, empty, num_tiles, r_kv, TILES, BLOCK_N)

    @gluon.jit
    def _dq_step(
        t, q, do, s, dp, dq, lse2, delta, k_bufs, v_bufs, ready, empty, go, c,
        WG: gl.constexpr, MASKED: gl.constexpr, P: gl.constexpr, BLOCK_N: gl.constexpr, HEAD_DIM: gl.constexpr,
        a_layout: gl.constexpr, cols: gl.constexpr,
    ):  # fmt: skip
        """Key tile ``t``: ``S``, ``dP``, one wait; ``P``, ``dS``; ``dQ += dS K``, one wait. ``MASKED``: a frame's
        last tile, whose columns past the frame's end get ``P = 0`` (selected: ``exp2(-lse2)`` may overflow, and
        ``inf * 0`` from the zero-filled K row would be NaN)."""
        STAGES: gl.constexpr = k_bufs.type.shape[0]
        stage = t % STAGES
        mbarrier.wait(ready.index(stage), (t // STAGES) & 1)
        k_t = k_bufs.index(stage).reshape([BLOCK_N, HEAD_DIM])
        v_t = v_bufs.index(stage).reshape([BLOCK_N, HEAD_DIM])
        s = warpgroup_mma(q, k_t.permute((1, 0)), s, use_acc=False, is_async=True)
        dp = warpgroup_mma(do, v_t.permute((1, 0)), dp, use_acc=False, is_async=True)
        s, dp = warpgroup_mma_wait(0, deps=(s, dp))
        if WG == 0:
            mbarrier.arrive(go, count=1, pred=t == 0)  # the other consumer starts under these exponentials
        p = gl.exp2(s * c - lse2[:, None])
        if MASKED:
            j0: gl.constexpr = (P // BLOCK_N) * BLOCK_N
            p = gl.where((j0 + gl.arange(0, BLOCK_N, layout=cols) < P)[None, :], p, 0.0)
        ds = p * (dp - delta[:, None])
        dq = warpgroup_mma(gl.convert_layout(ds.to(q.dtype), a_layout), k_t, dq, is_async=True)
        dq = warpgroup_mma_wait(0, deps=(dq,))
        mbarrier.arrive(empty.index(stage), count=1)
        return s, dp, dq

    @gluon.jit
    def _dq_consumer_partition(
        args,
        WG: gl.constexpr,
        P: gl.constexpr,
        TILES: gl.constexpr,
        BLOCK_M: gl.constexpr,
        BLOCK_N: gl.constexpr,
        HEAD_DIM: gl.constexpr,
    ):
        """Warpgroup ``WG``: dQ of the 64 query rows ``start_m + 64 WG + [0, 64)`` over every kept key tile."""
        (q_desc, do_desc, k_desc, v_desc, dq_desc, q_smem, do_smem, k_bufs, v_bufs, rows_bar, ready, empty) = args[:12]
        (go, start_m, num_tiles, r_kv, lse2_base, delta_base, lq, scale, c) = args[12:]
        s_layout: gl.constexpr = gl.NVMMADistributedLayout(
            version=[3, 0], warps_per_cta=[4, 1], instr_shape=[16, BLOCK_N, 16]
        )
        o_layout: gl.constexpr = gl.NVMMADistributedLayout(
            version=[3, 0], warps_per_cta=[4, 1], instr_shape=[16, HEAD_DIM, 16]
        )
        a_layout: gl.constexpr = gl.DotOperandLayout(operand_index=0, parent=o_layout, k_width=2)
        cols: gl.constexpr = gl.SliceLayout(0, s_layout)
        rows_l: gl.constexpr = gl.SliceLayout(1, s_layout)
        offs_m = start_m + WG * 64 + gl.arange(0, 64, layout=rows_l)
        # Padded statistics (zeros past Lq): unmasked loads; a row past Lq has q = dO = 0 and adds 0.
        lse2 = gl.load(lse2_base + offs_m)
        delta = gl.load(delta_base + offs_m)
        mbarrier.wait(rows_bar, 0)
        q = q_smem.index(WG)
        do = do_smem.index(WG)
        s = gl.zeros([64, BLOCK_N], gl.float32, s_layout)
        dp = gl.zeros([64, BLOCK_N], gl.float32, s_layout)
        dq = gl.zeros([64, HEAD_DIM], gl.float32, o_layout)
        if WG == 1:
            mbarrier.wait(go, 0)
        HAS_TAIL: gl.constexpr = (P % BLOCK_N) != 0
        FULL: gl.constexpr = P // BLOCK_N
        num_frames = num_tiles // TILES
        # Frames, then their tiles: the masked last tile is a step of its own (no branch inside a loop body).
        for f in range(num_frames):
            for j in range(FULL):
                s, dp, dq = _dq_step(
                    f * TILES + j, q, do, s, dp, dq, lse2, delta, k_bufs, v_bufs, ready, empty, go, c,
                    WG, False, P, BLOCK_N, HEAD_DIM, a_layout, cols,
                )  # fmt: skip
            if HAS_TAIL:
                s, dp, dq = _dq_step(
                    f * TILES + FULL, q, do, s, dp, dq, lse2, delta, k_bufs, v_bufs, ready, empty, go, c,
                    WG, True, P, BLOCK_N, HEAD_DIM, a_layout, cols,
                )  # fmt: skip
        out = q_smem.index(WG)  # q is read for the last time above
        out.store((dq * scale).to(q_smem.dtype))
        fence_async_shared()
        # The descriptor's row count is Lq: TMA drops the rows of a partial last tile past it.
        tma.async_copy_shared_to_global(dq_desc, [start_m + WG * 64, 0], out)
        tma.store_wait(0)

    @gluon.jit(do_not_specialize=["LQ", "NUM_FRAMES", "R_KV", "STATS_STRIDE"])
    def _dq_ws_kernel(
        Q,
        K,
        V,
        DOut,
        LSE2,
        Delta,
        DQ,
        stride_qb: gl.int64,
        stride_qh,
        stride_qm,
        stride_kb: gl.int64,
        stride_kh,
        stride_kn,
        stride_vb: gl.int64,
        stride_vh,
        stride_vn,
        stride_dob: gl.int64,
        stride_doh,
        stride_dom,
        stride_dqb: gl.int64,
        stride_dqh,
        stride_dqm,
        H,
        LQ,
        STATS_STRIDE,
        NUM_FRAMES,
        R_KV,
        SCALE,
        SCALE_LOG2E,
        P: gl.constexpr,
        HEAD_DIM: gl.constexpr,
        BLOCK_M: gl.constexpr,
        BLOCK_N: gl.constexpr,
        STAGES: gl.constexpr,
    ):
        gl.static_assert(BLOCK_M == 128, "two consumer warpgroups of 64 query rows")
        pid_m = gl.program_id(0)
        bh = gl.program_id(1)
        b = (bh // H).to(gl.int64)
        h = (bh % H).to(gl.int64)
        start_m = pid_m * BLOCK_M
        dtype: gl.constexpr = Q.dtype.element_ty
        rows_layout: gl.constexpr = gl.NVMMASharedLayout.get_default_for([64, HEAD_DIM], dtype)
        kv_layout: gl.constexpr = gl.NVMMASharedLayout.get_default_for([1, BLOCK_N, HEAD_DIM], dtype)
        q_desc = rows_desc(Q + b * stride_qb + h * stride_qh, stride_qm, LQ, HEAD_DIM, rows_layout)
        do_desc = rows_desc(DOut + b * stride_dob + h * stride_doh, stride_dom, LQ, HEAD_DIM, rows_layout)
        dq_desc = rows_desc(DQ + b * stride_dqb + h * stride_dqh, stride_dqm, LQ, HEAD_DIM, rows_layout)
        k_desc = frames_desc(K + b * stride_kb + h * stride_kh, stride_kn, NUM_FRAMES, P, HEAD_DIM, BLOCK_N, kv_layout)
        v_desc = frames_desc(V + b * stride_vb + h * stride_vh, stride_vn, NUM_FRAMES, P, HEAD_DIM, BLOCK_N, kv_layout)
        q_smem = gl.allocate_shared_memory(dtype, [2, 64, HEAD_DIM], rows_layout)
        do_smem = gl.allocate_shared_memory(dtype, [2, 64, HEAD_DIM], rows_layout)
        k_bufs = gl.allocate_shared_memory(dtype, [STAGES, 1, BLOCK_N, HEAD_DIM], kv_layout)
        v_bufs = gl.allocate_shared_memory(dtype, [STAGES, 1, BLOCK_N, HEAD_DIM], kv_layout)
        rows_bar = gl.allocate_shared_memory(gl.int64, [1], mbarrier.MBarrierLayout())
        go = gl.allocate_shared_memory(gl.int64, [1], mbarrier.MBarrierLayout())
        ready = gl.allocate_shared_memory(gl.int64, [STAGES, 1], mbarrier.MBarrierLayout())
        empty = gl.allocate_shared_memory(gl.int64, [STAGES, 1], mbarrier.MBarrierLayout())
        mbarrier.init(rows_bar, count=1)
        mbarrier.init(go, count=1)
        for i in gl.static_range(STAGES):
            mbarrier.init(ready.index(i), count=1)
            mbarrier.init(empty.index(i), count=2)  # one arrival per consumer warpgroup
        TILES: gl.constexpr = (P + BLOCK_N - 1) // BLOCK_N
        num_tiles = gl.cdiv(NUM_FRAMES, R_KV) * TILES
        stats = bh.to(gl.int64) * STATS_STRIDE
        args = (q_desc, do_desc, k_desc, v_desc, dq_desc, q_smem, do_smem, k_bufs, v_bufs, rows_bar, ready, empty)
        args = args + (go, start_m, num_tiles, R_KV, LSE2 + stats, Delta + stats, LQ, SCALE, SCALE_LOG2E)
        gl.warp_specialize(
            [
                (_dq_consumer_partition, (args, 0, P, TILES, BLOCK_M, BLOCK_N, HEAD_DIM)),
                (_dq_consumer_partition, (args, 1, P, TILES, BLOCK_M, BLOCK_N, HEAD_DIM)),
                (_dq_load_partition, (args, 0, P, TILES, BLOCK_M, BLOCK_N, HEAD_DIM)),
            ],
            [4, 1],
            [240, 24],
        )


def dkdv_ws(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    dout: torch.Tensor,
    lse2: torch.Tensor,
    delta: torch.Tensor,
    dk: torch.Tensor,
    dv: torch.Tensor,
    *,
    num_frames: int,
    r_kv: int,
    scale: float,
    scale_log2e: float,
) -> None:
    """Launch the kernel into ``dk``, ``dv`` (inputs checked by the caller: 16-bit, D = 64, TMA-aligned).

    q, dout: (B, H, Lq, 64); k, v, dk, dv: (B, H, N, 64), dv with dk's strides; lse2, delta: (B*H, Lq_pad) fp32.
    """
    if not GLUON_AVAILABLE:
        raise RuntimeError(f"the warp-specialized dK/dV kernel needs Gluon (Triton >= 3.5), not {triton.__version__}")
    B, H, Lq, D = q.shape
    if Lq == 0:
        # No query tile: a consumer would wait forever for the other's first one (and TMA takes no empty box).
        raise ValueError("the warp-specialized backward needs at least one query row, got Lq = 0")
    cfg = dkdv_ws_config()
    P = k.shape[2] // num_frames
    num_kept = (num_frames + r_kv - 1) // r_kv
    grid = (num_kept * triton.cdiv(P, cfg["BLOCK_N"]), B * H)
    ensure_tma_allocator()  # the descriptors are built on the device
    with on_device(q):
        _dkdv_ws_kernel[grid](
            q, k, v, dout, lse2, delta, dk, dv,
            *q.stride()[:3], *k.stride()[:3], *v.stride()[:3], *dout.stride()[:3], *dk.stride()[:3],
            H, Lq, lse2.shape[1], num_frames, r_kv, float(scale), float(scale_log2e),
            P=P, HEAD_DIM=D, BLOCK_M=cfg["BLOCK_M"], BLOCK_N=cfg["BLOCK_N"], STAGES=cfg["STAGES"],
            num_warps=cfg["num_warps"], maxnreg=cfg["maxnreg"],
        )  # fmt: skip


def dq_ws_config() -> dict:
    """128 query rows per CTA (two consumer warpgroups of 64), 128-key tiles, three K/V buffers of 32 KiB."""
    return {"BLOCK_M": 128, "BLOCK_N": 128, "STAGES": 3, "num_warps": 4, "maxnreg": 168}


def dq_ws(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    dout: torch.Tensor,
    lse2: torch.Tensor,
    delta: torch.Tensor,
    dq: torch.Tensor,
    *,
    num_frames: int,
    r_kv: int,
    scale: float,
    scale_log2e: float,
) -> None:
    """Launch the dQ kernel into ``dq`` (inputs checked by the caller, as for :func:`dkdv_ws`)."""
    if not GLUON_AVAILABLE:
        raise RuntimeError(f"the warp-specialized dQ kernel needs Gluon (Triton >= 3.5), not {triton.__version__}")
    B, H, Lq, D = q.shape
    if Lq == 0:
        # No query tile: a consumer would wait forever for the other's first one (and TMA takes no empty box).
        raise ValueError("the warp-specialized backward needs at least one query row, got Lq = 0")
    cfg = dq_ws_config()
    P = k.shape[2] // num_frames
    ensure_tma_allocator()  # the descriptors are built on the device
    with on_device(q):
        _dq_ws_kernel[(triton.cdiv(Lq, cfg["BLOCK_M"]), B * H)](
            q, k, v, dout, lse2, delta, dq,
            *q.stride()[:3], *k.stride()[:3], *v.stride()[:3], *dout.stride()[:3], *dq.stride()[:3],
            H, Lq, lse2.shape[1], num_frames, r_kv, float(scale), float(scale_log2e),
            P=P, HEAD_DIM=D, BLOCK_M=cfg["BLOCK_M"], BLOCK_N=cfg["BLOCK_N"], STAGES=cfg["STAGES"],
            num_warps=cfg["num_warps"], maxnreg=cfg["maxnreg"],
        )  # fmt: skip
