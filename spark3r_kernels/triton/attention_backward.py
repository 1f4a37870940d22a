"""Backward of frame-stride attention in Triton, FlashAttention-2 style (docs/spec.md, sections 2 and 3).

Forward: ``O = softmax(scale * Q K_kept^T) V_kept`` with ``K_kept``/``V_kept`` the rows of the frames
``f % r_kv == 0`` of the full ``K``, ``V``. With ``P_ij = exp(scale * q_i.k_j - lse_i)`` (``lse`` saved by
the forward) and ``delta_i = rowsum(dO_i * O_i)``::

    dV_kept = P^T dO        dS = P * (dO V_kept^T - delta)        dQ = scale * dS K_kept
    dK_kept = scale * dS^T Q

Two kernels, none with atomics (bitwise reproducible):

- ``_bwd_preprocess``: ``delta = rowsum(dO * O)`` and ``lse * log2(e)`` in fp32, one program per (query tile,
  b*H + h), into rows padded to a multiple of 128 with zeros past ``Lq``: the dK/dV loop reads them for every
  query tile, and unmasked, aligned loads there take a third fewer instructions per tile than masked ones.
- ``_bwd``, launched once per gradient with a compile-time switch: the dK/dV side runs one program per (kept
  K/V tile, b*H + h); the K/V tile stays in registers while the program walks every query tile, recomputing
  ``P`` from ``lse``. It writes the kept frames' rows of the full-size ``dK``/``dV`` and zeros into the same
  in-frame rows of the ``r_kv - 1`` pruned frames that follow its frame, so the gradients are written exactly
  once (no memset pass, no gathered copy of K/V or of their gradients). The dQ side runs one program per
  (query tile, b*H + h) walking the kept (frame, tile) pairs in one flat loop, as the forward does.

The row log-sum-exp ``lse`` comes from the forward kernel (``return_lse=True``).

The kept rows are read in place as in the forward: kept frame ``i`` starts at physical row ``i * r_kv * P``;
a frame's last tile may run past ``P`` into the next (pruned) frame, whose rows may hold anything (NaN
included). Those rows are masked out of the K/V loads (so ``0 * NaN`` never enters a dot); in dQ their
probabilities are selected to 0 with ``tl.where`` (never by adding ``-inf``), in dK/dV they only reach their
own rows, which are never stored. The logit scale is applied in
fp32 to the fp32 scores (``qk * scale*log2(e) - lse*log2(e)``, then ``exp2``); ``dS`` and ``P`` are rounded to
the input dtype for their dots, as in FlashAttention; every accumulator is fp32; every row offset is int64.
"""

from __future__ import annotations

import os

import torch
import triton
import triton.language as tl

from . import _gluon, _interpreter
from . import attention_backward_ws as _ws
from .attention import (
    _LOG2E,
    KERNELS,
    MAX_BATCH_HEADS,
    SUPPORTED_HEAD_DIMS,
    _batch_head,
    _ensure_allocator,
    _last_dim_contiguous,
    _load_kv_tile,
    _on_device,
    _tma_available,
    _tma_ok,
    choose_warp_specialized,
    hopper_gluon_unsupported,
    resolve_kernel,
)
from .attention import dot_precision as _dot_precision

__all__ = ["KERNELS", "backward_candidates", "backward_tiles", "frame_stride_attention_backward"]

# Overrides ``kernel="auto"`` for every call (read per call), as SPARK3R_ATTENTION_KERNEL does for the forward.
KERNEL_VARIABLE = "SPARK3R_BACKWARD_KERNEL"
# Whether ``kernel="auto"`` runs the warp-specialized Gluon kernels (dK/dV and dQ) where they can run.
WARP_SPECIALIZED_BY_DEFAULT = False


# ----------------------------------------------------------------------------- kernels
@triton.jit
def _rows(base, offs_m, stride_m, offs_d, LQ, MASKED: tl.constexpr = True):
    """The (BLOCK_M, D) tile of rows ``offs_m`` of one head's (Lq, D) matrix; with ``MASKED`` rows at or past
    ``LQ`` read as 0 (without, every row must be below ``LQ``)."""
    ptrs = base + offs_m.to(tl.int64)[:, None] * stride_m + offs_d[None, :]
    if MASKED:
        return tl.load(ptrs, mask=(offs_m < LQ)[:, None], other=0.0)
    return tl.load(ptrs)


