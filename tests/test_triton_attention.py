"""Triton frame-stride attention vs the PyTorch reference (CPU: Triton interpreter, float32 and float16).

On a GPU the same tests compile each (P, D, dtype, config) once: most use P = 45 to keep that count low.

Every launch writes into a NaN-poisoned ``out=``: an element the kernel forgets fails ``assert_within_2x``.
The yardstick is flash-attention's: error vs the fp32 reference at most twice the reference's own error
when it runs in the kernel's dtype, plus a small per-dtype ATOL.
"""

from __future__ import annotations

import json
import struct

import aot
import numpy as np
import pytest
import torch
import torch.nn.attention
from helpers import assert_equal, assert_within_2x, poison_like

import spark3r_kernels as sk
from spark3r_kernels import reference as ref
from spark3r_kernels.synthetic import video_like_qkv

tfa = pytest.importorskip("spark3r_kernels.triton.attention")

DTYPES = [torch.float32, torch.float16]


def _qkv(B, H, S, P, D, dtype, device, *, packed=False, seed=0):
    return video_like_qkv(B, H, S, P, D, dtype=dtype, packed=packed, seed=seed, device=device)


def _check(q, k, v, *, num_frames, r_kv, scale=None, what="output", **launch):
    """Run the kernel into a poisoned out= and compare with the reference (fp32 and in q's dtype).

    ``launch``: ``config=`` (tile sizes) and/or ``use_tma=`` (the load path); none: the defaults.
    """
    D = q.shape[-1]
    s = D**-0.5 if scale is None else scale
    out = poison_like(torch.empty(q.shape, dtype=q.dtype, device=q.device))
    got = tfa.frame_stride_attention(q, k, v, num_frames=num_frames, r_kv=r_kv, scale=s, out=out, **launch)
    assert got is out
    _assert_matches_reference(out, q, k, v, num_frames=num_frames, r_kv=r_kv, scale=s, what=what)
    return out


def _assert_matches_reference(out, q, k, v, *, num_frames, r_kv, scale, what):
    """``out`` against the reference by the 2x rule: fp32 yardstick, PyTorch's own error in q's dtype."""
    kw = {"num_frames": num_frames, "r_kv": r_kv, "scale": scale}
    hi = ref.frame_stride_attention(q.float(), k.float(), v.float(), **kw)
    lo = ref.frame_stride_attention(q, k, v, **kw)
    if not torch.isfinite(lo).all():  # PyTorch's fused fp16 SDPA kernels give NaN for some negative scales
        with torch.nn.attention.sdpa_kernel(torch.nn.attention.SDPBackend.MATH):
            lo = ref.frame_stride_attention(q, k, v, **kw)
    assert_within_2x(out, hi, lo, what)


# ----------------------------------------------------------------------------- parity
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("r_kv", [1, 2, 3, 9])  # 9 > num_frames: frame 0 only
def test_every_r_kv_odd_shapes(device, dtype, r_kv):
    # P = 45 is not a multiple of the 32-row K/V tile; Lq = 50 is neither N nor a multiple of the query tile.
    B, H, S, P, D = 2, 2, 7, 45, 32
    q, k, v = _qkv(B, H, S, P, D, dtype, device)
    _check(q[:, :, 3:53], k, v, num_frames=S, r_kv=r_kv, what=f"r_kv={r_kv}")


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("r_kv", [1, 2])
def test_single_frame(device, dtype, r_kv):
    q, k, v = _qkv(1, 2, 1, 45, 32, dtype, device)
    _check(q, k, v, num_frames=1, r_kv=r_kv)
    # One frame of one (partial) tile: the loop runs once, through the frame-tail branch.
    _check(q[:, :, :20], k[:, :, :20], v[:, :, :20], num_frames=1, r_kv=r_kv, config=_tiles(16, 32))


@pytest.mark.parametrize("P", [20, 64])  # shorter than one tile; an exact multiple of the tile (no tail)
def test_frame_length_vs_tile(device, P):
    q, k, v = _qkv(1, 1, 5, P, 32, torch.float16, device, seed=3)
    _check(q, k, v, num_frames=5, r_kv=2, what=f"P={P}")


@pytest.mark.parametrize("dtype", DTYPES)
def test_packed_strided_kv_and_noncontiguous_q(device, dtype):
    # VGGT layout: q, k, v are views of one (B, N, 3, H, D) buffer (token stride 3*H*D); q is also subsampled.
    B, H, S, P, D = 2, 2, 4, 45, 32
    q, k, v = _qkv(B, H, S, P, D, dtype, device, packed=True, seed=1)
    assert k.stride(2) == 3 * H * D and v.stride(2) == 3 * H * D
    q_sub = q[:, :, ::3]
    assert not q_sub.is_contiguous()
    _check(q_sub, k, v, num_frames=S, r_kv=3)


def test_head_dim_not_unit_stride_is_copied(device):
    # stride(-1) != 1 (a transposed view) is the one case the launcher copies.
    q, k, v = _qkv(1, 2, 3, 45, 32, torch.float32, device, seed=2)
    kt = k.transpose(-1, -2).contiguous().transpose(-1, -2)
    assert kt.stride(-1) != 1
    _check(q, kt, v, num_frames=3, r_kv=2)


@pytest.mark.parametrize("D", [32, 64])
def test_head_dims(device, D):
    q, k, v = _qkv(1, 2, 4, 45, D, torch.float16, device, seed=D)
    _check(q[:, :, :41], k, v, num_frames=4, r_kv=3, what=f"D={D}")


def test_head_dim_128_once(device):
    q, k, v = _qkv(1, 1, 3, 21, 128, torch.float32, device, seed=5)
    _check(q, k, v, num_frames=3, r_kv=2, what="D=128")


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("scale", [0.3, -0.2, 0.0, 1e-50, -1e-50])
def test_scale_given(device, dtype, scale):
    # Negative: the max of the scaled scores is the scaled min (the kernel flips q). Zero: uniform weights, and
    # so for +-1e-50, which fp32 cannot hold (the kernel would see 0, and 0 * -inf in the masked columns).
    q, k, v = _qkv(1, 2, 4, 45, 32, dtype, device, seed=7)
    _check(q, k, v, num_frames=4, r_kv=2, scale=scale)


def _tiles(block_m: int, block_n: int) -> dict:
    return {"BLOCK_M": block_m, "BLOCK_N": block_n, "num_warps": 4, "num_stages": 1}


@pytest.mark.parametrize("use_tma", [True, False], ids=["tma", "pointers"])
@pytest.mark.parametrize("tiles", [(16, 16), (16, 64), (64, 16)], ids=["16x16", "16x64", "64x16"])
def test_tile_sizes(device, tiles, use_tma):
    # BLOCK_N = 64 > P = 45: every tile is a frame tail; 16: three tiles per frame, the last one partial.
    q, k, v = _qkv(1, 2, 5, 45, 32, torch.float32, device, seed=11)
    _check(q[:, :, :70], k, v, num_frames=5, r_kv=2, config=_tiles(*tiles), use_tma=use_tma)


