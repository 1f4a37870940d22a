"""Triton frame-stride attention vs the PyTorch reference (CPU: Triton interpreter, float32 and float16).

On a GPU the same tests compile each (P, D, dtype, config) once: most use P = 45 to keep that count low.

Every launch writes into a NaN-poisoned ``out=``: an element the kernel forgets fails ``assert_within_2x``.
The yardstick is flash-attention's: error vs the fp32 reference at most twice the reference's own error
when it runs in the kernel's dtype, plus a small per-dtype ATOL.
"""

from __future__ import annotations

import importlib.util

import pytest
import torch
from helpers import assert_within_2x, poison_like

import spark3r_kernels as sk
from spark3r_kernels import reference as ref
from spark3r_kernels.synthetic import video_like_qkv

tfa = pytest.importorskip("spark3r_kernels.triton.attention")

DTYPES = [torch.float32, torch.float16]


def _qkv(B, H, S, P, D, dtype, device, *, packed=False, seed=0):
    return video_like_qkv(B, H, S, P, D, dtype=dtype, packed=packed, seed=seed, device=device)


def _check(q, k, v, *, num_frames, r_kv, scale=None, what="output", **launch):
    """Run the kernel into a poisoned out= and compare with the reference (fp32 and in q's dtype)."""
    D = q.shape[-1]
    s = D**-0.5 if scale is None else scale
    out = poison_like(torch.empty(q.shape, dtype=q.dtype, device=q.device))
    got = tfa.frame_stride_attention(q, k, v, num_frames=num_frames, r_kv=r_kv, scale=s, out=out, **launch)
    assert got is out
    hi = ref.frame_stride_attention(q.float(), k.float(), v.float(), num_frames=num_frames, r_kv=r_kv, scale=s)
    lo = ref.frame_stride_attention(q, k, v, num_frames=num_frames, r_kv=r_kv, scale=s)
    assert_within_2x(out, hi, lo, what)
    return out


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
    # The software-pipelined flat loop peels its last tile: one frame of one tile is its edge case.
    _check(
        q[:, :, :20],
        k[:, :, :20],
        v[:, :, :20],
        num_frames=1,
        r_kv=r_kv,
        _config={"BLOCK_M": 16, "BLOCK_N": 32, "FLAT": 2},
    )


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


@pytest.mark.parametrize("scale", [0.3, -0.2])
def test_scale_given(device, scale):
    # A negative scale checks that the scale is folded into q (a max taken before scaling would be wrong).
    q, k, v = _qkv(1, 2, 4, 45, 32, torch.float32, device, seed=7)
    _check(q, k, v, num_frames=4, r_kv=2, scale=scale)


@pytest.mark.parametrize(
    "config",
    [
        {"BLOCK_M": 16, "BLOCK_N": 16, "FLAT": True},
        {"BLOCK_M": 16, "BLOCK_N": 64, "FLAT": False},
        {"BLOCK_M": 64, "BLOCK_N": 16, "FLAT": False},
        {"BLOCK_M": 16, "BLOCK_N": 32, "FLAT": 2},
        {"BLOCK_M": 16, "BLOCK_N": 16, "FLAT": 3},
    ],
    ids=["flat-16x16", "nested-16x64", "nested-64x16", "flat2-16x32", "flat3-16x16"],
)
def test_explicit_configs(device, config):
    q, k, v = _qkv(1, 2, 5, 45, 32, torch.float32, device, seed=11)
    _check(q[:, :, :70], k, v, num_frames=5, r_kv=2, _config=config)


@pytest.mark.parametrize("flat", [0, 1, 2, 3])
def test_tensor_descriptor_path(device, flat):
    # The TMA path (tl.make_tensor_descriptor) is the default on Hopper; the interpreter can run it too.
    q, k, v = _qkv(2, 1, 5, 45, 32, torch.float16, device, packed=True, seed=13)
    _check(q[:, :, :60], k, v, num_frames=5, r_kv=2, use_tma=True, _config={"BLOCK_M": 32, "BLOCK_N": 32, "FLAT": flat})