@triton.jit
def _row_stats(lse2_base, delta_base, offs_m):
    """``lse * log2(e)`` and ``delta`` of the query rows ``offs_m``, unmasked: the preprocess wrote both for every
    row of the padded stride, zeros past ``Lq``."""
    return tl.load(lse2_base + offs_m), tl.load(delta_base + offs_m)


@triton.jit
def _query_tile(
    q_base, do_base, lse2_base, delta_base, stride_qm, stride_dom, offs_m, offs_d, LQ, MASKED: tl.constexpr
):
    """``q``, ``dO``, ``lse * log2(e)`` and ``delta`` of the query rows ``offs_m`` (zeros past ``LQ``)."""
    q = _rows(q_base, offs_m, stride_qm, offs_d, LQ, MASKED)
    do = _rows(do_base, offs_m, stride_dom, offs_d, LQ, MASKED)
    lse2, delta = _row_stats(lse2_base, delta_base, offs_m)
    return q, do, lse2, delta


@triton.jit
def _dkdv_step(
    k,
    v,
    dk,
    dv,
    q_base,
    do_base,
    q_desc,
    do_desc,
    lse2_base,
    delta_base,
    stride_qm,
    stride_dom,
    m0,
    offs_d,
    LQ,
    SCALE_LOG2E,
    BLOCK_M: tl.constexpr,
    DOT_PRECISION: tl.constexpr,
    DP_FIRST: tl.constexpr,
    TMA_Q: tl.constexpr,
    MASKED: tl.constexpr,
):
    """``dk``, ``dv`` after the query rows ``[m0, m0 + BLOCK_M)``: without ``MASKED`` they all lie below ``LQ``."""
    offs_m = m0 + tl.arange(0, BLOCK_M)
    if TMA_Q:
        q = q_desc.load([m0, 0])
        do = do_desc.load([m0, 0])
        lse2, delta = _row_stats(lse2_base, delta_base, offs_m)
    else:
        q, do, lse2, delta = _query_tile(
            q_base, do_base, lse2_base, delta_base, stride_qm, stride_dom, offs_m, offs_d, LQ, MASKED
        )
    # Transposed scores (BLOCK_N, BLOCK_M): the K/V tile is the dot's M side, the query tile its N side.
    qk_t = tl.dot(k, tl.trans(q), input_precision=DOT_PRECISION)
    if DP_FIRST:
        # Issued before the exponentials need the tensor cores' result: its async wgmma runs under them.
        dp_t = tl.dot(v, tl.trans(do), input_precision=DOT_PRECISION)
    # No select is needed here: a K/V row past the frame's end was loaded as zeros and only ever reaches its own
    # row of dK/dV (every dot keeps rows apart), which is never stored; a query row past Lq has q = dO = 0 and
    # lse = delta = 0, so it adds exactly 0 to every row.
    p_t = tl.math.exp2(qk_t * SCALE_LOG2E - lse2[None, :])
    dv = tl.dot(p_t.to(do.dtype), do, dv, input_precision=DOT_PRECISION)
    if not DP_FIRST:
        dp_t = tl.dot(v, tl.trans(do), input_precision=DOT_PRECISION)
    ds_t = p_t * (dp_t - delta[None, :])
    dk = tl.dot(ds_t.to(q.dtype), q, dk, input_precision=DOT_PRECISION)
    return dk, dv


@triton.jit
def _bwd_preprocess(
    Out,
    DOut,
    LSE,
    Delta,
    LSE2,
    stride_ob,
    stride_oh,
    stride_om,
    stride_dob,
    stride_doh,
    stride_dom,
    H,
    LQ,
    STATS_STRIDE,
    HEAD_DIM: tl.constexpr,
    BLOCK_M: tl.constexpr,
):
    """``delta = rowsum(dO * O)`` and ``lse * log2(e)`` of every row of the padded stride (zeros past ``LQ``)."""
    bh, b, h = _batch_head(H)
    offs_m = tl.program_id(0) * BLOCK_M + tl.arange(0, BLOCK_M)
    offs_d = tl.arange(0, HEAD_DIM)
    o = _rows(Out + b * stride_ob + h * stride_oh, offs_m, stride_om, offs_d, LQ)
    do = _rows(DOut + b * stride_dob + h * stride_doh, offs_m, stride_dom, offs_d, LQ)
    delta = tl.sum(o.to(tl.float32) * do.to(tl.float32), axis=1)
    lse2 = tl.load(LSE + bh.to(tl.int64) * LQ + offs_m, mask=offs_m < LQ, other=0.0) * 1.4426950408889634
    stats = bh.to(tl.int64) * STATS_STRIDE + offs_m
    tl.store(Delta + stats, delta, mask=offs_m < STATS_STRIDE)
    tl.store(LSE2 + stats, lse2, mask=offs_m < STATS_STRIDE)