@pytest.mark.parametrize("use_tma", [True, False], ids=["tma", "pointers"])
@pytest.mark.parametrize("scale", [None, -0.3], ids=["default-scale", "negative-scale"])
@pytest.mark.parametrize(
    ("S", "P", "r_kv", "block_n"),
    [(5, 45, 2, 16), (7, 45, 9, 32), (1, 20, 1, 32), (4, 64, 3, 32)],
    ids=["tails", "frame0-only", "one-partial-tile", "no-tail"],
)
def test_q_left_in_shared_memory(device, use_tma, scale, S, P, r_kv, block_n):
    # q_in_registers=False: no elementwise op on q, so that the scores' dot reads q from shared memory; a
    # negative scale takes the select on q all the same. Frame tails, a single tile and packed views.
    q, k, v = _qkv(2, 1, S, P, 32, torch.float16, device, packed=True, seed=S + P)
    _check(q[:, :, 1 : 1 + 3 * P // 2], k, v, num_frames=S, r_kv=r_kv, scale=scale, use_tma=use_tma,
           config={**_tiles(16, block_n), "q_in_registers": False})  # fmt: skip


@pytest.mark.parametrize("use_tma", [True, False], ids=["tma", "pointers"])
def test_both_load_paths_packed(device, use_tma):
    # Tensor descriptors (TMA) are the default on Hopper, pointer loads the fallback; the interpreter runs both.
    q, k, v = _qkv(2, 1, 5, 45, 32, torch.float16, device, packed=True, seed=13)
    _check(q[:, :, :60], k, v, num_frames=5, r_kv=2, use_tma=use_tma)


def test_default_path_is_tensor_descriptors_when_aligned(device):
    # The interpreter takes the Hopper default: TMA for 16-byte aligned strides, pointers otherwise.
    q, k, v = _qkv(1, 1, 2, 20, 32, torch.float16, device)
    assert tfa._tma_available(q.device) and tfa._tma_ok(q, k, v)
    odd = torch.empty(1, 1, 40, 33, dtype=torch.float16, device=device)[..., :32]  # token stride 33 * 2 bytes
    assert not tfa._tma_ok(odd)
    _check(q, odd.copy_(k), v, num_frames=2, r_kv=1)


def test_rows_over_256_bytes_take_pointer_loads(device):
    # fp32 at D = 128 (512-byte rows) faults through tensor descriptors on sm_90; 256-byte rows do not.
    for dtype, D, tma in ((torch.float32, 128, False), (torch.bfloat16, 128, True), (torch.float32, 64, True)):
        x = torch.empty(1, 1, 8, D, dtype=dtype, device=device)
        assert tfa._tma_ok(x, x, x) is tma, (dtype, D)


# ----------------------------------------------------------------------------- non-finite values, precision
@pytest.mark.parametrize("use_tma", [True, False], ids=["tma", "pointers"])
@pytest.mark.parametrize("where", ["k", "v"])
@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("dtype", DTYPES)
def test_non_finite_in_pruned_frame_never_reaches_the_output(device, dtype, value, where, use_tma):
    # P = 21 is not a multiple of the 32-row key tile: frame 0's tile also covers rows 21..31, the first rows of
    # the pruned frame 1. A value there must not matter at all: same bits as with clean inputs.
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(1, 1, 42, 32, generator=g).to(dtype).to(device) for _ in range(3))
    clean = tfa.frame_stride_attention(q, k, v, num_frames=2, r_kv=2, scale=32**-0.5, use_tma=use_tma)
    bad = {"k": k.clone(), "v": v.clone()}
    bad[where][0, 0, 21] = value
    bad[where][0, 0, 30, 5] = value
    out = poison_like(q)
    tfa.frame_stride_attention(q, bad["k"], bad["v"], num_frames=2, r_kv=2, scale=32**-0.5, out=out, use_tma=use_tma)
    assert torch.equal(out, clean)
    hi = ref.frame_stride_attention(q.float(), k.float(), v.float(), num_frames=2, r_kv=2)
    assert_within_2x(out, hi, ref.frame_stride_attention(q, k, v, num_frames=2, r_kv=2), "pruned frame NaN/Inf")


def test_nan_in_a_kept_frame_reaches_the_outputs_as_in_sdpa(device):
    q, k, v = _qkv(1, 1, 2, 21, 32, torch.float32, device, seed=4)
    k = k.clone()
    k[0, 0, 3] = float("nan")  # frame 0 is kept
    out = tfa.frame_stride_attention(q, k, v, num_frames=2, r_kv=2, scale=0.2)
    expected = ref.frame_stride_attention(q, k, v, num_frames=2, r_kv=2, scale=0.2)
    assert torch.isnan(out).all() and torch.isnan(expected).all()


@pytest.mark.parametrize("logit", [700.0, 7700.0])
def test_fp16_large_logits_within_2x(device, logit):
    # The scale is applied in fp32 to the fp32 scores: rounding q * scale * log2(e) to fp16 instead puts an
    # error of ~|logit| * 2^-11 on every logit (an error of 0.11 at |logit| ~ 7,700 against a bound of 4e-3).
    D = 32
    g = torch.Generator().manual_seed(1)
    q = torch.randn(1, 2, 64, D, generator=g)
    k = torch.randn(1, 2, 3 * 40, D, generator=g)
    v = torch.randn(1, 2, 3 * 40, D, generator=g)
    logits = (q @ k.transpose(-1, -2)) * D**-0.5
    q = (q * (logit / logits.abs().amax())).half()  # max |logit| ~ 700 or ~7,700; fp16 holds q exactly
    k, v = k.half(), v.half()
    for use_tma in (True, False):
        _check(q.to(device), k.to(device), v.to(device), num_frames=3, r_kv=2, use_tma=use_tma, what=f"{logit}")


# ----------------------------------------------------------------------------- log-sum-exp (for the backward)
@pytest.mark.parametrize("use_tma", [True, False], ids=["tma", "pointers"])
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("scale", [0.17, -0.3])
def test_return_lse(device, dtype, scale, use_tma):
    B, H, S, P, D = 2, 2, 5, 45, 32
    q, k, v = _qkv(B, H, S, P, D, dtype, device, seed=31)
    qm = q[:, :, 7:70]
    out, lse = tfa.frame_stride_attention(qm, k, v, num_frames=S, r_kv=2, scale=scale, return_lse=True, use_tma=use_tma)
    assert lse.shape == (B, H, 63) and lse.dtype == torch.float32
    kk = ref.kept_frames(k.float(), S, 2)
    expected = torch.logsumexp(scale * qm.float() @ kk.transpose(-1, -2), dim=-1)
    torch.testing.assert_close(lse, expected, atol=1e-4, rtol=1e-5)
    # The LSE costs no accuracy of the output: the same bits as without it.
    assert torch.equal(tfa.frame_stride_attention(qm, k, v, num_frames=S, r_kv=2, scale=scale, use_tma=use_tma), out)
    if use_tma:  # the interpreter's default path for these aligned inputs
        got = tfa.frame_stride_attention(qm, k, v, num_frames=S, r_kv=2, scale=scale, return_lse=True)
        assert isinstance(got, tuple) and torch.equal(got[0], out) and torch.equal(got[1], lse)


