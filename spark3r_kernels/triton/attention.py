"""Frame-stride flash attention in Triton (frame-stride pruning of K/V, then attention).

``softmax(q k_kept^T * scale) v_kept`` where ``k_kept``/``v_kept`` are the rows of the frames ``f % r_kv == 0``
of the full ``k``, ``v``, read in place: no gathered copy of K/V is ever made.

Design choices (why, not what):

- One program per ``(query tile, b*H + h)``: query tiles on grid axis 0 so that programs running at the same
  time walk the same K/V tiles of one head and share them in L2.
- One flat loop over every (kept frame, key tile) pair, ``ceil(P / BLOCK_N)`` tiles per frame: one
  software-pipelined loop instead of a (frame, tile) nest whose pipeline would drain at every frame.
- A frame's last tile runs past ``P``. Its rows beyond the frame are never read: the tensor-descriptor path
  views K/V as ``(S, P, D)``, so TMA zero-fills rows past the frame's end; the pointer path masks them. Their
  scores are then *selected* out (``tl.where`` to ``-inf``) behind a uniform branch that only each frame's
  last tile takes. So no value of a pruned frame (NaN and Inf included) can reach an output, and full tiles
  run without any mask arithmetic.
- The scores stay fp32 and unscaled out of the ``q k^T`` dot; ``scale * log2(e)`` is applied in fp32, fused
  into the max subtraction (``exp2(qk * c - m)``, one FMA per score) as in FlashAttention-3. Folding the scale
  into a rounded fp16/bf16 ``q`` instead would break the error bound at large logits. A negative scale flips
  the sign of ``q`` (exact) so that ``c > 0`` and the running max of ``qk * c`` is the scaled max.
- Tile sizes are a small table of (head dim, dtype, arch) in :func:`tile_config`; nothing is tuned at run time.
  ``P`` is a compile-time constant (one compile per resolution); the frame count, the number of kept frames,
  ``r_kv`` and the query length are run-time values that are not specialized on, so a video of a new length
  reuses the compiled kernel.
- Pointer-path offsets are 64-bit per row (``B*H*N*D`` passes 2^31 at 1,000 frames of 1,374 tokens, and
  VGGT's packed ``v`` has a token stride of ``3*H*D``).
"""

from __future__ import annotations

import os

import torch
import triton
import triton.language as tl

from ..backends import FUSED_HEAD_DIMS as SUPPORTED_HEAD_DIMS
from . import _gluon, _interpreter
from . import attention_ws as _ws
from ._launch import ensure_tma_allocator as _ensure_allocator
from ._launch import on_device as _on_device

__all__ = ["KERNELS", "MAX_BATCH_HEADS", "SUPPORTED_HEAD_DIMS", "frame_stride_attention", "tile_config"]

KERNELS = ("auto", "triton", "warp_specialized")
# Overrides ``kernel="auto"`` for every call (read per call): a switch for comparing the kernels inside a whole
# model, or for stepping around one of them, without code changes.
KERNEL_VARIABLE = "SPARK3R_ATTENTION_KERNEL"
# Head dims whose ``kernel="auto"`` runs the warp-specialized Gluon kernel on Hopper (bf16/fp16, TMA-aligned).
WARP_SPECIALIZED_BY_DEFAULT: tuple[int, ...] = ()

_interpreter.install()

MAX_BATCH_HEADS = 65535  # programs on grid axis 1 (B * H)
_LOG2E = 1.4426950408889634
# A zero scale gives every kept key the same weight. ``qk * 0`` would turn the masked ``-inf`` scores into NaN;
# the smallest normal fp32 scale instead rounds every ``qk * c - m`` to 0 (exp2 -> exactly 1) and keeps -inf.
# Scales that fp32 cannot hold as normals (|c| < 2**-126) take it too: they differ from zero by nothing fp32 sees.
_TINY_SCALE = 2.0**-126


