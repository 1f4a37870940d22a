"""Tolerances and checks shared by the test modules (one place for every dtype's yardstick)."""

from __future__ import annotations

import sys
import types

import torch
import torch.nn.functional as F

# Absolute slack added to the 2x rule, per dtype: covers rounding of the final cast.
ATOL = {torch.float32: 2e-5, torch.float16: 2e-3, torch.bfloat16: 1.6e-2}

POISON = float("nan")

# Whole-model fp32 outputs of two paths that compute the same function with different rounding (fused vs
# unfused prologue; K/V projected for the kept frames only vs for all). On the CPU both round alike and agree
# to 1e-5. On a GPU, cuBLAS picks other GEMM kernels for other row counts and the LayerNorm reduces in another
# order: relative differences of ~1e-7 per op grow through DA3-Small's 12 blocks and DPT head to ~7e-5 in
# depth, so the bound there is 2e-4 (3x that). A wrong plan, mask or row mapping moves outputs by 1e-2 or more.
MODEL_FP32_TOL = dict(atol=1e-5, rtol=2e-5) if not torch.cuda.is_available() else dict(atol=2e-4, rtol=2e-4)


def poison_like(x: torch.Tensor) -> torch.Tensor:
    """A tensor like ``x`` filled with NaN: an element a kernel forgets to write fails every check."""
    return torch.full_like(x, POISON)


def assert_within_2x(out: torch.Tensor, ref_hi: torch.Tensor, ref_lo: torch.Tensor, what: str = "output") -> None:
    """flash-attention's rule: the kernel's error vs the fp32 reference is at most twice PyTorch's own
    low-precision error (``ref_lo``: the reference run in the kernel's dtype) plus a small ``ATOL``."""
    assert out.shape == ref_hi.shape, f"{what}: shape {tuple(out.shape)} != {tuple(ref_hi.shape)}"
    finite = torch.isfinite(out)
    assert finite.all(), f"{what}: non-finite values (unwritten output?); {where_wrong(~finite)}"
    diff = (out.float() - ref_hi.float()).abs()
    err = diff.max().item()
    base = (ref_lo.float() - ref_hi.float()).abs().max().item()
    tol = 2 * base + ATOL[out.dtype]
    assert err <= tol, (
        f"{what}: max error {err:.3e} > 2 * {base:.3e} + {ATOL[out.dtype]:.1e}; {where_wrong(diff > tol)}"
    )


def assert_equal(got: torch.Tensor, want: torch.Tensor, what: str = "output", max_shown: int = 6) -> None:
    """``torch.equal`` (NaN equal to NaN), and on failure the count and the first differing elements with both
    values: where an exact output (argmax, plan, zeros of pruned frames) went wrong."""
    assert got.shape == want.shape, f"{what}: shape {tuple(got.shape)} != {tuple(want.shape)}"
    got, want = got.cpu(), want.cpu()
    differ = got != want
    if got.is_floating_point():
        differ &= ~(got.isnan() & want.isnan())
    if not differ.any():
        return
    idx = differ.nonzero()[:max_shown]
    shown = ", ".join(f"{tuple(i.tolist())}: {got[tuple(i)].item()} vs {want[tuple(i)].item()}" for i in idx)
    raise AssertionError(f"{what}: {int(differ.sum())} of {differ.numel()} elements differ (got vs want) {shown}")


def where_wrong(bad: torch.Tensor, max_runs: int = 6) -> str:
    """Where the ``True`` elements of ``bad`` (..., rows, cols) lie: how many, the first one's index and the
    row ranges that hold them, so that one failed GPU run says which tiles or frames a kernel got wrong."""
    count = int(bad.sum())
    if count == 0:
        return "no element out of bounds"
    first = tuple(int(i) for i in bad.nonzero()[0])
    if bad.dim() < 2:
        return f"{count} of {bad.numel()} elements, first at {first}"
    rows = bad.reshape(-1, bad.shape[-2], bad.shape[-1]).any(dim=(0, 2)).nonzero().flatten().tolist()
    runs: list[list[int]] = []
    for r in rows:
        if runs and r == runs[-1][1] + 1:
            runs[-1][1] = r
        else:
            runs.append([r, r])
    shown = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs[:max_runs])
    more = f" and {len(runs) - max_runs} more ranges" if len(runs) > max_runs else ""
    return (
        f"{count} of {bad.numel()} elements, first at {first}; rows (of {bad.shape[-2]}) {shown}{more}; "
        f"columns {int(bad.any(dim=-2).reshape(-1, bad.shape[-1]).any(dim=0).sum())} of {bad.shape[-1]}"
    )


