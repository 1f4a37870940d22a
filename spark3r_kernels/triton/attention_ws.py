"""Warp-specialized frame-stride attention for Hopper (sm_90), written in Gluon.

Same contract and numerics as :func:`spark3r_kernels.triton.attention.frame_stride_attention`, which calls it
(``kernel="auto"`` or ``"warp_specialized"``); see there for the arguments. Gluon is Triton's dialect with
explicit layouts, shared-memory buffers, barriers and partitions: it compiles with Triton's compiler but has
no CPU interpreter, so on the CPU this kernel is checked by compiling it for sm_90 (``tests/aot.py``) and its
parity runs in the GPU suite.

Why a second kernel (the schedule FlashAttention-3 uses, which Triton's automatic pipelining does not reach):

- At D = 64 the softmax's exp2 (one MUFU op per score, 16 per clock per SM) and its instruction slots cost as
  much as the tensor work. They only hide under MMAs that are already in flight.
- One producer warp issues the TMA loads of the kept frames' K/V tiles into a ring of ``STAGES`` buffers
  (an mbarrier "ready" and "empty" per buffer). The consumers never compute an address or wait on a load they
  issued themselves; the producer keeps ``STAGES - 2`` tiles ahead.
- Two consumer warpgroups each own 64 query rows of the 128-row tile and run without any barrier between
  them, so the warp schedulers interleave one's softmax with the other's MMAs.
- Inside a warpgroup, the scores GEMM of tile ``t + 1`` is issued before the softmax of tile ``t`` and runs
  under it; then the P·V GEMM of tile ``t``; one wait for both ends the step. That order is the one ptxas
  keeps pipelined: it drains every wgmma group before the first exp2 of scores that a wait has just released
  (so issuing P·V of ``t - 1`` before the softmax of ``t`` overlaps nothing), and it serializes every wgmma of
  the kernel when one is in flight at a loop's back edge or when a loop body branches between steps. So a
  frame's full tiles form a loop of their own and its masked last tile a separate step. P stays in registers
  as the A operand of the P·V wgmma.
- One CTA of 12 warps per SM at 168 registers per thread: ptxas compiles the whole kernel, consumers
  included, under that launch cap (the consumers' ``setmaxnreg`` to 240 only moves the producer's unused
  registers), and the consumers' code fits it without spills.
- K/V tiles come through ``(S, P, D)`` tensor descriptors (one per (batch, head)): a box never crosses a
  frame's end and TMA zero-fills the rows past it, so no value of a pruned frame reaches an output; the
  scores of those rows are selected to ``-inf`` on each frame's last tile only.
- Numerics as in the Triton kernel: fp32 scores, ``exp2(s * c - m)`` with ``c = scale * log2(e)`` (one FMA
  per score), fp32 running max and sum, P rounded to the input dtype for the P·V dot. A negative ``c`` takes
  the row max of ``s * c`` as ``min(s) * c`` (exact), so q is never touched.
"""

from __future__ import annotations

import torch
import triton

from ._gluon import GLUON_AVAILABLE, fence_async_shared, gl, gluon, mbarrier, tma, warpgroup_mma, warpgroup_mma_wait
from ._launch import ensure_tma_allocator, on_device

__all__ = [
    "GLUON_AVAILABLE",
    "SUPPORTED_HEAD_DIMS",
    "for_frame_size",
    "frame_stride_attention_ws",
    "row_strides",
    "ws_config",
]

SUPPORTED_HEAD_DIMS = (64, 128)
ROWS_PER_WARPGROUP = 64  # wgmma's M per warpgroup


