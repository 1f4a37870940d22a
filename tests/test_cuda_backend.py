"""The C++/CUDA backend (csrc/, spark3r_kernels.cuda).

On a GPU: parity of matching, merge and unmerge with the PyTorch reference (exact for unmerge, optimality
within tolerance for matching) for the matching kernel the device runs by default (wgmma on H100 / H200) and
for the mma.sync fallback of builds without sm_90a; NaN-poisoned outputs, odd shapes, strided inputs;
non-finite metric rows are never matched; merge writes 0 for rows without members; ``asym_sdpa`` end to end;
``torch.library.opcheck`` of the registered ops. The backend's attention is the Triton kernel
(tests/test_triton_attention.py); here only its routing is checked.
On a CPU: importing never compiles nor queries a device; calling the backend or missing a toolchain gives an
error that says how to build; a JIT build announces what it compiles, for which arch, why and where; the cache
key follows the sources and the arch; setup.py builds nothing; ``.ci/compile_csrc.sh`` compiles every csrc/
file when nvcc is present (skip it with ``SPARK3R_SKIP_CSRC_COMPILE=1``).
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import assert_within_2x, layout_of, poison_like
from torch.utils import cpp_extension

import spark3r_kernels as sk
import spark3r_kernels.cuda as cu
from spark3r_kernels import backends
from spark3r_kernels import reference as ref
from spark3r_kernels.cuda import _build
from spark3r_kernels.plan import MergePlan, merge_layout, plan_from_matches
from spark3r_kernels.synthetic import video_like_qkv, video_like_tokens

ROOT = Path(__file__).resolve().parents[1]
HAS_CUDA = torch.cuda.is_available()
gpu = pytest.mark.skipif(
    not HAS_CUDA, reason="needs a CUDA GPU: the cuda backend's kernels run only there (CPU runs check imports/builds)"
)
LOWP = [torch.float16, torch.bfloat16]
# "default": the matching kernel the device runs (wgmma on compute capability 9.0 with an sm_90a build);
# "fallback": the mma.sync kernel that builds without sm_90a and other GPUs run.
KERNELS = ["default", "fallback"]


def _run_python(code: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env={**os.environ, **env}, capture_output=True, text=True, timeout=120
    )


# =============================================================================== CPU: build UX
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
    assert "compiling" not in res.stderr


@pytest.mark.skipif(HAS_CUDA, reason="checks the error a CPU-only machine gives")
def test_cpu_call_says_how_to_build():
    q, k, v = video_like_qkv(1, 1, 2, 9, 32, dtype=torch.bfloat16)
    layout = merge_layout(num_frames=2, tokens_per_frame=9, patch_hw=(2, 2), num_special=5, r_q=2)
    with pytest.raises(cu.BuildError, match="SPARK3R_BUILD_CUDA=1") as info:
        cu.cosine_matches(q, layout)
    assert "SPARK3R_BACKEND=triton" in str(info.value) and "python -m spark3r_kernels build" in str(info.value)
    with pytest.raises(cu.BuildError, match=r"torch.cuda.is_available\(\) is False.*nvcc"):
        cu.build()
    assert not cu.is_loaded()
    # The public API refuses CPU tensors for backend='cuda' before reaching the backend.
    with pytest.raises(ValueError, match="CUDA tensors"):
        sk.frame_stride_attention(q, k, v, num_frames=2, r_kv=1, backend="cuda")


def test_missing_toolchain_says_how_to_build(monkeypatch):
    monkeypatch.setattr(cpp_extension, "CUDA_HOME", None)
    with pytest.raises(_build.BuildError) as info:
        _build._jit_build("90a")
    msg = str(info.value)
    for needed in (
        "nvcc",
        "ninja",
        "SPARK3R_BUILD_CUDA=1 pip install --no-build-isolation .",
        "SPARK3R_BACKEND=triton",
    ):
        assert needed in msg, msg
    monkeypatch.setattr(cpp_extension, "CUDA_HOME", "/opt/cuda")
    monkeypatch.setattr(cpp_extension, "is_ninja_available", lambda: False)
    with pytest.raises(_build.BuildError, match="pip install ninja"):
        _build._jit_build("80")


def test_float32_is_refused_by_the_validator():
    # Matching runs on tensor cores only: the validator refuses float32 for backend='cuda' before the extension
    # is reached (whose TORCH_CHECK guards memory); merge, unmerge and the (Triton) attention take float32.
    gpu_device = torch.device("cuda", 0)
    reason = backends.unsupported("cuda", "plan", gpu_device, torch.float32)
    assert reason is not None and "float16 or bfloat16" in reason and "backend='triton'" in reason, reason
    assert backends.unsupported("cuda", "plan", gpu_device, torch.bfloat16) is None
    for op in ("attention", "merge", "unmerge"):
        assert backends.unsupported("cuda", op, gpu_device, torch.float32, head_dim=64) is None


def test_attention_is_the_triton_kernel():
    # csrc holds no attention: backend='cuda' runs the Triton kernel (the default on every arch), so it needs
    # neither the extension nor nvcc for attention.
    from spark3r_kernels.triton.attention import frame_stride_attention

    assert backends.function("cuda", "frame_stride_attention") is frame_stride_attention


@gpu
def test_extension_refuses_float32_itself():
    # The memory guard behind the validator: a direct call with float32 is an error, never a misread buffer.
    q = video_like_qkv(1, 1, 2, 9, 32, device="cuda")[0]
    layout = merge_layout(num_frames=2, tokens_per_frame=9, patch_hw=(2, 2), num_special=5, r_q=2, device="cuda")
    with pytest.raises(RuntimeError, match="float16 or bfloat16"):
        cu.cosine_matches(q, layout)


def test_cache_key_follows_sources_torch_and_arch(tmp_path, monkeypatch):
    root = _build.csrc_dir()
    assert (root / "bindings.cpp").is_file()
    digest = _build.source_hash(root)
    assert len(digest) == 16 and digest == _build.source_hash(root)
    copy = tmp_path / "csrc"
    shutil.copytree(root, copy)
    (copy / "common.cuh").write_text((copy / "common.cuh").read_text() + "\n// changed\n")
    assert _build.source_hash(copy) != digest
    monkeypatch.setattr(torch, "__version__", torch.__version__ + "+other")
    assert _build.source_hash(root) != digest
    monkeypatch.setenv("SPARK3R_CACHE_DIR", str(tmp_path / "cache"))
    assert _build.cache_dir("90a", digest) == tmp_path / "cache" / f"{digest}-sm90a"
    assert _build.arch_for((9, 0)) == "90a" and _build.arch_for((8, 6)) == "86" and _build.arch_for((10, 0)) == "100"
    assert _build.cache_dir("90a", digest) != _build.cache_dir("80", digest)
    monkeypatch.delenv("SPARK3R_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert _build.cache_dir("80", digest) == tmp_path / "xdg" / "spark3r_kernels" / f"{digest}-sm80"


def _fake_toolchain(monkeypatch, tmp_path):
    """cpp_extension.load replaced by a stub that writes the library file: the build logic runs, nvcc does not."""
    calls = []

    def fake_load(**kwargs):
        calls.append(kwargs)
        path = Path(kwargs["build_directory"]) / f"{kwargs['name']}{getattr(cpp_extension, 'LIB_EXT', '.so')}"
        path.write_bytes(b"")
        return str(path)

    monkeypatch.setenv("SPARK3R_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(_build, "_check_toolchain", lambda: None)
    monkeypatch.setattr(cpp_extension, "load", fake_load)
    return calls


def test_jit_build_announces_what_why_where_once(tmp_path, monkeypatch, capsys, caplog):
    caplog.set_level(logging.WARNING, logger="spark3r_kernels.cuda")  # logging not set up to show INFO: stderr
    calls = _fake_toolchain(monkeypatch, tmp_path)
    path = _build._jit_build("90a")
    err = capsys.readouterr().err
    digest = _build.source_hash()
    first = err.splitlines()[0]
    assert "compiling the CUDA extension" in first and "sm_90a" in first, err
    assert f"first use of source version {digest}" in first and str(_build.cache_dir("90a", digest)) in first
    assert "python -m spark3r_kernels build" in first
    assert "built in" in err and path in err
    flags = calls[0]["extra_cuda_cflags"]
    assert "-gencode=arch=compute_90a,code=sm_90a" in flags and "-DSPARK3R_SM90A=1" in flags
    # A cached build of the same sources is reused without a word; another arch compiles again (no sm_90a code).
    assert _build._jit_build("90a") == path
    assert capsys.readouterr().err == ""
    _build._jit_build("80")
    assert "sm_80" in capsys.readouterr().err
    assert "-DSPARK3R_SM90A=1" not in calls[-1]["extra_cuda_cflags"]


def test_jit_build_logs_when_logging_shows_info(tmp_path, monkeypatch, capsys, caplog):
    _fake_toolchain(monkeypatch, tmp_path)
    with caplog.at_level(logging.INFO, logger="spark3r_kernels.cuda"):
        _build._jit_build("86")
    assert any("compiling the CUDA extension" in r.getMessage() and "sm_86" in r.getMessage() for r in caplog.records)
    assert "compiling" not in capsys.readouterr().err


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


def test_generated_wgmma_header_is_current():
    """csrc/wgmma.cuh is generated: a hand edit or a generator change without regenerating fails here."""
    res = _run_python(
        "import runpy; ns = runpy.run_path('tools/gen_wgmma_header.py', run_name='lib'); print(ns['header'](), end='')"
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout == (ROOT / "csrc" / "wgmma.cuh").read_text(), "run: python tools/gen_wgmma_header.py"


@pytest.mark.skipif(shutil.which("nvcc") is None, reason="nvcc not on PATH: cannot compile csrc/")
@pytest.mark.skipif(os.environ.get("SPARK3R_SKIP_CSRC_COMPILE") == "1", reason="SPARK3R_SKIP_CSRC_COMPILE=1")
def test_csrc_compiles_for_sm90a_sm90_sm80():
    script, env = str(ROOT / ".ci" / "compile_csrc.sh"), {**os.environ, "PYTHON": sys.executable}
    res = subprocess.run(["bash", script], cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-4000:]
    assert "all csrc/ files compiled" in res.stdout
    assert "registers" in res.stdout  # the ptxas resource report is printed
    spills = [ln for ln in res.stdout.splitlines() if re.search(r"[1-9]\d* bytes spill (stores|loads)", ln)]
    assert not spills, "register spills:\n" + "\n".join(spills)


# =============================================================================== GPU: matching
def _qkv(B, H, S, P, D, dtype, *, packed=False, seed=0):
    return video_like_qkv(B, H, S, P, D, dtype=dtype, packed=packed, seed=seed, device="cuda")


def _layout(S, P, r_q, **kw):
    return layout_of(S, P, r_q, device="cuda", **kw)


def _matches(metric, layout, kernel="default"):
    """(scores, best, finite) written into poisoned buffers, by the default kernel or the fallback."""
    B, n_src, N = metric.shape[0], layout.num_sources, metric.shape[-2]
    scores = poison_like(torch.empty(B, n_src, device="cuda"))
    best = torch.full((B, n_src), -7, dtype=torch.int64, device="cuda")
    finite = torch.zeros(B, N, dtype=torch.bool, device="cuda")
    finite[:, ::2] = True  # a kernel that forgets a token fails
    if kernel == "default":
        got = cu.cosine_matches(metric, layout, out=(scores, best, finite))
        assert [t.data_ptr() for t in got] == [scores.data_ptr(), best.data_ptr(), finite.data_ptr()]
    else:
        cu.load(metric.device)
        torch.ops.spark3r_cuda._cosine_matches_fallback(*cu._match_args(metric, layout), scores, best, finite)
    rows = ref.metric_from_q(metric) if metric.dim() == 4 else metric
    assert torch.equal(finite, torch.isfinite(rows).all(-1)), "finite flags disagree with the metric rows"
    return scores, best, finite


def _normalized(metric):
    m = ref.metric_from_q(metric) if metric.dim() == 4 else metric
    m = m.float()
    return m / m.norm(dim=-1, keepdim=True).clamp_min(1e-6)


def _check_optimal(metric, layout, scores, best, tol=2e-3):
    """Our choice is optimal within tol under the reference similarities, and in the source's own group."""
    r_scores, r_best = ref.cosine_matches(metric, layout)[:2]
    has = r_best >= 0
    assert torch.equal(best >= 0, has), "groups with / without destinations disagree"
    assert torch.isinf(scores[~has]).all() and (scores[~has] < 0).all()
    if not has.any():
        return
    n = _normalized(metric)
    B = n.shape[0]
    src = layout.src_index.expand(B, -1)
    safe = best.clamp_min(0)
    rows = lambda index: torch.gather(n, 1, index[..., None].expand(-1, -1, n.shape[-1]))
    chosen = (rows(src) * rows(safe)).sum(-1)
    assert (chosen[has] >= r_scores[has] - tol).all(), "a chosen destination is not (near-)optimal"
    assert (scores[has] - chosen[has]).abs().max() <= tol, "reported score is not the chosen similarity"
    # Same group: destination token's frame in the source's group.
    P, G = layout.tokens_per_frame, layout.group_size
    assert torch.equal((safe[has] // P) // G, (src[has] // P) // G)


@gpu
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("dtype", LOWP)
@pytest.mark.parametrize("heads_first", [True, False])
def test_matching_optimal_within_tolerance(kernel, dtype, heads_first):
    B, H, S, P, D = 2, 4, 23, 5 + 14 * 14, 64
    q, _, _ = _qkv(B, H, S, P, D, dtype, seed=4)
    metric = q if heads_first else ref.metric_from_q(q)
    layout = _layout(S, P, 4, group_size=10)
    scores, best, finite = _matches(metric, layout, kernel)
    assert torch.isfinite(scores).all() and (best >= 0).all() and finite.all()
    _check_optimal(metric, layout, scores, best)


@gpu
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("D", [32, 40, 128])  # 40: a head's channels are not a multiple of the K chunk
def test_matching_head_dims_and_strided_q(kernel, D):
    q, _, _ = _qkv(1, 3, 8, 5 + 10 * 10, D, torch.bfloat16, packed=True, seed=D)
    layout = _layout(8, 5 + 100, 9, group_size=3)  # cell 3x3, leftover row/col sources
    scores, best, _ = _matches(q, layout, kernel)
    _check_optimal(q, layout, scores, best)


@gpu
def test_matching_odd_channel_count_is_padded():
    x = video_like_tokens(2, 6, 5 + 64, 100, device="cuda", dtype=torch.float16, seed=5)  # C = 100
    layout = _layout(6, 69, 2, group_size=4)
    scores, best, _ = _matches(x, layout)
    _check_optimal(x, layout, scores, best)


def _clear_winners(layout, B=2, C=64, seed=0):
    """(B, N, C) fp32 metric where every source is a noisy copy of one destination of its group, and that pick."""
    N = layout.num_frames * layout.tokens_per_frame
    gen = torch.Generator(device="cuda").manual_seed(seed)
    x = torch.randn(B, N, C, device="cuda", generator=gen)
    src, dst, so, do = layout.src_index, layout.dst_index, layout.src_offsets_host, layout.dst_offsets_host
    picks = torch.full((B, layout.num_sources), -1, dtype=torch.int64, device="cuda")
    for g in range(layout.num_groups):
        if do[g + 1] == do[g]:
            continue
        pick = torch.randint(do[g], do[g + 1], (B, so[g + 1] - so[g]), device="cuda", generator=gen)
        picks[:, so[g] : so[g + 1]] = dst[pick]
        noise = 0.05 * torch.randn(B, so[g + 1] - so[g], C, device="cuda", generator=gen)
        x[:, src[so[g] : so[g + 1]]] = torch.gather(x, 1, dst[pick][..., None].expand(-1, -1, C)) + noise
    return x, picks


@gpu
@pytest.mark.parametrize("kernel", KERNELS)
def test_matching_exact_plan_on_clear_winners(kernel):
    S, P = 12, 5 + 8 * 8
    layout = _layout(S, P, 4, group_size=5)
    x, picks = _clear_winners(layout)
    x = x.to(torch.bfloat16)
    scores, best, finite = _matches(x, layout, kernel)
    r_scores, r_best, r_finite = ref.cosine_matches(x, layout)
    assert torch.equal(best, picks) and torch.equal(best, r_best) and torch.equal(finite, r_finite)
    torch.testing.assert_close(scores, r_scores, atol=1e-4, rtol=0)
    ours = plan_from_matches(scores, best, finite, layout)
    theirs = plan_from_matches(r_scores, r_best, r_finite, layout)
    assert torch.equal(ours.token_to_row, theirs.token_to_row)


@gpu
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("dtype", LOWP)
def test_matching_non_finite_rows_are_never_matched(kernel, dtype):
    S, P = 12, 5 + 8 * 8
    layout = _layout(S, P, 4, group_size=5)
    x, picks = _clear_winners(layout, C=96, seed=1)
    src, dst, so, do = layout.src_index, layout.dst_index, layout.src_offsets_host, layout.dst_offsets_host
    bad_dst = dst[do[1]]  # a destination of group 1: its sources must pick another destination
    bad_src = src[so[1] + 3]  # a source: -inf / -1 whatever its group holds
    x[0, bad_dst, 7] = float("nan")
    x[0, bad_src, 0] = float("inf")
    x[1, dst[do[1] : do[2]], 5] = float("-inf")  # every destination of group 1 in batch element 1
    x[0, 2, 3] = float("nan")  # a special token of frame 0: flagged, matched by no one
    x = x.to(dtype)
    scores, best, finite = _matches(x, layout, kernel)
    assert not (finite[0, bad_dst] or finite[0, bad_src] or finite[0, 2] or finite[1, dst[do[1] : do[2]]].any())
    assert finite.sum() == finite.numel() - 3 - (do[2] - do[1])
    i_bad = so[1] + 3
    assert best[0, i_bad] == -1 and scores[0, i_bad] == float("-inf")
    g1 = slice(so[1], so[2])
    assert (best[1, g1] == -1).all() and torch.isneginf(scores[1, g1]).all()
    assert not (best[0] == bad_dst).any(), "a non-finite destination was chosen"
    # Everyone else: the designed winner, unless it was the poisoned destination (then another of its group).
    n = _normalized(x.float().nan_to_num(0.0, 0.0, 0.0))
    keep = torch.ones_like(best, dtype=torch.bool)
    keep[0, i_bad] = False
    keep[1, g1] = False
    moved = keep & (picks == bad_dst) & (torch.arange(2, device="cuda")[:, None] == 0)
    assert torch.equal(best[keep & ~moved], picks[keep & ~moved])
    assert torch.isfinite(scores[keep]).all()
    for i in moved[0].nonzero().flatten().tolist():
        g = int(layout.src_group[i])
        cand = dst[do[g] : do[g + 1]]
        cand = cand[cand != bad_dst]
        sims = n[0, cand] @ n[0, src[i]]
        chosen = n[0, best[0, i]] @ n[0, src[i]]
        assert best[0, i] in cand and chosen >= sims.max() - 1e-3, "not the best finite destination"


@gpu
@pytest.mark.parametrize("kernel", KERNELS)
def test_matching_ties_go_to_the_smallest_destination(kernel):
    S, P, C = 4, 5 + 16 * 16, 96
    layout = _layout(S, P, 4, group_size=2, protect=False)
    x = torch.randn(1, 1, C, device="cuda").expand(1, S * P, C).to(torch.float16).contiguous()
    _, best, _ = _matches(x, layout, kernel)  # every similarity is exactly equal
    group_first_dst = layout.dst_index[torch.tensor(layout.dst_offsets_host[:-1], device="cuda")]
    assert torch.equal(best[0], group_first_dst[layout.src_group])


@gpu
@pytest.mark.parametrize("kernel", KERNELS)
def test_matching_groups_without_destinations(kernel):
    # A 1 x 7 patch grid has no 2 x 2 cell: no destinations anywhere, every patch token is a source.
    layout = _layout(3, 5 + 7, 4, patch_hw=(1, 7), protect=False)
    assert layout.num_destinations == 0 and layout.num_sources > 0
    x = video_like_tokens(1, 3, 12, 64, device="cuda", dtype=torch.bfloat16)
    scores, best, finite = _matches(x, layout, kernel)
    assert (best == -1).all() and torch.isneginf(scores).all() and finite.all()


@gpu
def test_plan_merge_through_public_api():
    q, _, _ = _qkv(1, 2, 21, 5 + 12 * 12, 64, torch.bfloat16, seed=8)
    plan = sk.plan_merge(q, num_frames=21, r_q=4, backend="cuda")
    assert plan.num_rows == plan.layout.num_rows


@gpu
def test_asym_sdpa_nan_query_at_a_destination_poisons_one_token():
    # Dense SDPA with a NaN in one query token gives NaN in that token's output only; so must asym_sdpa.
    S, P = 24, 5 + 12 * 12
    q, k, v = _qkv(1, 2, S, P, 64, torch.bfloat16, seed=13)
    layout = _layout(S, P, 2)
    bad = int(layout.dst_index[layout.dst_offsets_host[0] + 4])
    q = q.clone()
    q[0, 1, bad, 0] = float("nan")
    out = sk.asym_sdpa(q, k, v, num_frames=S, r_q=2, r_kv=3, backend="cuda")
    nan_tokens = torch.isnan(out).any(-1).any(1)[0].nonzero().flatten().tolist()
    assert nan_tokens == [bad]


# =============================================================================== GPU: merge / unmerge
def _plan(S=6, P=5 + 8 * 8, r_q=4, B=2, seed=0):
    x = video_like_tokens(B, S, P, 32, device="cuda", seed=seed)
    layout = _layout(S, P, r_q, group_size=3)
    return plan_from_matches(*ref.cosine_matches(x, layout), layout)


@gpu
@pytest.mark.parametrize("dtype", [torch.float32, *LOWP])
@pytest.mark.parametrize("D", [64, 7])  # 7: element-wise path
def test_merge_unmerge_parity(dtype, D):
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
@pytest.mark.parametrize("D", [64, 7])
def test_merge_writes_zero_for_rows_without_members(D):
    # Batch element 0 uses rows 0..R-1, element 1 only rows 0..R-3 (as when element 0 has two non-finite
    # tokens that keep rows of their own): element 1's last two rows are empty and must be 0, not 0/0.
    N, R = 40, 30
    t2r = torch.stack([torch.arange(N) * R // N, torch.arange(N) * (R - 2) // N]).cuda()
    plan = MergePlan(token_to_row=t2r, num_rows=R)
    x = torch.randn(2, 3, N, D, device="cuda", dtype=torch.bfloat16)
    out = poison_like(torch.empty(2, 3, R, D, dtype=torch.bfloat16, device="cuda"))
    cu.merge(x, plan, out=out)
    assert torch.isfinite(out).all()
    assert (out[1, :, R - 2 :] == 0).all()
    torch.testing.assert_close(out[:, :, : R - 2], ref.merge(x, plan)[:, :, : R - 2], atol=8e-3, rtol=8e-3)


@gpu
def test_merge_is_deterministic_and_takes_strided_3d_inputs():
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
    cu.load()
    ops = torch.ops.spark3r_cuda
    layout = _layout(6, 5 + 64, 4, group_size=3)
    x = video_like_tokens(1, 6, 69, 64, device="cuda", dtype=torch.bfloat16)
    torch.library.opcheck(ops.cosine_matches.default, cu._match_args(x, layout))
    plan = _plan(B=1)
    x4 = torch.randn(1, 2, plan.num_tokens, 64, device="cuda", dtype=torch.float16)
    torch.library.opcheck(ops.merge.default, (x4, plan.members_by_row, plan.row_offsets, plan.num_rows))
    y4 = torch.randn(1, 2, plan.num_rows, 64, device="cuda", dtype=torch.float16)
    torch.library.opcheck(ops.unmerge.default, (y4, plan.token_to_row))