def rel_error(out: torch.Tensor, ref: torch.Tensor) -> float:
    return ((out.double() - ref.double()).norm() / ref.double().norm().clamp_min(1e-30)).item()


def load_da3_config(name: str):
    """Depth-Anything-3's config of ``name`` ("da3-small", ...) and its ``create_object`` (its import warns
    about optional extras, which says nothing about the tests)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from depth_anything_3.cfg import create_object, load_config
        from depth_anything_3.registry import MODEL_REGISTRY

        return load_config(MODEL_REGISTRY[name]), create_object


def build_da3_small() -> torch.nn.Module:
    """Depth-Anything-3 Small with random weights (seed 0), built offline from its config (needs the
    package from .ci/install_models.sh; callers skip with ``pytest.importorskip`` first)."""
    cfg, create_object = load_da3_config("da3-small")
    torch.manual_seed(0)
    return create_object(cfg).eval()


def gradient_frames(num_frames: int, image_hw: tuple[int, int], seed: int = 1) -> torch.Tensor:
    """(1, S, 3, H, W) in [0, 1]: one random image plus a gradient that strengthens frame by frame, so
    neighbouring views are redundant, as in video (the DA3 model tests' input)."""
    gen = torch.Generator().manual_seed(seed)
    base = torch.rand(1, 1, 3, *image_hw, generator=gen)
    shift = torch.linspace(0, 0.3, num_frames).view(1, num_frames, 1, 1, 1)
    return (base + shift * torch.linspace(0, 1, image_hw[1])).clamp(0, 1)


def layout_of(S, P, r_q, *, protect=True, **kw):
    """``merge_layout`` of ``S`` frames of ``P`` tokens; ``kw``: its other arguments (``patch_hw``, ...)."""
    from spark3r_kernels.plan import merge_layout

    return merge_layout(num_frames=S, tokens_per_frame=P, r_q=r_q, protect_first_frame=protect, **kw)


def poison_pruned(x: torch.Tensor, num_frames: int, r_kv: int) -> torch.Tensor:
    """A copy of k or v (B, H, N, D), same strides, whose pruned frames (``f % r_kv != 0``) hold NaN, +Inf and
    -Inf: none of them may ever reach an output."""
    y = torch.empty_strided(x.shape, x.stride(), dtype=x.dtype, device=x.device).copy_(x)
    frames = y.unflatten(2, (num_frames, -1))
    for f in range(num_frames):
        if f % r_kv:
            frames[:, :, f] = float("nan") if f % 2 else (-1) ** (f // 2) * float("inf")
    return y


def import_da3_attention():
    """Depth-Anything-3's ``attention`` and ``rope`` layer modules, or ``(None, None)`` where it is not installed
    (its import warns about optional extras, which says nothing about the tests)."""
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from depth_anything_3.model.dinov2.layers import attention, rope
    except ImportError:
        return None, None
    return attention, rope


def stub_huggingface_hub(monkeypatch) -> None:
    """VGGT and pi3 import huggingface_hub only for its PyTorchModelHubMixin (weight download): an empty
    stand-in when it is not installed, so that their modules import."""
    try:
        import huggingface_hub  # noqa: F401
    except ImportError:
        stub = types.ModuleType("huggingface_hub")
        stub.PyTorchModelHubMixin = type("PyTorchModelHubMixin", (), {})
        monkeypatch.setitem(sys.modules, "huggingface_hub", stub)


def assert_identical(got, want, what: str) -> None:
    """``got`` equals ``want`` bit for bit: tensors (dtype, shape, values), dicts (same keys), lists and tuples
    (same length), anything else by ``==``."""
    if isinstance(want, torch.Tensor):
        assert isinstance(got, torch.Tensor) and got.dtype == want.dtype and got.shape == want.shape, what
        assert torch.equal(got, want), f"{what} differs"
    elif isinstance(want, dict):
        assert sorted(got) == sorted(want), what
        for key in want:
            assert_identical(got[key], want[key], f"{what}: {key}")
    elif isinstance(want, (list, tuple)):
        assert len(got) == len(want), what
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            assert_identical(g, w, f"{what}[{i}]")
    else:
        assert got == want, what


def tensor_peaks(model: torch.nn.Module, images: torch.Tensor, low_memory) -> dict:
    """The ``model_bench.TensorBytes`` of one no-grad forward on ``images``: "default" as the model is, "low"
    under ``low_memory(model)`` (removed after it)."""
    from spark3r_kernels.model_bench import TensorBytes

    trackers = {}
    with torch.no_grad():
        for option in ("default", "low"):
            handle = low_memory(model) if option == "low" else None
            with TensorBytes(model, exclude=(images,)) as trackers[option]:
                model(images)
            if handle is not None:
                handle.remove()
    return trackers


def cuda_peaks(model: torch.nn.Module, images: torch.Tensor, low_memory) -> tuple[dict, dict]:
    """The outputs of one forward on CUDA ``images`` ("default": the model as it is; "low": under
    ``low_memory(model)``, removed after it) and the CUDA memory each allocated at its peak over what was
    allocated before it. The caller's no_grad, autocast or accelerate context applies."""
    outs, peaks = {}, {}
    for option in ("default", "low"):
        handle = low_memory(model) if option == "low" else None
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        outs[option] = model(images)
        torch.cuda.synchronize()
        peaks[option] = torch.cuda.max_memory_allocated() - base
        if handle is not None:
            handle.remove()
    return outs, peaks


# The miniature VGGT / pi3 / VGGT-Omega trees of the integration tests are this wide.
DIM, HEADS = 16, 2


class Attention(torch.nn.Module):
    """q, k, v of shape (B, H, N, D) from one packed linear, then ``F.scaled_dot_product_attention`` (looked up
    at call time, as VGGT and VGGT-Omega do, so that a patched one is seen)."""

    def __init__(self, causal: bool = False, dropout: float = 0.0) -> None:
        super().__init__()
        self.qkv = torch.nn.Linear(DIM, 3 * DIM)
        self.proj = torch.nn.Linear(DIM, DIM)
        self.causal, self.dropout = causal, dropout

    def sdpa(self, q, k, v):
        return F.scaled_dot_product_attention(q, k, v, is_causal=self.causal, dropout_p=self.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        q, k, v = self.qkv(x).view(B, N, 3, HEADS, C // HEADS).permute(2, 0, 3, 1, 4).unbind(0)
        return self.proj(self.sdpa(q, k, v).transpose(1, 2).reshape(B, N, C))


def embed_tokens(images: torch.Tensor, patch_embed, special: torch.Tensor):
    """``(tokens, B, S)`` of a miniature tree: each frame of ``images`` (B, S, 3, H, W) is its ``special`` tokens
    (1, n, C), then its ``patch_embed`` patches."""
    B, S = images.shape[:2]
    x = patch_embed(images.flatten(0, 1)).flatten(2).transpose(1, 2)
    return torch.cat([special.expand(B * S, -1, -1), x], dim=1), B, S


class Block(torch.nn.Module):
    def __init__(self, attn_cls=Attention, **kw) -> None:
        super().__init__()
        self.norm = torch.nn.LayerNorm(DIM)
        self.attn = attn_cls(**kw)

    def forward(self, x):
        return x + self.attn(self.norm(x))


def assert_outputs_close(got: dict, want: dict, keys, tol: dict = MODEL_FP32_TOL) -> None:
    """``torch.testing.assert_close`` of the model outputs ``got[key]`` and ``want[key]`` for each of ``keys``, the
    key named in the message."""
    for key in keys:
        torch.testing.assert_close(got[key], want[key], **tol, msg=lambda m, k=key: f"{k}: {m}")
