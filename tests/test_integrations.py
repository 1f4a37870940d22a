"""Adapters' shape logic and the dispatcher's switching, on small module trees with the same paths as VGGT,
pi3 and VGGT-Omega (those models are not on PyPI; the real-model path is tested on DA3 in test_da3_model.py).

The skeletons are tiny alternating-attention networks (frame attention, then attention over all frames)
whose attention modules call SDPA the way each model does: ``F.scaled_dot_product_attention`` (VGGT,
VGGT-Omega) or a module-level name imported from ``torch.nn.functional`` (pi3).
"""

from __future__ import annotations

import sys
from collections import Counter

import pytest
import torch
import torch.nn.functional as F
from helpers import DIM, Attention, Block, build_da3_small, embed_tokens
from torch import nn
from torch.nn.functional import scaled_dot_product_attention  # pi3 style: a by-name import

import spark3r_kernels as sk
from spark3r_kernels.integrations import current_context, find_layout, passthrough_calls
from spark3r_kernels.integrations.base import frames_and_size
from spark3r_kernels.integrations.dispatcher import REFERENCE_GRAD

TORCH_SDPA = torch._C._nn.scaled_dot_product_attention
THIS_MODULE = sys.modules[__name__]


class ByNameAttention(Attention):
    def sdpa(self, q, k, v):
        return scaled_dot_product_attention(q, k, v)


class VGGTAggregator(nn.Module):
    def __init__(self, depth=24, patch=14, special=5, global_kw=None) -> None:
        super().__init__()
        self.patch_size, self.patch_start_idx = patch, special
        self.patch_embed = nn.Conv2d(3, DIM, patch, patch)
        self.special = nn.Parameter(torch.randn(1, special, DIM))
        self.frame_blocks = nn.ModuleList(Block() for _ in range(depth))
        self.global_blocks = nn.ModuleList(Block(**(global_kw or {})) for _ in range(depth))

    def forward(self, images):
        x, B, S = embed_tokens(images, self.patch_embed, self.special)
        P = x.shape[1]
        for frame, glob in zip(self.frame_blocks, self.global_blocks, strict=True):
            x = glob(frame(x).reshape(B, S * P, DIM)).reshape(B * S, P, DIM)
        return x.reshape(B, S, P, DIM)


class VGGTLike(nn.Module):
    def __init__(self, **kw) -> None:
        super().__init__()
        self.aggregator = VGGTAggregator(**kw)

    def forward(self, images):
        return self.aggregator(images if images.dim() == 5 else images[None])


class Pi3Like(nn.Module):
    def __init__(self, global_layers=18) -> None:
        super().__init__()
        self.patch_size, self.patch_start_idx = 14, 5
        self.encoder = nn.Conv2d(3, DIM, 14, 14)
        self.register_token = nn.Parameter(torch.randn(1, 5, DIM))
        self.decoder = nn.ModuleList(Block(ByNameAttention) for _ in range(2 * global_layers))

    def forward(self, imgs):
        x, B, S = embed_tokens(imgs, self.encoder, self.register_token)
        P = x.shape[1]
        for i, blk in enumerate(self.decoder):
            x = blk(x.reshape(B * S, P, DIM) if i % 2 == 0 else x.reshape(B, S * P, DIM))
        return x.reshape(B, S, P, DIM)


REGISTER_BLOCKS = (2, 6, 9, 14, 20)


class OmegaAggregator(nn.Module):
    def __init__(self, old_names: bool = False) -> None:
        super().__init__()
        self.patch_size, self.patch_token_start = 16, 17
        self.patch_embed = nn.Conv2d(3, DIM, 16, 16)
        self.special = nn.Parameter(torch.randn(1, 17, DIM))
        self.frame_blocks = nn.ModuleList(Block() for _ in range(24))
        blocks = nn.ModuleList(Block() for _ in range(24))
        modes = [("specials" if old_names else "register") if i in REGISTER_BLOCKS else "x" for i in range(24)]
        modes = [m if m != "x" else ("all" if old_names else "global") for m in modes]
        if old_names:
            self.global_blocks, self.global_attn_modes = blocks, modes
        else:
            self.inter_frame_blocks, self.inter_frame_attention_types = blocks, modes
        self._blocks, self._modes = blocks, modes

    def forward(self, images):
        x, B, S = embed_tokens(images, self.patch_embed, self.special)
        P = x.shape[1]
        for frame, blk, mode in zip(self.frame_blocks, self._blocks, self._modes, strict=True):
            x = frame(x).reshape(B, S, P, DIM)
            if mode in ("global", "all"):
                x = blk(x.reshape(B, S * P, DIM)).reshape(B, S, P, DIM)
            else:  # register attention: only the 17 special tokens of every frame attend across frames
                specials = blk(x[:, :, :17].reshape(B, S * 17, DIM)).reshape(B, S, 17, DIM)
                x = torch.cat([specials, x[:, :, 17:]], dim=2)
            x = x.reshape(B * S, P, DIM)
        return x.reshape(B, S, P, DIM)