@triton.jit
def _bwd(
    Q,
    K,
    V,
    DOut,
    LSE2,
    Delta,
    DQ,
    DK,
    DV,
    stride_qb,
    stride_qh,
    stride_qm,
    stride_kb,
    stride_kh,
    stride_kn,
    stride_vb,
    stride_vh,
    stride_vn,
    stride_dob,
    stride_doh,
    stride_dom,
    stride_dqb,
    stride_dqh,
    stride_dqm,
    stride_dkb,  # dK and dV share their strides
    stride_dkh,
    stride_dkn,
    H,
    LQ,
    STATS_STRIDE,
    NUM_FRAMES,
    R_KV,
    SCALE,
    SCALE_LOG2E,
    P: tl.constexpr,
    HEAD_DIM: tl.constexpr,
    BLOCK_M: tl.constexpr,
    BLOCK_N: tl.constexpr,
    DOT_PRECISION: tl.constexpr,
    DKDV: tl.constexpr,
    DP_FIRST: tl.constexpr = False,
    TMA_Q: tl.constexpr = False,
):
    """``DKDV``: the dK/dV program of one (kept K/V tile, b*H + h); else the dQ program of one (query tile,
    b*H + h). One kernel with a compile-time switch: each launch compiles only its side. ``DP_FIRST`` (dK/dV
    side): issue ``dO V^T`` right after the scores, so that it runs under the exponentials (one more fp32 tile
    live). ``TMA_Q`` (dK/dV side): the streamed q/dO tiles through tensor descriptors (the launcher sets it only
    for 16-byte aligned strides)."""
    TILES: tl.constexpr = (P + BLOCK_N - 1) // BLOCK_N
    pid = tl.program_id(0)
    bh, b, h = _batch_head(H)
    offs_n = tl.arange(0, BLOCK_N)
    offs_d = tl.arange(0, HEAD_DIM)
    q_base = Q + b * stride_qb + h * stride_qh
    k_base = K + b * stride_kb + h * stride_kh
    v_base = V + b * stride_vb + h * stride_vh
    do_base = DOut + b * stride_dob + h * stride_doh
    # Padded rows (a multiple of every BLOCK_M): the row statistics load unmasked, and 16-byte aligned.
    lse2_base = LSE2 + bh.to(tl.int64) * STATS_STRIDE
    delta_base = Delta + bh.to(tl.int64) * STATS_STRIDE
    if DKDV:
        f = pid // TILES  # index among the kept frames
        j0 = (pid - f * TILES) * BLOCK_N  # first in-frame row of the tile
        frame = f.to(tl.int64) * R_KV  # physical frame
        kv_mask = ((j0 + offs_n) < P)[:, None]
        k = _load_kv_tile(None, k_base, stride_kn, frame, j0, offs_n, offs_d, P, False)
        v = _load_kv_tile(None, v_base, stride_vn, frame, j0, offs_n, offs_d, P, False)
        dk = tl.zeros([BLOCK_N, HEAD_DIM], dtype=tl.float32)
        dv = tl.zeros([BLOCK_N, HEAD_DIM], dtype=tl.float32)
        q_desc = None
        do_desc = None
        if TMA_Q:
            # Tensor descriptors for the streamed q/dO tiles: TMA zero-fills rows past Lq, no address registers.
            q_desc = tl.make_tensor_descriptor(q_base, [LQ, HEAD_DIM], [stride_qm, 1], [BLOCK_M, HEAD_DIM])
            do_desc = tl.make_tensor_descriptor(do_base, [LQ, HEAD_DIM], [stride_dom, 1], [BLOCK_M, HEAD_DIM])
        # The full query tiles without masks (a row mask costs a compare and a predicate per load and thread), the
        # partial last one after them with its mask: a third fewer instructions per tile on sm_90.
        full = LQ // BLOCK_M
        for mt in tl.range(0, full):
            dk, dv = _dkdv_step(
                k, v, dk, dv, q_base, do_base, q_desc, do_desc, lse2_base, delta_base, stride_qm, stride_dom,
                mt * BLOCK_M, offs_d, LQ, SCALE_LOG2E, BLOCK_M, DOT_PRECISION, DP_FIRST, TMA_Q, False,
            )  # fmt: skip
        if full * BLOCK_M < LQ:
            dk, dv = _dkdv_step(
                k, v, dk, dv, q_base, do_base, q_desc, do_desc, lse2_base, delta_base, stride_qm, stride_dom,
                full * BLOCK_M, offs_d, LQ, SCALE_LOG2E, BLOCK_M, DOT_PRECISION, DP_FIRST, TMA_Q, True,
            )  # fmt: skip
        dk = dk * SCALE
        dk_base = DK + b * stride_dkb + h * stride_dkh
        dv_base = DV + b * stride_dkb + h * stride_dkh
        rows_n = (frame * P + j0 + offs_n).to(tl.int64)[:, None]
        tl.store(dk_base + rows_n * stride_dkn + offs_d[None, :], dk.to(DK.dtype.element_ty), mask=kv_mask)
        tl.store(dv_base + rows_n * stride_dkn + offs_d[None, :], dv.to(DV.dtype.element_ty), mask=kv_mask)
        # The pruned frames frame+1 .. frame+r_kv-1 (those < S) get zeros at the same in-frame rows: every pruned
        # row of the gradients is covered exactly once, by the program of its preceding kept frame's tile.
        zero = tl.zeros([BLOCK_N, HEAD_DIM], dtype=DK.dtype.element_ty)
        for g in tl.range(1, R_KV):
            z_rows = ((frame + g) * P + j0 + offs_n).to(tl.int64)[:, None]
            z_mask = kv_mask & (frame + g < NUM_FRAMES)
            tl.store(dk_base + z_rows * stride_dkn + offs_d[None, :], zero, mask=z_mask)
            tl.store(dv_base + z_rows * stride_dkn + offs_d[None, :], zero.to(DV.dtype.element_ty), mask=z_mask)
    else:
        offs_m = pid * BLOCK_M + tl.arange(0, BLOCK_M)
        q, do, lse2, delta = _query_tile(
            q_base, do_base, lse2_base, delta_base, stride_qm, stride_dom, offs_m, offs_d, LQ, True
        )
        dq = tl.zeros([BLOCK_M, HEAD_DIM], dtype=tl.float32)
        for t in tl.range(0, tl.cdiv(NUM_FRAMES, R_KV) * TILES):
            f = t // TILES
            j0 = (t - f * TILES) * BLOCK_N
            # Rows past the frame's end belong to a pruned frame: never loaded (0 * NaN would reach dQ).
            k = _load_kv_tile(None, k_base, stride_kn, f * R_KV, j0, offs_n, offs_d, P, False)
            v = _load_kv_tile(None, v_base, stride_vn, f * R_KV, j0, offs_n, offs_d, P, False)
            qk = tl.dot(q, tl.trans(k), input_precision=DOT_PRECISION)
            p = tl.math.exp2(qk * SCALE_LOG2E - lse2[:, None])
            # Only each frame's last tile has columns past the frame's end: a uniform branch skips the select on
            # the others. Those columns must be selected out, not left to the zero K row: exp2(-lse) can overflow
            # to inf when every score is very negative, and inf * 0 is NaN.
            if j0 + BLOCK_N > P:
                p = tl.where(((j0 + offs_n) < P)[None, :], p, 0.0)
            dp = tl.dot(do, tl.trans(v), input_precision=DOT_PRECISION)
            ds = p * (dp - delta[:, None])
            dq = tl.dot(ds.to(k.dtype), k, dq, input_precision=DOT_PRECISION)
        dq = dq * SCALE
        dq_ptrs = DQ + b * stride_dqb + h * stride_dqh + offs_m.to(tl.int64)[:, None] * stride_dqm + offs_d[None, :]
        tl.store(dq_ptrs, dq.to(DQ.dtype.element_ty), mask=(offs_m < LQ)[:, None])