def ws_config(head_dim: int) -> dict:
    """Tiles of the warp-specialized kernel: ``BLOCK_N`` keys per tile, ``STAGES`` K/V buffers, 128 query rows.

    D = 64: 128-key tiles, four buffers (32 KiB each, 160 KiB of shared memory with q and the output staging);
    a step holds its tile and the next one, so the producer runs up to two tiles ahead.
    D = 128: 64-key tiles keep a step's accumulators (this and the next tile's scores, 32 registers each, and
    the 64-register output) and three 32 KiB buffers within one CTA per SM.

    Schedule options, off until timed on a GPU: ``UNROLL`` (1 or 2) steps per loop iteration; with 2 the loops
    move no score registers (see :func:`_full_steps`). ``FMA_EVERY`` (0, 8 or 16): one score exponential in that
    many on the FMA pipe (:data:`EXP2_ON_FMA_PTX`), which balances the MUFU unit against the instruction slots
    once the moves are gone (per consumer thread and tile at D = 64: 58 MUFU ops and ~470 instructions).
    """
    if head_dim not in SUPPORTED_HEAD_DIMS:
        raise ValueError(f"the warp-specialized kernel runs head dims {SUPPORTED_HEAD_DIMS}, got D={head_dim}")
    if head_dim <= 64:
        tiles = {"BLOCK_M": 128, "BLOCK_N": 128, "STAGES": 4}
    else:
        tiles = {"BLOCK_M": 128, "BLOCK_N": 64, "STAGES": 3}
    return {**tiles, "num_warps": 4, "maxnreg": 168, "UNROLL": 1, "FMA_EVERY": 0}


# 2**x on the FMA pipe for x <= 0 (FlashAttention-4's way to unload the MUFU unit, whose 16 exp2 per clock per SM
# are the softmax's bottleneck at D = 64 once the loops issue nothing else): x = j + f with j = round(x) (adding
# 1.5 * 2**23 rounds in one add and leaves j in the sum's low mantissa bits), a degree-3 polynomial for 2**f on
# [-0.5, 0.5] (relative error 7.5e-5, below the fp16/bf16 rounding P gets for the P.V dot), and j added to the
# exponent bits. Clamping x at -125 keeps the exponent from wrapping: -inf (a masked score) gives 2**-125, which
# no fp32 row sum (its maximum contributes 1) can see, and which multiplies the zero rows TMA fills past a frame.
# A NaN (a NaN in a kept K row) is passed through as the input itself, as ex2 does: the clamp (max.f32 drops a
# NaN operand) and the exponent arithmetic would turn it into a finite value and hide it from the output.
# Operands: ``%(x)s`` the input, ``%(y)s`` the result.
EXP2_ON_FMA_PTX = """{
.reg .b32 x, t, j, f;
.reg .pred n;
setp.nan.f32 n, %(x)s, %(x)s;
max.f32 x, %(x)s, 0fC2FA0000;
add.rn.f32 t, x, 0f4B400000;
sub.rn.f32 j, t, 0f4B400000;
sub.rn.f32 f, x, j;
fma.rn.f32 j, f, 0f3D61FBB0, 0f3E786F0F;
fma.rn.f32 j, j, f, 0f3F31798D;
fma.rn.f32 j, j, f, 0f3F7FFB49;
shl.b32 t, t, 23;
add.s32 j, j, t;
selp.b32 %(y)s, %(x)s, j, n;
}"""


def exp2_group_ptx(group: int) -> tuple[str, str]:
    """``(asm, constraints)`` of ``inline_asm_elementwise`` over ``group`` fp32 values of a thread: the first
    ``group - 1`` through ``ex2.approx.ftz`` (what ``gl.exp2`` compiles to), the last through
    :data:`EXP2_ON_FMA_PTX`. Operands ``$0 .. $(group-1)`` are the results, the next ``group`` the inputs."""
    lines = [f"ex2.approx.ftz.f32 ${i}, ${group + i};" for i in range(group - 1)]
    lines.append(EXP2_ON_FMA_PTX % {"x": f"${2 * group - 1}", "y": f"${group - 1}"})
    return "\n".join(lines), ",".join(["=r"] * group + ["r"] * group)