class OmegaLike(nn.Module):
    def __init__(self, old_names: bool = False) -> None:
        super().__init__()
        self.aggregator = OmegaAggregator(old_names)

    def forward(self, images):
        return self.aggregator(images["images"] if isinstance(images, dict) else images)


def _video(B, S, H, W, seed=0):
    gen = torch.Generator().manual_seed(seed)
    base = torch.rand(B, 1, 3, H, W, generator=gen)
    return base + 0.05 * torch.arange(S).view(1, S, 1, 1, 1) * torch.rand(B, 1, 3, H, W, generator=gen)


def _record_contexts(module: nn.Module, seen: list):
    # Registered after accelerate's own pre-hook, so it sees the context that hook pushed.
    return module.register_forward_pre_hook(lambda m, args: seen.append(current_context()))


@pytest.fixture(autouse=True)
def _no_leaks():
    yield
    assert F.scaled_dot_product_attention is TORCH_SDPA, "a test left torch's SDPA patched"
    assert THIS_MODULE.scaled_dot_product_attention is TORCH_SDPA
    assert current_context() is None


# ----------------------------------------------------------------------------- VGGT
def test_vggt_layout_context_and_unbatched_input():
    torch.manual_seed(0)
    model = VGGTLike().eval()
    layout = find_layout(model)
    assert (layout.family, layout.num_layers, layout.patch_size, layout.num_special) == ("vggt", 24, 14, 5)
    assert layout.attention[3] is model.aggregator.global_blocks[3].attn
    images = _video(1, 3, 28, 42)[0]  # (S, 3, H, W): VGGT accepts unbatched input
    with torch.no_grad():
        want = model(images)
    seen: list = []
    with sk.accelerate(model, preset="vggt", r_q=1, r_kv=1, multiplier=1) as handle:
        hook = _record_contexts(model.aggregator.global_blocks[5].attn, seen)
        with torch.no_grad():
            got = model(images)
        hook.remove()
    ctx = seen[0]
    assert (ctx.layer, ctx.batch_size, ctx.num_frames, ctx.image_hw) == (5, 1, 3, (28, 42))
    assert (ctx.patch_hw, ctx.num_special, ctx.tokens_per_frame, ctx.num_tokens) == ((2, 3), 5, 11, 33)
    assert ctx.handle is handle and ctx.module is model.aggregator.global_blocks[5].attn
    assert dict(handle.stats.asym_calls) == dict.fromkeys(range(24), 1)
    torch.testing.assert_close(got, want)


def test_vggt_reduced_and_skipped_layers():
    torch.manual_seed(0)
    model = VGGTLike().eval()
    images = _video(2, 6, 28, 28)
    with torch.no_grad():
        want = model(images)
    preset = sk.Preset(24, high=range(11, 17), skip=(0, 23))
    before = passthrough_calls()
    with sk.accelerate(model, preset=preset, adapter="vggt", r_q=2, r_kv=2) as handle, torch.no_grad():
        got = model(images)
    assert dict(handle.stats.skipped_calls) == {0: 1, 23: 1}
    assert sorted(handle.stats.asym_calls) == list(range(1, 23))
    assert passthrough_calls() - before == 24  # the frame blocks
    assert torch.isfinite(got).all() and not torch.equal(got, want)


def test_token_count_mismatch_is_a_clear_error():
    model = VGGTLike()
    model.aggregator.patch_start_idx = 4  # the adapter now believes in 4 special tokens, the model has 5
    with sk.accelerate(model, preset="vggt") as handle, pytest.raises(ValueError, match=r"N=14 tokens.*S\*P = 12"):
        model(_video(1, 2, 28, 14))
    assert handle.stats.total_asym == 0


