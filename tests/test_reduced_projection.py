"""The fused module forward of a reduced global layer computes only what the reduction reads: K/V projected (and
normalised, rotated) for the kept frames only, ``proj`` on the merged rows. Its output must equal the fused forward
that projects everything, and the unfused accelerated module, to fp32 rounding, on DA3's own attention module, on
VGGT's (its forward, verbatim), and on the accelerated DA3-Small.

CPU runs the fused prologue kernel under the Triton interpreter (conftest sets TRITON_INTERPRET=1).
"""

from __future__ import annotations

import warnings

import pytest
import torch
import torch.nn.functional as F
from helpers import assert_outputs_close, build_da3_small, gradient_frames, import_da3_attention, rel_error
from torch import Tensor, nn

import spark3r_kernels as sk
from spark3r_kernels import ops, reference
from spark3r_kernels.integrations import AccelerationHandle, find_layout
from spark3r_kernels.integrations import prologue as pro
from spark3r_kernels.integrations.dispatcher import make_settings
from spark3r_kernels.synthetic import rope_positions

pytest.importorskip("spark3r_kernels.triton.norm_rope")
da3_attention, da3_rope = import_da3_attention()
needs_da3 = pytest.mark.skipif(da3_attention is None, reason="install depth-anything-3 with .ci/install_models.sh")

DEV = torch.device("cuda" if torch.cuda.is_available() else "cpu")
TOL = dict(atol=2e-5, rtol=1e-5)  # fp32: the GEMMs of other shapes and the attention's order of sums
HW = (3, 4)  # a non-square patch grid
S = 5  # frames: with r_kv = 2 the last frame is kept, with 3 it is not (a short last set of frames)


# ----------------------------------------------------------------------------- VGGT's attention, verbatim
class VGGTAttention(nn.Module):
    """``vggt.layers.attention.Attention`` (facebookresearch/vggt, Apache-2.0): ``__init__`` and ``forward`` as
    released, so that its forward's syntax tree is the one the fused prologue mirrors (checked below)."""

    def __init__(
        self,
        dim: int,
        num_heads: int = 8,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        attn_drop: float = 0.0,
        proj_drop: float = 0.0,
        norm_layer: nn.Module = nn.LayerNorm,
        qk_norm: bool = False,
        fused_attn: bool = True,  # use F.scaled_dot_product_attention or not
        rope=None,
    ) -> None:
        super().__init__()
        assert dim % num_heads == 0, "dim should be divisible by num_heads"
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.scale = self.head_dim**-0.5
        self.fused_attn = fused_attn

        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.q_norm = norm_layer(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = norm_layer(self.head_dim) if qk_norm else nn.Identity()
        self.attn_drop = nn.Dropout(attn_drop)
        self.proj = nn.Linear(dim, dim, bias=proj_bias)
        self.proj_drop = nn.Dropout(proj_drop)
        self.rope = rope

    def forward(self, x: Tensor, pos=None) -> Tensor:
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)

        if self.rope is not None:
            q = self.rope(q, pos)
            k = self.rope(k, pos)

        if self.fused_attn:
            x = F.scaled_dot_product_attention(q, k, v, dropout_p=self.attn_drop.p if self.training else 0.0)
        else:
            q = q * self.scale
            attn = q @ k.transpose(-2, -1)
            attn = attn.softmax(dim=-1)
            attn = self.attn_drop(attn)
            x = attn @ v

        x = x.transpose(1, 2).reshape(B, N, C)
        x = self.proj(x)
        x = self.proj_drop(x)
        return x


def _init(m: nn.Module, seed: int) -> nn.Module:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in m.parameters():  # every weight and bias away from its initialisation (LayerNorm's 1 and 0)
            p.copy_(torch.randn(p.shape, generator=gen) * (0.3 if p.dim() > 1 else 0.5) + (p.dim() == 1) * 0.2)
    return m.to(DEV).eval()


def _attention(family: str, C: int = 64, H: int = 2, seed: int = 0, qk_norm: bool = True) -> nn.Module:
    if family == "da3":
        rope = da3_rope.RotaryPositionEmbedding2D(100.0)
        return _init(da3_attention.Attention(C, num_heads=H, qkv_bias=True, qk_norm=qk_norm, rope=rope), seed)
    rope = da3_rope.RotaryPositionEmbedding2D(100.0)  # VGGT's RoPE has DA3's syntax tree (the prologue checks it)
    return _init(VGGTAttention(C, num_heads=H, qkv_bias=True, qk_norm=qk_norm, rope=rope), seed)


