"""Frame-stride flash attention in Triton (SPEC sections 2 and 3; KERNEL_NOTES "Frame-stride attention").

``softmax(q k_kept^T * scale) v_kept`` where ``k_kept``/``v_kept`` are the rows of the frames ``f % r_kv == 0``
of the full ``k``, ``v``. The kept rows are read in place: the kernel walks the kept frames and, inside each
frame, tiles of ``BLOCK_N`` rows starting at physical row ``f * P + j0``. The last tile of a frame runs past
``P`` into the next frame's rows (valid memory, or past the end of the tensor, where the load is bounded):
those columns get a score of ``-inf``. No gathered copy of K/V is ever made.

Design choices (why, not what):

- One program per ``(query tile, b*H + h)``: query tiles on grid axis 0 so that programs running at the same
  time walk the same K/V tiles of one head and share them in L2.
- ``scale * log2(e)`` is folded into ``q`` once (in fp32, then rounded to q's dtype), so the inner loop uses
  ``exp2`` and a plain subtraction; the running max and sum stay in fp32.
- ``FLAT=0``: a loop nest (kept frames, tiles); only the last tile of each frame is masked (when ``P`` is not
  a multiple of ``BLOCK_N``), full tiles run without any mask. ``FLAT=1``: one loop over (frame, tile) pairs
  that masks every tile (one software-pipelined loop instead of a nest, whose pipeline drains every frame).
  ``FLAT=2``: as 1, with the QK^T dot of the next tile issued before the current softmax. ``FLAT=3``: as 1,
  the mask behind a uniform branch that only each frame's last tile takes. sm_90 SASS of the bf16 D=64
  128x128 loop: 6.9 instructions per score for the nest, 8.8 for FLAT=1 (index and mask arithmetic), 1.03
  MUFU.EX2 per score for all: at D=64 the exp2 unit and the issue slots are as busy as the tensor cores.
- ``USE_TMA=True`` (Hopper and newer, 16-byte aligned bases and strides) reads tiles through device-side
  tensor descriptors (``tl.make_tensor_descriptor``, TMA); otherwise plain pointer loads with 64-bit row
  offsets (``B*H*N*D`` passes 2^31 at 1,000 frames of 1,374 tokens, and VGGT's packed ``v`` has a token
  stride of ``3*H*D``).
"""

from __future__ import annotations

import contextlib
import os

import torch
import triton
import triton.language as tl

__all__ = ["SUPPORTED_HEAD_DIMS", "frame_stride_attention"]

SUPPORTED_HEAD_DIMS = (32, 64, 128)
_LOG2E = 1.4426950408889634


def _interpreting() -> bool:
    return os.environ.get("TRITON_INTERPRET", "0") not in ("", "0")


# ----------------------------------------------------------------------------- kernel
@triton.jit
def _exp2_half2(x):
    """exp2 of a float16/bfloat16 tensor, two lanes per MUFU op (``ex2.approx.{f16x2, ftz.bf16x2}``, sm_90)."""
    if x.dtype == tl.bfloat16:
        return tl.inline_asm_elementwise(
            "ex2.approx.ftz.bf16x2 $0, $1;", "=r,r", [x], dtype=tl.bfloat16, is_pure=True, pack=2
        )
    else:
        return tl.inline_asm_elementwise(
            "ex2.approx.f16x2 $0, $1;", "=r,r", [x], dtype=tl.float16, is_pure=True, pack=2
        )


@triton.jit
def _softmax_pv(
    acc,
    l_i,
    m_i,
    qk,
    v,
    j0,
    offs_n,
    P: tl.constexpr,
    MASK: tl.constexpr,
    DOT_PRECISION: tl.constexpr,
    FAST_EXP: tl.constexpr = False,
):
    """Online-softmax step for the scores ``qk`` of a (BLOCK_N, D) tile whose first row is in-frame row ``j0``."""
    if MASK:
        # Rows past the frame's end belong to the next frame (or lie past the tensor): no weight.
        qk = qk + tl.where(j0 + offs_n < P, 0.0, float("-inf"))[None, :]
    # Every tile has at least one in-frame column, so m_ij is finite and exp2(m_i - m_ij) never sees inf - inf.
    m_ij = tl.maximum(m_i, tl.max(qk, 1))
    alpha = tl.math.exp2(m_i - m_ij)
    if FAST_EXP:
        # At D=64 the exp2 unit is as busy as the tensor cores: half-precision pairs halve its work. p is
        # rounded to v's dtype for the P @ V dot anyway; rounding its argument too costs ~10% more error.
        p = _exp2_half2((qk - m_ij[:, None]).to(v.dtype))
        l_i = l_i * alpha + tl.sum(p.to(tl.float32), 1)
    else:
        p = tl.math.exp2(qk - m_ij[:, None])
        l_i = l_i * alpha + tl.sum(p, 1)
        p = p.to(v.dtype)
    acc = acc * alpha[:, None]
    acc = tl.dot(p, v, acc, input_precision=DOT_PRECISION)
    return acc, l_i, m_ij