def test_autograd_through_the_reference_backend():
    torch.manual_seed(0)
    model = VGGTLike(depth=24)
    with sk.accelerate(model, preset="vggt", r_q=2, r_kv=2) as handle:
        model(_video(1, 4, 28, 28)).square().mean().backward()
    # "auto" on CPU trains through the reference: the asym path, counted as such (never the original SDPA).
    assert handle.stats.total_asym == 24 and handle.stats.fallbacks == {REFERENCE_GRAD: 24}
    grad = model.aggregator.global_blocks[0].attn.qkv.weight.grad
    assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0
    with sk.accelerate(model, preset="vggt", r_q=2, r_kv=2, backend="torch") as handle:
        model(_video(1, 4, 28, 28)).square().mean().backward()
    assert handle.stats.total_asym == 24 and not handle.stats.fallbacks  # asked for: not counted


def test_training_computes_what_inference_computes_and_dropout_still_falls_back():
    torch.manual_seed(0)
    model = VGGTLike(depth=3).train()
    images = _video(1, 4, 28, 28)
    with sk.accelerate(model, preset=sk.Preset(3, high=(1,)), adapter="vggt", r_q=2, r_kv=2) as handle:
        out = model(images)
        with torch.no_grad():
            want = model(images)
    assert out.requires_grad and model.training
    assert handle.stats.total_asym == 6
    torch.testing.assert_close(out.detach(), want)
    model = VGGTLike(depth=3, global_kw={"dropout": 0.5}).train()
    with sk.accelerate(model, preset=sk.Preset(3, high=(1,)), adapter="vggt", r_q=2, r_kv=2) as handle:
        model(images).square().mean().backward()
    assert handle.stats.fallbacks == {"dropout_p": 3} and handle.stats.total_asym == 0
    assert model.aggregator.global_blocks[0].attn.qkv.weight.grad is not None


def _grads(model, fn, images) -> list[torch.Tensor]:
    """The gradients of ``model``'s parameters from ``fn(images).square().mean()``, ``fn``: the model or a
    compiled or checkpointed form of it."""
    model.zero_grad(set_to_none=True)
    fn(images).square().mean().backward()
    return [p.grad.clone() for p in model.parameters()]


@pytest.mark.parametrize("use_reentrant", [False, True])
def test_activation_checkpointing_recomputes_the_asym_path(monkeypatch, use_reentrant):
    """Blocks under torch.utils.checkpoint are recomputed during the backward, outside the model's forward: the
    handle reuses the layer's context, so the gradients are those without checkpointing."""
    torch.manual_seed(0)
    model = VGGTLike(depth=3).train()
    images = _video(1, 4, 28, 28)
    opts = {"preset": sk.Preset(3, high=(1,)), "adapter": "vggt", "r_q": 2, "r_kv": 2}
    with sk.accelerate(model, **opts):
        want = _grads(model, model, images)
    for block in model.aggregator.global_blocks:

        def forward(x, _orig=block.forward):
            return torch.utils.checkpoint.checkpoint(_orig, x, use_reentrant=use_reentrant)

        monkeypatch.setattr(block, "forward", forward)
    with sk.accelerate(model, **opts) as handle:
        got = _grads(model, model, images)
    assert handle.stats.recomputed == 3 and handle.stats.total_asym == 6
    torch.testing.assert_close(got, want)


def test_accelerated_training_step_compiles_with_no_graph_break():
    torch.manual_seed(0)
    model = VGGTLike(depth=3).train()
    images = _video(1, 4, 28, 42)
    torch._dynamo.reset()
    with sk.accelerate(model, preset=sk.Preset(3, high=(1,)), adapter="vggt", r_q=2, r_kv=2, backend="torch") as h:
        want = _grads(model, model, images)
        got = _grads(model, torch.compile(model, fullgraph=True, backend="aot_eager"), images)
        assert h.stats.total_asym == 6
    torch.testing.assert_close(got, want)
    torch._dynamo.reset()


@pytest.mark.parametrize(
    ("kw", "reason"), [({"causal": True}, "is_causal"), ({"dropout": 0.5}, "dropout_p")], ids=["causal", "dropout"]
)
def test_calls_outside_the_method_fall_back(kw, reason):
    model = VGGTLike(global_kw=kw).eval()
    torch.manual_seed(0)
    images = _video(1, 2, 28, 28)
    with sk.accelerate(model, preset="vggt", r_q=2, r_kv=2) as handle, torch.no_grad():
        model(images)
    assert handle.stats.fallbacks == {reason: 24}
    assert handle.stats.total_asym == 0


def test_float64_runs_the_asym_path_on_the_reference():
    torch.manual_seed(0)
    model = VGGTLike().eval()
    images = _video(1, 2, 28, 28)
    with torch.no_grad(), sk.accelerate(model, preset="vggt", r_q=2, r_kv=2) as handle:
        want = model(images)
        got = model.double()(images.double())
    model.float()
    assert handle.stats.total_asym == 48 and not handle.stats.fallbacks
    assert got.dtype == torch.float64
    torch.testing.assert_close(got.float(), want, rtol=1e-4, atol=1e-4)