def test_matches_gathered_sdpa_exactly_enough_in_fp32(device):
    # Independent of the reference's gather: build kept rows by hand.
    S, P, r = 6, 45, 4
    q, k, v = _qkv(1, 2, S, P, 32, torch.float32, device, seed=17)
    rows = torch.cat([torch.arange(f * P, (f + 1) * P) for f in range(0, S, r)]).to(k.device)
    expected = torch.nn.functional.scaled_dot_product_attention(q, k[:, :, rows], v[:, :, rows])
    got = tfa.frame_stride_attention(q, k, v, num_frames=S, r_kv=r, scale=32**-0.5)
    torch.testing.assert_close(got, expected, atol=2e-5, rtol=1e-5)


# ----------------------------------------------------------------------------- errors
def test_bad_out_is_refused(device):
    q, k, v = _qkv(1, 1, 2, 10, 32, torch.float32, device)
    for out in (torch.empty(1, 1, 3, 32), torch.empty_like(q).half()):  # the wrong shape, the wrong dtype
        with pytest.raises(ValueError, match=r"out must be"):
            tfa.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, scale=0.1, out=out)


def test_empty_query_set(device):
    q, k, v = _qkv(1, 1, 2, 10, 32, torch.float32, device)
    assert tfa.frame_stride_attention(q[:, :, :0], k, v, num_frames=2, r_kv=1, scale=0.1).shape == (1, 1, 0, 32)


# ----------------------------------------------------------------------------- public API
@pytest.mark.parametrize("dtype", DTYPES)
def test_public_frame_stride_attention_backend_triton(device, dtype):
    q, k, v = _qkv(2, 2, 6, 45, 32, dtype, device, packed=True, seed=19)
    qm = q[:, :, 5:70]
    got = sk.frame_stride_attention(qm, k, v, num_frames=6, r_kv=2, backend="triton")
    hi = ref.frame_stride_attention(qm.float(), k.float(), v.float(), num_frames=6, r_kv=2)
    lo = sk.frame_stride_attention(qm, k, v, num_frames=6, r_kv=2, backend="torch")
    assert_within_2x(got, hi, lo)


def test_public_api_refuses_more_batch_heads_than_the_grid_holds(device):
    # B * H is grid axis 1 (at most 65,535 programs): the validator refuses before any kernel runs; expanded
    # views keep the inputs free.
    q = torch.randn(1, 1, 10, 32, device=device).expand(tfa.MAX_BATCH_HEADS + 1, 1, 10, 32)
    with pytest.raises(ValueError, match=r"backend='triton' runs attention for B \* H <= 65535, got 65536"):
        sk.frame_stride_attention(q, q, q, num_frames=2, r_kv=1, backend="triton")
    with pytest.raises(ValueError, match=r"B \* H <= 65535"):
        sk.asym_sdpa(q, q, q, num_frames=2, num_special=1, patch_hw=(2, 2), r_q=1, r_kv=2, backend="triton")
    few = q[:2].contiguous()
    assert sk.frame_stride_attention(few, few, few, num_frames=2, r_kv=1, backend="triton").shape == few.shape


