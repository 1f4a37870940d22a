"""Backward of frame-stride attention in Triton, FlashAttention-2 style (docs/spec.md, sections 2 and 3).

Forward: ``O = softmax(scale * Q K_kept^T) V_kept`` with ``K_kept``/``V_kept`` the rows of the frames
``f % r_kv == 0`` of the full ``K``, ``V``. With ``P_ij = exp(scale * q_i.k_j - lse_i)`` (``lse`` saved by
the forward) and ``delta_i = rowsum(dO_i * O_i)``::

    dV_kept = P^T dO        dS = P * (dO V_kept^T - delta)        dQ = scale * dS K_kept
    dK_kept = scale * dS^T Q

Three kernels, none with atomics (bitwise reproducible):

- ``_bwd_preprocess``: ``delta = rowsum(dO * O)`` in fp32, one program per (query tile, b*H + h).
- ``_bwd_dkdv``: one program per (kept K/V tile, b*H + h); the K/V tile stays in registers while the
  program walks every query tile, recomputing ``P`` from ``lse``. It writes the kept frames' rows of the
  full-size ``dK``/``dV`` and zeros into the same in-frame rows of the ``r_kv - 1`` pruned frames that follow
  its frame, so the gradients are written exactly once (no memset pass, no gathered copy of K/V or of
  their gradients).
- ``_bwd_dq``: one program per (query tile, b*H + h) walking the kept (frame, tile) pairs in one flat loop.

The kept rows are read in place as in the forward: kept frame ``i`` starts at physical row ``i * r_kv * P``;
a frame's last tile may run past ``P`` into the next (pruned) frame, whose rows may hold anything (NaN
included). Those rows are masked out of the K/V loads (so ``0 * NaN`` never enters a dot); in dQ their
probabilities are selected to 0 with ``tl.where`` (never by adding ``-inf``), in dK/dV they only reach their
own rows, which are never stored. The logit scale is applied in
fp32 to the fp32 scores (``qk * scale*log2(e) - lse*log2(e)``, then ``exp2``); ``dS`` and ``P`` are rounded to
the input dtype for their dots, as in FlashAttention; every accumulator is fp32; every row offset is int64.
"""

from __future__ import annotations

import contextlib
import os

import torch
import triton
import triton.language as tl

__all__ = [
    "SUPPORTED_HEAD_DIMS",
    "backward_candidates",
    "backward_tiles",
    "frame_stride_attention_backward",
    "frame_stride_lse",
]

SUPPORTED_HEAD_DIMS = (32, 64, 128)
_LOG2E = 1.4426950408889634


def _interpreting() -> bool:
    return os.environ.get("TRITON_INTERPRET", "0") not in ("", "0")


