"""The C++/CUDA backend (csrc/, spark3r_kernels.cuda).

On a GPU: parity of every op with the PyTorch reference (flash-attention's 2x rule for attention, exact for
unmerge, optimality within tolerance for matching), NaN-poisoned ``out=`` buffers, odd shapes, strided
inputs, every r_kv, and ``torch.library.opcheck`` of the registered ops.
On a CPU: importing never compiles nor queries a device, calling the backend gives an error that says how to
build it, setup.py builds nothing, and ``.ci/compile_csrc.sh`` compiles every csrc/ file when nvcc is
present (skip it with ``SPARK3R_SKIP_CSRC_COMPILE=1``).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import assert_within_2x, poison_like
from torch.nn.attention import SDPBackend, sdpa_kernel

import spark3r_kernels as sk
from spark3r_kernels import reference as ref
from spark3r_kernels.plan import merge_layout, plan_from_matches
from spark3r_kernels.synthetic import video_like_qkv, video_like_tokens

ROOT = Path(__file__).resolve().parents[1]
HAS_CUDA = torch.cuda.is_available()
gpu = pytest.mark.skipif(
    not HAS_CUDA, reason="needs a CUDA GPU: the cuda backend's kernels run only there (CPU runs check imports/builds)"
)
LOWP = [torch.float16, torch.bfloat16]


def _run_python(code: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env={**os.environ, **env}, capture_output=True, text=True, timeout=120
    )


# =============================================================================== CPU: no build at import
def test_import_compiles_nothing_and_queries_no_device():
    code = """
import torch, torch.utils.cpp_extension as ce
def boom(*a, **k):
    raise AssertionError("called at import time")
ce.load = boom
torch.cuda.get_device_capability = boom
torch.cuda.current_device = boom
import spark3r_kernels, spark3r_kernels.api, spark3r_kernels.backends
import spark3r_kernels.cuda as cu
assert not cu.is_loaded()
print("ok")
"""
    res = _run_python(code)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr


@pytest.mark.skipif(HAS_CUDA, reason="checks the error a CPU-only machine gives")
def test_cpu_call_says_how_to_build():
    import spark3r_kernels.cuda as cu

    q, k, v = video_like_qkv(1, 1, 2, 9, 32, dtype=torch.bfloat16)
    with pytest.raises(cu.BuildError, match="SPARK3R_BUILD_CUDA=1"):
        cu.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, scale=None)
    with pytest.raises(cu.BuildError, match=r"torch.cuda.is_available\(\) is False.*nvcc"):
        cu.load()
    assert not cu.is_loaded()
    # The public API refuses CPU tensors for backend='cuda' before reaching the backend.
    with pytest.raises(ValueError, match="needs CUDA tensors"):
        sk.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, backend="cuda")


def test_float32_attention_is_rejected_clearly():
    import spark3r_kernels.cuda as cu

    q, k, v = video_like_qkv(1, 1, 2, 9, 32)
    with pytest.raises(TypeError, match="float16 or bfloat16"):
        cu.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, scale=None)
    with pytest.raises(TypeError, match="float16 or bfloat16"):
        cu.cosine_matches(q, None)


def test_source_hash_keys_the_cache(tmp_path, monkeypatch):
    from spark3r_kernels.cuda import _build

    root = _build.csrc_dir()
    assert (root / "bindings.cpp").is_file()
    digest = _build.source_hash(root)
    assert len(digest) == 16 and digest == _build.source_hash(root)
    copy = tmp_path / "csrc"
    shutil.copytree(root, copy)
    (copy / "common.cuh").write_text((copy / "common.cuh").read_text() + "\n// changed\n")
    assert _build.source_hash(copy) != digest
    monkeypatch.setenv("SPARK3R_CACHE_DIR", str(tmp_path / "cache"))
    assert _build.cache_dir("90", digest) == tmp_path / "cache" / f"{digest}-sm90"


@pytest.mark.parametrize("flag", [None, "0"])
def test_setup_builds_nothing_without_cuda(flag):
    if HAS_CUDA and flag is None:
        pytest.skip("a GPU machine builds the extension when the flag is unset")
    code = """