# ----------------------------------------------------------------------------- trees the adapters recognise
class _DA3Backbone(nn.Module):
    """DA3's shape: ``backbone.pretrained.blocks[i].attn``, ``alt_start = 0`` (block 1 is global)."""

    def __init__(self, attn: nn.Module, num_special: int) -> None:
        super().__init__()
        vit = nn.Module()
        first, second = nn.Module(), nn.Module()
        first.attn, second.attn = nn.Identity(), attn
        vit.blocks = nn.ModuleList([first, second])
        vit.alt_start, vit.patch_size, vit.num_register_tokens = 0, 14, num_special - 1
        self.pretrained = vit

    def forward(self, images: Tensor, x: Tensor, pos: Tensor) -> Tensor:
        return self.pretrained.blocks[1].attn(x, pos=pos)


class _Aggregator(nn.Module):
    """VGGT's shape: ``aggregator.frame_blocks`` / ``aggregator.global_blocks[i].attn``, ``patch_start_idx``."""

    def __init__(self, attn: nn.Module, num_special: int) -> None:
        super().__init__()
        frame, glob = nn.Module(), nn.Module()
        frame.attn, glob.attn = nn.Identity(), attn
        self.frame_blocks = nn.ModuleList([frame])
        self.global_blocks = nn.ModuleList([glob])
        self.patch_size, self.patch_start_idx = 14, num_special

    def forward(self, images: Tensor, x: Tensor, pos: Tensor) -> Tensor:
        return self.global_blocks[0].attn(x, pos=pos)


class _Tree(nn.Module):
    """The model around the module the adapter finds: DA3's ``backbone``, VGGT's ``aggregator``."""

    def __init__(self, family: str, attn: nn.Module, num_special: int) -> None:
        super().__init__()
        self.inner = "backbone" if family == "da3" else "aggregator"
        self.add_module(self.inner, (_DA3Backbone if family == "da3" else _Aggregator)(attn, num_special))

    def forward(self, images, x, pos):
        return getattr(self, self.inner)(images, x, pos)


def _inputs(B: int, C: int, num_special: int, *, pos_batch: int | None = None, seed: int = 3):
    P = num_special + HW[0] * HW[1]
    gen = torch.Generator().manual_seed(seed)
    images = torch.zeros(B, S, 3, HW[0] * 14, HW[1] * 14, device=DEV)  # only its shape is read
    x = torch.randn(B, S * P, C, generator=gen).to(DEV)
    pos = rope_positions(B if pos_batch is None else pos_batch, S, HW, num_special, device=DEV)
    # DA3's grid positions repeat in every frame; shifted by frame (and batch element) here, so that a kept frame's
    # keys rotated at another frame's positions would show
    by_frame = torch.arange(S, device=DEV).repeat_interleave(P)
    by_batch = 7 * torch.arange(pos.shape[0], device=DEV)
    pos = pos + (by_frame[None, :] + by_batch[:, None])[..., None]
    return images, x, pos


def _run(tree, family, images, x, pos, mode, *, r_q, r_kv, preset=None, autocast=False, **kw):
    """One accelerated forward: ``mode`` "unfused" (the module's own forward), "full" (the fused forward projecting
    everything) or "reduced"; ``autocast``: under CUDA bf16 autocast. Returns the output and the handle's stats."""
    preset = sk.Preset(1, high=(0,)) if preset is None else preset  # a high-sensitivity layer: r_kv as given
    fused = {"unfused": False, "full": True, "reduced": True}[mode]
    with torch.no_grad(), sk.accelerate(tree, preset=preset, adapter=family, r_q=r_q, r_kv=r_kv, fused_prologue=fused,
                                        **kw) as handle:  # fmt: skip
        if handle.prologue is not None:
            handle.prologue.reduced_projections = mode == "reduced"
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=autocast):
            out = tree(images, x, pos)
    return out, handle.stats


# ----------------------------------------------------------------------------- module level
@needs_da3
def test_vggt_copy_is_the_mirrored_forward():
    assert pro.MIRRORED_FORWARDS[pro.source_digest(VGGTAttention.forward)][0] == "vggt"