def test_public_frame_stride_attention_takes_grad(device):
    # Trains through the fused backward (tests/test_backward.py checks its gradients in depth).
    q, k, v = (t.requires_grad_() for t in _qkv(1, 1, 2, 10, 32, torch.float32, device))
    sk.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, backend="triton").square().sum().backward()
    leaves = [t.detach().clone().requires_grad_() for t in (q, k, v)]
    ref.frame_stride_attention(*leaves, num_frames=2, r_kv=1, scale=32**-0.5).square().sum().backward()
    for got, want in zip((q, k, v), leaves, strict=True):
        torch.testing.assert_close(got.grad, want.grad, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("dtype", DTYPES)
def test_asym_sdpa_backend_triton_attention_only(device, dtype):
    # r_q = 1 needs no matching or merge kernel: the Triton attention is the only fused step.
    S, P = 6, 5 + 16
    q, k, v = _qkv(1, 2, S, P, 32, dtype, device, seed=23)
    got = sk.asym_sdpa(q, k, v, num_frames=S, r_q=1, r_kv=3, backend="triton")
    hi = ref.frame_stride_attention(q.float(), k.float(), v.float(), num_frames=S, r_kv=3)
    lo = sk.asym_sdpa(q, k, v, num_frames=S, r_q=1, r_kv=3, backend="torch")
    assert_within_2x(got, hi, lo)


def test_asym_sdpa_backend_triton_full(device):
    # Full pipeline: merged queries (r_q = 2) into the fused attention; compared with the same plan's
    # reference attention so that near-tie differences in matching cannot flake the test.
    S, P = 6, 5 + 16
    q, k, v = _qkv(1, 2, S, P, 32, torch.float32, device, seed=29)
    got = sk.asym_sdpa(q, k, v, num_frames=S, r_q=2, r_kv=2, backend="triton")
    plan = sk.plan_merge(q, num_frames=S, r_q=2, backend="triton")
    qm = sk.merge(q, plan, backend="torch")
    expected = sk.unmerge(sk.frame_stride_attention(qm, k, v, num_frames=S, r_kv=2, backend="torch"), plan)
    torch.testing.assert_close(got, expected, atol=1e-4, rtol=1e-4)


# ----------------------------------------------------------------------------- tiles and cold start (no GPU needed)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("D", tfa.SUPPORTED_HEAD_DIMS)
@pytest.mark.parametrize("arch", [80, 89, 90, 100])
def test_tile_table_fits_shared_memory(D, dtype, arch):
    for tma in (True, False):
        c = tfa.tile_config(D, dtype, arch, tma=tma)
        es = torch.empty(0, dtype=dtype).element_size()
        smem = es * D * (c["BLOCK_M"] + 2 * c["BLOCK_N"] * c["num_stages"])
        assert smem <= (227 if arch >= 90 else 163) * 1024, c
        assert c["maxnreg"] is None or (tma and arch >= 90), c  # the cap only where the compile report shows it fits


def test_interpreter_runs_the_gpu_table_with_smaller_tiles():
    for dtype in (torch.float32, torch.float16):
        for D in tfa.SUPPORTED_HEAD_DIMS:
            gpu = tfa.tile_config(D, dtype, 90)
            small = tfa._interpreter_tiles(gpu)
            assert small["BLOCK_M"] <= gpu["BLOCK_M"] and small["BLOCK_N"] <= gpu["BLOCK_N"]
            rest = lambda c: {k: v for k, v in c.items() if not k.startswith("BLOCK_") and k != "num_stages"}
            assert rest(small) == rest(gpu)


_COLD_START_SCRIPT = r"""
import json
import torch
from aot import launch_key as key
from spark3r_kernels.plan import merge_layout, plan_from_matches
from spark3r_kernels.triton import attention as A, matching as M, merge_unmerge as MU


def attention(S, P=1374, H=16, D=64, dtype=torch.bfloat16, packed=True, tma=True):
    # VGGT-like: packed qkv (token stride 3*H*D), merged contiguous queries, schedule r_q(S), r_kv = ceil(S/40)
    r_q, r_kv = (1 if S <= 100 else 2 if S <= 300 else 3 if S <= 500 else 4), max(1, -(-S // 40))
    N = S * P
    qkv = torch.empty(1, N, 3, H, D, dtype=dtype, device="meta")
    k = qkv[:, :, 1].transpose(1, 2) if packed else torch.empty(1, H, N, D, dtype=dtype, device="meta")
    q = torch.empty(1, H, -(-N // r_q), D, dtype=dtype, device="meta")
    out = torch.empty_like(q)
    lse = torch.empty(q.shape[:3], dtype=torch.float32, device="meta")
    cfg = A.tile_config(D, dtype, 90, tma=tma)
    grid, args, kwargs = A._launch_args(q, k, k, out, lse, num_frames=S, r_kv=r_kv, scale=D**-0.5, config=cfg,
                                        use_tma=tma)
    return key(A._frame_stride_fwd, args, kwargs)


def match_and_merge(S, P=1374, H=16, D=64):
    # VGGT's q (meta: only strides and dtype matter), a real layout and plan on the CPU.
    layout = merge_layout(num_frames=S, tokens_per_frame=P, patch_hw=(37, 37), num_special=5, r_q=4)
    q = torch.empty(1, S * P, 3, H, D, dtype=torch.bfloat16, device="meta")[:, :, 0].transpose(1, 2)
    inv = torch.empty(1, S * P, device="meta")
    finite = torch.empty(1, S * P, dtype=torch.bool, device="meta")
    out = (torch.empty(1, layout.num_sources, device="meta"),
           torch.empty(1, layout.num_sources, dtype=torch.int64, device="meta"), finite)
    # The matching's launches, one prep and one match per chunk of groups, then the decode, as on Hopper
    matching = M._packed_launches(q, layout, out, config=M.packed_match_config(q.dtype, 90), use_tma=True)
    per_kernel = {}
    for fn, _, args, kwargs in matching:
        per_kernel.setdefault(fn.__name__, set()).add(key(fn, args, kwargs))
    scores = torch.zeros(1, layout.num_sources)
    best = layout.dst_index[layout.dst_offsets[layout.src_group]][None].clone()
    plan = plan_from_matches(scores, best, torch.ones(1, S * P, dtype=torch.bool), layout)
    y = torch.empty(1, H, plan.num_rows, D, dtype=q.dtype, device="meta")
    launches = [
        (M._prep_kernel, M._inv_norm_launch(q, inv, finite)),
        (MU._merge_kernel, MU._merge_launch(q, plan, y)),
        (MU._unmerge_kernel, MU._unmerge_launch(y, plan, torch.empty_like(q))),
    ]
    keys = [key(fn, args, kwargs) for fn, (_, args, kwargs) in launches]
    # every chunk's launch of a kernel must share one key too: the sorted distinct keys of each
    return keys + [sorted(per_kernel[n]) for n in ("_prep_kernel", "_match_packed_kernel", "_decode_kernel")]


frames = [200, 333, 500, 1000, 1001]
res = {
    "attention": [attention(S) for S in frames],
    "attention_pointers_unpacked": [attention(S, packed=False, tma=False) for S in frames],
    "attention_d128_fp16": [attention(S, D=128, dtype=torch.float16) for S in frames],
    "other_P": attention(200, P=1025),
    "match_merge": [match_and_merge(S) for S in (200, 333, 1000, 1001)],
}
print(json.dumps(res))
"""


def test_new_frame_count_reuses_the_compiled_kernels():
    """Cold start: a video of a new length (same P, D, dtype) must not compile again. Triton's own binder computes
    the compiled-kernel cache key of each launch for several frame counts (sm_90 target, no GPU): the keys of
    the attention, inverse-norm, merge, unmerge and matching (prep, match, decode: every chunk's launch) kernels
    must not change with S, while a new P (a compile-time constant, one compile per resolution) must."""
    keys = aot.run(_COLD_START_SCRIPT)
    for name in ("attention", "attention_pointers_unpacked", "attention_d128_fp16"):
        assert len(set(keys[name])) == 1, f"{name}: the compiled-kernel key changes with the frame count"
    assert keys["other_P"] != keys["attention"][0]
    for i, kernel in enumerate(("inverse norms", "merge", "unmerge", "prep", "match", "decode")):
        runs = [k[i] if i < 3 else tuple(k[i]) for k in keys["match_merge"]]
        assert len(set(runs)) == 1, f"{kernel}: the key changes with the frame count"
        assert i < 3 or len(runs[0]) == 1, f"{kernel}: the chunks of one launch compile different kernels"


# ----------------------------------------------------------------------------- compiled path (no GPU needed)
_COMPILE_SCRIPT = r"""
import json, sys
from aot import compile_sm90, report
from spark3r_kernels.triton import attention as A

results = []
for case in json.loads(sys.argv[1]):
    dt = case["dtype"]
    cfg = A.tile_config(case["D"], {"bf16": A.torch.bfloat16, "fp16": A.torch.float16, "fp32": A.torch.float32}[dt],
                        90, tma=case["USE_TMA"])
    if "tile" in case:  # a candidate instead of the default
        cfg = A._cfg(*case["tile"], maxnreg=case.get("maxnreg"), q_in_registers=case["q_in_registers"])
    sig = {n: "*" + dt for n in ("Q", "K", "V", "Out")}
    sig["Lse"] = "*fp32" if case["lse"] else "constexpr"
    for n in ("qb", "qh", "qm", "kb", "kh", "kn", "vb", "vh", "vn", "ob", "oh", "om"):
        sig["stride_" + n] = "i64" if n.endswith("b") else "i32"
    sig.update(H="i32", LQ="i32", S="i32", NUM_KEPT="i32", R_KV="i32", QK_SCALE="fp32")
    const = dict(P=1374, HEAD_DIM=case["D"], BLOCK_M=cfg["BLOCK_M"], BLOCK_N=cfg["BLOCK_N"], USE_TMA=case["USE_TMA"],
                 DOT_PRECISION=A.dot_precision(A.torch.float32 if dt == "fp32" else A.torch.float16),
                 RETURN_LSE=case["lse"], Q_IN_REGISTERS=cfg["q_in_registers"])
    if not case["lse"]:
        const["Lse"] = None
    sig.update({k: "constexpr" for k in const})
    aligned = [n for n, t in sig.items() if (t.startswith("*") or n.startswith("stride_")) and t != "constexpr"]
    opts = dict(num_warps=cfg["num_warps"], num_stages=cfg["num_stages"])
    if cfg["maxnreg"]:
        opts["maxnreg"] = cfg["maxnreg"]
    k = compile_sm90(A._frame_stride_fwd, sig, const, aligned, **opts)
    results.append({**case, **cfg, **report(k), "cp_async": k.asm["ptx"].count("cp.async.cg")})
print(json.dumps(results))
"""

# The default config of each (dtype, head dim, load path) the package runs on Hopper, compiled as for VGGT's P.
_SM90_CASES = [
    {"dtype": "bf16", "D": 64, "USE_TMA": True, "lse": False},
    {"dtype": "bf16", "D": 64, "USE_TMA": True, "lse": True},
    {"dtype": "bf16", "D": 64, "USE_TMA": False, "lse": False},
    {"dtype": "fp16", "D": 32, "USE_TMA": True, "lse": False},
    {"dtype": "bf16", "D": 128, "USE_TMA": True, "lse": False},
    {"dtype": "bf16", "D": 128, "USE_TMA": False, "lse": False},
    {"dtype": "fp32", "D": 64, "USE_TMA": True, "lse": False},
    {"dtype": "fp32", "D": 128, "USE_TMA": False, "lse": False},
]


def test_default_configs_compile_for_sm90_on_tensor_cores_without_spills():
    """The compiled path (never run by the interpreter), each default config for sm_90 on this GPU-less machine,
    in a subprocess without TRITON_INTERPRET: wgmma dots, TMA tile loads (or pipelined cp.async copies on the
    pointer fallback), no local-memory spills; the 128-register config keeps two programs per SM."""
    for r in aot.run(_COMPILE_SCRIPT, json.dumps(_SM90_CASES)):
        ops = r["ops"]
        assert ops.get("HGMMA" if r["BLOCK_M"] >= 64 else "HMMA", 0) > 0, r  # wgmma needs 64-row tiles
        assert (ops.get("UTMALDG", 0) > 0) if r["USE_TMA"] else (r["cp_async"] > 0), r
        assert r["stack"] == 0 and r["local"] == 0, f"spills: {r}"
        if r["maxnreg"]:
            assert r["regs"] <= r["maxnreg"] and r["smem"] <= 227 * 1024 // 2, r


# Candidates with q left in shared memory (bench/gpu_attention.py --candidates):
# (BLOCK_M, BLOCK_N, warps, stages, register cap or None).
_SMEM_Q_TILES = {
    64: [(128, 64, 8, 2, None), (64, 64, 4, 2, None), (64, 128, 4, 2, None), (128, 128, 8, 1, 128)],
    128: [(128, 64, 8, 1, 128), (128, 32, 8, 2, None), (64, 64, 4, 2, None)],
}


@pytest.mark.parametrize("D", sorted(_SMEM_Q_TILES))
def test_q_in_shared_memory_lets_ptxas_pipeline_the_wgmma_steps(D):
    """bf16, sm_90: with q in registers (the default; D = 64 under the 128-register cap, D = 128 at 126
    registers uncapped) ptxas waits after every wgmma step; q left in shared memory frees the registers it needs
    to issue a dot's steps back to back, with no spill, at tiles that keep two or more programs per SM."""
    base = {"dtype": "bf16", "D": D, "USE_TMA": True, "lse": False}
    cases = [{**base, "tile": list(t[:4]), "maxnreg": t[4], "q_in_registers": False} for t in _SMEM_Q_TILES[D]]
    default, *candidates = aot.run(_COMPILE_SCRIPT, json.dumps([base, *cases]))
    assert "HH" not in default["wgmma"] and default["wgmma"].count("H") > 0, default["wgmma"]
    for r in candidates:
        assert "HHHH" in r["wgmma"] and r["stack"] == 0 and r["local"] == 0, r
        programs_per_sm = min(65536 // (r["regs"] * 32 * r["num_warps"]), 227 * 1024 // r["smem"])
        assert programs_per_sm >= 2, r


# ----------------------------------------------------------------------------- the warp-specialized kernel (Gluon)
def _on_hopper() -> bool:
    return torch.cuda.is_available() and torch.cuda.get_device_capability() == (9, 0)


def test_kernel_argument_is_checked(device):
    q, k, v = _qkv(1, 1, 2, 10, 32, torch.float32, device)
    with pytest.raises(ValueError, match=r"kernel must be one of \('auto', 'triton', 'warp_specialized'\), got 'x'"):
        tfa.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, scale=0.1, kernel="x")
    # fp32 at D = 32 never runs warp-specialized: the error names the first condition that fails
    with pytest.raises(ValueError, match=r"kernel='warp_specialized' cannot run these inputs: it (runs|needs|is)"):
        tfa.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, scale=0.1, kernel="warp_specialized")
    # "triton" and "auto" run this module's kernel here
    a = tfa.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, scale=0.1, kernel="triton")
    assert torch.equal(a, tfa.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, scale=0.1))