# ----------------------------------------------------------------------------- tiles
# The row statistics' padded length is a multiple of this, which every tile's BLOCK_M divides.
STATS_ALIGN = 128


def _t(block_m: int, block_n: int, warps: int, stages: int, maxnreg: int | None = None) -> dict[str, int]:
    tile = {"BLOCK_M": block_m, "BLOCK_N": block_n, "num_warps": warps, "num_stages": stages}
    return tile if maxnreg is None else {**tile, "maxnreg": maxnreg}


# Candidates per (kernel, head dim) for fp16/bf16, each compiled for sm_90 (P = 1374) with wgmma dots and,
# unless its comment says otherwise, without register spills; the first is the default (what runs below the
# autotuning threshold). The dK/dV program keeps two fp32 (BLOCK_N, D) accumulators and its K/V tile for the
# whole query loop: BLOCK_N = 128 K/V rows (twice the FLOPs per byte of q/dO streamed from L2 of a 64-row tile)
# over 64 query rows needs 8 warps (~210 registers, one program per SM); 64 K/V rows with 4 warps (~190
# registers) run two programs per SM, which at D = 64 measured fastest (H100, S = 200: 156 ms against 176-227
# ms for the 128-row tiles). The dQ program keeps one accumulator and q/dO: 128 query rows over 64-row K/V
# tiles fits 128 registers with 8 warps.
_HALF_CANDIDATES = {
    "dkdv": {
        32: [_t(64, 128, 8, 2), _t(128, 128, 8, 2), _t(64, 64, 4, 3)],
        # 64x64 within 168 registers: three programs per SM (12 warps) for 48 bytes of spills a thread.
        64: [_t(64, 64, 4, 3), _t(32, 64, 4, 3), _t(64, 128, 8, 3), _t(64, 128, 8, 2), _t(64, 64, 4, 3, maxnreg=168)],
        128: [_t(32, 128, 8, 2), _t(64, 64, 8, 2)],
    },
    "dq": {
        32: [_t(128, 64, 8, 2), _t(128, 128, 8, 2), _t(128, 64, 4, 3)],
        64: [_t(128, 64, 8, 2), _t(128, 32, 4, 3), _t(64, 64, 4, 3), _t(128, 128, 8, 2)],
        128: [_t(128, 32, 8, 2), _t(128, 64, 8, 2), _t(64, 64, 4, 2), _t(64, 32, 4, 3)],
    },
}
# fp32 inputs run 3xTF32 dots, whose split operands take about three times the registers: narrower tiles.
# At D = 128 every fp32 tile tried spills a little (as in the forward); these spill least.
_FP32_TILES = {
    "dkdv": {32: _t(32, 64, 8, 2), 64: _t(32, 64, 8, 2), 128: _t(32, 64, 8, 2)},
    "dq": {32: _t(64, 32, 4, 2), 64: _t(64, 32, 4, 2), 128: _t(64, 32, 8, 1)},
}
# The interpreter runs one program at a time in NumPy: small tiles, the same loop structure.
_INTERPRETER_TILES = {"dkdv": _t(16, 16, 4, 1), "dq": _t(16, 16, 4, 1), "pre": {"BLOCK_M": 16, "num_warps": 4}}