@triton.jit
def _tile_update(
    acc,
    l_i,
    m_i,
    q,
    k,
    v,
    j0,
    offs_n,
    P: tl.constexpr,
    MASK: tl.constexpr,
    DOT_PRECISION: tl.constexpr,
    FAST_EXP: tl.constexpr,
):
    """One online-softmax step over a (BLOCK_N, D) tile of k and v whose first row is in-frame row ``j0``."""
    qk = tl.dot(q, tl.trans(k), input_precision=DOT_PRECISION)
    return _softmax_pv(acc, l_i, m_i, qk, v, j0, offs_n, P, MASK, DOT_PRECISION, FAST_EXP)


@triton.jit
def _load_rows(desc, base, stride_n, row, offs_n, offs_d, N, USE_TMA: tl.constexpr, BOUNDED: tl.constexpr):
    """The (BLOCK_N, D) tile starting at physical row ``row``; ``BOUNDED`` masks rows >= N (pointer path)."""
    if USE_TMA:
        # TMA zero-fills rows past the descriptor's shape: no explicit bound needed.
        x = desc.load([row, 0])
    else:
        ptrs = base + row.to(tl.int64) * stride_n + (offs_n[:, None] * stride_n + offs_d[None, :])
        if BOUNDED:  # noqa: SIM108 (a constexpr branch: only the taken side is compiled)
            x = tl.load(ptrs, mask=(row + offs_n)[:, None] < N, other=0.0)
        else:
            x = tl.load(ptrs)
    return x


@triton.jit
def _load_kv(
    k_desc,
    v_desc,
    k_base,
    v_base,
    stride_kn,
    stride_vn,
    row,
    offs_n,
    offs_d,
    N,
    USE_TMA: tl.constexpr,
    BOUNDED: tl.constexpr,
):
    """The (BLOCK_N, D) tiles of k and v starting at physical row ``row``."""
    k = _load_rows(k_desc, k_base, stride_kn, row, offs_n, offs_d, N, USE_TMA, BOUNDED)
    v = _load_rows(v_desc, v_base, stride_vn, row, offs_n, offs_d, N, USE_TMA, BOUNDED)
    return k, v