if GLUON_AVAILABLE:
    _EXP2_PTX_8, _EXP2_CONSTRAINTS_8 = (gl.constexpr(x) for x in exp2_group_ptx(8))
    _EXP2_PTX_16, _EXP2_CONSTRAINTS_16 = (gl.constexpr(x) for x in exp2_group_ptx(16))

    @gluon.jit
    def _load_partition(
        args,
        WG: gl.constexpr,
        P: gl.constexpr,
        TILES: gl.constexpr,
        BLOCK_M: gl.constexpr,
        BLOCK_N: gl.constexpr,
        HEAD_DIM: gl.constexpr,
        NEG_SCALE: gl.constexpr,
        RETURN_LSE: gl.constexpr,
        UNROLL: gl.constexpr,
        FMA_EVERY: gl.constexpr,
    ):
        """The producer warp: q's row blocks once, then every (kept frame, key tile) pair into the ring."""
        (q_desc, k_desc, v_desc, o_desc, q_smem, k_bufs, v_bufs, o_smem, q_bar, ready, empty) = args[:11]
        (start_m, num_tiles, r_kv) = args[11:14]
        mbarrier.expect(q_bar, (BLOCK_M // 64) * q_desc.block_type.nbytes)
        for i in gl.static_range(BLOCK_M // 64):
            tma.async_copy_global_to_shared(q_desc, [start_m + i * 64, 0], q_bar, q_smem.index(i))
        load_kept_tiles(k_desc, v_desc, k_bufs, v_bufs, ready, empty, num_tiles, r_kv, TILES, BLOCK_N)

    @gluon.jit
    def load_kept_tiles(
        k_desc, v_desc, k_bufs, v_bufs, ready, empty, num_tiles, r_kv, TILES: gl.constexpr, BLOCK_N: gl.constexpr
    ):
        """Every (kept frame, key tile) pair's K and V into the ring of ``STAGES`` buffers, in order: the
        producer's loop of this kernel and of the backward's dQ kernel."""
        STAGES: gl.constexpr = k_bufs.type.shape[0]
        for t in range(num_tiles):
            stage = t % STAGES
            # A buffer's "empty" barrier starts in the completed phase: the first pass waits on nothing.
            mbarrier.wait(empty.index(stage), ((t // STAGES) & 1) ^ 1)
            f = t // TILES
            j0 = (t - f * TILES) * BLOCK_N
            bar = ready.index(stage)
            mbarrier.expect(bar, k_desc.block_type.nbytes + v_desc.block_type.nbytes)
            tma.async_copy_global_to_shared(k_desc, [f * r_kv, j0, 0], bar, k_bufs.index(stage))
            tma.async_copy_global_to_shared(v_desc, [f * r_kv, j0, 0], bar, v_bufs.index(stage))

    @gluon.jit
    def rows_desc(base, stride_m, rows, HEAD_DIM: gl.constexpr, layout: gl.constexpr):
        """One head's (rows, D) matrix in 64-row boxes (a consumer warpgroup's rows)."""
        return tma.make_tensor_descriptor(base, [rows, HEAD_DIM], [stride_m, 1], [64, HEAD_DIM], layout)

    @gluon.jit
    def frames_desc(
        base, stride_n, num_frames, P: gl.constexpr, HEAD_DIM: gl.constexpr, BOX: gl.constexpr, layout: gl.constexpr
    ):
        """One head's (S, P, D) view of an (N, D) matrix in (1, BOX, D) boxes: a box never crosses a frame's end;
        loads zero-fill past it, stores clip there."""
        return tma.make_tensor_descriptor(
            base, [num_frames, P, HEAD_DIM], [P * stride_n, stride_n, 1], [1, BOX, HEAD_DIM], layout
        )

    @gluon.jit
    def _scaled_row_max(s, c, NEG_SCALE: gl.constexpr):
        if NEG_SCALE:
            return gl.min(s, 1) * c
        else:
            return gl.max(s, 1) * c

    @gluon.jit
    def _tail_masked(s, P: gl.constexpr, BLOCK_N: gl.constexpr, cols: gl.constexpr, NEG_SCALE: gl.constexpr):
        """A frame's last tile: the columns past the frame's end (TMA's zero rows) get the score whose scaled
        value ``s * c`` is -inf: -inf, or +inf when ``c < 0`` (whose row max is ``min(s) * c``, which a -inf
        score would make +inf, and every probability of the row NaN)."""
        j0: gl.constexpr = (P // BLOCK_N) * BLOCK_N
        in_frame = (j0 + gl.arange(0, BLOCK_N, layout=cols) < P)[None, :]
        if NEG_SCALE:
            return gl.where(in_frame, s, float("inf"))
        else:
            return gl.where(in_frame, s, float("-inf"))

    @gluon.jit
    def _exp2_scores(x, FMA_EVERY: gl.constexpr):
        """``exp2`` of a score tile (``x <= 0`` or -inf): with ``FMA_EVERY = g``, one value in ``g`` on the FMA pipe
        (:data:`EXP2_ON_FMA_PTX`), the others on the MUFU unit as ``gl.exp2`` does."""
        if FMA_EVERY == 0:
            return gl.exp2(x)
        elif FMA_EVERY == 8:
            return gl.inline_asm_elementwise(_EXP2_PTX_8, _EXP2_CONSTRAINTS_8, [x], gl.float32, True, 8)
        else:
            gl.static_assert(FMA_EVERY == 16, "FMA_EVERY is 0, 8 or 16")
            return gl.inline_asm_elementwise(_EXP2_PTX_16, _EXP2_CONSTRAINTS_16, [x], gl.float32, True, 16)

    @gluon.jit
    def _next_scores(t, q, s, k_bufs, ready, BLOCK_N: gl.constexpr, HEAD_DIM: gl.constexpr):
        """The scores GEMM of tile ``t + 1``, issued asynchronously once its K is in."""
        STAGES: gl.constexpr = k_bufs.type.shape[0]
        nxt = (t + 1) % STAGES
        mbarrier.wait(ready.index(nxt), ((t + 1) // STAGES) & 1)
        k_next = k_bufs.index(nxt).reshape([BLOCK_N, HEAD_DIM]).permute((1, 0))
        # Fresh (zeroed) registers: handing it the last tile's dead scores instead (loop-carried) keeps a third
        # score tile live across the loop's back edge, and ptxas then spills at D = 64 and serializes every
        # wgmma (C7511).
        return warpgroup_mma(q, k_next, gl.zeros_like(s), use_acc=False, is_async=True)

    @gluon.jit
    def _softmax_step(
        t,
        q,
        s,
        m_i,
        l_i,
        acc,
        k_bufs,
        v_bufs,
        ready,
        empty,
        c,
        MASKED: gl.constexpr,
        HAS_NEXT: gl.constexpr,
        LATE: gl.constexpr,
        FMA_EVERY: gl.constexpr,
        P: gl.constexpr,
        BLOCK_N: gl.constexpr,
        HEAD_DIM: gl.constexpr,
        NEG_SCALE: gl.constexpr,
        p_layout: gl.constexpr,
        cols: gl.constexpr,
        o_rows: gl.constexpr,
    ):
        """Key tile ``t``, whose scores ``s`` are in: the scores GEMM of tile ``t + 1`` is issued first and runs
        under this tile's softmax, then this tile's P·V GEMM; both are waited for before the step ends.

        Why this order: ptxas keeps a wgmma in flight under arithmetic that does not read its group's results
        (the exponentials of tile t under the scores GEMM of tile t + 1), but it drains every group before the
        first exp2 of scores that a wait just released, and it serializes all wgmmas when one is still in
        flight at a loop's back edge or a branch's join. So nothing is left in flight past the step."""
        STAGES: gl.constexpr = k_bufs.type.shape[0]
        if HAS_NEXT and not LATE:
            s_next = _next_scores(t, q, s, k_bufs, ready, BLOCK_N, HEAD_DIM)
        if MASKED:
            s = _tail_masked(s, P, BLOCK_N, cols, NEG_SCALE)
        m_new = gl.maximum(m_i, _scaled_row_max(s, c, NEG_SCALE))
        # Every tile has an in-frame column, so m_new is finite and exp2(m_i - m_new) never sees inf - inf.
        p = _exp2_scores(s * c - m_new[:, None], FMA_EVERY)
        alpha = gl.exp2(m_i - m_new)
        l_i = l_i * alpha + gl.sum(p, 1)
        acc = acc * gl.convert_layout(alpha, o_rows)[:, None]
        if HAS_NEXT and LATE:  # into the registers these scores leave, under this tile's P·V GEMM only
            s_next = _next_scores(t, q, s, k_bufs, ready, BLOCK_N, HEAD_DIM)
        stage = t % STAGES
        v_t = v_bufs.index(stage).reshape([BLOCK_N, HEAD_DIM])
        acc = warpgroup_mma(gl.convert_layout(p.to(q.dtype), p_layout), v_t, acc, is_async=True)
        if HAS_NEXT:
            acc, s = warpgroup_mma_wait(0, deps=(acc, s_next))
        else:
            acc = warpgroup_mma_wait(0, deps=(acc,))
        mbarrier.arrive(empty.index(stage), count=1)  # K and V of tile t are read: the producer may refill
        return s, m_new, l_i, acc

    @gluon.jit
    def _full_steps(
        t0,
        n: gl.constexpr,
        q,
        s,
        m_i,
        l_i,
        acc,
        k_bufs,
        v_bufs,
        ready,
        empty,
        c,
        UNROLL: gl.constexpr,
        FMA_EVERY: gl.constexpr,
        P: gl.constexpr,
        BLOCK_N: gl.constexpr,
        HEAD_DIM: gl.constexpr,
        NEG_SCALE: gl.constexpr,
        p_layout: gl.constexpr,
        cols: gl.constexpr,
        o_rows: gl.constexpr,
    ):
        """The steps of the full tiles ``t0 .. t0 + n - 1`` (each with a next tile): ``UNROLL`` per loop iteration.

        Why two: a step's next scores come out of the wgmma in other registers than the scores it consumes, so a
        loop of one step ends with a register move per score (64 of a consumer's ~470 instructions per tile at
        D = 64) to put the next scores where the loop carries them. Two steps per iteration alternate between the
        two score tiles and end where they began. The ``n % UNROLL`` last steps follow the loop."""
        for j in range(n // UNROLL):
            for u in gl.static_range(UNROLL):
                s, m_i, l_i, acc = _softmax_step(
                    t0 + j * UNROLL + u, q, s, m_i, l_i, acc, k_bufs, v_bufs, ready, empty, c,
                    False, True, False, FMA_EVERY, P, BLOCK_N, HEAD_DIM, NEG_SCALE, p_layout, cols, o_rows,
                )  # fmt: skip
        for u in gl.static_range(n % UNROLL):
            s, m_i, l_i, acc = _softmax_step(
                t0 + (n // UNROLL) * UNROLL + u, q, s, m_i, l_i, acc, k_bufs, v_bufs, ready, empty, c,
                False, True, False, FMA_EVERY, P, BLOCK_N, HEAD_DIM, NEG_SCALE, p_layout, cols, o_rows,
            )  # fmt: skip
        return s, m_i, l_i, acc

    @gluon.jit
    def _frame_steps(
        t0,
        q,
        s,
        m_i,
        l_i,
        acc,
        k_bufs,
        v_bufs,
        ready,
        empty,
        c,
        UNROLL: gl.constexpr,
        FMA_EVERY: gl.constexpr,
        P: gl.constexpr,
        BLOCK_N: gl.constexpr,
        HEAD_DIM: gl.constexpr,
        NEG_SCALE: gl.constexpr,
        p_layout: gl.constexpr,
        cols: gl.constexpr,
        o_rows: gl.constexpr,
    ):
        """Every tile of a frame that is not the last kept one (its tiles ``t0 ..``, each with a next tile).

        With two steps per loop iteration (see :func:`_full_steps`), a frame of an odd number of tiles would swap
        the roles of the two score tiles at every frame, and ptxas then moves them back inside the tile loop. So
        the frame's last step issues the next scores GEMM late (after its exponentials, into the registers they
        free): one step in ``TILES`` overlaps its softmax with the other warpgroup's work only."""
        FULL: gl.constexpr = P // BLOCK_N
        HAS_TAIL: gl.constexpr = P % BLOCK_N != 0
        LATE: gl.constexpr = UNROLL == 2 and (FULL + HAS_TAIL) % 2 == 1
        LOOPED: gl.constexpr = FULL - 1 if LATE and not HAS_TAIL else FULL
        s, m_i, l_i, acc = _full_steps(
            t0, LOOPED, q, s, m_i, l_i, acc, k_bufs, v_bufs, ready, empty, c,
            UNROLL, FMA_EVERY, P, BLOCK_N, HEAD_DIM, NEG_SCALE, p_layout, cols, o_rows,
        )  # fmt: skip
        if LOOPED < FULL:  # the frame's last full tile, late
            s, m_i, l_i, acc = _softmax_step(
                t0 + LOOPED, q, s, m_i, l_i, acc, k_bufs, v_bufs, ready, empty, c,
                False, True, True, FMA_EVERY, P, BLOCK_N, HEAD_DIM, NEG_SCALE, p_layout, cols, o_rows,
            )  # fmt: skip
        if HAS_TAIL:  # the frame's partial last tile
            s, m_i, l_i, acc = _softmax_step(
                t0 + FULL, q, s, m_i, l_i, acc, k_bufs, v_bufs, ready, empty, c,
                True, True, LATE, FMA_EVERY, P, BLOCK_N, HEAD_DIM, NEG_SCALE, p_layout, cols, o_rows,
            )  # fmt: skip
        return s, m_i, l_i, acc

    @gluon.jit
    def _consumer_partition(
        args,
        WG: gl.constexpr,
        P: gl.constexpr,
        TILES: gl.constexpr,
        BLOCK_M: gl.constexpr,
        BLOCK_N: gl.constexpr,
        HEAD_DIM: gl.constexpr,
        NEG_SCALE: gl.constexpr,
        RETURN_LSE: gl.constexpr,
        UNROLL: gl.constexpr,
        FMA_EVERY: gl.constexpr,
    ):
        """Warpgroup ``WG``: online softmax of its 64 query rows over every key tile, then its output rows."""
        (q_desc, k_desc, v_desc, o_desc, q_smem, k_bufs, v_bufs, o_smem, q_bar, ready, empty) = args[:11]
        (start_m, num_tiles, r_kv, c, lse_ptr, bh, lq) = args[11:]
        ROWS: gl.constexpr = 64
        s_layout: gl.constexpr = gl.NVMMADistributedLayout(
            version=[3, 0], warps_per_cta=[4, 1], instr_shape=[16, BLOCK_N, 16]
        )
        o_layout: gl.constexpr = gl.NVMMADistributedLayout(
            version=[3, 0], warps_per_cta=[4, 1], instr_shape=[16, HEAD_DIM, 16]
        )
        # P as the register A operand of the P·V wgmma: the scores' accumulator layout, so the conversion moves
        # no data (the tests check the compiled loop has no shared-memory traffic).
        p_layout: gl.constexpr = gl.DotOperandLayout(operand_index=0, parent=o_layout, k_width=2)
        cols: gl.constexpr = gl.SliceLayout(0, s_layout)
        o_rows: gl.constexpr = gl.SliceLayout(1, o_layout)
        dtype: gl.constexpr = q_smem.dtype
        q = q_smem.index(WG)

        # A frame's last tile is partial (masked) when P is not a multiple of BLOCK_N.
        HAS_TAIL: gl.constexpr = (P % BLOCK_N) != 0
        mbarrier.wait(q_bar, 0)
        mbarrier.wait(ready.index(0), 0)
        s = gl.zeros([ROWS, BLOCK_N], gl.float32, s_layout)
        s = warpgroup_mma(q, k_bufs.index(0).reshape([BLOCK_N, HEAD_DIM]).permute((1, 0)), s, use_acc=False)
        m_i = gl.full([ROWS], float("-inf"), gl.float32, gl.SliceLayout(1, s_layout))
        l_i = gl.zeros([ROWS], gl.float32, gl.SliceLayout(1, s_layout))
        acc = gl.zeros([ROWS, HEAD_DIM], gl.float32, o_layout)
        # Frames, then their tiles: a branch between steps inside one loop body makes ptxas serialize every
        # wgmma, while a loop of full tiles and a separate (constexpr-masked) last tile keep them pipelined.
        last_frame = num_tiles // TILES - 1
        for f in range(last_frame):  # every tile of these frames has a next one
            s, m_i, l_i, acc = _frame_steps(
                f * TILES, q, s, m_i, l_i, acc, k_bufs, v_bufs, ready, empty, c,
                UNROLL, FMA_EVERY, P, BLOCK_N, HEAD_DIM, NEG_SCALE, p_layout, cols, o_rows,
            )  # fmt: skip
        # The last kept frame: its last tile has no next one.
        t0 = last_frame * TILES
        s, m_i, l_i, acc = _full_steps(
            t0, TILES - 1, q, s, m_i, l_i, acc, k_bufs, v_bufs, ready, empty, c,
            UNROLL, FMA_EVERY, P, BLOCK_N, HEAD_DIM, NEG_SCALE, p_layout, cols, o_rows,
        )  # fmt: skip
        s, m_i, l_i, acc = _softmax_step(
            t0 + TILES - 1, q, s, m_i, l_i, acc, k_bufs, v_bufs, ready, empty, c,
            HAS_TAIL, False, False, FMA_EVERY, P, BLOCK_N, HEAD_DIM, NEG_SCALE, p_layout, cols, o_rows,
        )  # fmt: skip

        l_o = gl.convert_layout(l_i, o_rows)
        o_smem.index(WG).store((acc * (1.0 / l_o)[:, None]).to(dtype))
        fence_async_shared()
        # The descriptor's row count is Lq: TMA drops the rows of a partial last tile past it.
        tma.async_copy_shared_to_global(o_desc, [start_m + WG * ROWS, 0], o_smem.index(WG))
        if RETURN_LSE:
            # m_i + log2(l_i) is log2-sum-exp2 of s * c: times ln(2), the natural-log LSE.
            lse = (gl.convert_layout(m_i, o_rows) + gl.log2(l_o)) * 0.6931471805599453
            offs_m = start_m + WG * ROWS + gl.arange(0, ROWS, layout=o_rows)
            gl.store(lse_ptr + bh.to(gl.int64) * lq + offs_m, lse, mask=offs_m < lq)
        tma.store_wait(0)

    # Nothing that changes with the frame count is specialized on (as in the Triton kernel).
    @gluon.jit(do_not_specialize=["LQ", "S", "NUM_KEPT", "R_KV"])
    def _frame_stride_fwd_ws(
        Q,
        K,
        V,
        Out,
        Lse,
        stride_qb: gl.int64,
        stride_qh,
        stride_qm,
        stride_kb: gl.int64,
        stride_kh,
        stride_kn,
        stride_vb: gl.int64,
        stride_vh,
        stride_vn,
        stride_ob: gl.int64,
        stride_oh,
        stride_om,
        H,
        LQ,
        S,
        NUM_KEPT,
        R_KV,
        QK_SCALE,
        P: gl.constexpr,
        HEAD_DIM: gl.constexpr,
        BLOCK_M: gl.constexpr,
        BLOCK_N: gl.constexpr,
        STAGES: gl.constexpr,
        NEG_SCALE: gl.constexpr,
        RETURN_LSE: gl.constexpr,
        UNROLL: gl.constexpr,
        FMA_EVERY: gl.constexpr,
    ):
        gl.static_assert(BLOCK_M == 128, "two consumer warpgroups of 64 rows")
        pid_m = gl.program_id(0)
        bh = gl.program_id(1)
        b = (bh // H).to(gl.int64)
        h = (bh % H).to(gl.int64)
        dtype: gl.constexpr = Q.dtype.element_ty
        start_m = pid_m * BLOCK_M
        rows_layout: gl.constexpr = gl.NVMMASharedLayout.get_default_for([64, HEAD_DIM], dtype)
        kv_layout: gl.constexpr = gl.NVMMASharedLayout.get_default_for([1, BLOCK_N, HEAD_DIM], dtype)
        q_desc = rows_desc(Q + b * stride_qb + h * stride_qh, stride_qm, LQ, HEAD_DIM, rows_layout)
        o_desc = rows_desc(Out + b * stride_ob + h * stride_oh, stride_om, LQ, HEAD_DIM, rows_layout)
        # (S, P, D) views: a box never crosses a frame's end, TMA zero-fills the rows past it.
        k_desc = frames_desc(K + b * stride_kb + h * stride_kh, stride_kn, S, P, HEAD_DIM, BLOCK_N, kv_layout)
        v_desc = frames_desc(V + b * stride_vb + h * stride_vh, stride_vn, S, P, HEAD_DIM, BLOCK_N, kv_layout)
        q_smem = gl.allocate_shared_memory(dtype, [BLOCK_M // 64, 64, HEAD_DIM], rows_layout)
        o_smem = gl.allocate_shared_memory(dtype, [BLOCK_M // 64, 64, HEAD_DIM], rows_layout)
        k_bufs = gl.allocate_shared_memory(dtype, [STAGES, 1, BLOCK_N, HEAD_DIM], kv_layout)
        v_bufs = gl.allocate_shared_memory(dtype, [STAGES, 1, BLOCK_N, HEAD_DIM], kv_layout)
        q_bar = gl.allocate_shared_memory(gl.int64, [1], mbarrier.MBarrierLayout())
        ready = gl.allocate_shared_memory(gl.int64, [STAGES, 1], mbarrier.MBarrierLayout())
        empty = gl.allocate_shared_memory(gl.int64, [STAGES, 1], mbarrier.MBarrierLayout())
        mbarrier.init(q_bar, count=1)
        for i in gl.static_range(STAGES):
            mbarrier.init(ready.index(i), count=1)
            mbarrier.init(empty.index(i), count=BLOCK_M // 64)  # one arrival per consumer warpgroup
        TILES: gl.constexpr = (P + BLOCK_N - 1) // BLOCK_N
        num_tiles = NUM_KEPT * TILES
        args = (q_desc, k_desc, v_desc, o_desc, q_smem, k_bufs, v_bufs, o_smem, q_bar, ready, empty)
        args = args + (start_m, num_tiles, R_KV, QK_SCALE, Lse, bh, LQ)
        # Worker partitions share one signature; constexprs travel as separate arguments to stay constexpr.
        gl.warp_specialize(
            [
                (
                    _consumer_partition,
                    (args, 0, P, TILES, BLOCK_M, BLOCK_N, HEAD_DIM, NEG_SCALE, RETURN_LSE, UNROLL, FMA_EVERY),
                ),
                (
                    _consumer_partition,
                    (args, 1, P, TILES, BLOCK_M, BLOCK_N, HEAD_DIM, NEG_SCALE, RETURN_LSE, UNROLL, FMA_EVERY),
                ),
                (
                    _load_partition,
                    (args, 0, P, TILES, BLOCK_M, BLOCK_N, HEAD_DIM, NEG_SCALE, RETURN_LSE, UNROLL, FMA_EVERY),
                ),
            ],
            [4, 1],
            [240, 24],
        )


def for_frame_size(config: dict, P: int, head_dim: int) -> dict:
    """``config`` as it compiles for frames of ``P`` tokens. At D = 64 a frame of three full tiles (P from 384
    to 511) runs its tile loop once: the compiler flattens it, the frame loop's body holds four steps in a row,
    and with two steps per iteration ptxas spills inside it. Those sizes keep one step per iteration; the
    models' sizes (DA3's 973 and 1,370, VGGT's 1,041 and 1,374) do not need to."""
    config = {"UNROLL": 1, "FMA_EVERY": 0, **config}
    if head_dim <= 64 and P // config["BLOCK_N"] == 3:
        config["UNROLL"] = 1
    return config


def row_strides(*tensors: torch.Tensor) -> tuple[int, ...]:
    """The batch, head and row strides of each (B, H, N, D) tensor, in order: both kernels' stride arguments."""
    return tuple(st for t in tensors for st in t.stride()[:3])


def frame_stride_attention_ws(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    out: torch.Tensor,
    lse: torch.Tensor | None,
    *,
    num_frames: int,
    r_kv: int,
    qk_scale_log2: float,
    config: dict | None = None,
) -> None:
    """Launch the kernel into ``out`` (and ``lse``): inputs already checked by the caller.

    q: (B, H, Lq, D), k, v: (B, H, N, D), out: (B, H, Lq, D), all 16-byte aligned with unit last stride;
    ``qk_scale_log2`` is ``scale * log2(e)`` (nonzero).
    """
    if not GLUON_AVAILABLE:
        raise RuntimeError(
            f"the warp-specialized kernel needs Gluon (Triton >= 3.5), this is Triton {triton.__version__}"
        )
    B, H, Lq, D = q.shape
    P = k.shape[2] // num_frames
    cfg = for_frame_size(ws_config(D) if config is None else config, P, D)
    grid = (triton.cdiv(Lq, cfg["BLOCK_M"]), B * H)
    ensure_tma_allocator()  # the descriptors are built on the device
    with on_device(q):
        _frame_stride_fwd_ws[grid](
            q,
            k,
            v,
            out,
            out if lse is None else lse,  # not written without RETURN_LSE
            *row_strides(q, k, v, out),
            H,
            Lq,
            num_frames,
            (num_frames + r_kv - 1) // r_kv,
            r_kv,
            qk_scale_log2,
            P=P,
            HEAD_DIM=D,
            BLOCK_M=cfg["BLOCK_M"],
            BLOCK_N=cfg["BLOCK_N"],
            STAGES=cfg["STAGES"],
            NEG_SCALE=qk_scale_log2 < 0,
            RETURN_LSE=lse is not None,
            UNROLL=cfg["UNROLL"],
            FMA_EVERY=cfg["FMA_EVERY"],
            num_warps=cfg["num_warps"],
            maxnreg=cfg["maxnreg"],
        )