_WS_SCRIPT = r"""
import json, sys
from aot import barrier_protocol, report
import triton
from triton.backends.compiler import GPUTarget
from triton.experimental.gluon._runtime import GluonASTSource
from spark3r_kernels.triton import attention_ws as W

results = []
for case in json.loads(sys.argv[1]):
    options = {k.upper(): case[k] for k in ("unroll", "fma_every") if k in case}
    P = case.get("P", 1374)
    cfg = W.for_frame_size({**W.ws_config(case["D"]), **options}, P, case["D"])  # as the launcher compiles it
    fn = W._frame_stride_fwd_ws
    sig = {n: "i32" for n in fn.arg_names}
    sig.update({n: "*" + case["dtype"] for n in ("Q", "K", "V", "Out")}, Lse="*fp32", QK_SCALE="fp32")
    sig.update({n: "i64" for n in ("stride_qb", "stride_kb", "stride_vb", "stride_ob")})
    const = dict(P=P, HEAD_DIM=case["D"], BLOCK_M=cfg["BLOCK_M"], BLOCK_N=cfg["BLOCK_N"], STAGES=cfg["STAGES"],
                 NEG_SCALE=case["neg"], RETURN_LSE=case["lse"], UNROLL=cfg["UNROLL"], FMA_EVERY=cfg["FMA_EVERY"])
    sig.update({k: "constexpr" for k in const})
    aligned = [n for n in fn.arg_names if n in ("Q", "K", "V", "Out") or (n.startswith("stride_") and n[-1] != "b")]
    attrs = {(fn.arg_names.index(n),): [["tt.divisibility", 16]] for n in aligned}
    src = GluonASTSource(fn=fn, signature=sig, attrs=attrs,
                         constexprs={(fn.arg_names.index(k),): v for k, v in const.items()})
    opts = dict(num_warps=cfg["num_warps"], maxnreg=cfg["maxnreg"])
    k = triton.compile(src, target=GPUTarget("cuda", 90, 32), options=opts)
    sass = report(k)
    # the instructions of each loop that computes exp2 (the consumers' main loops)
    import os, re, subprocess, tempfile
    tool = os.path.join(os.path.dirname(triton.backends.nvidia.__file__), "bin", "cuobjdump")
    with tempfile.NamedTemporaryFile(suffix=".cubin", delete=False) as f:
        f.write(k.asm["cubin"])
    text = subprocess.run([tool, "--dump-sass", f.name], capture_output=True, text=True).stdout
    os.unlink(f.name)
    ins = [(int(a, 16), t) for a, t in re.findall(r"/\*([0-9a-f]{4,})\*/\s+(.*?);", text)]
    spans = []  # (start, end) of every backward branch's loop that computes exp2 and issues wgmma
    for at, t in ins:
        m = re.match(r"(?:@!?U?P\w+\s+)?BRA\S*\s+(?:`\()?0x([0-9a-f]+)", t)
        if m and int(m.group(1), 16) < at:
            body = [x for a, x in ins if int(m.group(1), 16) <= a <= at]
            # (the partitions' dispatch also branches back, over everything: it resizes registers)
            if any("MUFU.EX2" in x for x in body) and any("HGMMA" in x for x in body) and not any(
                "USETMAXREG" in x for x in body
            ):
                spans.append((int(m.group(1), 16), at))
    loops = []
    for lo, hi in spans:  # innermost only: a branch inside a loop (the frame-tail mask) closes a longer span
        if not any((a, b) != (lo, hi) and lo <= a and b <= hi for a, b in spans):
            ops = [x.split()[1] if x.startswith("@") else x.split()[0] for a, x in ins if lo <= a <= hi]
            loops.append({"counts": {o: ops.count(o) for o in set(ops)}, "seq": ops})
    setmaxnreg = sorted(set(re.findall(r"USETMAXREG\.(\w+)\.CTAPOOL (?:UP0, )?(0x[0-9a-f]+)", text)))
    results.append({**case, **cfg, **sass, "ex2_loops": loops, "setmaxnreg": setmaxnreg,
                    "barriers": barrier_protocol(k)})
print(json.dumps(results))
"""