def test_matches_gathered_sdpa_exactly_enough_in_fp32(device):
    # Independent of the reference's gather: build kept rows by hand.
    S, P, r = 6, 45, 4
    q, k, v = _qkv(1, 2, S, P, 32, torch.float32, device, seed=17)
    rows = torch.cat([torch.arange(f * P, (f + 1) * P) for f in range(0, S, r)]).to(k.device)
    expected = torch.nn.functional.scaled_dot_product_attention(q, k[:, :, rows], v[:, :, rows])
    got = tfa.frame_stride_attention(q, k, v, num_frames=S, r_kv=r, scale=32**-0.5)
    torch.testing.assert_close(got, expected, atol=2e-5, rtol=1e-5)


# ----------------------------------------------------------------------------- errors
def test_unsupported_head_dim_names_the_argument(device):
    q, k, v = _qkv(1, 1, 2, 10, 48, torch.float32, device)
    with pytest.raises(ValueError, match=r"head dim"):
        tfa.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, scale=0.1)


def test_bad_out_is_refused(device):
    q, k, v = _qkv(1, 1, 2, 10, 32, torch.float32, device)
    with pytest.raises(ValueError, match=r"out must be"):
        tfa.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, scale=0.1, out=torch.empty(1, 1, 3, 32))
    with pytest.raises(ValueError, match=r"out must be"):
        tfa.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, scale=0.1, out=torch.empty_like(q).half())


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


def test_public_frame_stride_attention_refuses_grad(device):
    q, k, v = _qkv(1, 1, 2, 10, 32, torch.float32, device)
    with pytest.raises(ValueError, match=r"inference-only"):
        sk.frame_stride_attention(q.requires_grad_(), k, v, num_frames=2, r_kv=1, backend="triton")


@pytest.mark.parametrize("dtype", DTYPES)
def test_asym_sdpa_backend_triton_attention_only(device, dtype):
    # r_q = 1 needs no matching or merge kernel: the Triton attention is the only fused step.
    S, P = 6, 5 + 16
    q, k, v = _qkv(1, 2, S, P, 32, dtype, device, seed=23)
    got = sk.asym_sdpa(q, k, v, num_frames=S, r_q=1, r_kv=3, backend="triton")
    hi = ref.frame_stride_attention(q.float(), k.float(), v.float(), num_frames=S, r_kv=3)
    lo = sk.asym_sdpa(q, k, v, num_frames=S, r_q=1, r_kv=3, backend="torch")
    assert_within_2x(got, hi, lo)


_HAS_OTHER_TRITON_OPS = all(
    importlib.util.find_spec(f"spark3r_kernels.triton.{m}") is not None for m in ("matching", "merge")
)


@pytest.mark.skipif(not _HAS_OTHER_TRITON_OPS, reason="Triton matching/merge kernels not in this checkout yet")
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


# ----------------------------------------------------------------------------- GPU autotune space (no GPU needed)
@pytest.mark.parametrize("D", [32, 64, 128])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_autotune_pruning_keeps_fitting_configs_of_the_dtype(D, dtype):
    kept = tfa._prune(tfa._GPU_CONFIGS, {"Q": torch.empty(1, dtype=dtype)}, HEAD_DIM=D)
    assert kept
    fp32_ids = {id(c) for c in tfa._FP32_CONFIGS}
    assert all((id(c) in fp32_ids) == (dtype == torch.float32) for c in kept)
    es = torch.empty(0, dtype=dtype).element_size()
    for c in kept:
        bm, bn = c.kwargs["BLOCK_M"], c.kwargs["BLOCK_N"]
        assert es * D * (bm + 2 * bn * c.num_stages) <= 227 * 1024