def backward_tiles(head_dim: int, dtype: torch.dtype, interpreter: bool | None = None) -> dict[str, dict[str, int]]:
    """Default tile sizes of the three backward kernels for a head dim and dtype.

    Returns ``{"dkdv": {...}, "dq": {...}, "pre": {...}}``, each with ``BLOCK_M`` (query rows), ``BLOCK_N``
    (K/V rows, absent for "pre"), ``num_warps`` and ``num_stages``. ``interpreter=None`` reads
    ``TRITON_INTERPRET``.
    """
    if interpreter is None:
        interpreter = _interpreter.interpreting()
    if interpreter:
        return {k: dict(v) for k, v in _INTERPRETER_TILES.items()}
    pre = {"BLOCK_M": 128 if head_dim <= 64 else 64, "num_warps": 4}
    if dtype == torch.float32:
        return {"dkdv": dict(_FP32_TILES["dkdv"][head_dim]), "dq": dict(_FP32_TILES["dq"][head_dim]), "pre": pre}
    return {
        "dkdv": dict(_HALF_CANDIDATES["dkdv"][head_dim][0]),
        "dq": dict(_HALF_CANDIDATES["dq"][head_dim][0]),
        "pre": pre,
    }


def backward_candidates(head_dim: int) -> dict[str, list[dict[str, int]]]:
    """The fp16/bf16 tile candidates the autotuner times (``{"dkdv": [...], "dq": [...]}``), default first."""
    return {kind: [dict(c) for c in _HALF_CANDIDATES[kind][head_dim]] for kind in ("dkdv", "dq")}