# Per consumer warpgroup, the steps that issue the next tile's scores GEMM and this tile's P.V before their one
# wait, at P = 1374, by (D, steps per loop iteration): one step per iteration: the full tiles' loop, a frame's
# masked last tile, the last frame's loop (3). Two at D = 64 (10 full tiles and a tail per frame): the loop's
# 2, the tail, the last frame's loop's 2 (5). Two at D = 128 (21 full tiles and a tail): the loop's 2 and its
# odd step out, the tail, the last frame's 2 and odd step (7).
_WS_OVERLAPPED_STEPS = {(64, 1): 3, (128, 1): 3, (64, 2): 5, (128, 2): 7}


def test_warp_specialized_kernel_compiles_for_sm90_with_the_fa3_schedule():
    """The Gluon kernel, compiled for sm_90 here (no GPU, no interpreter for Gluon): no spills; TMA loads; each
    barrier's arrival count met by one thread of each arriving warp or warpgroup; the producer warp gives registers back
    and the consumers take 240; no wgmma serialized (ptxas waits after each one when it cannot pipeline them); in each
    consumer's loop over full tiles, the exponentials of tile t are issued among the steps of tile t+1's scores GEMM,
    one exp2 per score (plus one per row for the rescale), one wait per tile, no mask and no shared-memory traffic (P
    goes from the scores' accumulator to the P.V operand in registers). With two steps per loop iteration, the loops
    move no score registers."""
    cases = [{"dtype": dt, "D": D, "neg": neg, "lse": lse} for dt in ("bf16", "fp16") for D in (64, 128)
             for neg, lse in ((False, True), (True, False))]  # fmt: skip
    cases += [{"dtype": "bf16", "D": D, "neg": False, "lse": True, "unroll": 3 - tfa._ws.ws_config(D)["UNROLL"]}
              for D in (64, 128)]  # fmt: skip
    cases += [{"dtype": dt, "D": 64, "neg": False, "lse": False, "unroll": 2, "fma_every": 8}
              for dt in ("bf16", "fp16")]  # fmt: skip
    for r in aot.run(_WS_SCRIPT, json.dumps(cases)):
        unroll, fma_every = r["UNROLL"], r["FMA_EVERY"]
        assert r["stack"] == 0 and r["local"] == 0, f"spills: {r}"
        assert r["smem"] <= 227 * 1024 and r["ops"].get("UTMALDG", 0) > 0, r
        assert ["DEALLOC", "0x18"] in r["setmaxnreg"] and ["TRY_ALLOC", "0xf0"] in r["setmaxnreg"], r["setmaxnreg"]
        # q's barrier and the ready ring wait for the producer's TMA (one expect, from one thread of its warp);
        # the empty ring for one arrival per consumer warpgroup (one thread of each)
        barriers = r["barriers"]
        assert barriers["init"] == {"1": r["STAGES"] + 1, "2": r["STAGES"]}, barriers
        assert set(barriers["arrive"]) == {"arrive: one per warpgroup", "expect_tx: one per warp"}, barriers
        # Per consumer warpgroup: the scores GEMM of the next tile and this tile's P.V, then one wait, in the
        # steps of full tiles, of a frame's masked last tile and of the last frame; the very last tile: P.V only.
        both = "H" * (r["D"] // 16 + r["BLOCK_N"] // 16) + "w"
        expected = 2 * _WS_OVERLAPPED_STEPS[r["D"], unroll]
        assert r["wgmma"].count(both) == expected and "HwHw" not in r["wgmma"], r["wgmma"]
        # the loops over full tiles: the non-last frames' and the last frame's, in each consumer
        assert len(r["ex2_loops"]) == 4, [loop["counts"] for loop in r["ex2_loops"]]
        rows_per_thread = 2  # a warpgroup's 64 rows over 4 warps of 8 row-pairs
        scores_gemm = f"HGMMA.64x{r['BLOCK_N']}x16."  # fp16 and bf16 name their input type differently
        for loop in r["ex2_loops"]:
            ops, seq = loop["counts"], loop["seq"]
            scores = 64 * r["BLOCK_N"] // 128  # a thread's share of a 64-row score tile
            on_fma = scores // fma_every if fma_every else 0
            assert ops["MUFU.EX2"] == unroll * (scores - on_fma + rows_per_thread), ops
            assert not any(o.startswith(("LDS", "STS", "LDL", "STL", "LDSM", "STSM")) for o in ops), ops
            assert ops.get("FSEL", 0) < 16, ops  # unmasked: the frame-tail select is 64 per thread
            assert ops.get("WARPGROUP.DEPBAR.LE", 0) == unroll, ops
            if unroll == 2:  # the scores of a tile stay in the registers their GEMM wrote
                assert ops.get("MOV", 0) < 16, ops  # 64 a tile: the copies two steps per iteration remove
            # the exponentials of each tile are issued between the next tile's scores GEMM steps
            gemm = [i for i, o in enumerate(seq) if o.startswith(scores_gemm)]
            assert len(gemm) == unroll * r["D"] // 16, (scores_gemm, ops)
            for step in range(unroll):
                first, last = gemm[step * r["D"] // 16], gemm[(step + 1) * r["D"] // 16 - 1]
                assert any(first < i < last for i, o in enumerate(seq) if o == "MUFU.EX2"), (step, seq)


needs_hopper = pytest.mark.skipif(not _on_hopper(), reason="the warp-specialized kernel runs on Hopper GPUs")


@needs_hopper
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("D", [64, 128])
@pytest.mark.parametrize(
    ("B", "H", "S", "P", "r_kv", "q_rows"),
    [(1, 2, 7, 45, 3, slice(3, 200, 2)), (2, 3, 5, 200, 2, slice(0, 777)), (1, 2, 1, 136, 1, slice(None)),
     (1, 1, 5, 129, 9, slice(0, 13)), (1, 2, 40, 1374 // 8, 5, slice(None))],
)  # fmt: skip
def test_warp_specialized_matches_the_reference(B, H, S, P, r_kv, q_rows, D, dtype):
    q, k, v = _qkv(B, H, S, P, D, dtype, "cuda", packed=True, seed=S + P)
    _check(q[:, :, q_rows], k, v, num_frames=S, r_kv=r_kv, kernel="warp_specialized", what=f"ws S={S} P={P}")


def test_warp_specialized_schedule_options_compile_without_spills_at_model_frame_sizes():
    """Both schedule options on, at the frame sizes of the supported models (DA3 at 504x378 and 518x518, VGGT
    at 518x392 and 518x518) and at a frame of three full tiles, as the launcher compiles them: no local-memory
    traffic in the tile loops (at most a few values stored once for the epilogue), no score register moves
    with two steps per iteration; three full tiles at D = 64 (P = 400) run one step per iteration."""
    sizes = {64: (400, 973, 1041, 1370), 128: (973, 1041)}
    cases = [{"dtype": "bf16", "D": D, "neg": False, "lse": True, "unroll": 2, "fma_every": 8, "P": P}
             for D, ps in sizes.items() for P in ps]  # fmt: skip
    for r in aot.run(_WS_SCRIPT, json.dumps(cases)):
        assert r["UNROLL"] == (1 if r["P"] == 400 else 2), (r["P"], r["UNROLL"])
        assert r["stack"] <= 32 and r["local"] == 0, f"spills: D={r['D']} P={r['P']} stack {r['stack']}"
        assert "HwHw" not in r["wgmma"] and len(r["ex2_loops"]) == 4, (r["P"], r["wgmma"])
        for loop in r["ex2_loops"]:
            ops = loop["counts"]
            assert not any(o.startswith(("LDL", "STL", "LDS", "STS")) for o in ops), (r["P"], ops)
            assert r["UNROLL"] == 1 or ops.get("MOV", 0) < 16, (r["P"], ops)  # 64 a tile: the copies


# The schedule options beside the default, (UNROLL, FMA_EVERY), on the ways a frame's steps split (BLOCK_N = 128 at
# D = 64, 64 at D = 128): one partial tile (P = 45: the tail late); two full tiles (256); 10 full tiles and a
# tail (1374 at D = 64: the tail late); 7 and a tail (973 at D = 64: the odd step out, then the tail); 3 and a
# tail (400 at D = 64: one step per iteration, see for_frame_size); 3 full tiles (192 at D = 128: the last one
# late); 21 and a tail (1374 at D = 128). Each case is one compile (P is a compile-time constant): a short list.
_WS_SCHEDULE_CASES = [
    # (D, P, dtype, S, r_kv, scale)
    (64, 45, torch.float16, 4, 1, -0.3),
    (64, 256, torch.bfloat16, 5, 2, None),
    (64, 1374, torch.bfloat16, 3, 2, None),
    (64, 973, torch.bfloat16, 3, 3, None),
    (64, 400, torch.bfloat16, 4, 2, None),
    (128, 192, torch.float16, 4, 1, -0.3),
    (128, 1374, torch.bfloat16, 3, 2, None),
]


@needs_hopper
@pytest.mark.parametrize(("unroll", "fma_every"), [(2, 0), (2, 8)])
@pytest.mark.parametrize(("D", "P", "dtype", "S", "r_kv", "scale"), _WS_SCHEDULE_CASES)
def test_warp_specialized_schedule_options_match_the_reference(D, P, dtype, S, r_kv, scale, unroll, fma_every):
    ws = tfa._ws
    scale = D**-0.5 if scale is None else scale
    config = {**ws.ws_config(D), "UNROLL": unroll, "FMA_EVERY": fma_every}
    q, k, v = _qkv(2, 2, S, P, D, dtype, "cuda", packed=True, seed=P + S)
    q = q[:, :, 1 : S * P : 3]
    out = poison_like(torch.empty(q.shape, dtype=q.dtype, device=q.device))
    lse = torch.full(q.shape[:3], float("nan"), device=q.device)
    c = tfa._log2_scale(scale)
    ws.frame_stride_attention_ws(q, k, v, out, lse, num_frames=S, r_kv=r_kv, qk_scale_log2=c, config=config)
    what = f"ws UNROLL={unroll} FMA_EVERY={fma_every} P={P} {dtype}"
    _assert_matches_reference(out, q, k, v, num_frames=S, r_kv=r_kv, scale=scale, what=what)
    kk = ref.kept_frames(k.float(), S, r_kv)
    expected = torch.logsumexp(scale * q.float() @ kk.transpose(-1, -2), dim=-1)
    torch.testing.assert_close(lse, expected, atol=2e-3, rtol=1e-5)


@needs_hopper
@pytest.mark.parametrize("scale", [0.17, -0.3, 0.0])
def test_warp_specialized_scale_and_lse(scale):
    q, k, v = _qkv(2, 2, 5, 45, 64, torch.bfloat16, "cuda", seed=7)
    _check(q, k, v, num_frames=5, r_kv=2, scale=scale, kernel="warp_specialized", what=f"ws scale={scale}")
    out, lse = tfa.frame_stride_attention(q, k, v, num_frames=5, r_kv=2, scale=scale, return_lse=True,
                                          kernel="warp_specialized")  # fmt: skip
    kk = ref.kept_frames(k.float(), 5, 2)
    expected = torch.logsumexp(scale * q.float() @ kk.transpose(-1, -2), dim=-1)
    torch.testing.assert_close(lse, expected, atol=2e-3, rtol=1e-5)


@needs_hopper
@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_warp_specialized_never_reads_pruned_frames(value):
    q, k, v = _qkv(1, 2, 4, 45, 64, torch.bfloat16, "cuda", seed=3)
    clean = tfa.frame_stride_attention(q, k, v, num_frames=4, r_kv=2, scale=0.125, kernel="warp_specialized")
    k, v = k.clone(), v.clone()
    k[:, :, 45:90] = value  # frame 1, where frame 0's last 128-row tile reaches
    v[:, :, 45:90] = value
    got = tfa.frame_stride_attention(q, k, v, num_frames=4, r_kv=2, scale=0.125, kernel="warp_specialized")
    assert_equal(got, clean, f"output with {value} in a pruned frame")


def test_kernel_environment_variable_replaces_auto(device, monkeypatch):
    q, k, v = _qkv(1, 1, 2, 10, 32, torch.float32, device)
    monkeypatch.setenv("SPARK3R_ATTENTION_KERNEL", "triton")
    a = tfa.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, scale=0.1)
    # The variable's "warp_specialized" is a preference: inputs the Gluon kernel cannot run (here fp32 at D = 32)
    # run the Triton kernel, so one variable can switch a whole model.
    monkeypatch.setenv("SPARK3R_ATTENTION_KERNEL", "warp_specialized")
    assert torch.equal(tfa.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, scale=0.1), a)
    # an explicit kernel= wins over the variable
    assert torch.equal(tfa.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, scale=0.1, kernel="triton"), a)
    monkeypatch.setenv("SPARK3R_ATTENTION_KERNEL", "fastest")
    with pytest.raises(ValueError, match=r"SPARK3R_ATTENTION_KERNEL must be one of .*got 'fastest'"):
        tfa.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, scale=0.1)