# ----------------------------------------------------------------------------- compiled path (no GPU needed)
_COMPILE_SCRIPT = r"""
import json, os, subprocess, sys, tempfile
import triton
from triton.backends.compiler import GPUTarget
from triton.compiler import ASTSource
from spark3r_kernels.triton import attention as A

cfg = json.loads(sys.argv[1])
sig = {n: "*bf16" for n in ("Q", "K", "V", "Out")}
for n in ("qb", "qh", "qm", "kb", "kh", "kn", "vb", "vh", "vn", "ob", "oh", "om"):
    sig["stride_" + n] = "i64" if n.endswith("b") else "i32"
sig.update(H="i32", LQ="i32", N="i32", NUM_KEPT="i32", FRAME_STEP="i32", QK_SCALE="fp32", L_KV="i32")
const = dict(P=1374, HEAD_DIM=64, BLOCK_M=cfg["BLOCK_M"], BLOCK_N=cfg["BLOCK_N"], USE_TMA=cfg["USE_TMA"],
             FLAT=cfg["FLAT"], WARP_SPECIALIZE=False, DOT_PRECISION="tf32", FAST_EXP=False, NUM_KEPT_STATIC=0)
sig.update({k: "constexpr" for k in const})
attrs = {(i,): [["tt.divisibility", 16]] for i in range(16)}  # pointers and strides, as the JIT specializes them
src = ASTSource(fn=A._frame_stride_fwd, signature=sig, constexprs=const, attrs=attrs)
opts = dict(num_warps=cfg["num_warps"], num_stages=cfg["num_stages"])
if cfg.get("maxnreg"):
    opts["maxnreg"] = cfg["maxnreg"]
k = triton.compile(src, target=GPUTarget("cuda", 90, 64), options=opts)
tool = os.path.join(os.path.dirname(triton.backends.nvidia.__file__), "bin", "cuobjdump")
with tempfile.NamedTemporaryFile(suffix=".cubin", delete=False) as f:
    f.write(k.asm["cubin"])
res = subprocess.run([tool, "--dump-resource-usage", f.name], capture_output=True, text=True).stdout
sass = subprocess.run([tool, "--dump-sass", f.name], capture_output=True, text=True).stdout
usage = dict(w.split(":") for w in res.split() if w.startswith(("REG:", "STACK:")))
print(json.dumps({"regs": int(usage["REG"]), "stack": int(usage["STACK"]), "hgmma": sass.count("HGMMA"),
                  "tma_loads": sass.count("UTMALDG"), "cp_async": k.asm["ptx"].count("cp.async.cg"),
                  "smem": k.metadata.shared}))
"""


def _compile_sm90(config: dict) -> dict:
    """Register/stack use and key instructions of the kernel compiled for sm_90 on this GPU-less machine, in a
    subprocess without TRITON_INTERPRET (under the interpreter the kernel is not a compilable object)."""
    import json
    import os
    import subprocess
    import sys

    pytest.importorskip("triton.backends.nvidia")
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    res = subprocess.run(
        [sys.executable, "-c", _COMPILE_SCRIPT, json.dumps(config)], env=env, capture_output=True, text=True
    )
    if res.returncode != 0 and ("ASTSource" in res.stderr or "cuobjdump" in res.stderr):
        pytest.skip(f"this Triton cannot compile or disassemble ahead of time: {res.stderr[-300:]}")
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize(
    "config",
    [
        {"BLOCK_M": 128, "BLOCK_N": 128, "num_warps": 8, "num_stages": 2, "FLAT": 0, "USE_TMA": True},
        {"BLOCK_M": 128, "BLOCK_N": 128, "num_warps": 8, "num_stages": 2, "FLAT": 1, "USE_TMA": True, "maxnreg": 128},
        {"BLOCK_M": 128, "BLOCK_N": 128, "num_warps": 8, "num_stages": 2, "FLAT": 3, "USE_TMA": True, "maxnreg": 128},
        {"BLOCK_M": 256, "BLOCK_N": 128, "num_warps": 8, "num_stages": 2, "FLAT": 3, "USE_TMA": True},
        {"BLOCK_M": 128, "BLOCK_N": 128, "num_warps": 8, "num_stages": 2, "FLAT": 0, "USE_TMA": False},
    ],
    ids=["nested-128x128", "flat-128x128-r128", "flat3-128x128-r128", "flat3-256x128", "pointers-nested-128x128"],
)
def test_vggt_configs_compile_for_sm90_on_tensor_cores_without_spills(config):
    """bf16, D=64, P=1374 (VGGT): wgmma and TMA tile loads, no local-memory spills; the two-programs-per-SM
    config must fit 128 registers and half the shared memory."""
    r = _compile_sm90(config)
    if config["USE_TMA"]:
        assert r["hgmma"] > 0 and r["tma_loads"] > 0, r
    else:  # the fallback for unaligned strides: pipelined cp.async 16-byte copies instead of TMA
        assert r["hgmma"] > 0 and r["cp_async"] > 0, r
    assert r["stack"] == 0, f"spills: {r}"
    if config.get("maxnreg"):
        assert r["regs"] <= 128 and r["smem"] <= 227 * 1024 // 2, r