def test_block_called_outside_the_model_forward_is_left_alone():
    model = VGGTLike().eval()
    with sk.accelerate(model, preset="vggt") as handle, torch.no_grad():
        model.aggregator.global_blocks[0](torch.randn(1, 20, DIM))
    assert handle.stats.fallbacks == {"no model input seen": 1}


def test_an_exception_inside_the_model_leaves_no_context_behind():
    model = VGGTLike().eval()

    def boom(module, args):
        raise RuntimeError("boom")

    with sk.accelerate(model, preset="vggt") as handle:
        # Fails inside global block 3, while layer 3's attention has not started: layers 0-2 have run.
        hook = model.aggregator.global_blocks[3].attn.qkv.register_forward_pre_hook(boom)
        with pytest.raises(RuntimeError, match="boom"), torch.no_grad():
            model(_video(1, 2, 28, 28))
        hook.remove()
        assert current_context() is None
        with torch.no_grad():
            model(_video(1, 2, 28, 28))
    assert handle.stats.asym_calls[2] == 2 and handle.stats.asym_calls[3] == 1  # still works after the failure


# ----------------------------------------------------------------------------- pi3
def test_pi3_patches_its_by_name_import_and_restores_it():
    torch.manual_seed(0)
    model = Pi3Like().eval()
    layout = find_layout(model, "pi3")
    assert layout.num_layers == 18 and layout.attention[0] is model.decoder[1].attn
    assert layout.attention[17] is model.decoder[35].attn
    assert (THIS_MODULE, "scaled_dot_product_attention") in layout.sdpa_sites
    images = _video(1, 3, 28, 28)
    with torch.no_grad():
        want = model(images)
    handle = sk.accelerate(model, preset="pi3", r_q=2, r_kv=2)
    try:
        assert THIS_MODULE.scaled_dot_product_attention is not TORCH_SDPA
        assert handle.settings.protect_first_frame is False  # pi3 has no reference frame
        with torch.no_grad():
            got = model(images)
    finally:
        handle.remove()
    assert THIS_MODULE.scaled_dot_product_attention is TORCH_SDPA
    assert dict(handle.stats.asym_calls) == dict.fromkeys(range(18), 1)
    assert torch.isfinite(got).all() and not torch.equal(got, want)


# ----------------------------------------------------------------------------- VGGT-Omega
@pytest.mark.parametrize("old_names", [False, True], ids=["inter_frame_blocks", "global_blocks"])
def test_vggt_omega_leaves_register_attention_alone(old_names):
    torch.manual_seed(0)
    model = OmegaLike(old_names).eval()
    layout = find_layout(model)
    assert layout.family == "vggt_omega"
    assert (layout.num_layers, layout.skipped, layout.patch_size, layout.num_special) == (24, REGISTER_BLOCKS, 16, 17)
    assert sorted(layout.attention) == [i for i in range(24) if i not in REGISTER_BLOCKS]
    images = {"images": _video(2, 3, 32, 48)}
    before = passthrough_calls()
    seen: list = []
    with sk.accelerate(model, preset="vggt_omega", r_q=2, r_kv=2) as handle, torch.no_grad():
        _record_contexts(layout.attention[0], seen)
        out = model(images)
    assert sorted(handle.stats.asym_calls) == sorted(layout.attention)
    assert not handle.stats.skipped_calls and not handle.stats.fallbacks
    assert passthrough_calls() - before == 24 + len(REGISTER_BLOCKS)  # frame blocks + register attention
    assert (seen[0].batch_size, seen[0].patch_hw, seen[0].tokens_per_frame) == (2, (2, 3), 23)
    assert torch.isfinite(out).all()


# ----------------------------------------------------------------------------- handles and options
def test_handles_on_two_models_any_removal_order():
    a, b = VGGTLike().eval(), Pi3Like().eval()
    ha = sk.accelerate(a, preset="vggt", r_q=2, r_kv=2)
    hb = sk.accelerate(b, preset="pi3", r_q=2, r_kv=2)
    with torch.no_grad():
        a(_video(1, 2, 28, 28))
        b(_video(1, 2, 28, 28))
    assert ha.stats.total_asym == 24 and hb.stats.total_asym == 18
    ha.remove()
    assert F.scaled_dot_product_attention is not TORCH_SDPA  # still needed by hb
    with torch.no_grad():
        b(_video(1, 2, 28, 28))
    assert hb.stats.total_asym == 36
    hb.remove()