CASES = [("da3", 1, 1), ("da3", 2, 5), ("vggt", 1, 5), ("vggt", 2, 1)]  # (family, B, special tokens)


@needs_da3
@pytest.mark.parametrize("family, B, special", CASES)
@pytest.mark.parametrize("r_q", [1, 2])
@pytest.mark.parametrize("r_kv", [1, 2, 3])
def test_reduced_module_equals_full_and_unfused(family, B, special, r_q, r_kv):
    C = 64
    attn = _attention(family, C, seed=10 * r_kv + r_q)
    tree = _Tree(family, attn, special)
    # VGGT with B = 2: one set of positions for the whole batch (batch stride 0 in the kernel)
    images, x, pos = _inputs(B, C, special, pos_batch=1 if family == "vggt" and B == 2 else None)
    kw = dict(r_q=r_q, r_kv=r_kv, group_size=2)  # groups of 2 frames: the last group (frame 4) is short
    outs, stats = {}, {}
    for mode in ("unfused", "full", "reduced"):
        outs[mode], stats[mode] = _run(tree, family, images, x, pos, mode, **kw)
    assert torch.isfinite(outs["reduced"]).all() and outs["reduced"].shape == x.shape
    torch.testing.assert_close(outs["reduced"], outs["full"], **TOL)
    torch.testing.assert_close(outs["reduced"], outs["unfused"], **TOL)
    for mode, st in stats.items():  # every path ran the layer's asym attention once
        assert dict(st.asym_calls) == {0: 1} and not st.fallbacks and not st.skipped_calls, (mode, st)
    assert not stats["unfused"].prologue.fused
    assert dict(stats["full"].prologue.fused) == {0: 1} and not stats["full"].prologue.reduced
    assert dict(stats["reduced"].prologue.fused) == {0: 1} and not stats["reduced"].prologue.fallbacks
    assert dict(stats["reduced"].prologue.reduced) == ({} if r_q == r_kv == 1 else {0: 1})


@needs_da3
@pytest.mark.parametrize("family", ["da3", "vggt"])
def test_reduced_module_on_the_fused_backend(family):
    """backend="triton" (the interpreter on CPU): the Triton merge, attention over the compact K/V and unmerge of
    the projected rows (B, M, C)."""
    C, B, special, r_q, r_kv = 64, 2, 5, 2, 3
    attn = _attention(family, C, seed=11)
    images, x, pos = _inputs(B, C, special)
    kw = dict(r_q=r_q, r_kv=r_kv, backend="triton")
    got, st = _run(_Tree(family, attn, special), family, images, x, pos, "reduced", **kw)
    want, _ = _run(_Tree(family, attn, special), family, images, x, pos, "full", **kw)
    ref, _ = _run(_Tree(family, attn, special), family, images, x, pos, "unfused", r_q=r_q, r_kv=r_kv)
    assert dict(st.prologue.reduced) == {0: 1} and dict(st.asym_calls) == {0: 1}
    torch.testing.assert_close(got, want, **TOL)
    torch.testing.assert_close(got, ref, **TOL)


@needs_da3
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("family", ["da3", "vggt"])
@pytest.mark.parametrize("r_q, r_kv", [(1, 3), (2, 1), (4, 2)])
def test_reduced_module_under_cuda_autocast(family, r_q, r_kv):
    """bf16 autocast on the GPU (the compiled kernels, the fused backends): the reduced layer equals the full fused
    one and the model's own module to bf16 rounding."""
    C, B, special = 128, 2, 5  # D = 64
    attn = _attention(family, C, seed=12)
    images, x, pos = _inputs(B, C, special)
    kw = dict(r_q=r_q, r_kv=r_kv, autocast=True)
    got, st = _run(_Tree(family, attn, special), family, images, x, pos, "reduced", **kw)
    want, _ = _run(_Tree(family, attn, special), family, images, x, pos, "full", **kw)
    ref, _ = _run(_Tree(family, attn, special), family, images, x, pos, "unfused", **kw)
    assert dict(st.prologue.reduced) == {0: 1} and got.dtype == torch.bfloat16
    assert rel_error(got, want) < 1e-2 and rel_error(got, ref) < 2e-2, (rel_error(got, want), rel_error(got, ref))