# ----------------------------------------------------------------------------- kernel
@triton.jit
def _batch_head(H):
    """``(b*H + h, b, h)`` of a program on grid axis 1; ``b``, ``h`` int64 for the row offsets."""
    bh = tl.program_id(1)
    return bh, (bh // H).to(tl.int64), (bh % H).to(tl.int64)


@triton.jit
def _load_kv_tile(desc, base, stride_n, frame, j0, offs_n, offs_d, P: tl.constexpr, USE_TMA: tl.constexpr):
    """The (BLOCK_N, D) tile of rows ``j0 ..`` of ``frame``; rows at or past the frame's end read as 0."""
    if USE_TMA:
        x = desc.load([frame, j0, 0])
        x = x.reshape(x.shape[1], x.shape[2])
    else:
        row = tl.cast(frame, tl.int64) * P + j0
        ptrs = base + row * stride_n + (offs_n[:, None] * stride_n + offs_d[None, :])
        x = tl.load(ptrs, mask=(j0 + offs_n < P)[:, None], other=0.0)
    return x


@triton.jit
def _tile_position(t, TILES: tl.constexpr, R_KV, BLOCK_N: tl.constexpr):
    """``(frame, j0)`` of flat tile ``t``: kept frame ``t // TILES`` (physical frame ``f * R_KV``), rows ``j0 ..``."""
    f = t // TILES
    return f * R_KV, (t - f * TILES) * BLOCK_N


@triton.jit
def _online_softmax_step(
    qk, v, m_i, l_i, acc, j0, offs_n, qk_scale, P: tl.constexpr, BLOCK_N: tl.constexpr, DOT_PRECISION: tl.constexpr
):
    """One key tile of the online softmax: ``(m_i, l_i, acc)`` updated with scores ``qk`` and values ``v``."""
    if j0 + BLOCK_N > P:  # uniform: only a frame's last tile, when P is not a multiple of BLOCK_N
        qk = tl.where((j0 + offs_n < P)[None, :], qk, float("-inf"))
    # Every tile has an in-frame column (j0 < P), so m_ij is finite and exp2(m_i - m_ij) never sees inf - inf.
    m_ij = tl.maximum(m_i, tl.max(qk, 1) * qk_scale)
    p = tl.math.exp2(qk * qk_scale - m_ij[:, None])
    alpha = tl.math.exp2(m_i - m_ij)
    l_i = l_i * alpha + tl.sum(p, 1)
    acc = acc * alpha[:, None]
    acc = tl.dot(p.to(v.dtype), v, acc, input_precision=DOT_PRECISION)
    return m_ij, l_i, acc


# Nothing that changes with the frame count is specialized on: not the run-time scalars (their divisibility by
# 16 or equality to 1), nor the type of the batch strides (typed int64: they pass 2^31 from ~500 frames).
@triton.jit(do_not_specialize=["LQ", "S", "NUM_KEPT", "R_KV"])
def _frame_stride_fwd(
    Q,
    K,
    V,
    Out,
    Lse,
    stride_qb: tl.int64,
    stride_qh,
    stride_qm,
    stride_kb: tl.int64,
    stride_kh,
    stride_kn,
    stride_vb: tl.int64,
    stride_vh,
    stride_vn,
    stride_ob: tl.int64,
    stride_oh,
    stride_om,
    H,
    LQ,
    S,
    NUM_KEPT,
    R_KV,
    QK_SCALE,
    P: tl.constexpr,
    HEAD_DIM: tl.constexpr,
    BLOCK_M: tl.constexpr,
    BLOCK_N: tl.constexpr,
    USE_TMA: tl.constexpr,
    DOT_PRECISION: tl.constexpr,
    RETURN_LSE: tl.constexpr,
    Q_IN_REGISTERS: tl.constexpr,
):
    pid_m = tl.program_id(0)
    bh, b, h = _batch_head(H)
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
        # (S, P, D) views: a box never crosses a frame's end, TMA zero-fills the rows past it.
        k_desc = tl.make_tensor_descriptor(
            k_base, [S, P, HEAD_DIM], [P * stride_kn, stride_kn, 1], [1, BLOCK_N, HEAD_DIM]
        )
        v_desc = tl.make_tensor_descriptor(
            v_base, [S, P, HEAD_DIM], [P * stride_vn, stride_vn, 1], [1, BLOCK_N, HEAD_DIM]
        )
        q = q_desc.load([start_m, 0])
    else:
        q_desc = None
        o_desc = None
        k_desc = None
        v_desc = None
        q_ptrs = q_base + offs_m[:, None].to(tl.int64) * stride_qm + offs_d[None, :]
        q = tl.load(q_ptrs, mask=offs_m[:, None] < LQ, other=0.0)
    # exp2(qk * c - m) needs c > 0 for max(qk) * c to be the max of the scaled scores: flip q instead (exact).
    # Any elementwise op on q moves it from shared memory into registers (the compiler even redoes the select
    # in the loop), and those registers are what the wgmma pipeline needs: without Q_IN_REGISTERS the launcher
    # guarantees a non-negative scale and q is left alone.
    if Q_IN_REGISTERS:
        q = tl.where(QK_SCALE < 0, -q, q)
    qk_scale = tl.abs(QK_SCALE)

    m_i = tl.full([BLOCK_M], float("-inf"), dtype=tl.float32)
    l_i = tl.zeros([BLOCK_M], dtype=tl.float32)
    acc = tl.zeros([BLOCK_M, HEAD_DIM], dtype=tl.float32)

    TILES: tl.constexpr = (P + BLOCK_N - 1) // BLOCK_N
    num_tiles = NUM_KEPT * TILES
    for t in tl.range(0, num_tiles):
        frame, j0 = _tile_position(t, TILES, R_KV, BLOCK_N)
        k = _load_kv_tile(k_desc, k_base, stride_kn, frame, j0, offs_n, offs_d, P, USE_TMA)
        v = _load_kv_tile(v_desc, v_base, stride_vn, frame, j0, offs_n, offs_d, P, USE_TMA)
        qk = tl.dot(q, tl.trans(k), input_precision=DOT_PRECISION)
        m_i, l_i, acc = _online_softmax_step(qk, v, m_i, l_i, acc, j0, offs_n, qk_scale, P, BLOCK_N, DOT_PRECISION)

    # One reciprocal per row instead of a full-precision division per element.
    out = (acc * (1.0 / l_i)[:, None]).to(Out.dtype.element_ty)
    if USE_TMA:
        o_desc.store([start_m, 0], out)
    else:
        o_ptrs = o_base + offs_m[:, None].to(tl.int64) * stride_om + offs_d[None, :]
        tl.store(o_ptrs, out, mask=offs_m[:, None] < LQ)
    if RETURN_LSE:
        # m_i + log2(l_i) is log2-sum-exp2 of qk * scale * log2(e): times ln(2), the natural-log LSE.
        lse = (m_i + tl.math.log2(l_i)) * 0.6931471805599453
        tl.store(Lse + bh.to(tl.int64) * LQ + offs_m, lse, mask=offs_m < LQ)


# ----------------------------------------------------------------------------- tiles
def tile_config(head_dim: int, dtype: torch.dtype, arch: int, *, tma: bool = True) -> dict:
    """Tile sizes and launch options of the attention kernel: a fixed table, like FlashAttention-3's.

    Parameters
    ----------
    head_dim : int
        ``D`` (one of :data:`SUPPORTED_HEAD_DIMS`).
    dtype : torch.dtype
        float16, bfloat16 or float32 (3xTF32 dots).
    arch : int
        Compute capability ``10 * major + minor`` (90 for H100/H200); the interpreter uses 90.
    tma : bool
        Whether K/V tiles come through tensor descriptors (Hopper, aligned strides) or pointer loads.

    Returns
    -------
    dict with ``BLOCK_M``, ``BLOCK_N``, ``num_warps``, ``num_stages``, ``maxnreg`` (None: no cap) and
    ``q_in_registers`` (whether q is moved into registers for the scores' dot, see below).

    Every entry compiles for its arch without register spills (the tests check the sm_90 ones from their
    compile reports). bf16/fp16 on Hopper, D <= 64: 128x128, 8 warps, 2 stages, 128 registers per thread,
    so two programs share an SM and one program's softmax runs under the other's MMAs (at D = 64 the exp2
    unit and the instruction slots are as busy as the tensor cores); pointer loads keep their addresses in
    registers and would spill under the cap, so that path runs one program per SM. D = 128 doubles the
    accumulator and the K/V tiles: 128-key tiles leave one program per SM with nothing to hide its softmax
    under, while 128x64 tiles halve the score tile and the K/V stages (H200: 1.36x faster). Ampere/Ada
    (mma.sync, cp.async): 128x64 with 8 warps fits every head dim. fp32 splits each operand into a high and
    a low TF32 part (three dots): about three times the operand registers, so small tiles; at D = 128 (512-byte
    rows, which take pointer loads) only 16-query tiles (mma.sync) avoid spills.

    Every entry keeps q in registers (``q_in_registers=True``), the layout these tiles were timed with. At
    about 126 registers, ptxas then issues the bf16 wgmma steps one at a time (a wait after each). With q
    left in shared memory it pipelines them (tests check both orders); those tiles are benchmark candidates
    until timed against these.
    """
    if dtype in (torch.float16, torch.bfloat16):
        if arch < 90:
            return _cfg(128, 64, 8, 2)
        if head_dim <= 64:
            return _cfg(128, 128, 8, 2, maxnreg=128) if tma else _cfg(128, 128, 8, 2)
        return _cfg(128, 64, 8, 2)
    if head_dim <= 64:
        return _cfg(64, 32, 4, 2) if arch >= 90 else _cfg(32, 32, 4, 2)
    return _cfg(16, 32, 4, 2)  # D = 128: 512-byte fp32 rows always take pointer loads (see _tma_ok)


def _cfg(
    block_m: int, block_n: int, warps: int, stages: int, maxnreg: int | None = None, q_in_registers: bool = True
) -> dict:
    return {
        "BLOCK_M": block_m,
        "BLOCK_N": block_n,
        "num_warps": warps,
        "num_stages": stages,
        "maxnreg": maxnreg,
        "q_in_registers": q_in_registers,
    }


def _interpreter_tiles(config: dict) -> dict:
    """The interpreter runs one program at a time in NumPy: the same kernel and loop, tiles of at most 32 rows
    (which also makes the tests cross several tiles per frame and the frame tail)."""
    return {**config, "BLOCK_M": min(config["BLOCK_M"], 32), "BLOCK_N": min(config["BLOCK_N"], 32), "num_stages": 1}


def _arch(device: torch.device) -> int:
    if device.type != "cuda":
        return 90  # the interpreter runs what Hopper runs
    major, minor = torch.cuda.get_device_capability(device)
    return 10 * major + minor


def _default_config(q: torch.Tensor, use_tma: bool) -> dict:
    cfg = tile_config(q.shape[-1], q.dtype, _arch(q.device), tma=use_tma)
    return _interpreter_tiles(cfg) if _interpreter.interpreting() else cfg


# ----------------------------------------------------------------------------- launcher
def hopper_gluon_unsupported(x: torch.Tensor) -> str | None:
    """Why no warp-specialized (Gluon) kernel can run on ``x`` here, or None: each kernel adds its own limits."""
    if not _gluon.GLUON_AVAILABLE:
        return f"it needs Gluon's warp specialization (Triton >= 3.5), this is Triton {triton.__version__}"
    if not x.is_cuda or _interpreter.interpreting():
        return "it runs on a CUDA device only (Gluon has no CPU interpreter)"
    if _arch(x.device) != 90:
        return f"it is written for Hopper (sm_90), this device is sm_{_arch(x.device)}"
    if x.dtype not in (torch.float16, torch.bfloat16):
        return f"it runs float16/bfloat16, got {x.dtype}"
    return None


def _warp_specialized_unsupported(q: torch.Tensor, use_tma: bool, config: dict | None) -> str | None:
    """Why the warp-specialized kernel cannot run these inputs (None: it can)."""
    why_not = hopper_gluon_unsupported(q)
    if why_not is not None:
        return why_not
    if q.shape[-1] not in _ws.SUPPORTED_HEAD_DIMS:
        return f"it runs head dims {_ws.SUPPORTED_HEAD_DIMS}, got D={q.shape[-1]}"
    if not use_tma:
        return "its loads are TMA boxes: q, k, v and out need 16-byte aligned bases and strides"
    if config is not None:
        return "config= names a tile of the Triton kernel"
    return None


def _runs_warp_specialized(kernel: str, q: torch.Tensor, use_tma: bool, config: dict | None) -> bool:
    why_not = None if kernel == "triton" else _warp_specialized_unsupported(q, use_tma, config)
    return choose_warp_specialized(kernel, why_not, q.shape[-1] in WARP_SPECIALIZED_BY_DEFAULT, family="attention")


# The environment's "warp_specialized": the Gluon kernel wherever it can run, the Triton one elsewhere (a whole
# model switched by one variable must not fail on a layer the Gluon kernel does not cover).
PREFER_WARP_SPECIALIZED = "prefer_warp_specialized"


def resolve_kernel(kernel: str, variable: str) -> str:
    """``kernel`` as given (checked), or for ``"auto"`` the choice of the environment variable ``variable``."""
    if kernel not in KERNELS and kernel != PREFER_WARP_SPECIALIZED:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    if kernel != "auto":
        return kernel
    chosen = os.environ.get(variable, "auto") or "auto"
    if chosen not in KERNELS:
        raise ValueError(f"the environment variable {variable} must be one of {KERNELS}, got {chosen!r}")
    return PREFER_WARP_SPECIALIZED if chosen == "warp_specialized" else chosen


def choose_warp_specialized(kernel: str, why_not: str | None, by_default: bool, *, family: str) -> bool:
    """Whether a resolved ``kernel`` runs the Gluon kernel of ``family``, given why it cannot run (None: it can):
    an explicit ``kernel="warp_specialized"`` that cannot run raises a ``ValueError`` saying why. A preferred or
    default Gluon kernel that failed to compile earlier in the process is not tried again (``_gluon.fall_back``),
    and a default is one only on the Triton releases the Gluon kernels were written and tested against."""
    if kernel == "triton":
        return False
    if kernel == "warp_specialized" and why_not is not None:
        raise ValueError(f"kernel='warp_specialized' cannot run these inputs: {why_not}")
    if kernel != "warp_specialized" and _gluon.failed(family):
        return False
    return why_not is None and (kernel != "auto" or (by_default and _gluon.tested_triton()))


def _log2_scale(scale: float) -> float:
    """``scale * log2(e)`` as the kernels take it (fp32): a value below fp32's smallest normal would reach them as
    0 (or flush to 0 in their multiplies), so it becomes that normal, its sign kept."""
    c = float(scale) * _LOG2E
    if abs(c) < _TINY_SCALE:
        return -_TINY_SCALE if c < 0 else _TINY_SCALE
    return c


def _tma_ok(*tensors: torch.Tensor) -> bool:
    """TMA needs 16-byte aligned bases and 16-byte multiples for every stride but the last (which is 1). Rows
    of more than 256 bytes (fp32 at D = 128) take the pointer path: their tensor-descriptor loads fault on
    sm_90 with this Triton, while 256-byte rows (bf16 at D = 128, fp32 at D = 64) run correctly. A row stride of 0
    (an expanded tensor, e.g. the gradient of a sum over the rows) is not a valid descriptor stride: pointers."""
    if tensors and tensors[0].shape[-1] * tensors[0].element_size() > 256:
        return False
    for t in tensors:
        es = t.element_size()
        if t.data_ptr() % 16 or any((s * es) % 16 for s in t.stride()[:-1]) or t.stride(-2) == 0:
            return False
    return True


def _tma_available(device: torch.device) -> bool:
    if not hasattr(tl, "make_tensor_descriptor"):
        return False
    return _arch(device) >= 90


def _last_dim_contiguous(x: torch.Tensor) -> torch.Tensor:
    # Copy only when the head dimension itself is strided: any other stride is handled in the kernel.
    return x if x.stride(-1) == 1 or x.shape[-1] == 1 else x.contiguous()


def dot_precision(dtype: torch.dtype) -> str:
    """``input_precision`` of the dots: 3xTF32 for float32 (error close to fp32's; the interpreter's NumPy dots
    are plain fp32 whatever it says), ignored for half inputs."""
    return "tf32x3" if dtype == torch.float32 else "tf32"


def _launch_args(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    out: torch.Tensor,
    lse: torch.Tensor | None,
    *,
    num_frames: int,
    r_kv: int,
    scale: float,
    config: dict,
    use_tma: bool,
) -> tuple[tuple, tuple, dict]:
    """``(grid, positional args, keyword args)`` of one launch (also what the cold-start tests bind)."""
    B, H, Lq, D = q.shape
    P = k.shape[2] // num_frames
    num_kept = (num_frames + r_kv - 1) // r_kv
    c = _log2_scale(scale)
    args = (
        q,
        k,
        v,
        out,
        lse,
        *_ws.row_strides(q, k, v, out),
        H,
        Lq,
        num_frames,
        num_kept,
        r_kv,
        c,
    )
    kwargs = {
        "P": P,
        "HEAD_DIM": D,
        "BLOCK_M": config["BLOCK_M"],
        "BLOCK_N": config["BLOCK_N"],
        "USE_TMA": bool(use_tma),
        "DOT_PRECISION": dot_precision(q.dtype),
        "RETURN_LSE": lse is not None,
        # A negative scale flips q (a select), which puts q in registers anyway.
        "Q_IN_REGISTERS": bool(config.get("q_in_registers", True)) or c < 0,
        "num_warps": config["num_warps"],
        "num_stages": config["num_stages"],
    }
    if config.get("maxnreg") is not None:
        kwargs["maxnreg"] = config["maxnreg"]
    grid = (triton.cdiv(Lq, config["BLOCK_M"]), B * H)
    return grid, args, kwargs


@torch.no_grad()
def frame_stride_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    num_frames: int,
    r_kv: int,
    scale: float,
    return_lse: bool = False,
    out: torch.Tensor | None = None,
    config: dict | None = None,
    use_tma: bool | None = None,
    kernel: str = "auto",
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Attention of ``q`` over the kept frames (``f % r_kv == 0``) of the full ``k``, ``v``, fused.

    Inputs are validated by the public API (``spark3r_kernels.frame_stride_attention``); this backend
    function only asserts its own limits (head dim in :data:`SUPPORTED_HEAD_DIMS`, ``B * H`` at most
    :data:`MAX_BATCH_HEADS`).

    Parameters
    ----------
    q : (B, H, Lq, D) tensor
        Queries, any ``Lq`` (e.g. merged queries), any strides; float16, bfloat16 or float32.
    k, v : (B, H, N, D) tensors
        Full keys and values, ``N = num_frames * P``, any strides (VGGT's packed qkv views included); a copy
        is made only when ``stride(-1) != 1``. Rows of pruned frames are never read.
    num_frames : int
        ``S``, the number of frames of ``k`` and ``v``.
    r_kv : int
        Keep frames ``0, r_kv, 2*r_kv, ...``; 1 is plain attention, ``r_kv >= num_frames`` keeps frame 0 only.
    scale : float
        Logit scale (the API passes ``1/sqrt(D)`` by default); any finite value, 0 and negative included.
    return_lse : bool
        Also return the natural-log log-sum-exp of each row's scaled scores (what a flash backward needs).
    out : (B, H, Lq, D) tensor, optional
        Written in place (q's dtype, ``stride(-1) == 1``) and returned.
    config, use_tma : optional
        Tests and benchmarks only: a tile config (:func:`tile_config`'s keys) and the K/V load path (tensor
        descriptors or pointers) instead of the defaults for the inputs.
    kernel : {"auto", "triton", "warp_specialized"}
        ``"warp_specialized"``: the Gluon kernel of :mod:`.attention_ws` (Hopper, bf16/fp16, D = 64 or 128,
        TMA-aligned inputs; ``ValueError`` saying which condition fails otherwise). ``"triton"``: this module's
        kernel. ``"auto"``: the warp-specialized kernel for the head dims in ``WARP_SPECIALIZED_BY_DEFAULT``
        where it can run, this module's kernel everywhere else; the environment variable
        ``SPARK3R_ATTENTION_KERNEL`` (one of these three names) replaces ``"auto"`` when set.

    Returns
    -------
    out : (B, H, Lq, D) tensor in q's dtype
    lse : (B, H, Lq) float32 tensor, only with ``return_lse=True``
        ``log(sum_j exp(scale * q_i . k_j))`` over the kept keys.

    Notes
    -----
    float16/bfloat16: tensor-core dots in the input dtype with fp32 accumulation; the scale is applied to the
    fp32 scores; probabilities are rounded to the input dtype for the ``P @ V`` dot, as in FlashAttention.
    float32: both dots run as 3xTF32 (``input_precision="tf32x3"``: each operand split into a TF32 high and
    low part, error close to fp32's) with fp32 probabilities. Tiles come from :func:`tile_config` (no run-time
    tuning); ``P`` is a compile-time constant, so the first call at a new resolution compiles once and a new
    frame count compiles nothing. No autograd here: spark3r_kernels.ops registers the backward.
    """
    kernel = resolve_kernel(kernel, KERNEL_VARIABLE)
    B, H, Lq, D = q.shape
    assert D in SUPPORTED_HEAD_DIMS and B * H <= MAX_BATCH_HEADS, (D, B * H)
    assert num_frames >= 1 and r_kv >= 1 and k.shape[2] % num_frames == 0 and k.shape[2] > 0, (k.shape, num_frames)
    if out is None:
        out = torch.empty((B, H, Lq, D), dtype=q.dtype, device=q.device)
    elif out.shape != (B, H, Lq, D) or out.dtype != q.dtype or out.device != q.device or out.stride(-1) != 1:
        raise ValueError(
            f"out must be a (B, H, Lq, D) = {(B, H, Lq, D)} tensor of q's dtype {q.dtype} on {q.device} with "
            f"stride(-1) == 1, got {tuple(out.shape)}, {out.dtype}, {out.device}, strides {out.stride()}"
        )
    lse = torch.empty((B, H, Lq), dtype=torch.float32, device=q.device) if return_lse else None
    if Lq > 0 and B * H > 0:
        q, k, v = _last_dim_contiguous(q), _last_dim_contiguous(k), _last_dim_contiguous(v)
        if use_tma is None:
            use_tma = _tma_available(q.device) and _tma_ok(q, k, v, out)
        if q.is_cuda:
            _ensure_allocator()
        if _runs_warp_specialized(kernel, q, use_tma, config):
            try:
                with _on_device(q):
                    _ws.frame_stride_attention_ws(
                        q, k, v, out, lse, num_frames=num_frames, r_kv=r_kv, qk_scale_log2=_log2_scale(scale)
                    )
                return (out, lse) if return_lse else out
            except Exception as exc:  # a compile failure of a preferred/default Gluon kernel: Triton's below
                if kernel == "warp_specialized" or not _gluon.fall_back("attention", exc):
                    raise
        if config is None:
            config = _default_config(q, use_tma)
        grid, args, kwargs = _launch_args(
            q, k, v, out, lse, num_frames=num_frames, r_kv=r_kv, scale=scale, config=config, use_tma=use_tma
        )
        with _on_device(q):
            _frame_stride_fwd[grid](*args, **kwargs)
    return (out, lse) if return_lse else out