def test_log2_scale_keeps_the_sign_and_fp32_normal_range():
    assert tfa._log2_scale(0.125) == 0.125 * 1.4426950408889634
    for tiny in (0.0, -0.0, 1e-50, 2.0**-140):
        assert tfa._log2_scale(tiny) == 2.0**-126, tiny
    assert tfa._log2_scale(-1e-50) == -(2.0**-126)
    assert tfa._log2_scale(-(2.0**-100)) == -(2.0**-100) * 1.4426950408889634  # an fp32 normal: unchanged


def test_tma_path_refuses_a_zero_row_stride():
    # The gradient of a sum over rows is an expanded tensor: row stride 0, not a valid descriptor stride.
    x = torch.empty(1, 2, 1, 64, dtype=torch.float16).expand(1, 2, 40, 64)
    assert x.stride(-2) == 0 and not tfa._tma_ok(x)
    assert tfa._tma_ok(torch.empty(1, 2, 40, 64, dtype=torch.float16))


def test_warp_specialized_launchers_install_the_descriptor_allocator(monkeypatch):
    """Each Gluon launcher can be called on its own (the GPU tests do): it installs the scratch allocator that
    device-side tensor descriptors need, which otherwise only the Triton launchers would have set."""
    ws = tfa._ws
    if not ws.GLUON_AVAILABLE:
        pytest.skip("this Triton has no Gluon")
    from triton.runtime._allocation import NullAllocator, _allocator

    class _Kernel:
        def __getitem__(self, grid):
            return lambda *args, **kw: seen.append(isinstance(_allocator.get(), NullAllocator))

    seen: list[bool] = []
    monkeypatch.setattr(ws, "_frame_stride_fwd_ws", _Kernel())
    q = torch.randn(1, 1, 8, 64, dtype=torch.float16)
    k = torch.randn(1, 1, 16, 64, dtype=torch.float16)
    token = _allocator.set(NullAllocator())
    try:
        ws.frame_stride_attention_ws(q, k, k, torch.empty_like(q), None, num_frames=2, r_kv=1, qk_scale_log2=0.2)
    finally:
        _allocator.reset(token)
    assert seen == [False]