# Below this many scores (B*H*Lq*Lkv, as in the forward) the default tiles run: tuning would cost more than it
# could save. Above it, the first call per (P, D, dtype) times the candidates; the winner is cached on disk.
_TUNE_MIN_SCORES = 1 << 30
_TUNED: dict = {}


def _tuned(kind: str, head_dim: int):
    """The autotuned kernel of ``kind`` ("dkdv" or "dq") over the fp16/bf16 candidates of ``head_dim``."""
    key = (kind, head_dim)
    if key not in _TUNED:
        configs = []
        for candidate in _HALF_CANDIDATES[kind][head_dim]:
            meta, launch = _launch_opts(candidate)  # every constexpr a candidate names, not only the tile
            configs.append(triton.Config(meta, **launch))
        # Both sides overwrite every element they own on each run: repeated timed runs are harmless.
        key_names = ["P", "HEAD_DIM", "DOT_PRECISION", "DKDV"]
        _TUNED[key] = triton.autotune(configs=configs, key=key_names, cache_results=True)(_bwd)
    return _TUNED[key]


# ----------------------------------------------------------------------------- launchers
def _launch_opts(cfg: dict) -> tuple[dict, dict]:
    cfg = dict(cfg)
    launch = {"num_warps": cfg.pop("num_warps", 4), "num_stages": cfg.pop("num_stages", 2)}
    maxnreg = cfg.pop("maxnreg", None)
    if maxnreg is not None:
        launch["maxnreg"] = maxnreg
    return cfg, launch