def _linear_rows(monkeypatch) -> list[tuple[int, int, int]]:
    """Records (rows, in, out) of every F.linear call (nn.Linear calls it too)."""
    calls = []
    original = F.linear

    def recording(x, weight, bias=None):
        calls.append((x.numel() // x.shape[-1], weight.shape[1], weight.shape[0]))
        return original(x, weight, bias)

    monkeypatch.setattr(torch.nn.functional, "linear", recording)
    return calls


@needs_da3
@pytest.mark.parametrize("family", ["da3", "vggt"])
def test_reduced_module_projects_only_the_kept_frames_and_merged_rows(family, monkeypatch):
    C, B, special, r_q, r_kv = 64, 2, 1, 2, 3
    attn = _attention(family, C, seed=1)
    images, x, pos = _inputs(B, C, special)
    P = special + HW[0] * HW[1]
    N, kept = S * P, -(-S // r_kv) * P
    calls = _linear_rows(monkeypatch)
    out, st = _run(_Tree(family, attn, special), family, images, x, pos, "reduced", r_q=r_q, r_kv=r_kv)
    assert dict(st.prologue.reduced) == {0: 1}
    # q for every token, K/V for the kept frames' tokens, proj for the merged rows (r_q = 2: about half)
    (q_rows, q_in, q_out), (kv_rows, _, kv_out), (proj_rows, _, proj_out) = calls
    assert (q_rows, q_in, q_out) == (B * N, C, C) and (kv_rows, kv_out) == (B * kept, 2 * C)
    assert proj_out == C and B * N // 2 <= proj_rows < B * N
    calls.clear()
    _run(_Tree(family, attn, special), family, images, x, pos, "full", r_q=r_q, r_kv=r_kv)
    assert calls == [(B * N, C, 3 * C), (B * N, C, C)]


@needs_da3
@pytest.mark.parametrize("family", ["da3", "vggt"])
@pytest.mark.parametrize("r_q", [1, 2])
def test_pruned_frames_inputs_reach_only_their_own_queries(family, r_q):
    """NaN and Inf in the x rows of pruned frames: with r_q = 1 the kept frames' outputs are exactly the clean
    run's (the pruned frames' K/V are never computed), and those frames' own rows are what the full fused path
    gives; with r_q = 2 (a non-finite query is never merged, its group is planned without it) the reduced output
    is the full fused path's, NaN for NaN."""
    C, B, special, r_kv = 64, 2, 5, 2
    attn = _attention(family, C, seed=2)
    images, x, pos = _inputs(B, C, special)
    P = special + HW[0] * HW[1]
    poisoned = x.clone().unflatten(1, (S, P))
    poisoned[:, 1, ::2] = float("nan")
    poisoned[:, 1, 1::2] = float("inf")
    poisoned[:, 3] = -float("inf")
    poisoned = poisoned.flatten(1, 2)
    kw = dict(r_q=r_q, r_kv=r_kv)
    clean, _ = _run(_Tree(family, attn, special), family, images, x, pos, "reduced", **kw)
    got, st = _run(_Tree(family, attn, special), family, images, poisoned, pos, "reduced", **kw)
    want, _ = _run(_Tree(family, attn, special), family, images, poisoned, pos, "full", **kw)
    assert dict(st.prologue.reduced) == {0: 1}
    torch.testing.assert_close(got, want, equal_nan=True, **TOL)
    kept_rows = torch.zeros(S, P, dtype=torch.bool)
    kept_rows[::r_kv] = True
    kept_rows = kept_rows.flatten()
    assert not torch.isfinite(got[:, ~kept_rows]).any(), "a non-finite query gives a non-finite row (as SDPA)"
    if r_q == 1:
        assert torch.equal(got[:, kept_rows], clean[:, kept_rows])
    else:  # the poisoned tokens' group is planned without them: other merges, all rows of kept frames finite
        assert torch.isfinite(got[:, kept_rows]).all()


@needs_da3
def test_calls_that_keep_the_full_forward():
    """Layers the preset leaves alone, factors of 1, DA3 without positions (fused, reduced without RoPE), a proj
    with a hook or a subclassed qkv, training with proj dropout, and a handle whose compute is overridden."""
    family, C, B, special = "da3", 64, 1, 1
    images, x, pos = _inputs(B, C, special)

    # a skipped layer: the dispatch's plain SDPA, counted as skipped; nothing reduced
    attn = _attention(family, C, seed=4)
    skip = sk.Preset(1, high=(), skip=(0,))
    out, st = _run(_Tree(family, attn, special), family, images, x, pos, "reduced", r_q=2, r_kv=2, preset=skip)
    assert dict(st.skipped_calls) == {0: 1} and not st.asym_calls and not st.prologue.reduced
    assert dict(st.prologue.fused) == {0: 1}

    # the multiplier of a low-sensitivity layer (3 * r_kv) is the factor the reduced forward uses
    low = sk.Preset(1, high=())
    got, st = _run(_Tree(family, attn, special), family, images, x, pos, "reduced", r_q=1, r_kv=1, preset=low)
    want, _ = _run(_Tree(family, attn, special), family, images, x, pos, "unfused", r_q=1, r_kv=3)
    assert dict(st.prologue.reduced) == {0: 1}
    torch.testing.assert_close(got, want, **TOL)

    # no batch elements: the full fused forward (SDPA's behaviour on empty inputs, as the dispatch gives it)
    empty, st = _run(_Tree(family, attn, special), family, images[:0], x[:0], pos[:0], "reduced", r_q=2, r_kv=2)
    assert empty.shape == (0, *x.shape[1:]) and dict(st.prologue.fused) == {0: 1} and not st.prologue.reduced

    # DA3 without positions: no RoPE, fused and reduced
    tree, options = _Tree(family, attn, special), dict(preset=sk.Preset(1, high=(0,)), adapter=family, r_q=2, r_kv=2)
    with torch.no_grad():
        with sk.accelerate(tree, **options, fused_prologue=False):
            want = tree.backbone(images, x, None)
        with sk.accelerate(tree, **options, fused_prologue=True) as handle:
            got = tree.backbone(images, x, None)
    assert dict(handle.stats.prologue.reduced) == {0: 1}
    torch.testing.assert_close(got, want, **TOL)

    # a forward hook on proj (it would see merged rows), a Linear subclass as qkv: the full fused forward
    hooked = _attention(family, C, seed=5)
    hooked.proj.register_forward_hook(lambda mod, args, out: out * 2)

    class MyLinear(nn.Linear):
        pass

    subclassed = _attention(family, C, seed=6)
    lin = MyLinear(C, 3 * C).to(DEV)
    lin.load_state_dict(subclassed.qkv.state_dict())
    subclassed.qkv = lin
    for m in (hooked, subclassed):
        want, _ = _run(_Tree(family, m, special), family, images, x, pos, "unfused", r_q=2, r_kv=2)
        got, st = _run(_Tree(family, m, special), family, images, x, pos, "reduced", r_q=2, r_kv=2)
        assert dict(st.prologue.fused) == {0: 1} and not st.prologue.reduced
        torch.testing.assert_close(got, want, **TOL)

    # training mode without grad, proj dropout: dropout runs after the rows are copied back, on every token's
    # row as the model's own forward does it (same shape, same generator draws)
    drop = _attention(family, C, seed=7)
    drop.proj_drop.p = 0.5
    drop.train()
    outs = []
    for mode in ("unfused", "reduced"):
        torch.manual_seed(0)
        outs.append(_run(_Tree(family, drop, special), family, images, x, pos, mode, r_q=2, r_kv=2)[0])
    torch.testing.assert_close(outs[1], outs[0], **TOL)
    assert (outs[0] == 0).float().mean() > 0.3


@needs_da3
def test_a_handle_with_its_own_compute_keeps_the_full_forward():
    """An extension that overrides ``AccelerationHandle.compute`` (frame-parallel mode does) sees every call."""
    family, C, special = "da3", 64, 1
    images, x, pos = _inputs(1, C, special)
    tree = _Tree(family, _attention(family, C, seed=8), special)
    seen = []

    class Recording(AccelerationHandle):
        def compute(self, ctx, q, k, v, **kw):
            seen.append(tuple(k.shape))
            return super().compute(ctx, q, k, v, **kw)

    settings = make_settings(sk.Preset(1, high=(0,)), dict(r_q=2, r_kv=2, fused_prologue=True), True)
    with torch.no_grad():
        handle = Recording(tree, find_layout(tree, "da3"), settings)
        try:
            got = tree(images, x, pos)
        finally:
            handle.remove()
        want, _ = _run(tree, family, images, x, pos, "reduced", r_q=2, r_kv=2)
    assert seen == [(1, 2, x.shape[1], 32)]
    assert dict(handle.stats.prologue.fused) == {0: 1} and not handle.stats.prologue.reduced
    torch.testing.assert_close(got, want, **TOL)


# ----------------------------------------------------------------------------- the one-tensor prologue op
@pytest.mark.parametrize("norm", [True, False])
@pytest.mark.parametrize("rope", [True, False])
def test_norm_rope_op_is_one_slot_of_the_qk_prologue(norm, rope):
    B, N, H, D = 2, 23, 3, 32
    gen = torch.Generator().manual_seed(9)
    kv = (torch.randn(B, N, 2, H, D, generator=gen) * 2 + 0.5).to(DEV)
    x = kv[:, :, 0]  # a strided view, as the reduced forward passes k
    w, b = (torch.rand(D, generator=gen).to(DEV) + 0.5, torch.randn(D, generator=gen).to(DEV)) if norm else (None, None)
    eps = 1e-5 if norm else None
    pos = torch.randint(0, 7, (1, N, 2), generator=gen).to(DEV) if rope else None
    base = 100.0 if rope else None
    packed = torch.stack([x, x, x], dim=2)
    pos_b = None if pos is None else pos.expand(B, N, 2)
    want = reference.qk_prologue(packed, q_weight=w, q_bias=b, q_eps=eps, pos=pos_b, rope_base=base)[0]
    for backend in ("torch", "triton"):
        got = ops.norm_rope(x, w, b, eps, pos, base, torch.float32, backend)
        assert got.shape == (B, H, N, D) and got.is_contiguous()
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    half = ops.norm_rope(x, w, b, eps, pos, base, torch.float16, "triton")
    assert half.dtype == torch.float16
    args = (x, w, b, eps, pos, base, torch.float16)
    torch.library.opcheck(ops.norm_rope, (*args, "triton"), test_utils=("test_schema", "test_faketensor"))


# ----------------------------------------------------------------------------- the accelerated DA3-Small
KEYS = ("depth", "depth_conf", "extrinsics", "intrinsics")


@pytest.fixture(scope="module")
def da3_small():
    pytest.importorskip("depth_anything_3")
    return build_da3_small().to(DEV)


def _da3_forward(model, images, mode, **kw):
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with sk.accelerate(model, preset=sk.Preset(4, high=(1, 2)), adapter="da3", fused_prologue=mode != "unfused",
                           **kw) as handle:  # fmt: skip
            if handle.prologue is not None:
                handle.prologue.reduced_projections = mode == "reduced"
            out = model(images)
    return {k: out[k] for k in KEYS}, handle.stats


@needs_da3
@pytest.mark.parametrize("r_q, r_kv, reuse", [(2, 3, 1), (1, 2, 2), (2, 1, 2)])
def test_accelerated_da3_small_reduced_equals_full(da3_small, r_q, r_kv, reuse):
    """The whole model, 5 frames of a 4x5 grid: reduced global layers give the full fused model's outputs and the
    unfused model's, and the same stats (asym calls, merge plans built and reused)."""
    images = gradient_frames(5, (56, 70)).to(DEV)
    kw = dict(r_q=r_q, r_kv=r_kv, reuse_plan=reuse)
    outs, stats = {}, {}
    for mode in ("unfused", "full", "reduced"):
        outs[mode], stats[mode] = _da3_forward(da3_small, images, mode, **kw)
    assert_outputs_close(outs["reduced"], outs["full"], KEYS)
    assert_outputs_close(outs["reduced"], outs["unfused"], KEYS)
    # low-sensitivity layers 0 and 3 run 3 * r_kv: every layer is reduced
    assert dict(stats["reduced"].prologue.reduced) == {0: 1, 1: 1, 2: 1, 3: 1}
    for mode in ("full", "unfused"):
        for name in ("asym_calls", "skipped_calls", "fallbacks", "plans_built", "plans_reused"):
            assert getattr(stats["reduced"], name) == getattr(stats[mode], name), (mode, name)
    # counted where layers share plans (reuse_plan > 1): one plan per pair of layers
    plans = (stats["reduced"].plans_built, stats["reduced"].plans_reused)
    assert plans == ((2, 2) if reuse > 1 and r_q > 1 else (0, 0))