def test_option_errors():
    model = VGGTLike()
    with pytest.raises(TypeError, match="unknown accelerate.. option.*r_qq"):
        sk.accelerate(model, preset="vggt", r_qq=2)
    with pytest.raises(ValueError, match="r_kv must be an integer"):
        sk.accelerate(model, preset="vggt", r_kv=0)
    with pytest.raises(ValueError, match="unknown backend=.tpu.; allowed"):
        sk.accelerate(model, preset="vggt", backend="tpu")
    with pytest.raises(ValueError, match="does not look like a supported model"):
        sk.accelerate(nn.Linear(2, 2))
    with pytest.raises(ValueError, match="does not look like"):
        sk.accelerate(model, preset="pi3")
    with pytest.raises(ValueError, match=r"24 global layers.*18 cross-frame blocks.*sk\.Preset\(18"):
        sk.accelerate(Pi3Like(), preset="vggt", adapter="pi3")
    assert all(not m._forward_pre_hooks for m in model.modules())


def test_frames_and_size_reads_every_input_form():
    x5, x4 = torch.zeros(2, 3, 3, 28, 42), torch.zeros(3, 3, 28, 42)
    assert frames_and_size((x5,), {}, "m") == (2, 3, (28, 42))
    assert frames_and_size((x4,), {}, "m") == (1, 3, (28, 42))
    assert frames_and_size((), {"images": x5}, "m") == (2, 3, (28, 42))
    assert frames_and_size(({"images": x4},), {}, "m") == (1, 3, (28, 42))
    with pytest.raises(ValueError, match=r"expected \(B, S, 3, H, W\).*shape \(3, 4\)"):
        frames_and_size((torch.zeros(3, 4),), {}, "m")


# ----------------------------------------------------------------------------- torch.compile
@pytest.mark.parametrize("fp8_matching", [False, True], ids=["q_metric", "fp8_metric"])
def test_accelerated_model_compiles_with_no_graph_break(fp8_matching):
    """Hooks, the patched SDPA, the context stack, the counters and the operators (the 8-bit metric's quantizer
    too) all trace into one graph."""
    torch.manual_seed(0)
    model = VGGTLike(depth=3).eval()
    images = _video(1, 4, 28, 42)
    torch._dynamo.reset()
    opts = dict(preset=sk.Preset(3, high=(1,)), adapter="vggt", r_q=2, r_kv=2, fp8_matching=fp8_matching)
    with torch.no_grad(), sk.accelerate(model, **opts) as h:
        want = model(images)
        got = torch.compile(model, fullgraph=True, backend="aot_eager")(images)
        assert dict(h.stats.asym_calls) == dict.fromkeys(range(3), 2)  # counted in the compiled run too
    torch.testing.assert_close(got, want)
    torch._dynamo.reset()


def test_accelerated_da3_adds_no_graph_break():
    """Depth-Anything-3 has graph breaks of its own (rope's data-dependent ``int(positions.max())``, logging,
    addict outputs), so it cannot compile with fullgraph=True; acceleration adds none to them once dynamo may
    capture operators whose output size depends on data (our plan: ``capture_dynamic_output_shape_ops``, which
    fullgraph=True turns on by itself)."""
    pytest.importorskip("depth_anything_3")
    model = build_da3_small()
    images = _video(1, 4, 28, 42)

    def breaks():
        torch._dynamo.reset()
        explained = torch._dynamo.explain(model)(images)
        return [(b.reason.splitlines()[0], [f.filename for f in b.user_stack]) for b in explained.break_reasons]

    # config.patch, not monkeypatch: pytest's undo deletes the option from torch's config module for the session
    with torch._dynamo.config.patch(capture_dynamic_output_shape_ops=True), torch.no_grad():
        plain = breaks()
        with sk.accelerate(model, preset=sk.Preset(4, high=(1, 2)), adapter="da3", r_q=2, r_kv=2) as handle:
            accelerated = breaks()
        assert handle.stats.total_asym == 4 and not handle.stats.fallbacks
    torch._dynamo.reset()
    assert plain, "DA3 compiles without a graph break now: test it with fullgraph=True instead"
    # The fused q/k prologue (on CUDA by default) removes the RoPE breaks of the layers it fuses: never adds one.
    assert not Counter(r for r, _ in accelerated) - Counter(r for r, _ in plain)
    assert not any("spark3r_kernels" in f for _, stack in accelerated for f in stack)
