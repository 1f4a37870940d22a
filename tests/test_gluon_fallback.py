"""A preferred or default warp-specialized (Gluon) kernel that fails to compile falls back to the Triton kernel of
its family, once, with a warning; an explicit ``kernel="warp_specialized"`` raises; errors that are not compile
failures are never swallowed.

Gluon has no CPU interpreter, so the Gluon launches are replaced by stand-ins that raise what Triton raises when
a kernel does not compile (or, for the dK/dV pass, compute its result with the Triton kernel); the fallbacks then
run the real Triton kernels, in the interpreter on the CPU.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from test_triton_matching import CASES, _layout

from spark3r_kernels.synthetic import video_like_qkv

tfa = pytest.importorskip("spark3r_kernels.triton.attention")
from triton.runtime.errors import PTXASError  # noqa: E402

from spark3r_kernels.triton import _gluon  # noqa: E402
from spark3r_kernels.triton import attention_backward as ab  # noqa: E402
from spark3r_kernels.triton import matching as tmatch  # noqa: E402


@pytest.fixture(autouse=True)
def fresh_registry(monkeypatch):
    """Each test starts in a process where no Gluon kernel has failed yet."""
    monkeypatch.setattr(_gluon, "_FAILED", {})


def _raising(exc: BaseException, calls: list):
    def launch(*args, **kwargs):
        calls.append(1)
        raise exc

    return launch


def _raised_in(filename: str) -> RuntimeError:
    """A RuntimeError whose traceback ends in ``filename`` (as Triton's MLIR pass managers raise them)."""
    scope: dict = {}
    exec(compile("def fail():\n    raise RuntimeError('PassManager::run failed')\n", filename, "exec"), scope)
    try:
        scope["fail"]()
    except RuntimeError as exc:
        return exc
    raise AssertionError("unreachable")


# ----------------------------------------------------------------------------- what counts as a compile failure
def test_compile_failures_are_told_from_run_time_errors():
    from triton.compiler.errors import CompilationError
    from triton.runtime.errors import OutOfResources

    assert _gluon.compile_failure(PTXASError("ptxas fatal: unknown instruction"))
    assert _gluon.compile_failure(OutOfResources(262144, 232448, "shared memory"))
    assert _gluon.compile_failure(CompilationError("def k(): pass", None, "unsupported layout"))
    assert _gluon.compile_failure(_raised_in("/site-packages/triton/compiler/compiler.py"))
    assert _gluon.compile_failure(_raised_in("/site-packages/triton/backends/nvidia/compiler.py"))
    # A launch or run-time failure (the driver's launcher, CUDA itself) is not a compile failure.
    assert not _gluon.compile_failure(_raised_in("/site-packages/triton/backends/nvidia/driver.py"))
    assert not _gluon.compile_failure(RuntimeError("CUDA error: an illegal memory access was encountered"))
    assert not _gluon.compile_failure(ValueError("bad argument"))


# ----------------------------------------------------------------------------- attention
def _attention_inputs(device):
    q, k, v = video_like_qkv(1, 2, 4, 24, 32, dtype=torch.float32, seed=3, device=device)
    return q[:, :, 5:45], k, v, dict(num_frames=4, r_kv=2, scale=32**-0.5)


def test_attention_falls_back_once_with_a_warning(device, monkeypatch):
    q, k, v, kw = _attention_inputs(device)
    want = tfa.frame_stride_attention(q, k, v, **kw, kernel="triton")
    calls: list = []
    monkeypatch.setattr(tfa, "_warp_specialized_unsupported", lambda *a: None)
    monkeypatch.setattr(tfa._ws, "frame_stride_attention_ws", _raising(PTXASError("ptxas: bad wgmma"), calls))
    monkeypatch.setenv(tfa.KERNEL_VARIABLE, "warp_specialized")
    with pytest.warns(RuntimeWarning, match=r"Gluon\) attention kernel failed to compile.*PTXASError"):
        got = tfa.frame_stride_attention(q, k, v, **kw)
    assert torch.equal(got, want) and len(calls) == 1
    assert _gluon.failed("attention") and not _gluon.failed("matching")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second warning, and the Gluon kernel is not tried again
        got = tfa.frame_stride_attention(q, k, v, **kw)
    assert torch.equal(got, want) and len(calls) == 1
    # An explicit kernel= still tries it, and raises what it raised.
    with pytest.raises(PTXASError):
        tfa.frame_stride_attention(q, k, v, **kw, kernel="warp_specialized")
    assert len(calls) == 2


def test_attention_does_not_swallow_run_time_errors(device, monkeypatch):
    q, k, v, kw = _attention_inputs(device)
    calls: list = []
    monkeypatch.setattr(tfa, "_warp_specialized_unsupported", lambda *a: None)
    monkeypatch.setattr(tfa._ws, "frame_stride_attention_ws", _raising(RuntimeError("CUDA error: misaligned"), calls))
    monkeypatch.setenv(tfa.KERNEL_VARIABLE, "warp_specialized")
    with pytest.raises(RuntimeError, match="misaligned"):
        tfa.frame_stride_attention(q, k, v, **kw)
    assert not _gluon.failed("attention")


def test_an_explicit_kernel_raises_the_compile_failure(device, monkeypatch):
    q, k, v, kw = _attention_inputs(device)
    monkeypatch.setattr(tfa, "_warp_specialized_unsupported", lambda *a: None)
    monkeypatch.setattr(tfa._ws, "frame_stride_attention_ws", _raising(PTXASError("ptxas: bad wgmma"), []))
    with pytest.raises(PTXASError):
        tfa.frame_stride_attention(q, k, v, **kw, kernel="warp_specialized")
    assert not _gluon.failed("attention")  # nothing recorded: the user asked for this kernel


# ----------------------------------------------------------------------------- backward
def _backward_inputs(device):
    q, k, v, kw = _attention_inputs(device)
    out, lse = tfa.frame_stride_attention(q, k, v, **kw, kernel="triton", return_lse=True)
    dout = torch.randn(out.shape, generator=torch.Generator(device="cpu").manual_seed(1)).to(device)
    return (q, k, v, out, dout, lse), kw


@pytest.mark.parametrize("failing_pass", ["dkdv", "dq"])
def test_backward_falls_back_pass_by_pass(device, monkeypatch, failing_pass):
    args, kw = _backward_inputs(device)
    want = ab.frame_stride_attention_backward(*args, **kw, kernel="triton")
    calls: list = []

    def dkdv_by_triton(q, k, v, dout, lse2, delta, dk, dv, **_):
        # A dK/dV pass that succeeds: the Triton kernel's gradients, written where the Gluon kernel writes them.
        calls.append("dkdv")
        _, gk, gv = ab.frame_stride_attention_backward(*args, **kw, compute_dq=False, kernel="triton")
        dk.copy_(gk)
        dv.copy_(gv)

    fail = _raising(PTXASError("ptxas: too many registers"), calls)
    monkeypatch.setattr(ab, "_warp_specialized_unsupported", lambda *a, **k: None)
    monkeypatch.setattr(ab._ws, "dkdv_ws", fail if failing_pass == "dkdv" else dkdv_by_triton)
    monkeypatch.setattr(ab._ws, "dq_ws", fail if failing_pass == "dq" else _raising(AssertionError("not reached"), []))
    monkeypatch.setenv(ab.KERNEL_VARIABLE, "warp_specialized")
    with pytest.warns(RuntimeWarning, match=r"Gluon\) backward kernel failed to compile"):
        got = ab.frame_stride_attention_backward(*args, **kw)
    assert all(torch.equal(a, b) for a, b in zip(got, want, strict=True))
    assert calls == (["dkdv", 1] if failing_pass == "dq" else [1])
    # Later calls run the Triton kernels only.
    got = ab.frame_stride_attention_backward(*args, **kw)
    assert all(torch.equal(a, b) for a, b in zip(got, want, strict=True))
    assert len(calls) == (2 if failing_pass == "dq" else 1)


# ----------------------------------------------------------------------------- matching
def _matching_inputs(device):
    layout = _layout(CASES[0], device=str(device))
    metric = torch.randn(2, layout.num_tokens, 64, generator=torch.Generator().manual_seed(5)).to(device)
    return metric, layout


def test_matching_falls_back_to_the_triton_kernel(device, monkeypatch):
    metric, layout = _matching_inputs(device)
    want = tmatch.cosine_matches(metric, layout, kernel="triton")
    calls: list = []
    monkeypatch.setattr(tmatch, "_warp_specialized_unsupported", lambda *a: None)
    monkeypatch.setattr(tmatch._ws, "launch_match_ws", _raising(PTXASError("ptxas: bad mbarrier"), calls))
    monkeypatch.setenv(tmatch.KERNEL_VARIABLE, "warp_specialized")
    with pytest.warns(RuntimeWarning, match=r"Gluon\) matching kernel failed to compile"):
        got = tmatch.cosine_matches(metric, layout)
    assert all(torch.equal(a, b) for a, b in zip(got, want, strict=True)) and len(calls) == 1
    got = tmatch.cosine_matches(metric, layout)
    assert all(torch.equal(a, b) for a, b in zip(got, want, strict=True)) and len(calls) == 1
    with pytest.raises(PTXASError):
        tmatch.cosine_matches(metric, layout, kernel="warp_specialized")


# ----------------------------------------------------------------------------- defaults only on tested releases
def test_a_gluon_default_holds_only_on_the_tested_triton_releases(monkeypatch):
    choose = tfa.choose_warp_specialized
    assert (
        _gluon.tested_triton("3.6.0") and _gluon.tested_triton("3.6.1+git4ab3c") and not _gluon.tested_triton("3.7.0")
    )
    monkeypatch.setattr(_gluon.triton, "__version__", "3.6.0")
    assert choose("auto", None, True, family="attention")
    assert not choose("auto", None, False, family="attention")
    monkeypatch.setattr(_gluon.triton, "__version__", "3.7.1")
    assert not choose("auto", None, True, family="attention")  # a default: not on an untested release
    assert choose(tfa.PREFER_WARP_SPECIALIZED, None, True, family="attention")  # asked for: tried (falls back)
    assert choose("warp_specialized", None, False, family="attention")
    # a family that failed to compile is not tried again unless asked for explicitly
    _gluon._FAILED["attention"] = "PTXASError: ..."
    assert not choose(tfa.PREFER_WARP_SPECIALIZED, None, True, family="attention")
    assert choose("warp_specialized", None, True, family="attention")
    assert choose(tfa.PREFER_WARP_SPECIALIZED, None, True, family="matching")


def test_matching_does_not_blame_gluon_for_a_triton_launch(device, monkeypatch):
    """A compile failure in one of the Triton launches around the Gluon one propagates, and nothing is recorded."""
    metric, layout = _matching_inputs(device)

    class FailingKernel:
        def __getitem__(self, grid):
            return _raising(PTXASError("ptxas: the decode kernel"), [])

    monkeypatch.setattr(tmatch, "_warp_specialized_unsupported", lambda *a: None)
    monkeypatch.setattr(tmatch._ws, "launch_match_ws", lambda *a, **k: None)
    monkeypatch.setattr(tmatch, "_decode_kernel", FailingKernel())
    monkeypatch.setenv(tmatch.KERNEL_VARIABLE, "warp_specialized")
    with pytest.raises(PTXASError, match="decode kernel"):
        tmatch.cosine_matches(metric, layout)
    assert not _gluon.failed("matching")


def test_bench_model_rows_say_when_a_gluon_kernel_fell_back():
    from spark3r_kernels import model_bench

    assert model_bench.gluon_fallbacks() == ""
    with pytest.warns(RuntimeWarning):
        assert _gluon.fall_back("attention", PTXASError("ptxas: bad mbarrier"))
    note = model_bench.gluon_fallbacks()
    assert note.startswith("Gluon fell back to Triton: attention (PTXASError") and "bad mbarrier" in note
