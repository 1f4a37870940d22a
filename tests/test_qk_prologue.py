"""The fused q/k prologue (LayerNorm over the head dim + 2-D RoPE + cast): kernel vs reference, reference vs
Depth-Anything-3's own modules, and the accelerated models' fused attention forward.

CPU runs the Triton kernel under the interpreter (float32/float16; conftest sets TRITON_INTERPRET=1).
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import types
import warnings
from collections import Counter
from pathlib import Path

import aot
import pytest
import torch
import torch.nn.functional as F
from helpers import (
    ATOL,
    assert_outputs_close,
    assert_within_2x,
    build_da3_small,
    gradient_frames,
    import_da3_attention,
    poison_like,
    stub_huggingface_hub,
)
from torch import nn

import spark3r_kernels as sk
from spark3r_kernels import ops, reference
from spark3r_kernels.integrations import prologue as pro
from spark3r_kernels.reference.norm_rope import rope_frequency_table
from spark3r_kernels.synthetic import rope_positions
from spark3r_kernels.triton._interpreter import interpreting

norm_rope = pytest.importorskip("spark3r_kernels.triton.norm_rope")

ROOT = Path(__file__).resolve().parents[1]
# CUDA where there is one (the compiled kernel), else the CPU under the interpreter (conftest sets it)
DEV = torch.device("cuda" if torch.cuda.is_available() else "cpu")
cpu_only = pytest.mark.skipif(DEV.type != "cpu", reason="CPU-specific behaviour (CPU autocast, the interpreter)")


# ----------------------------------------------------------------------------- inputs
def _packed_qkv(B, N, H, D, dtype=torch.float32, *, layout="linear", seed=0):
    """A (B, N, 3, H, D) view of a packed projection output. ``linear``: ``linear(x).reshape`` (contiguous);
    ``strided``: every other token of a wider buffer with padding per token; ``heads_outer``: memory ordered
    (B, N, H, 3, D), so q/k/v of one head are adjacent (stride of the 3-axis D, of the head axis 3D)."""
    gen = torch.Generator().manual_seed(seed)
    C = H * D
    if layout == "linear":
        return (torch.randn(B, N, 3 * C, generator=gen) * 2 + 0.5).to(DEV, dtype).reshape(B, N, 3, H, D)
    if layout == "strided":
        buf = (torch.randn(B, 2 * N, 3 * C + 8, generator=gen) * 2 + 0.5).to(DEV, dtype)
        return buf[:, ::2, 8:].unflatten(-1, (3, H, D))
    if layout == "heads_outer":
        buf = (torch.randn(B, N, H, 3, D, generator=gen) * 2 + 0.5).to(DEV, dtype)
        return buf.permute(0, 1, 3, 2, 4)
    raise ValueError(layout)


def _positions(B, S, hw, num_special, *, nodiff=False):
    """DA3's positions (B, S * P, 2) (``nodiff``: all patches at (1, 1), what DA3's global layers get)."""
    return rope_positions(B, S, hw, num_special, same_position=nodiff, device=DEV)


def _norm_params(D, seed, *, weight=True, bias=True):
    gen = torch.Generator().manual_seed(seed)
    w = torch.rand(D, generator=gen).to(DEV) + 0.5 if weight else None
    b = torch.randn(D, generator=gen).to(DEV) * 0.3 if bias else None
    return w, b


def _args(D, *, q_norm="affine", k_norm="affine", pos=None, base=100.0):
    def norm(kind, seed):
        if kind is None:
            return None, None, None
        w, b = _norm_params(D, seed, weight=kind != "plain", bias=kind == "affine")
        return w, b, 1e-5 if seed else 1e-6

    (qw, qb, qe), (kw, kb, ke) = norm(q_norm, 1), norm(k_norm, 2)
    rope_base = None if pos is None else base
    return dict(q_weight=qw, q_bias=qb, q_eps=qe, k_weight=kw, k_bias=kb, k_eps=ke, pos=pos, rope_base=rope_base)


def _run_fused(qkv, kw, out_dtype, **options):
    B, N, _, H, D = qkv.shape
    out = tuple(poison_like(torch.empty(B, H, N, D, dtype=out_dtype, device=DEV)) for _ in range(2))
    # 16 tokens per program: every test crosses several programs and ends in a partial one
    config = {"BLOCK_N": 16, "num_warps": 4}
    q, k = norm_rope.qk_prologue(qkv, **kw, out_dtype=out_dtype, out=out, config=config, **options)
    assert q is out[0] and k is out[1]
    assert torch.isfinite(q).all() and torch.isfinite(k).all(), "an output element was not written"
    return q, k


def _check_fp32(qkv, kw, *, ref_kw=None, atol=1e-5, rtol=1e-5):
    """The kernel's fp32 q and k vs the reference's (``ref_kw``: the reference's arguments, if not ``kw``)."""
    q, k = _run_fused(qkv, kw, torch.float32)
    q_ref, k_ref = reference.qk_prologue(qkv, **(kw if ref_kw is None else ref_kw))
    torch.testing.assert_close(q, q_ref, atol=atol, rtol=rtol)
    torch.testing.assert_close(k, k_ref, atol=atol, rtol=rtol)
    return q, k


def _check_2x(got, qkv, kw, out_dtype, what="output"):
    """Each of ``got`` (q, k) in ``out_dtype`` within the 2x rule of the reference's own cast."""
    hi = reference.qk_prologue(qkv, **kw, out_dtype=torch.float32)
    lo = reference.qk_prologue(qkv, **kw, out_dtype=out_dtype)
    for g, h, lo_ in zip(got, hi, lo, strict=True):
        assert g.dtype == out_dtype
        assert_within_2x(g, h, lo_, what=what)
    return hi


# ----------------------------------------------------------------------------- kernel vs reference
@pytest.mark.parametrize("D", [64, 128, 32])
@pytest.mark.parametrize("layout", ["linear", "strided", "heads_outer"])
def test_kernel_matches_reference_fp32(D, layout):
    B, S, hw, special = 2, 3, (3, 4), 1
    N = S * (special + hw[0] * hw[1])  # 39 tokens: odd, several programs and a partial last one
    q, _ = _check_fp32(_packed_qkv(B, N, 3, D, layout=layout), _args(D, pos=_positions(B, S, hw, special)))
    assert q.is_contiguous() and q.shape == (B, 3, N, D)


@pytest.mark.parametrize("q_norm, k_norm", [("affine", None), (None, "plain"), ("weight", "affine"), (None, None)])
@pytest.mark.parametrize("rope", [True, False])
def test_kernel_norm_and_rope_variants(q_norm, k_norm, rope):
    """Identity norms, LayerNorm without affine / without bias, and no RoPE (the prologue is then a split + cast)."""
    B, S, hw, special, D = 1, 2, (2, 3), 5, 64  # 5 special tokens (VGGT's count)
    N = S * (special + hw[0] * hw[1])
    qkv = _packed_qkv(B, N, 2, D, layout="strided", seed=3)
    q, _ = _check_fp32(qkv, _args(D, q_norm=q_norm, k_norm=k_norm, pos=_positions(B, S, hw, special) if rope else None))
    if q_norm is None and not rope:
        assert torch.equal(q, qkv[:, :, 0].transpose(1, 2)), "a pure split must copy q exactly"


@pytest.mark.parametrize("dtype", [torch.float16, torch.float32])
@pytest.mark.parametrize("out_dtype", [torch.float16, torch.float32])
def test_kernel_half_precision_two_x_rule(dtype, out_dtype):
    """fp32 math inside, one rounding at the end: the kernel's error vs the fp32 result is within twice the
    rounding of the cast itself (the reference's own cast) plus ATOL."""
    B, S, hw, special, D = 2, 2, (3, 3), 1, 64
    N = S * (special + hw[0] * hw[1])
    qkv = _packed_qkv(B, N, 2, D, dtype, seed=4)
    kw = _args(D, pos=_positions(B, S, hw, special))
    _check_2x(_run_fused(qkv, kw, out_dtype), qkv, kw, out_dtype, what=f"{dtype} -> {out_dtype}")


def test_kernel_positions_broadcast_int32_strided_and_large():
    """One set of positions for every batch element (batch stride 0), int32 positions read through a strided
    view, and positions far beyond a patch grid (the kernel computes angles, it has no table)."""
    B, N, H, D = 3, 21, 2, 32
    qkv = _packed_qkv(B, N, H, D, seed=5)
    gen = torch.Generator().manual_seed(6)
    wide = torch.randint(0, 5000, (1, N, 3), generator=gen, dtype=torch.int32).to(DEV)
    pos = wide[..., 1:]  # (1, N, 2), strides (3N, 3, 1)
    kw = _args(D, pos=pos)
    # cos/sin of angles up to ~5000 rad: fp32 argument reduction differs between libraries by a few ulp of 5000
    _check_fp32(qkv, kw, ref_kw=dict(kw, pos=pos.expand(B, N, 2).long()), atol=2e-4, rtol=1e-4)


@pytest.mark.parametrize("D", [12, 20])
def test_kernel_head_dims_whose_quarter_is_not_a_power_of_two(D):
    B, N, H = 1, 17, 2
    qkv = _packed_qkv(B, N, H, D, seed=7)
    _check_fp32(qkv, _args(D, pos=torch.randint(0, 9, (B, N, 2), generator=torch.Generator().manual_seed(8)).to(DEV)))


def test_kernel_no_tokens_and_bad_input():
    empty = torch.empty(2, 0, 3, 2, 64, device=DEV)
    q, k = norm_rope.qk_prologue(empty, q_eps=1e-5, k_eps=1e-5)
    assert q.shape == (2, 2, 0, 64) and k.shape == (2, 2, 0, 64)
    qkv = _packed_qkv(1, 5, 2, 64)
    with pytest.raises(ValueError, match="multiple of 4"):
        norm_rope.qk_prologue(torch.randn(1, 5, 3, 2, 6, device=DEV))
    with pytest.raises(ValueError, match=r"qkv must be \(B, N, 3, H, D\)"):
        norm_rope.qk_prologue(torch.randn(1, 5, 2, 2, 8, device=DEV))
    with pytest.raises(ValueError, match="pos must be"):
        norm_rope.qk_prologue(qkv, pos=torch.zeros(1, 4, 2, dtype=torch.long, device=DEV), rope_base=100.0)
    with pytest.raises(ValueError, match="pos must be"):
        norm_rope.qk_prologue(qkv, pos=torch.zeros(1, 5, 2, device=DEV), rope_base=100.0)
    with pytest.raises(ValueError, match="q_weight must be"):
        norm_rope.qk_prologue(qkv, q_weight=torch.ones(32, device=DEV), q_eps=1e-5)
    with pytest.raises(ValueError, match=r"out\[0\] must be"):
        norm_rope.qk_prologue(qkv, out=(torch.empty(1, 2, 5, 32, device=DEV), torch.empty(1, 2, 5, 64, device=DEV)))
    with pytest.raises(TypeError, match="float32, float16 or bfloat16"):
        norm_rope.qk_prologue(qkv, out_dtype=torch.float64)


def test_operator_schema_fake_and_kernels():
    qkv = _packed_qkv(1, 9, 2, 32, layout="strided")
    kw = _args(32, pos=torch.randint(0, 4, (1, 9, 2), generator=torch.Generator().manual_seed(1)).to(DEV))
    args = (qkv, *kw.values(), torch.float16)  # _args lists them in the operator's order
    for backend in ("torch", "triton"):
        torch.library.opcheck(ops.qk_prologue, (*args, backend), test_utils=("test_schema", "test_faketensor"))
    q_t, k_t = ops.qk_prologue(*args, "triton")
    q_r, k_r = ops.qk_prologue(*args, "torch")
    assert q_t.dtype == torch.float16 and q_t.is_contiguous()
    assert_within_2x(q_t, reference.qk_prologue(qkv, **kw)[0], q_r)
    with torch.device("meta"):
        meta = ops.qk_prologue(torch.empty(2, 7, 3, 4, 64), None, None, 1e-5, None, None, None, None, None,
                               torch.bfloat16, "triton")  # fmt: skip
    assert meta[0].shape == (2, 4, 7, 64) and meta[1].dtype == torch.bfloat16


# ----------------------------------------------------------------------------- compiled path (no GPU needed)
_AOT_SCRIPT = r"""
import json
import torch
from aot import compile_sm90, launch_key, report
from spark3r_kernels.triton import norm_rope as NR

ROUND = False  # rope_in_out_dtype (the test sets it)

def launch(S, P=973, H=24, D=64, B=1, batch_pos=True):
    N = S * P
    qkv = torch.empty(B, N, 3 * H * D, dtype=torch.bfloat16, device="meta").unflatten(-1, (3, H, D))
    q = torch.empty(B, H, N, D, dtype=torch.bfloat16, device="meta")
    w = torch.empty(D, device="meta")
    pos = torch.empty(B if batch_pos else 1, N, 2, dtype=torch.int64, device="meta")
    return NR._launch_args(qkv, q, torch.empty_like(q), (w, w, 1e-5, w, w, 1e-5), pos, 100.0, None, ROUND)


keys = [launch_key(NR._qk_prologue_kernel, *launch(S)[1:]) for S in (200, 333, 999, 1000, 1001)]
grid, args, kwargs = launch(1000)
sig = {n: "constexpr" if n in kwargs else None for n in NR._qk_prologue_kernel.arg_names}
names = NR._qk_prologue_kernel.arg_names
for name, value in zip(names, args):
    if isinstance(value, torch.Tensor):
        sig[name] = "*" + {torch.bfloat16: "bf16", torch.float32: "fp32", torch.int64: "i64"}[value.dtype]
    elif isinstance(value, float):
        sig[name] = "fp32"
    else:
        sig[name] = "i64" if name in ("s_b", "s_n", "p_b", "o_b", "o_h") else "i32"
const = {n: v for n, v in kwargs.items() if n in names}
for name, value in zip(names, args):  # strides of 1 are specialized as constants, as the launcher's are
    if sig[name] in ("i32", "i64") and value == 1:
        sig[name], const[name] = "constexpr", 1
aligned = [n for n, v in zip(names, args) if sig[n] != "constexpr" and (isinstance(v, torch.Tensor) or
           (isinstance(v, int) and v % 16 == 0 and n not in ("N", "p_b")))]
options = {k: v for k, v in kwargs.items() if k in ("num_warps", "enable_fp_fusion")}
k = compile_sm90(NR._qk_prologue_kernel, sig, const, aligned, **options)
ptx = k.asm["ptx"]
print(json.dumps({"keys": keys, "grid": grid, "int64_tokens": 1000 * 973 * 3 * 24 * 64 > 2**31, **report(k),
                  "ld_v4": ptx.count("ld.global.v4"), "st_v4": ptx.count("st.global.v4"),
                  "approx_trig": "sin.approx" in ptx or "cos.approx" in ptx,
                  "bf16_mul": ptx.count("mul.rn.bf16"), "bf16_fma": ptx.count("fma.rn.bf16")}))
"""


@pytest.mark.parametrize("rope_in_out_dtype", [False, True])
def test_kernel_compiles_for_sm90_vectorized_and_cold_start_free(rope_in_out_dtype):
    """The compiled path, which the interpreter never runs: sm_90 code without register spills, 16-byte loads
    and stores, libdevice (not approximate) cos/sin; and one compiled kernel for every frame count (nothing
    that changes with N is specialized on). pi3's mode (``rope_in_out_dtype``) rounds to bf16 at every step."""
    res = aot.run(_AOT_SCRIPT.replace("ROUND = False", f"ROUND = {rope_in_out_dtype}"))
    # pi3's mode: each rounded fp32 product and sum becomes an exact bf16 op (LLVM narrows them), and none
    # contracts into an FMA (torch rounds the products before the sum); the plain mode has no bf16 arithmetic
    assert (res["bf16_mul"] > 0) == rope_in_out_dtype and res["bf16_fma"] == 0, res
    assert len(set(res["keys"])) == 1, res["keys"]
    assert res["local"] == 0 and res["regs"] <= 255, res
    assert res["ld_v4"] > 0 and res["st_v4"] > 0 and not res["approx_trig"], res
    assert res["int64_tokens"] and res["grid"] == [-(-973000 // 64), 1]


# ----------------------------------------------------------------------------- the models' own modules
da3_attention, da3_rope = import_da3_attention()
needs_da3 = pytest.mark.skipif(da3_attention is None, reason="install depth-anything-3 with .ci/install_models.sh")


@torch.no_grad()
def _spread_norms(module: nn.Module) -> None:
    """The q/k LayerNorms' weights and biases away from their (1, 0) initialisation, so that they matter."""
    for norm in (module.q_norm, module.k_norm):
        if isinstance(norm, nn.LayerNorm):
            norm.weight.uniform_(0.5, 1.5)
            norm.bias.normal_(0, 0.3)


def _da3_attention(C=96, H=3, *, qk_norm=True, rope=True, seed=0, device=DEV):
    torch.manual_seed(seed)
    m = da3_attention.Attention(
        C, num_heads=H, qkv_bias=True, qk_norm=qk_norm, rope=da3_rope.RotaryPositionEmbedding2D(100.0) if rope else None
    ).eval()
    _spread_norms(m)
    return m.to(device)


def _reference_kw(m, **kw):
    """The reference's arguments for the q/k LayerNorms of module ``m``, and ``kw``."""
    q, k = m.q_norm, m.k_norm
    return dict(q_weight=q.weight, q_bias=q.bias, q_eps=q.eps, k_weight=k.weight, k_bias=k.bias, k_eps=k.eps, **kw)


def _sdpa_inputs(owner, call):
    """The q and k of the first call ``call()`` makes to ``owner.scaled_dot_product_attention`` (zeros stand in
    for its result: only the inputs are checked)."""
    seen = []

    def recording(q, k, v, **kw):
        seen.append((q, k))
        return torch.zeros_like(q)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(owner, "scaled_dot_product_attention", recording)
        call()
    return seen[0]


@needs_da3
@pytest.mark.parametrize("nodiff", [False, True])
def test_reference_is_da3s_own_math_in_fp32(nodiff):
    """fp32: the q, k DA3's attention hands to SDPA are exactly the reference's (local and global positions)."""
    m = _da3_attention()
    B, S, hw = 2, 2, (3, 4)
    pos = _positions(B, S, hw, 1, nodiff=nodiff)
    x = torch.randn(B, pos.shape[1], 96, device=DEV)
    with torch.no_grad():
        q_e, k_e = _sdpa_inputs(F, lambda: m(x, pos=pos))
        qkv = m.qkv(x).reshape(B, -1, 3, 3, 32)
        q_r, k_r = reference.qk_prologue(qkv, **_reference_kw(m, pos=pos, rope_base=m.rope.base_frequency))
    torch.testing.assert_close(q_r, q_e, atol=0, rtol=0)
    torch.testing.assert_close(k_r, k_e, atol=0, rtol=0)


@needs_da3
def test_reference_beats_da3_under_cpu_bf16_autocast():
    """CPU autocast runs DA3's LayerNorm and RoPE in bf16 (rounding at every step); the reference rounds once,
    so its error vs the fp32 math on the same bf16 projection is within the 2x rule of DA3's own."""
    m = _da3_attention(seed=1, device="cpu")
    B, S, hw = 1, 3, (2, 5)
    pos = _positions(B, S, hw, 1).cpu()
    x = torch.randn(B, pos.shape[1], 96)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        q_e, k_e = _sdpa_inputs(F, lambda: m(x, pos=pos))
        qkv = m.qkv(x).reshape(B, -1, 3, 3, 32)
    assert qkv.dtype == torch.bfloat16 and q_e.dtype == torch.bfloat16
    kw = _reference_kw(m, pos=pos, rope_base=100.0)
    hi = reference.qk_prologue(qkv, **kw, out_dtype=torch.float32)
    once = reference.qk_prologue(qkv, **kw, out_dtype=torch.bfloat16)
    for got, h, eager in zip(once, hi, (q_e, k_e), strict=True):
        assert_within_2x(got, h, eager, what="reference vs DA3 bf16")


@needs_da3
def test_inv_freq_and_table_follow_the_rope_module():
    rope = da3_rope.RotaryPositionEmbedding2D(frequency=100.0)
    cos, sin = rope._compute_frequency_components(32, 7, torch.device("cpu"), torch.float32)
    cos_r, sin_r = rope_frequency_table(64, 100.0, 7, "cpu", torch.float32)
    assert torch.equal(cos, cos_r) and torch.equal(sin, sin_r)
    tokens = torch.randn(2, 3, 11, 64)
    pos = torch.randint(0, 7, (2, 11, 2), generator=torch.Generator().manual_seed(2))
    assert torch.equal(rope(tokens, pos), reference.rope2d(tokens, pos, 100.0))


# ----------------------------------------------------------------------------- the fused forward, module level
def _fake_handle(global_modules=(), frame_modules=(), backend="auto"):
    """What FusedPrologue reads from an AccelerationHandle (its layout's modules, the backend, the hook list)."""
    layout = types.SimpleNamespace(
        attention=dict(enumerate(global_modules)), frame_attention=dict(enumerate(frame_modules)), fused_prologue=True
    )
    return types.SimpleNamespace(layout=layout, settings=types.SimpleNamespace(backend=backend), _hooks=[])


@contextlib.contextmanager
def _fused(*frame_modules):
    """The fused prologue installed on ``frame_modules`` (a layout's frame attention), removed on exit."""
    fp = pro.install(_fake_handle(frame_modules=frame_modules), "all")
    try:
        yield fp
    finally:
        fp.remove()


# A module's own forward vs its fused one, by the module's dtype (half: the kernel's one rounding vs the model's)
MODULE_TOL = {torch.float32: dict(atol=2e-5, rtol=1e-5), torch.float16: dict(atol=4e-3, rtol=4e-3)}


@needs_da3
@pytest.mark.parametrize("nodiff", [False, True])
def test_fused_forward_equals_the_modules_forward(nodiff):
    m = _da3_attention(seed=2)
    B, S, hw = 2, 2, (3, 3)
    pos = _positions(B, S, hw, 1, nodiff=nodiff)
    x = torch.randn(B, pos.shape[1], 96, device=DEV)
    with torch.no_grad():
        want = m(x, pos=pos)
        with _fused(m) as fp:
            got, got_kw = m(x, pos=pos), m(x=x, pos=pos, attn_mask=None)
        again = m(x, pos=pos)
    assert dict(fp.stats.frame_fused) == {0: 2} and not fp.stats.fallbacks
    torch.testing.assert_close(got, want, **MODULE_TOL[torch.float32])
    torch.testing.assert_close(got_kw, want, **MODULE_TOL[torch.float32])
    assert torch.equal(again, want) and "forward" not in vars(m)


@needs_da3
def test_fused_forward_without_positions_and_with_identity_norms():
    """DA3 without positions skips its RoPE (so does the fused forward); a module with RoPE but no q/k norm is
    fused in fp32; one with neither has nothing to fuse and keeps its own forward."""
    with_rope = _da3_attention(qk_norm=False, seed=3)
    bare = _da3_attention(qk_norm=False, rope=False, seed=4)
    normed = _da3_attention(seed=5)
    x = torch.randn(1, 13, 96, device=DEV)
    pos = torch.randint(0, 5, (1, 13, 2), generator=torch.Generator().manual_seed(5)).to(DEV)
    with torch.no_grad():
        want = (with_rope(x, pos=pos), normed(x))
        with _fused(with_rope, bare, normed) as fp:
            got = (with_rope(x, pos=pos), normed(x))
    assert fp.not_fused == {"frame 1": "no q/k norm and no RoPE: nothing to fuse"}
    assert dict(fp.stats.frame_fused) == {0: 1, 2: 1}
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, **MODULE_TOL[torch.float32])


@needs_da3
@cpu_only
def test_fallbacks_run_the_original_forward():
    m = _da3_attention(seed=6)
    x = torch.randn(1, 10, 96)
    pos = torch.randint(0, 4, (1, 10, 2), generator=torch.Generator().manual_seed(6))
    with _fused(m) as fp:
        want = m.__class__.forward(m, x, pos=pos)  # the module's own forward, with grad
        out = m(x, pos=pos)  # parameters require grad
        assert torch.equal(out, want) and out.requires_grad
        out.sum().backward()
        assert m.q_norm.weight.grad is not None
        with torch.no_grad():
            m(x, pos=pos, attn_mask=torch.ones(1, 10, 10, dtype=torch.bool))
            with pytest.raises(AssertionError):  # DA3's RoPE refuses positions of this shape
                m(x, pos=torch.zeros(1, 10, 3, dtype=torch.long))
            with pytest.raises(RuntimeError):  # and F.embedding float positions
                m(x, pos=pos.float())
            with torch.autocast("cpu", dtype=torch.bfloat16):
                m(x, pos=pos)  # CPU autocast: DA3's own LayerNorm and RoPE run in bf16
            m.attn_drop.p = 0.1
            m.train()
            m(x, pos=pos)
            m.attn_drop.p = 0.0
            m(x, pos=pos)  # training mode without dropout and without grad: fused
            m.eval()
            m.fused_attn = False
            m(x, pos=pos)
            m.fused_attn = True
            fp.cpu_ok = False
            m(x, pos=pos)
            fp.cpu_ok = True
            with torch.autocast("cpu", dtype=torch.bfloat16):
                m(x)  # no positions: no RoPE in DA3 either; LayerNorm alone rounds once in both
    assert dict(fp.stats.fallbacks) == {
        "requires grad": 1,
        "attn_mask": 1,
        "positions not (B, N, 2)": 1,
        "positions not int32/int64 on the input's device": 1,
        "the model's RoPE runs in half precision": 1,
        "attention dropout in training": 1,
        "fused_attn=False": 1,
        "device cpu (the kernel runs CUDA; CPU under TRITON_INTERPRET=1 when asked for)": 1,
    }
    assert dict(fp.stats.frame_fused) == {0: 2}


@needs_da3
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_fused_forward_under_cuda_autocast():
    """CUDA autocast runs DA3's LayerNorm in fp32, so its RoPE is fp32 too: fused, within the 2x rule of the
    model's own bf16 result vs its fp32 one. Without q/k norm the model's RoPE runs in bf16: not fused."""
    normed = _da3_attention(seed=10)
    bare = _da3_attention(qk_norm=False, seed=11)
    B, S, hw = 2, 3, (4, 5)
    pos = _positions(B, S, hw, 1)
    x = torch.randn(B, pos.shape[1], 96, device=DEV)
    with torch.no_grad():
        hi = normed(x, pos=pos)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            lo = normed(x, pos=pos)
            with _fused(normed, bare) as fp:
                got = normed(x, pos=pos)
                bare(x, pos=pos)
    assert dict(fp.stats.frame_fused) == {0: 1}
    assert dict(fp.stats.fallbacks) == {"the model's RoPE runs in half precision": 1}
    assert got.dtype == lo.dtype == torch.bfloat16
    assert_within_2x(got, hi, lo, what="fused vs DA3 under CUDA autocast")


def test_source_digest_is_the_same_on_every_python_version():
    # The mirrored digests are pinned constants, so the tree they hash must not depend on the interpreter:
    # Python 3.12 adds FunctionDef.type_params and 3.13's ast.dump leaves out empty fields. This string is what
    # 3.10, 3.11, 3.12 and 3.13 all give.
    import ast

    tree = ast.parse("def f(x, *, y=1):\n    return x[y] + f'{x!r}'\n")
    assert pro._canonical_dump(tree) == (
        "Module(body=[FunctionDef(name='f', args=arguments(args=[arg(arg='x')], kwonlyargs=[arg(arg='y')], "
        "kw_defaults=[Constant(value=1)]), body=[Return(value=BinOp(left=Subscript(value=Name(id='x', "
        "ctx=Load()), slice=Name(id='y', ctx=Load()), ctx=Load()), op=Add(), right=JoinedStr(values=["
        "FormattedValue(value=Name(id='x', ctx=Load()), conversion=114)])))])])"
    )


@needs_da3
def test_only_mirrored_modules_are_fused():
    class Edited(da3_attention.Attention):
        def forward(self, x, pos=None, attn_mask=None):
            return super().forward(x, pos=pos, attn_mask=attn_mask) * 2

    class OtherRope(da3_rope.RotaryPositionEmbedding2D):
        def _rotate_features(self, x):
            return x

    torch.manual_seed(0)
    edited = Edited(64, num_heads=2, qk_norm=True).to(DEV)
    other_rope = da3_attention.Attention(64, num_heads=2, qk_norm=True, rope=OtherRope()).to(DEV)
    rms = da3_attention.Attention(64, num_heads=2, qk_norm=True, norm_layer=nn.RMSNorm).to(DEV)
    instance = _da3_attention()
    instance.forward = lambda *a, **k: None
    fp = pro.install(_fake_handle(frame_modules=[edited, other_rope, rms, instance]), "all")
    assert set(fp.not_fused) == {"frame 0", "frame 1", "frame 2", "frame 3"} and not fp.fused_modules
    assert "is not a mirrored attention forward" in fp.not_fused["frame 0"]
    assert "is not a mirrored 2-D RoPE" in fp.not_fused["frame 1"]
    assert "RMSNorm" in fp.not_fused["frame 2"]
    assert fp.not_fused["frame 3"] == "forward already replaced on the instance"
    torch_backend = pro.install(_fake_handle(frame_modules=[_da3_attention()], backend="torch"), "all")
    assert "backend='torch'" in torch_backend.not_fused["frame 0"]


@needs_da3
def test_two_holders_and_removal_in_any_order():
    m = _da3_attention(seed=7)
    x, pos = torch.randn(1, 6, 96, device=DEV), torch.zeros(1, 6, 2, dtype=torch.long, device=DEV)
    outer = pro.install(_fake_handle(global_modules=[m]), True)
    inner = pro.install(_fake_handle(global_modules=[m]), True)
    with torch.no_grad():
        m(x, pos=pos)
        outer.remove()
        m(x, pos=pos)
        assert "forward" in vars(m), "the inner holder still fuses"
        inner.remove()
        m(x, pos=pos)
    assert dict(inner.stats.fused) == {0: 2} and not outer.stats.fused
    assert "forward" not in vars(m) and not hasattr(m, pro._Override.ATTR)
    assert pro.install(_fake_handle(global_modules=[m]), False) is None
    on_cpu = _da3_attention(seed=9, device="cpu")
    default = pro.install(_fake_handle(global_modules=[on_cpu]), None)  # the adapter's default: CUDA tensors only
    assert not default.fused_modules and "forward" not in vars(on_cpu)
    assert default.not_fused == {"global 0": "parameters on cpu (the kernel runs CUDA tensors: move the model there "
                                 "before accelerate())"}  # fmt: skip
    with pytest.raises(ValueError, match="fused_prologue must be"):
        pro.install(_fake_handle(global_modules=[m]), "frames")


@needs_da3
def test_fused_frame_module_traces_in_one_graph():
    m = _da3_attention(seed=8)
    x = torch.randn(1, 12, 96, device=DEV)
    pos = _positions(1, 2, (2, 3), 0)
    with _fused(m) as fp:
        try:
            with torch.no_grad():
                want = m(x, pos=pos)
                torch._dynamo.reset()
                got = torch.compile(m, fullgraph=True, backend="eager")(x, pos=pos)
        finally:
            torch._dynamo.reset()
    torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-6)
    assert fp.stats.frame_fused[0] >= 2


def test_mirrored_vggt_sources_match_when_installed():
    vggt_attention = pytest.importorskip("vggt.layers.attention", reason="VGGT is not installed")
    vggt_rope = pytest.importorskip("vggt.layers.rope")
    assert pro.MIRRORED_FORWARDS[pro.source_digest(vggt_attention.Attention.forward)][0] == "vggt"
    assert pro._rope_base_attr(vggt_rope.RotaryPositionEmbedding2D(100.0)) == "base_frequency"


# ----------------------------------------------------------------------------- pi3: the RoPE in v's dtype
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
def test_kernel_rope_in_out_dtype_rounds_where_the_reference_does(dtype):
    """``rope_in_out_dtype`` (pi3's order): the norm's result, the angles, cos/sin and every product and sum of
    the RoPE rounded to the output dtype. Against the reference doing the same with torch ops, the only
    difference left is the LayerNorm's fp32 summation order before the first rounding: at most one unit in the
    last place there, so nearly every element equal and the rest within a few units of the output dtype."""
    if dtype == torch.bfloat16 and DEV.type == "cpu":
        pytest.skip("the interpreter's bfloat16 conversion does not round to nearest even")
    B, S, hw, special, D = 2, 3, (3, 4), 5, 64
    N = S * (special + hw[0] * hw[1])
    qkv = _packed_qkv(B, N, 3, D, dtype, seed=7)
    kw = _args(D, pos=_positions(B, S, hw, special))
    got = _run_fused(qkv, kw, dtype, rope_in_out_dtype=True)
    want = reference.qk_prologue(qkv, **kw, out_dtype=dtype, rope_in_out_dtype=True)
    fp32_math = reference.qk_prologue(qkv, **kw, out_dtype=dtype)
    eps = torch.finfo(dtype).eps
    for g, w, f in zip(got, want, fp32_math, strict=True):
        if dtype == torch.float32:  # rounding to fp32 is no rounding: the fp32 path, to its summation order
            torch.testing.assert_close(g, f, atol=1e-5, rtol=1e-5)
            continue
        assert (g == w).float().mean() > 0.99
        torch.testing.assert_close(g, w, atol=8 * eps, rtol=8 * eps)
        assert not torch.equal(w, f)  # the option changes the result: it is not the fp32-math path


@pytest.fixture
def pi3_modules(monkeypatch):
    """pi3's attention and RoPE modules (pi3 from its source on PYTHONPATH; huggingface_hub stubbed if absent:
    pi3 imports it only for its weight download)."""
    stub_huggingface_hub(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        attention = pytest.importorskip("pi3.models.layers.attention", reason="pi3 is not installed")
        pos_embed = pytest.importorskip("pi3.models.layers.pos_embed")
    if not hasattr(pos_embed.RoPE2D, "get_cos_sin"):
        pytest.skip("pi3's compiled RoPE2D (cuRoPE2D) is installed: a different module, not fused")
    return attention, pos_embed


def _pi3_attention(pi3_modules, C=128, H=2, *, dtype=torch.float32, seed=0):
    attention, pos_embed = pi3_modules
    torch.manual_seed(seed)
    m = attention.FlashAttentionRope(C, num_heads=H, qkv_bias=True, qk_norm=True, rope=pos_embed.RoPE2D(freq=100.0))
    _spread_norms(m)
    return m.eval().to(DEV, dtype)


def test_mirrored_pi3_sources_match_when_installed(pi3_modules):
    attention, pos_embed = pi3_modules
    assert pro.MIRRORED_FORWARDS[pro.source_digest(attention.FlashAttentionRope.forward)][0] == "pi3"
    assert pro._rope_base_attr(pos_embed.RoPE2D(freq=100.0)) == "base"
    spec = pro.module_spec(_pi3_attention(pi3_modules))
    assert spec.rope_in_out_dtype and spec.pos_param == "xpos" and spec.mask_param == "attn_bias"
    # its other attention classes compute the scores themselves: not mirrored
    assert isinstance(pro.module_spec(attention.AttentionRope(64, num_heads=2, rope=pos_embed.RoPE2D())), str)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_reference_is_pi3s_own_prologue(pi3_modules, dtype):
    """The q and k pi3's FlashAttentionRope hands to SDPA (torch ops, so bfloat16 runs on the CPU too) are the
    reference's with ``rope_in_out_dtype``: the same ops in the same dtype, up to the LayerNorm's summation
    order in the bfloat16 model."""
    attention, _ = pi3_modules
    m = _pi3_attention(pi3_modules, dtype=dtype, seed=3)
    B, N = 2, 29
    x = torch.randn(B, N, 128, device=DEV, dtype=dtype)
    xpos = torch.randint(0, 24, (B, N, 2), generator=torch.Generator().manual_seed(0)).to(DEV)
    with torch.no_grad():
        seen = _sdpa_inputs(attention, lambda: m(x, xpos=xpos))
        qkv = m.qkv(x).reshape(B, N, 3, 2, 64)
    kw = _reference_kw(m, pos=xpos, rope_base=100.0)
    for got, w in zip(seen, reference.qk_prologue(qkv, **kw, out_dtype=dtype, rope_in_out_dtype=True), strict=True):
        assert got.dtype == dtype
        if dtype == torch.float32:
            torch.testing.assert_close(got, w, atol=1e-5, rtol=1e-5)
        else:
            assert (got == w).float().mean() > 0.98
            torch.testing.assert_close(got, w, atol=0.05, rtol=0.02)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_fused_pi3_forward_equals_the_modules_forward(pi3_modules, dtype):
    """pi3's module fused (as frame attention: torch's SDPA on the fused q/k), in fp32 and in a half-precision
    model, where pi3 rounds q/k before its RoPE and the kernel rounds there too (fused, no fallback)."""
    m = _pi3_attention(pi3_modules, dtype=dtype, seed=5)
    B, N = 2, 37
    x = torch.randn(B, N, 128, device=DEV, dtype=dtype)
    xpos = torch.randint(0, 24, (B, N, 2), generator=torch.Generator().manual_seed(1)).to(DEV)
    with torch.no_grad():
        want = m(x, xpos=xpos)
        with _fused(m) as fp:
            got, got_kw = m(x, xpos=xpos), m(x=x, attn_bias=None, xpos=xpos)
    assert dict(fp.stats.frame_fused) == {0: 2} and not fp.stats.fallbacks
    torch.testing.assert_close(got, want, **MODULE_TOL[dtype])
    torch.testing.assert_close(got_kw, want, **MODULE_TOL[dtype])
    assert "forward" not in vars(m)


def _skip_unless_the_fused_prologue_runs():
    if DEV.type == "cpu" and not interpreting():
        pytest.skip("the fused prologue runs CUDA tensors, or CPU ones under TRITON_INTERPRET=1")


def _accelerated_runs(model, images, preset, modes):
    """Outputs and stats of ``model(images)`` accelerated (r_q = r_kv = 2) with each ``fused_prologue`` of ``modes``."""
    outs, stats = {}, {}
    with torch.no_grad():
        for mode in modes:
            with sk.accelerate(model, preset=preset, r_q=2, r_kv=2, fused_prologue=mode) as handle:
                outs[mode], stats[mode] = model(images), handle.stats
    return outs, stats


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_real_pi3_fused_prologue_equals_the_models_own(pi3_modules):
    """The whole pi3 (its real 36-block decoder; random weights) accelerated with the fused prologue in every
    global and frame layer, the reduced layers projecting only what the reduction reads: the outputs of the
    model's own prologue, to fp32 rounding (the interpreter on the CPU, the kernels on a GPU)."""
    from spark3r_kernels.model_bench import build_model

    _skip_unless_the_fused_prologue_runs()
    outs, stats = _accelerated_runs(
        build_model("pi3", DEV), gradient_frames(4, (28, 42)).to(DEV), "pi3", (False, "all")
    )
    fused = stats["all"].prologue
    assert stats[False].prologue.total_fused == 0 and stats["all"].total_asym == stats[False].total_asym == 18
    assert dict(fused.fused) == dict.fromkeys(range(18), 1) and not fused.fallbacks
    assert dict(fused.frame_fused) == dict.fromkeys(range(0, 36, 2), 1)
    assert sum(fused.reduced.values()) > 0
    assert_outputs_close(outs["all"], outs[False], ("points", "local_points", "conf", "camera_poses"))


# ----------------------------------------------------------------------------- VGGT-Omega: q/k norm, no RoPE
def _omega_attention(C=128, H=2, *, dtype=torch.float32, seed=0):
    attention = pytest.importorskip("vggt_omega.models.layers.attention", reason="VGGT-Omega is not installed")
    torch.manual_seed(seed)
    m = attention.SelfAttention(C, num_heads=H, qkv_bias=True, mask_k_bias=True, use_qk_norm=True)
    with torch.no_grad():
        m.qkv.bias.normal_(0, 0.5)
        o = m.qkv.out_features
        m.qkv.bias_mask.fill_(1)
        m.qkv.bias_mask[o // 3 : 2 * o // 3] = 0  # what its initialisation (and a checkpoint) holds
    _spread_norms(m)
    return m.eval().to(DEV, dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_fused_vggt_omega_global_attention_equals_its_own(dtype):
    """VGGT-Omega's SelfAttention as its global layers call it (``rope=None``: q/k LayerNorm only), fused, in
    fp32 and in a half-precision model; its frame layers' call (RoPE from sin/cos tables) keeps the original."""
    m = _omega_attention(dtype=dtype, seed=4)
    spec = pro.module_spec(m)
    assert not isinstance(spec, str), spec
    assert pro._linear_parts(m.qkv) is not None and pro._linear_parts(m.qkv)[1].isfinite().all()
    B, N = 2, 41
    x = torch.randn(B, N, 128, device=DEV, dtype=dtype)
    tables = (torch.rand(N - 1, 64, device=DEV), torch.rand(N - 1, 64, device=DEV))
    with torch.no_grad():
        want = m(x)
        want_rope = m(x, rope=tables)
        with _fused(m) as fp:
            got, got_kw, got_rope = m(x), m(x=x, attn_bias=None, rope=None), m(x, rope=tables)
    assert dict(fp.stats.frame_fused) == {0: 2}
    assert dict(fp.stats.fallbacks) == {"RoPE from sin/cos tables (VGGT-Omega's frame attention)": 1}
    torch.testing.assert_close(got, want, **MODULE_TOL[dtype])
    torch.testing.assert_close(got_kw, want, **MODULE_TOL[dtype])
    assert torch.equal(got_rope, want_rope) and "forward" not in vars(m)


def test_vggt_omega_needs_its_own_compute_attention():
    m = _omega_attention()

    class Edited(type(m)):  # the same forward, another helper it calls
        def compute_attention(self, qkv, attn_bias=None, rope=None):
            return super().compute_attention(qkv, attn_bias, rope) * 2

    m.__class__ = Edited
    assert "compute_attention is not the mirrored one" in pro.module_spec(m)


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_real_vggt_omega_fused_prologue_equals_the_models_own():
    """The whole VGGT-Omega (its real aggregator at width 64, its own initialisation) accelerated with the
    fused prologue in its 19 global layers, the reduced ones projecting K/V for the kept frames only (through
    its masked-bias qkv Linear): the model's own outputs, to fp32 rounding."""
    omega = pytest.importorskip("vggt_omega.models.vggt_omega", reason="VGGT-Omega is not installed")
    from vggt_omega.models.layers.vision_transformer import init_weights_vit

    _skip_unless_the_fused_prologue_runs()
    torch.manual_seed(0)
    model = omega.VGGTOmega(embed_dim=64).eval()
    model.apply(init_weights_vit)
    with torch.no_grad():
        for module in model.modules():
            if getattr(module, "bias_mask", None) is not None:  # off zero: the K part's mask then matters
                module.bias.normal_(0, 0.2)
            if hasattr(module, "gamma"):  # LayerScale: 1e-5 at init would hide the attention branches
                module.gamma.fill_(0.3)
    outs, stats = _accelerated_runs(model.to(DEV), gradient_frames(4, (32, 48)).to(DEV), "vggt_omega", (False, True))
    fused = stats[True].prologue
    assert stats[False].prologue.total_fused == 0 and stats[True].total_asym == stats[False].total_asym == 19
    assert sum(fused.fused.values()) == 19 and not fused.fallbacks and sum(fused.reduced.values()) > 0
    keys = ("depth", "depth_conf", "pose_enc")
    assert all(torch.isfinite(outs[True][key]).all() for key in keys)
    assert_outputs_close(outs[True], outs[False], keys)


def test_pi3_layout_lists_its_frame_attention():
    from spark3r_kernels.integrations import find_layout

    class Pi3Like(nn.Module):  # pi3's shape: a decoder whose odd blocks attend across frames
        def __init__(self):
            super().__init__()
            self.decoder = nn.ModuleList(nn.Module() for _ in range(4))
            for b in self.decoder:
                b.attn = nn.Identity()
            self.register_token = nn.Parameter(torch.zeros(1))
            self.encoder = nn.Identity()

    model = Pi3Like()
    layout = find_layout(model, "pi3")
    assert layout.attention == {0: model.decoder[1].attn, 1: model.decoder[3].attn}
    assert layout.frame_attention == {0: model.decoder[0].attn, 2: model.decoder[2].attn}
    assert layout.fused_prologue == "all"  # pi3 fuses its frame layers too by default


# ----------------------------------------------------------------------------- accelerated DA3-Small
OUTPUT_KEYS = ("depth", "depth_conf", "extrinsics", "intrinsics")


@pytest.fixture(scope="module")
def da3_model():
    pytest.importorskip("depth_anything_3")
    return build_da3_small().to(DEV)


def _accelerate_da3(model, **kw):
    """``sk.accelerate`` of DA3-Small by its adapter, two of its four global layers highly sensitive."""
    return sk.accelerate(model, preset=sk.Preset(4, high=(1, 2)), adapter="da3", **kw)


@needs_da3
def test_accelerated_da3_fused_equals_unfused(da3_model):
    images = gradient_frames(4, (56, 70)).to(DEV)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with _accelerate_da3(da3_model, r_q=2, r_kv=2, fused_prologue=False) as handle:
            want = {k: da3_model(images)[k].clone() for k in OUTPUT_KEYS}
        with _accelerate_da3(da3_model, r_q=2, r_kv=2, fused_prologue=False) as handle:
            fp = pro.install(handle, "all")
            got = da3_model(images)
        assert handle.stats.total_asym == 4 and not handle.stats.fallbacks
    assert dict(fp.stats.fused) == {0: 1, 1: 1, 2: 1, 3: 1}
    # DA3-Small: blocks 0-3 have neither q/k norm nor RoPE; the frame blocks from alt_start = 4 are fused.
    assert dict(fp.stats.frame_fused) == {4: 1, 6: 1, 8: 1, 10: 1} and not fp.stats.fallbacks
    assert set(fp.not_fused) == {"frame 0", "frame 1", "frame 2", "frame 3"}
    assert not any("forward" in vars(m) for m in da3_model.modules()), "remove() left a fused forward"
    assert_outputs_close(got, want, OUTPUT_KEYS)


@needs_da3
def test_accelerate_fused_prologue_option(da3_model):
    images = gradient_frames(4, (56, 70)).to(DEV)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with _accelerate_da3(da3_model, r_kv=2, fused_prologue="all") as handle:
            da3_model(images)
            assert handle.prologue is not None and handle.stats.prologue is handle.prologue.stats
        with _accelerate_da3(da3_model, r_kv=2, fused_prologue=False) as off:
            assert off.prologue is None
        with _accelerate_da3(da3_model, r_kv=2) as default:
            # DA3's default is on, for CUDA tensors only: a CPU model keeps every module's own forward
            assert default.prologue is not None
            assert bool(default.prologue.fused_modules) == (DEV.type == "cuda")
    assert dict(handle.stats.prologue.fused) == {0: 1, 1: 1, 2: 1, 3: 1}
    assert dict(handle.stats.prologue.frame_fused) == {4: 1, 6: 1, 8: 1, 10: 1}
    assert not any("forward" in vars(m) for m in da3_model.modules())
    handle.stats.reset()
    assert not handle.stats.prologue.fused
    with pytest.raises(ValueError, match="fused_prologue must be"):
        _accelerate_da3(da3_model, fused_prologue="frames")


@needs_da3
def test_accelerated_da3_training_falls_back(da3_model):
    images = gradient_frames(3, (28, 42)).to(DEV)
    da3_model.train()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with sk.accelerate(da3_model, preset=sk.Preset(4, high=()), adapter="da3", r_q=2, r_kv=2) as handle:
                fp = pro.install(handle, True)
                out = da3_model(images)
                out["depth"].mean().backward()
    finally:
        da3_model.eval()
        da3_model.zero_grad(set_to_none=True)
    assert fp.stats.total_fused == 0 and dict(fp.stats.fallbacks) == {"requires grad": 4}
    assert handle.stats.total_asym == 4


def _run_interpreted(*args, timeout=None):
    """``python *args`` in a fresh process under the interpreter (the package and tests/ importable); it must pass."""
    env = dict(os.environ, TRITON_INTERPRET="1")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(ROOT / "tests"), env.get("PYTHONPATH", "")])
    res = subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, timeout=timeout)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return res


_GRAPH_BREAKS_SCRIPT = r"""
import json, warnings
import torch
from helpers import build_da3_small
import spark3r_kernels as sk
from spark3r_kernels.integrations import prologue as pro

warnings.simplefilter("ignore")
torch._dynamo.config.capture_dynamic_output_shape_ops = True
model = build_da3_small()
images = torch.rand(1, 4, 3, 28, 42, generator=torch.Generator().manual_seed(0))
with torch.no_grad():
    with sk.accelerate(model, preset=sk.Preset(4, high=(1, 2)), adapter="da3", r_q=2, r_kv=2) as handle:
        fp = pro.install(handle, True)
        explained = torch._dynamo.explain(model)(images)
breaks = [(b.reason.splitlines()[0], [f.filename for f in b.user_stack]) for b in explained.break_reasons]
counts = {"fused": fp.stats.total_fused, "asym": handle.stats.total_asym, "reduced": sum(fp.stats.reduced.values())}
print(json.dumps({**counts, "breaks": breaks}))
"""


@needs_da3
def test_accelerated_da3_fused_adds_no_graph_break():
    """With the global layers fused (and run reduced: K/V of the kept frames, proj on the merged rows), the
    accelerated model's graph breaks are DA3's own, fewer of them (the fused layers no longer run RoPE's
    ``int(positions.max())``), and none in spark3r_kernels. In a fresh process: the dynamo state of this one
    depends on which tests ran before."""
    out = json.loads(_run_interpreted("-c", _GRAPH_BREAKS_SCRIPT).stdout.strip().splitlines()[-1])
    assert out["fused"] == 4 and out["asym"] == 4 and out["reduced"] == 4  # every global layer runs reduced
    assert not any("spark3r_kernels" in f for _, stack in out["breaks"] for f in stack), out["breaks"]
    # DA3-Small's 8 RoPE layers break at int(positions.max()) unfused; the 4 fused global layers do not.
    item = Counter(r for r, _ in out["breaks"])["Unsupported Tensor.item() call with capture_scalar_outputs=False"]
    assert item == 4, out["breaks"]


@needs_da3
def test_layouts_name_the_frame_attention_modules(da3_model):
    from spark3r_kernels.integrations import find_layout

    layout = find_layout(da3_model)
    blocks = da3_model.backbone.pretrained.blocks
    assert layout.fused_prologue == "all"  # global and frame attention by default for DA3 (CUDA tensors only)
    assert layout.frame_attention == {i: blocks[i].attn for i in (0, 1, 2, 3, 4, 6, 8, 10)}

    class Blocks(nn.Module):  # VGGT's aggregator shape: frame_blocks and global_blocks of blocks with .attn
        def __init__(self):
            super().__init__()
            self.frame_blocks = nn.ModuleList(nn.Module() for _ in range(2))
            self.global_blocks = nn.ModuleList(nn.Module() for _ in range(2))
            for b in (*self.frame_blocks, *self.global_blocks):
                b.attn = _da3_attention(64, 2)

    vggt = nn.Module()
    vggt.aggregator = Blocks()
    layout = find_layout(vggt, "vggt")
    assert layout.fused_prologue == "all"  # and for VGGT
    assert layout.frame_attention == {i: vggt.aggregator.frame_blocks[i].attn for i in range(2)}


# ----------------------------------------------------------------------------- the GPU script and the GPU
def test_gpu_script_smoke_mode_runs_on_cpu():
    res = _run_interpreted(str(ROOT / "bench" / "gpu_prologue.py"), "--smoke", timeout=600)
    assert "parity" in res.stdout and "FAIL" not in res.stdout and "fused prologue" in res.stdout


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("out_dtype", [torch.bfloat16, torch.float16, torch.float32])
def test_kernel_on_the_gpu(out_dtype):
    B, S, hw, special, H, D = 2, 5, (7, 9), 1, 4, 64
    N = S * (special + hw[0] * hw[1])
    qkv = _packed_qkv(B, N, H, D, torch.bfloat16)  # DEV is the GPU here
    kw = _args(D, pos=_positions(B, S, hw, special))
    got = norm_rope.qk_prologue(qkv, **kw, out_dtype=out_dtype)
    hi = _check_2x(got, qkv, kw, out_dtype)
    if out_dtype == torch.float32:  # libdevice cos/sin are torch's: fp32 rounding only
        for g, h in zip(got, hi, strict=True):
            torch.testing.assert_close(g, h, atol=ATOL[torch.float32], rtol=1e-5)