def _row_statistics(
    out: torch.Tensor,
    dout: torch.Tensor,
    lse: torch.Tensor,
    tile: dict,
    delta: torch.Tensor | None = None,
    lse2: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``delta = rowsum(dO * O)`` and ``lse * log2(e)`` as (B*H, Lq_pad) float32, ``Lq_pad`` = Lq rounded up to
    :data:`STATS_ALIGN`, zeros in the padding: the backward reads them without row masks. ``out``, ``dout``:
    (B, H, Lq, D) with ``stride(-1) == 1``; ``lse``: (B, H, Lq) contiguous; ``delta``/``lse2``: buffers to fill
    (every element is written)."""
    B, H, Lq, D = out.shape
    shape = (B * H, triton.cdiv(Lq, STATS_ALIGN) * STATS_ALIGN)
    delta = torch.empty(shape, dtype=torch.float32, device=out.device) if delta is None else delta
    lse2 = torch.empty_like(delta) if lse2 is None else lse2
    assert delta.shape == lse2.shape == shape and delta.is_contiguous() and lse2.is_contiguous()
    cfg, launch = _launch_opts(tile)
    _bwd_preprocess[(triton.cdiv(shape[1], cfg["BLOCK_M"]), B * H)](
        out, dout, lse, delta, lse2, *out.stride()[:3], *dout.stride()[:3], H, Lq, shape[1], HEAD_DIM=D,
        **cfg, **launch,
    )  # fmt: skip
    return delta, lse2


def frame_stride_attention_backward(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    out: torch.Tensor,
    dout: torch.Tensor,
    lse: torch.Tensor,
    *,
    num_frames: int,
    r_kv: int,
    scale: float,
    dq: torch.Tensor | None = None,
    dk: torch.Tensor | None = None,
    dv: torch.Tensor | None = None,
    compute_dq: bool = True,
    compute_dkdv: bool = True,
    kernel: str = "auto",
    _config: dict | None = None,
) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]:
    """Gradients of ``out = softmax(scale * q k_kept^T) v_kept`` with respect to ``q`` and the full ``k``, ``v``.

    Parameters
    ----------
    q : (B, H, Lq, D) tensor
        The forward's queries (e.g. merged queries), any strides.
    k, v : (B, H, N, D) tensors
        The forward's full keys and values, ``N = num_frames * P``, any strides (packed qkv views included);
        a copy is made only when ``stride(-1) != 1``.
    out : (B, H, Lq, D) tensor
        The forward's output.
    dout : (B, H, Lq, D) tensor
        Gradient of the loss with respect to ``out``, any strides.
    lse : (B, H, Lq) float32 tensor
        Natural-log log-sum-exp of the scaled scores of each row (saved by the forward).
    num_frames, r_kv : int
        As in the forward: frames ``f % r_kv == 0`` are kept.
    scale : float
        The forward's logit scale.
    dq, dk, dv : tensors, optional
        Outputs to write (q's dtype; dq (B, H, Lq, D), dk/dv (B, H, N, D); ``stride(-1) == 1``, dv with dk's
        strides); every element is written (pruned frames' rows get zeros).
    compute_dq, compute_dkdv : bool
        Skip a kernel whose gradients are not needed (its outputs are then returned as ``None``).
    kernel : {"auto", "triton", "warp_specialized"}
        ``"warp_specialized"``: the Gluon dK/dV and dQ kernels of :mod:`.attention_backward_ws` (Hopper,
        bf16/fp16, D = 64, 16-byte aligned rows; a ``ValueError`` says why not otherwise). ``"auto"``: the
        Triton kernels, or the Gluon ones where ``WARP_SPECIALIZED_BY_DEFAULT`` is set; the environment
        variable ``SPARK3R_BACKWARD_KERNEL`` replaces ``"auto"`` (inputs the Gluon kernels cannot run take the
        Triton ones).
    _config : dict, optional
        Tile override ``{"dkdv": {...}, "dq": {...}, "pre": {...}}`` (benchmarks), see :func:`backward_tiles`.

    Returns
    -------
    (dq, dk, dv) in q's dtype; ``dk``/``dv`` are zero on the rows of pruned frames. Deterministic (no atomics).
    """
    kernel = resolve_kernel(kernel, KERNEL_VARIABLE)
    B, H, Lq, D = q.shape
    N = k.shape[2]
    P = N // num_frames
    # Validated by the public API; the kernel's own limits only.
    assert D in SUPPORTED_HEAD_DIMS and B * H <= MAX_BATCH_HEADS and N > 0 and N % num_frames == 0, (q.shape, k.shape)

    def _out(t: torch.Tensor | None, shape: tuple[int, ...], name: str, like: torch.Tensor | None = None):
        if t is None:
            strides = torch.empty(shape, device="meta").stride() if like is None else like.stride()
            return torch.empty_strided(shape, strides, dtype=q.dtype, device=q.device)
        strides_ok = t.stride(-1) == 1 if like is None else t.stride() == like.stride()
        if t.shape != shape or t.dtype != q.dtype or t.device != q.device or not strides_ok:
            need = "stride(-1) == 1" if like is None else f"dk's strides {like.stride()}"
            raise ValueError(
                f"{name} must be a {shape} tensor of q's dtype {q.dtype} on {q.device} with {need}, got "
                f"{tuple(t.shape)} {t.dtype} on {t.device}, strides {t.stride()}"
            )
        return t

    for name, t in (("k", k), ("v", v), ("out", out), ("dout", dout)):
        if t.dtype != q.dtype:
            # One dtype for every operand: the kernels' tiles and shared buffers are all in q's.
            raise ValueError(f"{name} must have q's dtype {q.dtype}, got {t.dtype}")
    dq = _out(dq, (B, H, Lq, D), "dq") if compute_dq else None
    dk = _out(dk, (B, H, N, D), "dk") if compute_dkdv else None
    dv = _out(dv, (B, H, N, D), "dv", like=dk) if compute_dkdv else None
    if B * H == 0:
        return dq, dk, dv
    if Lq == 0:
        # No query: every gradient of k and v is zero (a softmax over no rows contributes nothing).
        if dk is not None:
            dk.zero_()
            dv.zero_()
        return dq, dk, dv

    q, k, v = _last_dim_contiguous(q), _last_dim_contiguous(k), _last_dim_contiguous(v)
    out, dout = _last_dim_contiguous(out), _last_dim_contiguous(dout)
    lse = lse.contiguous()
    tiles = backward_tiles(D, q.dtype) if _config is None else _config
    num_kept = (num_frames + r_kv - 1) // r_kv
    scale = float(scale)
    tune = (
        _config is None
        and not _interpreter.interpreting()
        and q.dtype != torch.float32
        and B * H * Lq * num_kept * P >= _TUNE_MIN_SCORES
        and os.environ.get("SPARK3R_TRITON_AUTOTUNE") != "0"
    )

    grads = [t for t in (dq, dk, dv) if t is not None]
    ws = _runs_warp_specialized(kernel, q, k, v, dout, *grads, config=_config)
    if q.is_cuda:
        _ensure_allocator()  # the tensor-descriptor loads' scratch
    with _on_device(q):
        delta, lse2 = _row_statistics(out, dout, lse, tiles["pre"])
        stats_stride = delta.shape[1]
        ws_kw = dict(num_frames=num_frames, r_kv=r_kv, scale=scale, scale_log2e=scale * _LOG2E)
        ran_ws = set()  # the passes the Gluon kernels computed; a compile failure leaves the rest to Triton's
        for kind in ("dkdv",) * (ws and compute_dkdv) + ("dq",) * (ws and compute_dq):
            try:
                if kind == "dkdv":
                    _ws.dkdv_ws(q, k, v, dout, lse2, delta, dk, dv, **ws_kw)
                else:
                    _ws.dq_ws(q, k, v, dout, lse2, delta, dq, **ws_kw)
            except Exception as exc:
                if kernel == "warp_specialized" or not _gluon.fall_back("backward", exc):
                    raise
                break
            ran_ws.add(kind)
        # A gradient not computed gets a stand-in pointer (its side of the kernel never touches it).
        args = (q, k, v, dout, lse2, delta, q if dq is None else dq, k if dk is None else dk, v if dv is None else dv)
        args += (*q.stride()[:3], *k.stride()[:3], *v.stride()[:3], *dout.stride()[:3])
        args += (*(q if dq is None else dq).stride()[:3], *(k if dk is None else dk).stride()[:3])
        args += (H, Lq, stats_stride, num_frames, r_kv, scale, scale * _LOG2E)
        for kind in ("dkdv",) * (compute_dkdv and "dkdv" not in ran_ws) + ("dq",) * (compute_dq and "dq" not in ran_ws):
            common = {"P": P, "HEAD_DIM": D, "DOT_PRECISION": _dot_precision(q.dtype), "DKDV": kind == "dkdv"}

            def grid(meta: dict, dkdv: bool = kind == "dkdv") -> tuple[int, int]:
                # dK/dV: one program per kept K/V tile; dQ: one per query tile
                return num_kept * triton.cdiv(P, meta["BLOCK_N"]) if dkdv else triton.cdiv(Lq, meta["BLOCK_M"]), B * H

            if tune:
                _tuned(kind, D)[grid](*args, **common)
            else:
                cfg, launch = _launch_opts(tiles[kind])
                if cfg.get("TMA_Q") and not (_tma_available(q.device) and _tma_ok(q, dout)):
                    cfg["TMA_Q"] = False  # unaligned q/dO strides: pointer loads
                _bwd[grid(cfg)](*args, **common, **cfg, **launch)
    return dq, dk, dv


def _warp_specialized_unsupported(q: torch.Tensor, *tensors: torch.Tensor, config: dict | None) -> str | None:
    """Why the warp-specialized kernels cannot run these inputs (None: they can); ``tensors``: k, v, dout and
    the gradients to write."""
    why_not = hopper_gluon_unsupported(q)
    if why_not is not None:
        return why_not
    if q.shape[-1] not in _ws.SUPPORTED_HEAD_DIMS:
        return f"it runs head dims {_ws.SUPPORTED_HEAD_DIMS}, got D={q.shape[-1]}"
    if not _tma_ok(q, *tensors):
        return "its loads and stores are TMA boxes: q, k, v, dout, dk, dv need 16-byte aligned bases and strides"
    if config is not None:
        return "_config= names tiles of the Triton kernels"
    return None


def _runs_warp_specialized(kernel: str, q: torch.Tensor, *tensors: torch.Tensor | None, config: dict | None) -> bool:
    why_not = None if kernel == "triton" else _warp_specialized_unsupported(q, *tensors, config=config)
    return choose_warp_specialized(kernel, why_not, WARP_SPECIALIZED_BY_DEFAULT, family="backward")