# ----------------------------------------------------------------------------- kernels
@triton.jit
def _bwd_preprocess(
    Out,
    DOut,
    Delta,
    stride_ob,
    stride_oh,
    stride_om,
    stride_dob,
    stride_doh,
    stride_dom,
    H,
    LQ,
    HEAD_DIM: tl.constexpr,
    BLOCK_M: tl.constexpr,
):
    pid_m = tl.program_id(0)
    bh = tl.program_id(1)
    b = (bh // H).to(tl.int64)
    h = (bh % H).to(tl.int64)
    offs_m = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    offs_d = tl.arange(0, HEAD_DIM)
    m_ok = offs_m < LQ
    rows = offs_m.to(tl.int64)[:, None]
    o = tl.load(Out + b * stride_ob + h * stride_oh + rows * stride_om + offs_d[None, :], mask=m_ok[:, None])
    do = tl.load(DOut + b * stride_dob + h * stride_doh + rows * stride_dom + offs_d[None, :], mask=m_ok[:, None])
    delta = tl.sum(o.to(tl.float32) * do.to(tl.float32), axis=1)
    tl.store(Delta + bh.to(tl.int64) * LQ + offs_m, delta, mask=m_ok)


@triton.jit
def _bwd_dkdv(
    Q,
    K,
    V,
    DOut,
    LSE,
    Delta,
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
    stride_dkb,
    stride_dkh,
    stride_dkn,
    stride_dvb,
    stride_dvh,
    stride_dvn,
    H,
    LQ,
    NUM_FRAMES,
    R_KV,
    SCALE,
    SCALE_LOG2E,
    P: tl.constexpr,
    HEAD_DIM: tl.constexpr,
    BLOCK_M: tl.constexpr,
    BLOCK_N: tl.constexpr,
    DOT_PRECISION: tl.constexpr,
    M_TILES_STATIC: tl.constexpr = 0,
    R_KV_STATIC: tl.constexpr = 0,
):
    # *_STATIC > 0 only under the interpreter, which turns scalar arguments into 1-element arrays that
    # NumPy >= 2.3 refuses as a range() bound; on the GPU the bounds stay run-time values (one compile for
    # every Lq and r_kv). Written inline because the interpreter also rewrites assigned values.
    TILES: tl.constexpr = (P + BLOCK_N - 1) // BLOCK_N
    pid_t = tl.program_id(0)
    bh = tl.program_id(1)
    b = (bh // H).to(tl.int64)
    h = (bh % H).to(tl.int64)
    f = pid_t // TILES  # index among the kept frames
    j0 = (pid_t - f * TILES) * BLOCK_N  # first in-frame row of the tile
    frame = f.to(tl.int64) * R_KV  # physical frame

    offs_n = tl.arange(0, BLOCK_N)
    offs_d = tl.arange(0, HEAD_DIM)
    in_frame = (j0 + offs_n) < P
    rows_n = (frame * P + j0 + offs_n).to(tl.int64)[:, None]
    kv_mask = in_frame[:, None]
    k = tl.load(K + b * stride_kb + h * stride_kh + rows_n * stride_kn + offs_d[None, :], mask=kv_mask, other=0.0)
    v = tl.load(V + b * stride_vb + h * stride_vh + rows_n * stride_vn + offs_d[None, :], mask=kv_mask, other=0.0)

    q_base = Q + b * stride_qb + h * stride_qh
    do_base = DOut + b * stride_dob + h * stride_doh
    lse_base = LSE + bh.to(tl.int64) * LQ
    delta_base = Delta + bh.to(tl.int64) * LQ

    dk = tl.zeros([BLOCK_N, HEAD_DIM], dtype=tl.float32)
    dv = tl.zeros([BLOCK_N, HEAD_DIM], dtype=tl.float32)
    for mt in tl.range(0, M_TILES_STATIC if M_TILES_STATIC > 0 else tl.cdiv(LQ, BLOCK_M)):
        offs_m = mt * BLOCK_M + tl.arange(0, BLOCK_M)
        m_ok = offs_m < LQ
        rows_m = offs_m.to(tl.int64)[:, None]
        q = tl.load(q_base + rows_m * stride_qm + offs_d[None, :], mask=m_ok[:, None], other=0.0)
        do = tl.load(do_base + rows_m * stride_dom + offs_d[None, :], mask=m_ok[:, None], other=0.0)
        lse2 = tl.load(lse_base + offs_m, mask=m_ok, other=0.0) * 1.4426950408889634
        delta = tl.load(delta_base + offs_m, mask=m_ok, other=0.0)
        # Transposed scores (BLOCK_N, BLOCK_M): the K/V tile is the dot's M side, the query tile its N side.
        qk_t = tl.dot(k, tl.trans(q), input_precision=DOT_PRECISION)
        # No select is needed here: a K/V row past the frame's end was loaded as zeros and only ever reaches
        # its own row of dK/dV (every dot keeps rows apart), which is never stored; a query row past Lq has
        # q = dO = 0 and lse = delta = 0, so it adds exactly 0 to every row.
        p_t = tl.math.exp2(qk_t * SCALE_LOG2E - lse2[None, :])
        dv = tl.dot(p_t.to(do.dtype), do, dv, input_precision=DOT_PRECISION)
        dp_t = tl.dot(v, tl.trans(do), input_precision=DOT_PRECISION)
        ds_t = p_t * (dp_t - delta[None, :])
        dk = tl.dot(ds_t.to(q.dtype), q, dk, input_precision=DOT_PRECISION)
    dk = dk * SCALE

    dk_base = DK + b * stride_dkb + h * stride_dkh
    dv_base = DV + b * stride_dvb + h * stride_dvh
    tl.store(dk_base + rows_n * stride_dkn + offs_d[None, :], dk.to(DK.dtype.element_ty), mask=kv_mask)
    tl.store(dv_base + rows_n * stride_dvn + offs_d[None, :], dv.to(DV.dtype.element_ty), mask=kv_mask)
    # The pruned frames frame+1 .. frame+r_kv-1 (those < S) get zeros at the same in-frame rows: every pruned
    # row of the gradients is covered exactly once, by the program of its preceding kept frame's tile.
    zero = tl.zeros([BLOCK_N, HEAD_DIM], dtype=DK.dtype.element_ty)
    for g in tl.range(1, R_KV_STATIC if R_KV_STATIC > 0 else R_KV):
        z_rows = ((frame + g) * P + j0 + offs_n).to(tl.int64)[:, None]
        z_mask = kv_mask & (frame + g < NUM_FRAMES)
        tl.store(dk_base + z_rows * stride_dkn + offs_d[None, :], zero, mask=z_mask)
        tl.store(dv_base + z_rows * stride_dvn + offs_d[None, :], zero.to(DV.dtype.element_ty), mask=z_mask)


@triton.jit
def _bwd_dq(
    Q,
    K,
    V,
    DOut,
    LSE,
    Delta,
    DQ,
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
    H,
    LQ,
    NUM_KEPT,
    FRAME_STEP,
    SCALE,
    SCALE_LOG2E,
    P: tl.constexpr,
    HEAD_DIM: tl.constexpr,
    BLOCK_M: tl.constexpr,
    BLOCK_N: tl.constexpr,
    DOT_PRECISION: tl.constexpr,
    NUM_KEPT_STATIC: tl.constexpr = 0,
):
    TILES: tl.constexpr = (P + BLOCK_N - 1) // BLOCK_N
    TAIL: tl.constexpr = P % BLOCK_N != 0
    pid_m = tl.program_id(0)
    bh = tl.program_id(1)
    b = (bh // H).to(tl.int64)
    h = (bh % H).to(tl.int64)
    offs_m = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    offs_n = tl.arange(0, BLOCK_N)
    offs_d = tl.arange(0, HEAD_DIM)
    m_ok = offs_m < LQ
    rows_m = offs_m.to(tl.int64)[:, None]
    q = tl.load(Q + b * stride_qb + h * stride_qh + rows_m * stride_qm + offs_d[None, :], mask=m_ok[:, None], other=0.0)
    do = tl.load(
        DOut + b * stride_dob + h * stride_doh + rows_m * stride_dom + offs_d[None, :], mask=m_ok[:, None], other=0.0
    )
    lse2 = tl.load(LSE + bh.to(tl.int64) * LQ + offs_m, mask=m_ok, other=0.0) * 1.4426950408889634
    delta = tl.load(Delta + bh.to(tl.int64) * LQ + offs_m, mask=m_ok, other=0.0)
    k_base = K + b * stride_kb + h * stride_kh
    v_base = V + b * stride_vb + h * stride_vh

    dq = tl.zeros([BLOCK_M, HEAD_DIM], dtype=tl.float32)
    for t in tl.range(0, (NUM_KEPT_STATIC if NUM_KEPT_STATIC > 0 else NUM_KEPT) * TILES):
        f = t // TILES
        j0 = (t - f * TILES) * BLOCK_N
        rows_n = (f.to(tl.int64) * FRAME_STEP + j0 + offs_n)[:, None]
        in_frame = (j0 + offs_n) < P
        if TAIL:
            # Rows past the frame's end belong to a pruned frame: never loaded (0 * NaN would reach dQ).
            k = tl.load(k_base + rows_n * stride_kn + offs_d[None, :], mask=in_frame[:, None], other=0.0)
            v = tl.load(v_base + rows_n * stride_vn + offs_d[None, :], mask=in_frame[:, None], other=0.0)
        else:
            k = tl.load(k_base + rows_n * stride_kn + offs_d[None, :])
            v = tl.load(v_base + rows_n * stride_vn + offs_d[None, :])
        qk = tl.dot(q, tl.trans(k), input_precision=DOT_PRECISION)
        p = tl.math.exp2(qk * SCALE_LOG2E - lse2[:, None])
        if TAIL:  # noqa: SIM102 (a constexpr branch around a run-time one: only the taken side is compiled)
            # Only each frame's last tile has columns past the frame's end: a uniform branch skips the select
            # on the others. Those columns must be selected out, not left to the zero K row: exp2(-lse) can
            # overflow to inf when every score is very negative, and inf * 0 is NaN.
            if j0 + BLOCK_N > P:
                p = tl.where(in_frame[None, :], p, 0.0)
        dp = tl.dot(do, tl.trans(v), input_precision=DOT_PRECISION)
        ds = p * (dp - delta[:, None])
        dq = tl.dot(ds.to(k.dtype), k, dq, input_precision=DOT_PRECISION)
    dq = dq * SCALE
    tl.store(
        DQ + b * stride_dqb + h * stride_dqh + rows_m * stride_dqm + offs_d[None, :],
        dq.to(DQ.dtype.element_ty),
        mask=m_ok[:, None],
    )


@triton.jit
def _lse_fwd(
    Q,
    K,
    LSE,
    stride_qb,
    stride_qh,
    stride_qm,
    stride_kb,
    stride_kh,
    stride_kn,
    H,
    LQ,
    NUM_KEPT,
    FRAME_STEP,
    SCALE_LOG2E,
    P: tl.constexpr,
    HEAD_DIM: tl.constexpr,
    BLOCK_M: tl.constexpr,
    BLOCK_N: tl.constexpr,
    DOT_PRECISION: tl.constexpr,
    NUM_KEPT_STATIC: tl.constexpr = 0,
):
    """Row-wise log-sum-exp of the scaled scores over the kept rows (online, base 2, stored in natural log)."""
    TILES: tl.constexpr = (P + BLOCK_N - 1) // BLOCK_N
    pid_m = tl.program_id(0)
    bh = tl.program_id(1)
    b = (bh // H).to(tl.int64)
    h = (bh % H).to(tl.int64)
    offs_m = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    offs_n = tl.arange(0, BLOCK_N)
    offs_d = tl.arange(0, HEAD_DIM)
    m_ok = offs_m < LQ
    rows_m = offs_m.to(tl.int64)[:, None]
    q = tl.load(Q + b * stride_qb + h * stride_qh + rows_m * stride_qm + offs_d[None, :], mask=m_ok[:, None], other=0.0)
    k_base = K + b * stride_kb + h * stride_kh
    m_i = tl.full([BLOCK_M], float("-inf"), dtype=tl.float32)
    l_i = tl.zeros([BLOCK_M], dtype=tl.float32)
    for t in tl.range(0, (NUM_KEPT_STATIC if NUM_KEPT_STATIC > 0 else NUM_KEPT) * TILES):
        f = t // TILES
        j0 = (t - f * TILES) * BLOCK_N
        rows_n = (f.to(tl.int64) * FRAME_STEP + j0 + offs_n)[:, None]
        in_frame = (j0 + offs_n) < P
        k = tl.load(k_base + rows_n * stride_kn + offs_d[None, :], mask=in_frame[:, None], other=0.0)
        s = tl.dot(q, tl.trans(k), input_precision=DOT_PRECISION) * SCALE_LOG2E
        s = tl.where(in_frame[None, :], s, float("-inf"))
        # Every tile has an in-frame column: m_new is finite and exp2(m_i - m_new) never sees inf - inf.
        m_new = tl.maximum(m_i, tl.max(s, 1))
        l_i = l_i * tl.math.exp2(m_i - m_new) + tl.sum(tl.math.exp2(s - m_new[:, None]), 1)
        m_i = m_new
    lse = (m_i + tl.math.log2(l_i)) * 0.6931471805599453
    tl.store(LSE + bh.to(tl.int64) * LQ + offs_m, lse, mask=m_ok)


# ----------------------------------------------------------------------------- tiles
def _t(block_m: int, block_n: int, warps: int, stages: int) -> dict[str, int]:
    return {"BLOCK_M": block_m, "BLOCK_N": block_n, "num_warps": warps, "num_stages": stages}


# Candidates per (kernel, head dim) for fp16/bf16, each compiled for sm_90 (P = 1374) without register spills
# and with wgmma dots; the first is the default. The dK/dV program keeps two fp32 (BLOCK_N, D) accumulators and
# its K/V tile for the whole query loop: BLOCK_N = 128 K/V rows (twice the FLOPs per byte of q/dO streamed
# from L2 of a 64-row tile) over 64 query rows needs 8 warps (~225 registers); 4 warps spill. The dQ program
# keeps one accumulator and q/dO: 128 query rows over 64-row K/V tiles fits 128 registers with 8 warps.
_HALF_CANDIDATES = {
    "dkdv": {
        32: [_t(64, 128, 8, 2), _t(128, 128, 8, 2), _t(64, 64, 4, 3)],
        64: [_t(64, 128, 8, 2), _t(64, 128, 8, 3), _t(64, 64, 4, 3), _t(32, 64, 4, 3)],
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
        interpreter = _interpreting()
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
        configs = [
            triton.Config(
                {"BLOCK_M": c["BLOCK_M"], "BLOCK_N": c["BLOCK_N"]}, num_warps=c["num_warps"], num_stages=c["num_stages"]
            )
            for c in _HALF_CANDIDATES[kind][head_dim]
        ]
        fn = _bwd_dkdv if kind == "dkdv" else _bwd_dq
        # Both kernels overwrite every element they own on each run: repeated timed runs are harmless.
        _TUNED[key] = triton.autotune(configs=configs, key=["P", "HEAD_DIM", "DOT_PRECISION"], cache_results=True)(fn)
    return _TUNED[key]


# ----------------------------------------------------------------------------- launchers
def _last_dim_contiguous(x: torch.Tensor) -> torch.Tensor:
    # Only a strided head dimension needs a copy: every other stride is handled in the kernels.
    return x if x.stride(-1) == 1 or x.shape[-1] == 1 else x.contiguous()


def _check_common(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, num_frames: int, r_kv: int) -> int:
    """Validate shapes; return ``P``."""
    if q.dim() != 4 or k.dim() != 4 or k.shape != v.shape:
        raise ValueError(
            f"q must be (B, H, Lq, D) and k, v (B, H, N, D) of one shape, got q: {tuple(q.shape)}, "
            f"k: {tuple(k.shape)}, v: {tuple(v.shape)}"
        )
    B, H, _, D = q.shape
    if k.shape[0] != B or k.shape[1] != H or k.shape[3] != D:
        raise ValueError(f"q {tuple(q.shape)} and k {tuple(k.shape)} disagree in batch, heads or head dim")
    if D not in SUPPORTED_HEAD_DIMS:
        raise ValueError(
            f"q.shape[-1] (head dim D) = {D} is not supported by the Triton frame-stride attention backward; "
            f"supported: {SUPPORTED_HEAD_DIMS}"
        )
    if q.dtype not in (torch.float16, torch.bfloat16, torch.float32) or not (q.dtype == k.dtype == v.dtype):
        raise TypeError(
            f"q, k, v must share one dtype among float16, bfloat16, float32, got {q.dtype}, {k.dtype}, {v.dtype}"
        )
    N = k.shape[2]
    if isinstance(num_frames, bool) or not isinstance(num_frames, int) or num_frames < 1 or N % num_frames:
        raise ValueError(f"num_frames must be a positive int dividing k's N={N}, got {num_frames!r}")
    if isinstance(r_kv, bool) or not isinstance(r_kv, int) or r_kv < 1:
        raise ValueError(f"r_kv must be an int >= 1, got {r_kv!r}")
    if N == 0:
        raise ValueError("k and v have no tokens (N = 0): attention over an empty key set is undefined")
    if B * H > 65535:
        raise ValueError(f"B * H = {B * H} exceeds the 65,535 programs of grid axis 1; split the batch")
    return N // num_frames


def _launch_opts(cfg: dict) -> tuple[dict, dict]:
    cfg = dict(cfg)
    launch = {"num_warps": cfg.pop("num_warps", 4), "num_stages": cfg.pop("num_stages", 2)}
    return cfg, launch


def _device_ctx(x: torch.Tensor):
    # Triton launches on the current device: make it the tensors' device.
    return torch.cuda.device(x.device) if x.is_cuda else contextlib.nullcontext()


def frame_stride_lse(
    q: torch.Tensor, k: torch.Tensor, *, num_frames: int, r_kv: int, scale: float, block: int | None = None
) -> torch.Tensor:
    """Natural-log log-sum-exp of ``scale * q k_kept^T`` per query row, fused (no gathered copy of ``k``).

    The backward needs it; a forward that returns it (``return_lse=True``) makes this pass unnecessary.

    Parameters
    ----------
    q : (B, H, Lq, D), any strides
    k : (B, H, N, D), ``N = num_frames * P``, any strides
    num_frames, r_kv : int
    scale : float
    block : int, optional
        Square tile override (tests).

    Returns
    -------
    (B, H, Lq) float32, contiguous.
    """
    P = _check_common(q, k, k, num_frames, r_kv)
    B, H, Lq, D = q.shape
    lse = torch.empty((B, H, Lq), dtype=torch.float32, device=q.device)
    if Lq == 0 or B * H == 0:
        return lse
    q, k = _last_dim_contiguous(q), _last_dim_contiguous(k)
    num_kept = (num_frames + r_kv - 1) // r_kv
    interp = _interpreting()
    if block is not None:
        bm = bn = block
        launch = {"num_warps": 4, "num_stages": 1 if interp else 2}
    elif interp:
        bm = bn = 16
        launch = {"num_warps": 4, "num_stages": 1}
    else:
        bm, bn = (64, 32) if q.dtype == torch.float32 else (128, 64)
        launch = {"num_warps": 4 if q.dtype == torch.float32 else 8, "num_stages": 2}
    precision = _dot_precision(q.dtype)
    with _device_ctx(q):
        _lse_fwd[(triton.cdiv(Lq, bm), B * H)](
            q,
            k,
            lse,
            q.stride(0),
            q.stride(1),
            q.stride(2),
            k.stride(0),
            k.stride(1),
            k.stride(2),
            H,
            Lq,
            num_kept,
            r_kv * P,
            float(scale) * _LOG2E,
            P=P,
            HEAD_DIM=D,
            BLOCK_M=bm,
            BLOCK_N=bn,
            DOT_PRECISION=precision,
            NUM_KEPT_STATIC=num_kept if interp else 0,
            **launch,
        )
    return lse


def _dot_precision(dtype: torch.dtype) -> str:
    if dtype != torch.float32:
        return "tf32"  # ignored for half inputs
    # 3xTF32 on the GPU (error close to fp32's); the interpreter's NumPy dots are plain fp32 ("ieee").
    return "ieee" if _interpreting() else "tf32x3"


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
        Outputs to write (q's dtype; dq (B, H, Lq, D), dk/dv (B, H, N, D); ``stride(-1) == 1``); every element
        is written (pruned frames' rows get zeros).
    compute_dq, compute_dkdv : bool
        Skip a kernel whose gradients are not needed (its outputs are then returned as ``None``).
    _config : dict, optional
        Tile override ``{"dkdv": {...}, "dq": {...}, "pre": {...}}`` (benchmarks), see :func:`backward_tiles`.

    Returns
    -------
    (dq, dk, dv) in q's dtype; ``dk``/``dv`` are zero on the rows of pruned frames. Deterministic (no atomics).
    """
    P = _check_common(q, k, v, num_frames, r_kv)
    B, H, Lq, D = q.shape
    N = k.shape[2]
    if out.shape != q.shape or dout.shape != q.shape:
        raise ValueError(
            f"out and dout must be (B, H, Lq, D) = {tuple(q.shape)}, got {tuple(out.shape)}, {tuple(dout.shape)}"
        )
    if lse.shape != (B, H, Lq) or lse.dtype != torch.float32:
        raise ValueError(f"lse must be a (B, H, Lq) = {(B, H, Lq)} float32 tensor, got {tuple(lse.shape)} {lse.dtype}")

    def _out(t: torch.Tensor | None, shape: tuple[int, ...], name: str) -> torch.Tensor:
        if t is None:
            return torch.empty(shape, dtype=q.dtype, device=q.device)
        if t.shape != shape or t.dtype != q.dtype or t.device != q.device or t.stride(-1) != 1:
            raise ValueError(
                f"{name} must be a {shape} tensor of q's dtype {q.dtype} on {q.device} with stride(-1) == 1, got "
                f"{tuple(t.shape)} {t.dtype} on {t.device}, strides {t.stride()}"
            )
        return t

    dq = _out(dq, (B, H, Lq, D), "dq") if compute_dq else None
    dk = _out(dk, (B, H, N, D), "dk") if compute_dkdv else None
    dv = _out(dv, (B, H, N, D), "dv") if compute_dkdv else None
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
    interp = _interpreting()
    precision = _dot_precision(q.dtype)
    num_kept = (num_frames + r_kv - 1) // r_kv
    scale = float(scale)
    tune = (
        _config is None
        and not interp
        and q.dtype != torch.float32
        and B * H * Lq * num_kept * P >= _TUNE_MIN_SCORES
        and os.environ.get("SPARK3R_TRITON_AUTOTUNE") != "0"
    )

    with _device_ctx(q):
        delta = torch.empty((B, H, Lq), dtype=torch.float32, device=q.device)
        cfg, launch = _launch_opts(tiles["pre"])
        _bwd_preprocess[(triton.cdiv(Lq, cfg["BLOCK_M"]), B * H)](
            out,
            dout,
            delta,
            out.stride(0),
            out.stride(1),
            out.stride(2),
            dout.stride(0),
            dout.stride(1),
            dout.stride(2),
            H,
            Lq,
            HEAD_DIM=D,
            **cfg,
            **launch,
        )
        if compute_dkdv:
            args = (
                q,
                k,
                v,
                dout,
                lse,
                delta,
                dk,
                dv,
                *q.stride()[:3],
                *k.stride()[:3],
                *v.stride()[:3],
                *dout.stride()[:3],
                *dk.stride()[:3],
                *dv.stride()[:3],
                H,
                Lq,
                num_frames,
                r_kv,
                scale,
                scale * _LOG2E,
            )
            common = {"P": P, "HEAD_DIM": D, "DOT_PRECISION": precision}
            if tune:
                _tuned("dkdv", D)[lambda meta: (num_kept * triton.cdiv(P, meta["BLOCK_N"]), B * H)](*args, **common)
            else:
                cfg, launch = _launch_opts(tiles["dkdv"])
                static = {
                    "M_TILES_STATIC": triton.cdiv(Lq, cfg["BLOCK_M"]) if interp else 0,
                    "R_KV_STATIC": r_kv if interp else 0,
                }
                grid = (num_kept * triton.cdiv(P, cfg["BLOCK_N"]), B * H)
                _bwd_dkdv[grid](*args, **common, **static, **cfg, **launch)
        if compute_dq:
            args = (
                q,
                k,
                v,
                dout,
                lse,
                delta,
                dq,
                *q.stride()[:3],
                *k.stride()[:3],
                *v.stride()[:3],
                *dout.stride()[:3],
                *dq.stride()[:3],
                H,
                Lq,
                num_kept,
                r_kv * P,
                scale,
                scale * _LOG2E,
            )
            common = {"P": P, "HEAD_DIM": D, "DOT_PRECISION": precision}
            if tune:
                _tuned("dq", D)[lambda meta: (triton.cdiv(Lq, meta["BLOCK_M"]), B * H)](*args, **common)
            else:
                cfg, launch = _launch_opts(tiles["dq"])
                static = {"NUM_KEPT_STATIC": num_kept if interp else 0}
                _bwd_dq[(triton.cdiv(Lq, cfg["BLOCK_M"]), B * H)](*args, **common, **static, **cfg, **launch)
    return dq, dk, dv