import runpy, setuptools
seen = {}
setuptools.setup = lambda **kw: seen.update(kw)
runpy.run_path("setup.py", run_name="__main__")
print(len(seen.get("ext_modules", [])))
"""
    env = {} if flag is None else {"SPARK3R_BUILD_CUDA": flag}
    res = _run_python(code, **env)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == "0"


@pytest.mark.slow
def test_generated_wgmma_header_is_current():
    """csrc/wgmma.cuh is generated: a hand edit or a generator change without regenerating fails here."""
    res = _run_python(
        "import runpy, sys; sys.argv = ['x']; ns = runpy.run_path('python/gen_wgmma_header.py', run_name='lib'); "
        "print(ns['header'](), end='')"
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout == (ROOT / "csrc" / "wgmma.cuh").read_text(), "run: python python/gen_wgmma_header.py"


@pytest.mark.skipif(shutil.which("nvcc") is None, reason="nvcc not on PATH: cannot compile csrc/")
@pytest.mark.skipif(os.environ.get("SPARK3R_SKIP_CSRC_COMPILE") == "1", reason="SPARK3R_SKIP_CSRC_COMPILE=1")
def test_csrc_compiles_for_sm90a_sm90_sm80():
    res = subprocess.run(
        ["bash", str(ROOT / ".ci" / "compile_csrc.sh")],
        cwd=ROOT,
        env={**os.environ, "PYTHON": sys.executable},
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-4000:]
    assert "all csrc/ files compiled" in res.stdout
    assert "registers" in res.stdout  # the ptxas resource report is printed


# =============================================================================== GPU: attention
def _qkv(B, H, S, P, D, dtype, *, packed=False, seed=0):
    return video_like_qkv(B, H, S, P, D, dtype=dtype, packed=packed, seed=seed, device="cuda")


def _check_attention(q, k, v, *, num_frames, r_kv, scale=None, what="output", variant=0):
    import spark3r_kernels.cuda as cu

    s = q.shape[-1] ** -0.5 if scale is None else scale
    out = poison_like(torch.empty(q.shape, dtype=q.dtype, device=q.device))
    got = cu.frame_stride_attention(q, k, v, num_frames=num_frames, r_kv=r_kv, scale=s, out=out, variant=variant)
    assert got.data_ptr() == out.data_ptr()
    hi = ref.frame_stride_attention(q.float(), k.float(), v.float(), num_frames=num_frames, r_kv=r_kv, scale=s)
    # Seen on an H100 (torch 2.11): the fused fp16 SDPA kernels return NaN for scale <= 0, so the low-precision
    # yardstick uses the math backend there.
    with sdpa_kernel(SDPBackend.MATH) if s <= 0 else contextlib.nullcontext():
        lo = ref.frame_stride_attention(q, k, v, num_frames=num_frames, r_kv=r_kv, scale=s)
    assert_within_2x(out, hi, lo, what)


@gpu
@pytest.mark.parametrize("dtype", LOWP)
@pytest.mark.parametrize("r_kv", [1, 2, 3, 5, 9])  # 9 > num_frames: frame 0 only
def test_attention_every_r_kv_odd_shapes(dtype, r_kv):
    # P = 45 is not a multiple of the K/V tile; Lq = 50 is neither N nor a multiple of the query tile.
    q, k, v = _qkv(2, 3, 7, 45, 64, dtype)
    _check_attention(q[:, :, 3:53], k, v, num_frames=7, r_kv=r_kv, what=f"r_kv={r_kv}")


@gpu
@pytest.mark.parametrize("P", [20, 64, 128, 200])  # shorter than a tile, exact multiples, a tail
def test_attention_frame_length_vs_tile(P):
    q, k, v = _qkv(1, 2, 5, P, 64, torch.bfloat16, seed=P)
    _check_attention(q, k, v, num_frames=5, r_kv=2, what=f"P={P}")


@gpu
@pytest.mark.parametrize("dtype", LOWP)
@pytest.mark.parametrize("D", [32, 64, 128])
def test_attention_head_dims(dtype, D):
    q, k, v = _qkv(2, 2, 6, 77, D, dtype, seed=D)
    _check_attention(q[:, :, :301], k, v, num_frames=6, r_kv=2, what=f"D={D}")


@gpu
@pytest.mark.parametrize("variant", range(9))
def test_attention_every_tile_variant(variant):
    q, k, v = _qkv(1, 4, 9, 137, 64, torch.bfloat16, seed=variant)
    _check_attention(q[:, :, 5:600], k, v, num_frames=9, r_kv=3, variant=variant, what=f"variant={variant}")


WGMMA_VARIANTS = (9, 10, 11, 12, 13)  # csrc/attention_wgmma.cuh, after the 9 mma.sync tile variants
hopper = pytest.mark.skipif(
    not (HAS_CUDA and torch.cuda.get_device_capability() == (9, 0)),
    reason="the wgmma attention variants run on compute capability 9.0 (H100/H200) only",
)


@gpu
@hopper
@pytest.mark.parametrize("variant", WGMMA_VARIANTS)
@pytest.mark.parametrize("dtype", LOWP)
@pytest.mark.parametrize("D", [64, 128])
def test_attention_wgmma_variants(variant, dtype, D):
    # P = 137: every frame ends in a partial K/V tile; Lq = 595 is not a multiple of 128 or 192 query rows.
    q, k, v = _qkv(2, 3, 9, 137, D, dtype, seed=variant + D)
    _check_attention(q[:, :, 5:600], k, v, num_frames=9, r_kv=3, variant=variant, what=f"variant={variant} D={D}")


@gpu
@hopper
@pytest.mark.parametrize("variant", WGMMA_VARIANTS)
@pytest.mark.parametrize("scale", [-0.2, 0.0, 0.31])
def test_attention_wgmma_packed_kv_scales_one_frame(variant, scale):
    q, k, v = _qkv(1, 2, 4, 45, 64, torch.bfloat16, packed=True, seed=3)
    _check_attention(q[:, :, ::3], k, v, num_frames=4, r_kv=2, scale=scale, variant=variant, what=f"scale={scale}")
    q1, k1, v1 = _qkv(1, 2, 1, 20, 64, torch.float16, seed=4)  # one frame shorter than a K/V tile
    _check_attention(q1, k1, v1, num_frames=1, r_kv=1, variant=variant, what="one frame")


@gpu
def test_attention_wgmma_rejects_unsupported_head_dim_or_arch():
    import spark3r_kernels.cuda as cu

    q, k, v = _qkv(1, 1, 2, 16, 32, torch.bfloat16)
    with pytest.raises(RuntimeError, match="wgmma"):
        cu.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, variant=9)


@gpu
@pytest.mark.parametrize("dtype", LOWP)
def test_attention_packed_strided_kv_and_noncontiguous_q(dtype):
    q, k, v = _qkv(2, 2, 4, 37, 64, dtype, packed=True, seed=1)
    assert k.stride(2) == 3 * 2 * 64
    _check_attention(q[:, :, ::3], k, v, num_frames=4, r_kv=3)


@gpu
def test_attention_unit_stride_copy():
    q, k, v = _qkv(1, 2, 3, 40, 64, torch.float16, seed=2)
    kt = k.transpose(-1, -2).contiguous().transpose(-1, -2)
    assert kt.stride(-1) != 1
    _check_attention(q, kt, v, num_frames=3, r_kv=2)


@gpu
@pytest.mark.parametrize("scale", [0.3, -0.2, 0.0])
def test_attention_scale_given(scale):
    q, k, v = _qkv(1, 2, 4, 25, 64, torch.float16, seed=7)
    _check_attention(q, k, v, num_frames=4, r_kv=2, scale=scale)


@gpu
def test_attention_offsets_past_2_pow_31():
    # Packed qkv at S=1000, P=1374, H=16, D=64: token stride 3072 elements, element offsets up to ~4.2e9.
    S, P = 1000, 1374
    q, k, v = _qkv(1, 16, S, P, 64, torch.bfloat16, packed=True, seed=3)
    assert (S * P - 1) * k.stride(2) > 2**31
    _check_attention(q[:, :, -300:], k, v, num_frames=S, r_kv=75)


@gpu
def test_attention_through_public_api():
    q, k, v = _qkv(1, 2, 6, 45, 64, torch.bfloat16, seed=9)
    got = sk.frame_stride_attention(q, k, v, num_frames=6, r_kv=2, backend="cuda")
    hi = ref.frame_stride_attention(q.float(), k.float(), v.float(), num_frames=6, r_kv=2)
    lo = ref.frame_stride_attention(q, k, v, num_frames=6, r_kv=2)
    assert_within_2x(got, hi, lo)


# =============================================================================== GPU: matching
def _layout(S, P, r_q, *, patch_hw=None, num_special=5, group_size=20, protect=True):
    return merge_layout(
        num_frames=S,
        tokens_per_frame=P,
        patch_hw=patch_hw,
        num_special=num_special,
        r_q=r_q,
        group_size=group_size,
        protect_first_frame=protect,
        device="cuda",
    )


def _normalized(metric):
    m = ref.metric_from_q(metric) if metric.dim() == 4 else metric
    m = m.float()
    return m / m.norm(dim=-1, keepdim=True).clamp_min(1e-6)


def _check_optimal(metric, layout, scores, best, tol=2e-3):
    """Our choice is optimal within tol under the reference similarities, and in the source's own group."""
    r_scores, r_best = ref.cosine_matches(metric, layout)
    has = r_best >= 0
    assert torch.equal(best >= 0, has), "groups with / without destinations disagree"
    assert torch.isinf(scores[~has]).all() and (scores[~has] < 0).all()
    if not has.any():
        return
    n = _normalized(metric)
    B = n.shape[0]
    src = layout.src_index.expand(B, -1)
    safe = best.clamp_min(0)
    chosen = (
        torch.gather(n, 1, src[..., None].expand(-1, -1, n.shape[-1]))
        * torch.gather(n, 1, safe[..., None].expand(-1, -1, n.shape[-1]))
    ).sum(-1)
    assert (chosen[has] >= r_scores[has] - tol).all(), "a chosen destination is not (near-)optimal"
    assert (scores[has] - chosen[has]).abs().max() <= tol, "reported score is not the chosen similarity"
    # Same group: destination token's frame in the source's group.
    P = layout.tokens_per_frame
    G = layout.group_size
    assert torch.equal((safe[has] // P) // G, (src[has] // P) // G)


@gpu
@pytest.mark.parametrize("dtype", LOWP)
@pytest.mark.parametrize("heads_first", [True, False])
def test_matching_optimal_within_tolerance(dtype, heads_first):
    import spark3r_kernels.cuda as cu

    B, H, S, P, D = 2, 4, 23, 5 + 14 * 14, 64
    q, _, _ = _qkv(B, H, S, P, D, dtype, seed=4)
    metric = q if heads_first else ref.metric_from_q(q)
    layout = _layout(S, P, 4, group_size=10)
    scores = poison_like(torch.empty(B, layout.num_sources, device="cuda"))
    best = torch.full((B, layout.num_sources), -7, dtype=torch.int64, device="cuda")
    got = cu.cosine_matches(metric, layout, out=(scores, best))
    assert got[0].data_ptr() == scores.data_ptr() and got[1].data_ptr() == best.data_ptr()
    assert torch.isfinite(scores).all() and (best >= 0).all()
    _check_optimal(metric, layout, scores, best)


# The mma.sync tiles, then the wgmma kernels (csrc/matching_wgmma.cuh) on compute capability 9.0.
MATCH_WGMMA = [pytest.param(3, marks=hopper), pytest.param(4, marks=hopper)]


@gpu
@pytest.mark.parametrize("variant", [0, 1, 2, *MATCH_WGMMA])
def test_matching_every_tile_variant(variant):
    import spark3r_kernels.cuda as cu

    q, _, _ = _qkv(1, 8, 13, 5 + 16 * 16, 64, torch.bfloat16, seed=20 + variant)
    layout = _layout(13, 5 + 256, 4, group_size=6)
    scores, best = cu.cosine_matches(q, layout, variant=variant)
    _check_optimal(q, layout, scores, best)


@gpu
@pytest.mark.parametrize("variant", [0, *MATCH_WGMMA])
@pytest.mark.parametrize("D", [32, 40, 128])  # 40: a head's channels are not a multiple of the K chunk
def test_matching_head_dims_and_strided_q(D, variant):
    import spark3r_kernels.cuda as cu

    q, _, _ = _qkv(1, 3, 8, 5 + 10 * 10, D, torch.bfloat16, packed=True, seed=D)
    layout = _layout(8, 5 + 100, 9, group_size=3)  # cell 3x3, leftover row/col sources
    scores, best = cu.cosine_matches(q, layout, variant=variant)
    _check_optimal(q, layout, scores, best)


@gpu
def test_matching_odd_channel_count_is_padded():
    import spark3r_kernels.cuda as cu

    x = video_like_tokens(2, 6, 5 + 64, 100, device="cuda", dtype=torch.float16, seed=5)  # C = 100
    layout = _layout(6, 69, 2, group_size=4)
    scores, best = cu.cosine_matches(x, layout)
    _check_optimal(x, layout, scores, best)


@gpu
@pytest.mark.parametrize("variant", [0, *MATCH_WGMMA])
def test_matching_exact_plan_on_clear_winners(variant):
    import spark3r_kernels.cuda as cu

    S, P, C = 12, 5 + 8 * 8, 64
    layout = _layout(S, P, 4, group_size=5)
    gen = torch.Generator(device="cuda").manual_seed(0)
    x = torch.randn(2, S * P, C, device="cuda", generator=gen)
    # Every source is a noisy copy of one destination of its group: a clear, unique winner.
    src, dst, so, do = layout.src_index, layout.dst_index, layout.src_offsets_host, layout.dst_offsets_host
    for g in range(layout.num_groups):
        if do[g + 1] == do[g]:
            continue
        pick = torch.randint(do[g], do[g + 1], (2, so[g + 1] - so[g]), device="cuda", generator=gen)
        x[:, src[so[g] : so[g + 1]]] = torch.gather(x, 1, dst[pick][..., None].expand(-1, -1, C)) + 0.05 * torch.randn(
            2, so[g + 1] - so[g], C, device="cuda", generator=gen
        )
    x = x.to(torch.bfloat16)
    scores, best = cu.cosine_matches(x, layout, variant=variant)
    r_scores, r_best = ref.cosine_matches(x, layout)
    assert torch.equal(best, r_best)
    torch.testing.assert_close(scores, r_scores, atol=1e-4, rtol=0)
    assert torch.equal(
        plan_from_matches(scores, best, layout).token_to_row, plan_from_matches(r_scores, r_best, layout).token_to_row
    )


@gpu
@pytest.mark.parametrize("variant", [0, *MATCH_WGMMA])
def test_matching_ties_go_to_the_smallest_destination(variant):
    import spark3r_kernels.cuda as cu

    S, P, C = 4, 5 + 16 * 16, 96
    layout = _layout(S, P, 4, group_size=2, protect=False)
    x = torch.randn(1, 1, C, device="cuda").expand(1, S * P, C).to(torch.float16).contiguous()
    scores, best = cu.cosine_matches(x, layout, variant=variant)  # every similarity is exactly equal
    group_first_dst = layout.dst_index[torch.tensor(layout.dst_offsets_host[:-1], device="cuda")]
    assert torch.equal(best[0], group_first_dst[layout.src_group])


@gpu
@pytest.mark.parametrize("variant", [0, *MATCH_WGMMA])
def test_matching_groups_without_destinations(variant):
    import spark3r_kernels.cuda as cu

    # A 1 x 7 patch grid has no 2 x 2 cell: no destinations anywhere, every patch token is a source.
    layout = _layout(3, 5 + 7, 4, patch_hw=(1, 7), protect=False)
    assert layout.num_destinations == 0 and layout.num_sources > 0
    x = video_like_tokens(1, 3, 12, 64, device="cuda", dtype=torch.bfloat16)
    scores, best = cu.cosine_matches(x, layout, variant=variant)
    assert (best == -1).all() and torch.isneginf(scores).all()


@gpu
def test_plan_merge_through_public_api():
    q, _, _ = _qkv(1, 2, 21, 5 + 12 * 12, 64, torch.bfloat16, seed=8)
    plan = sk.plan_merge(q, num_frames=21, r_q=4, backend="cuda")
    assert plan.num_rows == plan.layout.num_rows


# =============================================================================== GPU: merge / unmerge
def _plan(S=6, P=5 + 8 * 8, r_q=4, B=2, seed=0):
    x = video_like_tokens(B, S, P, 32, device="cuda", seed=seed)
    layout = _layout(S, P, r_q, group_size=3)
    return plan_from_matches(*ref.cosine_matches(x, layout), layout)


@gpu
@pytest.mark.parametrize("dtype", [torch.float32, *LOWP])
@pytest.mark.parametrize("D", [64, 7])  # 7: element-wise path
def test_merge_unmerge_parity(dtype, D):
    import spark3r_kernels.cuda as cu

    plan = _plan()
    B, N, R = plan.batch_size, plan.num_tokens, plan.num_rows
    x = torch.randn(B, 3, N, D, device="cuda").to(dtype)
    out = poison_like(torch.empty(B, 3, R, D, dtype=dtype, device="cuda"))
    got = cu.merge(x, plan, out=out)
    assert got.data_ptr() == out.data_ptr()
    expect = ref.merge(x, plan)
    tol = {torch.float32: 1e-6, torch.float16: 1e-3, torch.bfloat16: 8e-3}[dtype]
    torch.testing.assert_close(out, expect, atol=tol, rtol=tol)
    y = torch.randn(B, 3, R, D, device="cuda").to(dtype)
    back = poison_like(torch.empty(B, 3, N, D, dtype=dtype, device="cuda"))
    cu.unmerge(y, plan, out=back)
    assert torch.equal(back, ref.unmerge(y, plan))


@gpu
def test_merge_is_deterministic_and_takes_strided_3d_inputs():
    import spark3r_kernels.cuda as cu

    plan = _plan(seed=1)
    q, _, _ = _qkv(plan.batch_size, 4, 6, 5 + 64, 64, torch.bfloat16, packed=True, seed=1)
    a, b = cu.merge(q, plan), cu.merge(q, plan)
    assert torch.equal(a, b)
    torch.testing.assert_close(a, ref.merge(q, plan), atol=8e-3, rtol=8e-3)
    x3 = ref.metric_from_q(q)[:, :, 8:]  # (B, N, C) view with a row stride larger than C
    torch.testing.assert_close(cu.merge(x3, plan), ref.merge(x3, plan), atol=8e-3, rtol=8e-3)
    y3 = cu.merge(x3, plan)
    assert torch.equal(cu.unmerge(y3, plan), ref.unmerge(y3, plan))


@gpu
def test_asym_sdpa_cuda_end_to_end():
    S, P = 24, 5 + 12 * 12
    q, k, v = _qkv(1, 2, S, P, 64, torch.bfloat16, seed=12)
    got = sk.asym_sdpa(q, k, v, num_frames=S, r_q=2, r_kv=3, backend="cuda")
    plan = sk.plan_merge(q, num_frames=S, r_q=2, backend="cuda")
    hi = ref.unmerge(
        ref.frame_stride_attention(ref.merge(q, plan).float(), k.float(), v.float(), num_frames=S, r_kv=3), plan
    )
    lo = ref.unmerge(ref.frame_stride_attention(ref.merge(q, plan), k, v, num_frames=S, r_kv=3), plan)
    assert_within_2x(got, hi, lo, "asym_sdpa")


# =============================================================================== GPU: op registration
@gpu
def test_opcheck_registered_ops():
    import spark3r_kernels.cuda as cu

    cu.load()
    ops = torch.ops.spark3r_cuda
    q, k, v = _qkv(1, 2, 4, 45, 64, torch.bfloat16, seed=2)
    torch.library.opcheck(ops.frame_stride_attention.default, (q, k, v, 4, 2, 0.125, 0))
    layout = _layout(6, 5 + 64, 4, group_size=3)
    x = video_like_tokens(1, 6, 69, 64, device="cuda", dtype=torch.bfloat16)
    torch.library.opcheck(ops.cosine_matches.default, (x, layout.src_index, layout.dst_index, cu.match_tiles(layout)))
    plan = _plan(B=1)
    x4 = torch.randn(1, 2, plan.num_tokens, 64, device="cuda", dtype=torch.float16)
    torch.library.opcheck(ops.merge.default, (x4, plan.members_by_row, plan.row_offsets, plan.num_rows))
    y4 = torch.randn(1, 2, plan.num_rows, 64, device="cuda", dtype=torch.float16)
    torch.library.opcheck(ops.unmerge.default, (y4, plan.token_to_row))