# ----------------------------------------------------------------------------- exp2 on the FMA pipe (PTX text)
def _run_exp2_ptx(text: str, x: np.ndarray) -> np.ndarray:
    """The instructions of ``EXP2_ON_FMA_PTX`` executed in NumPy on fp32/uint32 registers (the input ``$in``,
    the result ``$out``): every opcode it uses, each with PTX's semantics (fma rounded once, from float64)."""
    regs: dict[str, np.ndarray] = {"$in": x.astype(np.float32).view(np.uint32)}

    def f(r):
        return regs[r].view(np.float32) if r in regs else np.float32(struct.unpack(">f", bytes.fromhex(r[2:]))[0])

    for line in text.splitlines():
        line = line.strip().rstrip(";")
        if not line or line in "{}" or line.startswith(".reg"):
            continue
        op, rest = line.split(None, 1)
        d, *a = [t.strip() for t in rest.split(",")]
        if op == "max.f32":  # PTX's max returns the other operand when one is NaN
            out = np.fmax(f(a[0]), f(a[1]))
        elif op == "setp.nan.f32":
            regs[d] = np.isnan(f(a[0])) | np.isnan(f(a[1]))
            continue
        elif op == "selp.b32":
            out = np.where(regs[a[2]], regs[a[0]], regs[a[1]]).astype(np.uint32)
        elif op == "add.rn.f32":
            out = (f(a[0]) + f(a[1])).astype(np.float32)
        elif op == "sub.rn.f32":
            out = (f(a[0]) - f(a[1])).astype(np.float32)
        elif op == "fma.rn.f32":
            out = (f(a[0]).astype(np.float64) * f(a[1]) + f(a[2])).astype(np.float32)
        elif op == "shl.b32":
            out = regs[a[0]] << np.uint32(int(a[1]))
        elif op == "add.s32":
            out = regs[a[0]] + regs[a[1]]
        else:
            raise AssertionError(f"unexpected PTX instruction {line!r}")
        regs[d] = np.asarray(out).view(np.uint32) if np.asarray(out).dtype != np.uint32 else np.asarray(out)
    return regs["$out"].view(np.float32)


def test_exp2_on_the_fma_pipe_is_exp2_within_fp16_rounding():
    """The PTX the warp-specialized kernel can run instead of MUFU's exp2 (one value in FMA_EVERY), executed
    instruction by instruction: relative error under 1e-4 on [-125, 0] (fp16's rounding of P is 4.9e-4), 1 at
    0, never negative or NaN, and a masked score (-inf) or an underflowing one gives a value no fp32 row sum
    sees, a NaN stays NaN (as through ex2: a NaN in a kept K row must reach the output); the group's operands: all
    but the last value through ex2, the last through this code."""
    ws = tfa._ws
    x = np.concatenate([-np.linspace(0, 125, 200_001), -np.geomspace(1e-7, 1, 1001), [0.0, -1e-30]])
    got = _run_exp2_ptx(ws.EXP2_ON_FMA_PTX % {"x": "$in", "y": "$out"}, x)
    want = np.exp2(x.astype(np.float32).astype(np.float64))
    assert np.max(np.abs(got / want - 1)) < 1e-4
    assert got[x == 0.0][0] == pytest.approx(1.0, abs=1e-4)
    tiny = _run_exp2_ptx(ws.EXP2_ON_FMA_PTX % {"x": "$in", "y": "$out"}, np.array([-np.inf, -126.0, -1e30, -200.0]))
    assert np.all(tiny >= 0) and np.all(tiny < 2.0**-120)
    nan = _run_exp2_ptx(ws.EXP2_ON_FMA_PTX % {"x": "$in", "y": "$out"}, np.array([np.nan, -np.nan, -3.0]))
    assert np.isnan(nan[:2]).all() and np.isfinite(nan[2])
    asm, constraints = ws.exp2_group_ptx(8)
    assert constraints == ",".join(["=r"] * 8 + ["r"] * 8)
    assert [f"ex2.approx.ftz.f32 ${i}, ${8 + i};" for i in range(7)] == asm.splitlines()[:7]
    assert "max.f32 x, $15," in asm and "selp.b32 $7, $15, j, n;" in asm and asm.count("ex2") == 7