@triton.jit
def _frame_stride_fwd(
    Q,
    K,
    V,
    Out,
    stride_qb,
    stride_qh,
    stride_qm,
    stride_kb,
    stride_kh,
    stride_kn,
    stride_vb,
    stride_vh,
    stride_vn,
    stride_ob,
    stride_oh,
    stride_om,
    H,
    LQ,
    N,
    NUM_KEPT,
    FRAME_STEP,
    QK_SCALE,
    L_KV,
    P: tl.constexpr,
    HEAD_DIM: tl.constexpr,
    BLOCK_M: tl.constexpr,
    BLOCK_N: tl.constexpr,
    USE_TMA: tl.constexpr,
    FLAT: tl.constexpr,  # 0: loop nest (frames, tiles); 1: flat loop; 2: flat, next QK early; 3: flat, branch mask
    WARP_SPECIALIZE: tl.constexpr,
    DOT_PRECISION: tl.constexpr,
    FAST_EXP: tl.constexpr = False,
    NUM_KEPT_STATIC: tl.constexpr = 0,
):
    # L_KV (= NUM_KEPT * P) is only an autotuning key.
    # NUM_KEPT_STATIC > 0 only under the interpreter: it turns scalar arguments (and every assigned value) into
    # 1-element arrays, which NumPy >= 2.3 refuses as a range() bound. On the GPU the bound stays a run-time
    # value (no recompilation per frame count). Written inline because the interpreter rewrites assignments.
    pid_m = tl.program_id(0)
    bh = tl.program_id(1)
    b = (bh // H).to(tl.int64)
    h = (bh % H).to(tl.int64)
    q_base = Q + b * stride_qb + h * stride_qh
    k_base = K + b * stride_kb + h * stride_kh
    v_base = V + b * stride_vb + h * stride_vh
    o_base = Out + b * stride_ob + h * stride_oh

    start_m = pid_m * BLOCK_M
    offs_m = start_m + tl.arange(0, BLOCK_M)
    offs_n = tl.arange(0, BLOCK_N)
    offs_d = tl.arange(0, HEAD_DIM)

    if USE_TMA:
        q_desc = tl.make_tensor_descriptor(q_base, [LQ, HEAD_DIM], [stride_qm, 1], [BLOCK_M, HEAD_DIM])
        o_desc = tl.make_tensor_descriptor(o_base, [LQ, HEAD_DIM], [stride_om, 1], [BLOCK_M, HEAD_DIM])
        k_desc = tl.make_tensor_descriptor(k_base, [N, HEAD_DIM], [stride_kn, 1], [BLOCK_N, HEAD_DIM])
        v_desc = tl.make_tensor_descriptor(v_base, [N, HEAD_DIM], [stride_vn, 1], [BLOCK_N, HEAD_DIM])
        q = q_desc.load([start_m, 0])
    else:
        q_desc = None
        o_desc = None
        k_desc = None
        v_desc = None
        q_ptrs = q_base + offs_m[:, None].to(tl.int64) * stride_qm + offs_d[None, :]
        q = tl.load(q_ptrs, mask=offs_m[:, None] < LQ, other=0.0)
    # Fold scale*log2(e) into q once (fp32 product, one rounding to q's dtype): the loop then needs exp2 only.
    q = (q.to(tl.float32) * QK_SCALE).to(q.dtype)

    m_i = tl.full([BLOCK_M], float("-inf"), dtype=tl.float32)
    l_i = tl.zeros([BLOCK_M], dtype=tl.float32)
    acc = tl.zeros([BLOCK_M, HEAD_DIM], dtype=tl.float32)

    TILES: tl.constexpr = (P + BLOCK_N - 1) // BLOCK_N
    FULL: tl.constexpr = P // BLOCK_N
    if FLAT == 2:
        # Flat loop, software-pipelined by hand: the QK^T dot of tile t+1 is issued before the softmax of
        # tile t, so the tensor cores have work while the exp2/FMA units run the softmax.
        k = _load_rows(k_desc, k_base, stride_kn, pid_m * 0, offs_n, offs_d, N, USE_TMA, True)
        qk = tl.dot(q, tl.trans(k), input_precision=DOT_PRECISION)
        for t in tl.range(0, (NUM_KEPT_STATIC if NUM_KEPT_STATIC > 0 else NUM_KEPT) * TILES - 1):
            f1 = (t + 1) // TILES
            row1 = f1 * FRAME_STEP + (t + 1 - f1 * TILES) * BLOCK_N
            k_next = _load_rows(k_desc, k_base, stride_kn, row1, offs_n, offs_d, N, USE_TMA, True)
            qk_next = tl.dot(q, tl.trans(k_next), input_precision=DOT_PRECISION)
            f = t // TILES
            j0 = (t - f * TILES) * BLOCK_N
            v = _load_rows(v_desc, v_base, stride_vn, f * FRAME_STEP + j0, offs_n, offs_d, N, USE_TMA, True)
            acc, l_i, m_i = _softmax_pv(acc, l_i, m_i, qk, v, j0, offs_n, P, P % BLOCK_N != 0, DOT_PRECISION, FAST_EXP)
            qk = qk_next
        # The last tile is the last kept frame's last tile.
        j0 = (TILES - 1) * BLOCK_N
        row = ((NUM_KEPT_STATIC if NUM_KEPT_STATIC > 0 else NUM_KEPT) - 1) * FRAME_STEP + j0
        v = _load_rows(v_desc, v_base, stride_vn, row, offs_n, offs_d, N, USE_TMA, True)
        acc, l_i, m_i = _softmax_pv(acc, l_i, m_i, qk, v, j0, offs_n, P, P % BLOCK_N != 0, DOT_PRECISION, FAST_EXP)
    elif FLAT == 3:
        # Flat loop; the in-frame mask sits behind a uniform run-time branch taken by each frame's last tile only.
        for t in tl.range(
            0, (NUM_KEPT_STATIC if NUM_KEPT_STATIC > 0 else NUM_KEPT) * TILES, warp_specialize=WARP_SPECIALIZE
        ):
            f = t // TILES
            j0 = (t - f * TILES) * BLOCK_N
            k, v = _load_kv(
                k_desc,
                v_desc,
                k_base,
                v_base,
                stride_kn,
                stride_vn,
                f * FRAME_STEP + j0,
                offs_n,
                offs_d,
                N,
                USE_TMA,
                True,
            )
            qk = tl.dot(q, tl.trans(k), input_precision=DOT_PRECISION)
            if j0 + BLOCK_N > P:
                qk = qk + tl.where(j0 + offs_n < P, 0.0, float("-inf"))[None, :]
            acc, l_i, m_i = _softmax_pv(acc, l_i, m_i, qk, v, j0, offs_n, P, False, DOT_PRECISION, FAST_EXP)
    elif FLAT:
        # One loop over every (kept frame, tile) pair; the in-frame bias is added on every tile.
        for t in tl.range(
            0, (NUM_KEPT_STATIC if NUM_KEPT_STATIC > 0 else NUM_KEPT) * TILES, warp_specialize=WARP_SPECIALIZE
        ):
            f = t // TILES
            j0 = (t - f * TILES) * BLOCK_N
            row = f * FRAME_STEP + j0
            k, v = _load_kv(k_desc, v_desc, k_base, v_base, stride_kn, stride_vn, row, offs_n, offs_d, N, USE_TMA, True)
            acc, l_i, m_i = _tile_update(
                acc, l_i, m_i, q, k, v, j0, offs_n, P, P % BLOCK_N != 0, DOT_PRECISION, FAST_EXP
            )
    else:
        for f in range(0, NUM_KEPT_STATIC if NUM_KEPT_STATIC > 0 else NUM_KEPT):
            frame_row = f * FRAME_STEP
            for jt in tl.range(0, FULL, warp_specialize=WARP_SPECIALIZE):
                j0 = jt * BLOCK_N
                k, v = _load_kv(
                    k_desc,
                    v_desc,
                    k_base,
                    v_base,
                    stride_kn,
                    stride_vn,
                    frame_row + j0,
                    offs_n,
                    offs_d,
                    N,
                    USE_TMA,
                    False,
                )
                acc, l_i, m_i = _tile_update(acc, l_i, m_i, q, k, v, j0, offs_n, P, False, DOT_PRECISION, FAST_EXP)
            if P % BLOCK_N != 0:
                j0 = FULL * BLOCK_N
                k, v = _load_kv(
                    k_desc,
                    v_desc,
                    k_base,
                    v_base,
                    stride_kn,
                    stride_vn,
                    frame_row + j0,
                    offs_n,
                    offs_d,
                    N,
                    USE_TMA,
                    True,
                )
                acc, l_i, m_i = _tile_update(acc, l_i, m_i, q, k, v, j0, offs_n, P, True, DOT_PRECISION, FAST_EXP)

    # One reciprocal per row instead of a full-precision division per element.
    out = (acc * (1.0 / l_i)[:, None]).to(Out.dtype.element_ty)
    if USE_TMA:
        o_desc.store([start_m, 0], out)
    else:
        o_ptrs = o_base + offs_m[:, None].to(tl.int64) * stride_om + offs_d[None, :]
        tl.store(o_ptrs, out, mask=offs_m[:, None] < LQ)


# ----------------------------------------------------------------------------- configs
def _config(
    block_m: int, block_n: int, warps: int, stages: int, flat: int = 0, maxnreg: int | None = None
) -> triton.Config:
    return triton.Config(
        {"BLOCK_M": block_m, "BLOCK_N": block_n, "FLAT": int(flat)}, num_warps=warps, num_stages=stages, maxnreg=maxnreg
    )


# Hopper-oriented search space for fp16/bf16: 128- or 256-row query tiles (one or two warpgroups), 64/128-row
# K/V tiles, 2-3 stages. maxnreg=128 with 8 warps and 2 stages lets two programs share an SM (65,536
# registers, ~82 KB of shared memory each), so one program's softmax can overlap the other's MMAs. Larger
# query tiles cut the K/V bytes each SM pulls from L2 per FLOP (at D=64 a 128-row tile needs ~32 B/clk/SM).
_HALF_CONFIGS = [
    _config(128, 128, 8, 2, flat=3, maxnreg=128),
    _config(128, 128, 8, 2, flat=1, maxnreg=128),
    _config(128, 128, 8, 3),
    _config(128, 128, 8, 2),
    _config(128, 64, 4, 3),
    _config(256, 64, 8, 2, flat=1),
    _config(256, 128, 8, 2, flat=3),
    _config(64, 64, 4, 3),
]
# fp32 (3xTF32 dots) needs about three times the operand registers: smaller tiles, flat loop (sm_90 compile
# reports: 64x32 and 128x64 do not spill at D <= 64; at D=128 every tile spills a little).
_FP32_CONFIGS = [
    _config(128, 64, 8, 2, flat=1),
    _config(64, 32, 4, 2, flat=1),
    _config(32, 32, 4, 2, flat=1),
]
_GPU_CONFIGS = _HALF_CONFIGS + _FP32_CONFIGS
# The interpreter runs one program at a time in NumPy: one small config keeps the tests fast.
_INTERPRETER_CONFIGS = [_config(32, 32, 4, 1)]

_SMEM_BYTES = 227 * 1024  # the most shared memory one program may use on sm_90
# Below this many scores (B*H*Lq*Lkv, ~0.3 TFLOP at D=64: well under a millisecond) a fixed config runs.
_TUNE_MIN_SCORES = 1 << 30
# Fastest of bench/gpu_attention.py's sweep (NVIDIA H200, 2026-12-15, bf16 D=64 P=1374): the flat loop with the
# in-frame mask behind a uniform branch, 128x128, 8 warps, 2 stages, 128 registers: 436-439 TF/s against
# cuDNN's 405-411 on the pre-gathered K/V in the same run (the loop nest at the same tile: 301 TF/s).
_HALF_DEFAULT = {"BLOCK_M": 128, "BLOCK_N": 128, "num_warps": 8, "num_stages": 2, "FLAT": 3, "maxnreg": 128}
# D = 128 was never timed: the previous default (loop nest, no register cap, which would spill at D = 128).
_HALF_DEFAULT_D128 = {"BLOCK_M": 128, "BLOCK_N": 128, "num_warps": 8, "num_stages": 2, "FLAT": 0}
_FP32_DEFAULT = {"BLOCK_M": 64, "BLOCK_N": 32, "num_warps": 4, "num_stages": 2, "FLAT": 1}


def _fits(config: triton.Config, head_dim: int, elem_size: int) -> bool:
    """Rough resource model calibrated on sm_90 compile reports (fp16/bf16): shared memory holds the q tile
    and ``num_stages`` K and V tiles; the fp32 output accumulator plus score tile per thread must stay
    under ~160 registers with 4 warps and ~192 with 8 (beyond that ptxas spills)."""
    bm, bn = config.kwargs["BLOCK_M"], config.kwargs["BLOCK_N"]
    smem = elem_size * head_dim * (bm + 2 * bn * config.num_stages)
    regs = (bm * head_dim + bm * bn) // (32 * config.num_warps)
    if config.maxnreg is not None:
        regs = regs * 256 // config.maxnreg  # a register cap leaves less room: scale the need up
    return smem <= _SMEM_BYTES and regs <= (192 if config.num_warps >= 8 else 160)


def _prune(configs, named_args, **kwargs):
    """Keep the configs of the input's dtype family that fit its head dim (each other one would cost a
    compile and a failed or spilling run while tuning)."""
    D = kwargs.get("HEAD_DIM", named_args.get("HEAD_DIM"))
    q = named_args.get("Q")
    es = q.element_size() if hasattr(q, "element_size") else 2
    if es == 4:
        kept = [c for c in configs if any(c is f for f in _FP32_CONFIGS)]
        kept = [c for c in kept if _fits_smem(c, D, es)] or kept[-1:]
    else:
        kept = [c for c in configs if not any(c is f for f in _FP32_CONFIGS) and _fits(c, D, es)]
    return kept or configs[-1:]


def _fits_smem(config: triton.Config, head_dim: int, elem_size: int) -> bool:
    bm, bn = config.kwargs["BLOCK_M"], config.kwargs["BLOCK_N"]
    return elem_size * head_dim * (bm + 2 * bn * config.num_stages) <= _SMEM_BYTES


_frame_stride_fwd_tuned = triton.autotune(
    configs=_INTERPRETER_CONFIGS if _interpreting() else _GPU_CONFIGS,
    key=["P", "HEAD_DIM", "L_KV", "USE_TMA", "DOT_PRECISION"],
    prune_configs_by={"early_config_prune": _prune},
    # Tuning a 1,000-frame shape costs ~30 s (8 compiles + timed runs): keep the winner in Triton's cache dir.
    cache_results=True,
)(_frame_stride_fwd)


# ----------------------------------------------------------------------------- launcher
def _tma_allocator(size: int, alignment: int, stream: int | None) -> torch.Tensor:
    # Called inside the launch, under the launcher's torch.cuda.device(q.device): "cuda" is q's device.
    return torch.empty(size, dtype=torch.int8, device="cuda")


def _ensure_allocator() -> None:
    """Device-side tensor descriptors need a scratch allocator; install one unless the user set their own."""
    try:
        from triton.runtime._allocation import NullAllocator, _allocator
    except ImportError:  # layout of a future Triton: set ours unconditionally
        triton.set_allocator(_tma_allocator)
        return
    if isinstance(_allocator.get(), NullAllocator):
        triton.set_allocator(_tma_allocator)


def _tma_ok(*tensors: torch.Tensor) -> bool:
    """TMA needs 16-byte aligned bases and 16-byte multiples for every stride but the last (which is 1)."""
    for t in tensors:
        es = t.element_size()
        if t.data_ptr() % 16 or any((s * es) % 16 for s in t.stride()[:-1]):
            return False
    return True


def _tma_available(device: torch.device) -> bool:
    if _interpreting() or device.type != "cuda":
        return False
    return torch.cuda.get_device_capability(device)[0] >= 9 and hasattr(tl, "make_tensor_descriptor")


def _last_dim_contiguous(x: torch.Tensor) -> torch.Tensor:
    # Copy only when the head dimension itself is strided: any other stride is handled in the kernel.
    return x if x.stride(-1) == 1 or x.shape[-1] == 1 else x.contiguous()


def frame_stride_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    num_frames: int,
    r_kv: int,
    scale: float,
    out: torch.Tensor | None = None,
    use_tma: bool | None = None,
    _config: dict | None = None,
) -> torch.Tensor:
    """Attention of ``q`` over the kept frames (``f % r_kv == 0``) of the full ``k``, ``v``, fused.

    Parameters
    ----------
    q : (B, H, Lq, D) tensor
        Queries, any ``Lq`` (e.g. merged queries), any strides.
    k, v : (B, H, N, D) tensors
        Full keys and values, ``N = num_frames * P``, any strides (VGGT's packed qkv views included); a copy
        is made only when ``stride(-1) != 1``.
    num_frames : int
        ``S``, the number of frames of ``k`` and ``v``.
    r_kv : int
        Keep frames ``0, r_kv, 2*r_kv, ...``; 1 is plain attention, ``r_kv >= num_frames`` keeps frame 0 only.
    scale : float
        Logit scale (the API passes ``1/sqrt(D)`` by default).
    out : (B, H, Lq, D) tensor, optional
        Written in place (q's dtype, ``stride(-1) == 1``) and returned.
    use_tma : bool, optional
        Force tensor-descriptor (TMA) loads on or off; default: on for Hopper and newer when bases and
        strides are 16-byte aligned.

    Returns
    -------
    (B, H, Lq, D) tensor in q's dtype.

    Notes
    -----
    float16/bfloat16: tensor-core dots in the input dtype with fp32 accumulation; probabilities are rounded
    to the input dtype for the ``P @ V`` dot, as in FlashAttention. float32: both dots run as 3xTF32
    (``input_precision="tf32x3"``: each operand split into a TF32 high and low part, error close to fp32's)
    with fp32 probabilities. Head dims 32, 64 and 128 only. Inference only (no autograd).
    Problems of at least 2^30 scores (``B*H*Lq*Lkv``) are autotuned on first use per (P, D, Lkv, dtype, TMA)
    and the choice is cached on disk; smaller ones run a fixed config. ``P`` is a compile-time constant.
    """
    B, H, Lq, D = q.shape
    N = k.shape[2]
    if D not in SUPPORTED_HEAD_DIMS:
        raise ValueError(
            f"q.shape[-1] (head dim D) = {D} is not supported by the Triton frame-stride attention; "
            f"supported: {SUPPORTED_HEAD_DIMS} (use backend='torch' for other head dims)"
        )
    if num_frames < 1 or N % num_frames:
        raise ValueError(f"k has N={N} tokens, not a positive multiple of num_frames={num_frames}")
    if r_kv < 1:
        raise ValueError(f"r_kv must be >= 1, got {r_kv}")
    P = N // num_frames
    if P == 0:
        raise ValueError("k and v have no tokens (N = 0): attention over an empty key set is undefined")
    if q.dtype not in (torch.float16, torch.bfloat16, torch.float32):
        raise TypeError(f"q.dtype must be float16, bfloat16 or float32, got {q.dtype}")
    if out is None:
        out = torch.empty((B, H, Lq, D), dtype=q.dtype, device=q.device)
    elif out.shape != (B, H, Lq, D) or out.dtype != q.dtype or out.device != q.device or out.stride(-1) != 1:
        raise ValueError(
            f"out must be a (B, H, Lq, D) = {(B, H, Lq, D)} tensor of q's dtype {q.dtype} on {q.device} with "
            f"stride(-1) == 1, got {tuple(out.shape)}, {out.dtype}, {out.device}, strides {out.stride()}"
        )
    if Lq == 0 or B * H == 0:
        return out
    if B * H > 65535:
        raise ValueError(f"B * H = {B * H} exceeds the 65,535 programs of grid axis 1; split the batch")
    q, k, v = _last_dim_contiguous(q), _last_dim_contiguous(k), _last_dim_contiguous(v)

    num_kept = (num_frames + r_kv - 1) // r_kv
    if use_tma is None:
        use_tma = _tma_available(q.device) and _tma_ok(q, k, v, out)
    if use_tma:
        _ensure_allocator()
    precision = "tf32x3" if q.dtype == torch.float32 else "tf32"

    args = (
        q,
        k,
        v,
        out,
        q.stride(0),
        q.stride(1),
        q.stride(2),
        k.stride(0),
        k.stride(1),
        k.stride(2),
        v.stride(0),
        v.stride(1),
        v.stride(2),
        out.stride(0),
        out.stride(1),
        out.stride(2),
        H,
        Lq,
        N,
        num_kept,
        r_kv * P,
        float(scale) * _LOG2E,
        num_kept * P,
    )
    common = {
        "P": P,
        "HEAD_DIM": D,
        "USE_TMA": bool(use_tma),
        "DOT_PRECISION": precision,
        "NUM_KEPT_STATIC": num_kept if _interpreting() else 0,
    }
    small = B * H * Lq * num_kept * P < _TUNE_MIN_SCORES
    if _config is None and not _interpreting() and (small or os.environ.get("SPARK3R_TRITON_AUTOTUNE") == "0"):
        # Small problems: tuning (8 compiles and timed runs) would cost more than it could save.
        # SPARK3R_TRITON_AUTOTUNE=0 skips tuning everywhere (time-boxed benchmark runs on a fresh machine).
        half_default = _HALF_DEFAULT_D128 if D > 64 else _HALF_DEFAULT
        _config = _FP32_DEFAULT if q.dtype == torch.float32 else half_default
    # Triton launches on the current device and the TMA scratch is allocated there: make it q's device.
    with torch.cuda.device(q.device) if q.is_cuda else contextlib.nullcontext():
        _launch(args, common, Lq, B * H, _config)
    return out


def _launch(args: tuple, common: dict, Lq: int, programs_bh: int, _config: dict | None) -> None:
    if _config is None:

        def grid(meta):
            return (triton.cdiv(Lq, meta["BLOCK_M"]), programs_bh)

        _frame_stride_fwd_tuned[grid](*args, WARP_SPECIALIZE=False, **common)
    else:
        # Explicit block sizes (tests and benchmarks): bypass the autotuner.
        cfg = dict(_config)
        launch = {"num_warps": cfg.pop("num_warps", 4), "num_stages": cfg.pop("num_stages", 2)}
        if cfg.get("maxnreg") is not None:
            launch["maxnreg"] = cfg.pop("maxnreg")
        cfg.pop("maxnreg", None)
        cfg["FLAT"] = int(cfg.get("FLAT", 0))
        cfg.setdefault("WARP_SPECIALIZE", False)
        grid = (triton.cdiv(Lq, cfg["BLOCK_M"]), programs_bh)
        _frame_stride_fwd[grid](*args, **common, **cfg, **launch)
