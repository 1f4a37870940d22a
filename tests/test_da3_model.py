"""accelerate() on a real Depth-Anything-3 network (PyPI ``depth-anything-3``, random weights, CPU-sized).

DA3-Small (ViT-S, 12 blocks, ``alt_start = 4``) has 4 global layers (blocks 5, 7, 9, 11) and 8 blocks of
frame attention; 4 frames of 56 x 70 pixels give a 4 x 5 patch grid, P = 1 + 20 tokens per frame.
"""

from __future__ import annotations

import os

import pytest
import torch
import torch.nn.functional as F
from helpers import assert_identical, build_da3_small, gradient_frames, load_da3_config

import spark3r_kernels as sk
from spark3r_kernels.integrations import da3, find_layout, passthrough_calls
from spark3r_kernels.integrations.dispatcher import make_settings
from spark3r_kernels.model_bench import synthetic_video

pytest.importorskip("depth_anything_3", reason="install with .ci/install_models.sh")

NUM_FRAMES, IMAGE_HW = 4, (56, 70)
PRESET = sk.Preset(4, high=(1, 2))  # DA3-Small: 4 global layers
OUTPUT_KEYS = ("depth", "depth_conf", "extrinsics", "intrinsics")


@pytest.fixture(scope="module")
def model() -> torch.nn.Module:
    return build_da3_small()


@pytest.fixture(scope="module")
def images() -> torch.Tensor:
    return gradient_frames(NUM_FRAMES, IMAGE_HW)


@pytest.fixture(scope="module")
def reference(model, images) -> dict:
    with torch.no_grad():
        out = model(images)
    return {k: out[k].clone() for k in OUTPUT_KEYS}


def _run(model, images) -> dict:
    with torch.no_grad():
        out = model(images)
    return {k: out[k] for k in OUTPUT_KEYS}


def _hook_counts(model) -> list[int]:
    return [len(m._forward_pre_hooks) + len(m._forward_hooks) for m in model.modules()]


def test_layout_of_da3_small(model):
    layout = find_layout(model)
    assert layout.family == "da3"
    assert layout.num_layers == 4
    blocks = model.backbone.pretrained.blocks
    assert [layout.attention[i] for i in range(4)] == [blocks[i].attn for i in (5, 7, 9, 11)]
    assert (layout.num_special, layout.patch_size, layout.input_module) == (1, 14, model.backbone)


def test_preset_mismatch_is_a_clear_error(model):
    before = _hook_counts(model)
    with pytest.raises(ValueError, match=r"14 global layers.*4 cross-frame blocks.*sk\.Preset\(4"):
        sk.accelerate(model, preset="da3")
    assert _hook_counts(model) == before
    assert F.scaled_dot_product_attention is torch._C._nn.scaled_dot_product_attention


def test_unit_factors_equal_the_original(model, images, reference):
    with sk.accelerate(model, preset=PRESET, adapter="da3", r_q=1, r_kv=1, multiplier=1) as handle:
        out = _run(model, images)
    assert dict(handle.stats.asym_calls) == {0: 1, 1: 1, 2: 1, 3: 1}
    torch.testing.assert_close(out, reference)


def test_reductions_take_the_asym_path_on_global_layers_only(model, images, reference):
    passthrough_before = passthrough_calls()
    with sk.accelerate(model, preset=PRESET, adapter="da3", r_q=2, r_kv=2) as handle:
        out = _run(model, images)
    assert dict(handle.stats.asym_calls) == {0: 1, 1: 1, 2: 1, 3: 1}
    assert handle.stats.total_fallbacks == 0
    # Every other SDPA call of the network (its 8 frame-attention blocks) ran the original.
    assert passthrough_calls() - passthrough_before == 12 - 4
    for key in OUTPUT_KEYS:
        assert torch.isfinite(out[key]).all(), key
    assert not torch.equal(out["depth"], reference["depth"]), "the reduction changed nothing"


def test_remove_restores_the_model_exactly(model, images, reference):
    hooks_before = _hook_counts(model)
    state_before = {k: v.clone() for k, v in model.state_dict().items()}
    original = F.scaled_dot_product_attention
    handle = sk.accelerate(model, preset=PRESET, adapter="da3", r_q=2, r_kv=2)
    assert F.scaled_dot_product_attention is not original
    assert _hook_counts(model) != hooks_before
    _run(model, images)
    handle.remove()
    handle.remove()  # idempotent
    assert F.scaled_dot_product_attention is original
    assert _hook_counts(model) == hooks_before
    assert all(torch.equal(v, state_before[k]) for k, v in model.state_dict().items())
    assert_identical(_run(model, images), reference, "after remove()")


def test_bf16_autocast_mixed_dtypes(model, images, reference):
    seen = []

    class Recording(sk.AccelerationHandle):
        def compute(self, ctx, q, k, v, **kw):
            seen.append((q.dtype, k.dtype, v.dtype))
            return super().compute(ctx, q, k, v, **kw)

    layout = find_layout(model, "da3")
    handle = Recording(model, layout, make_settings(PRESET, {"r_q": 2, "r_kv": 2}, True))
    try:
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            out = model(images)
    finally:
        handle.remove()
    assert seen == [(torch.bfloat16,) * 3] * 4
    depth = out["depth"].float()
    assert torch.isfinite(depth).all()
    # bf16 plus reduction stays near the fp32 original on this tiny random network.
    assert (depth - reference["depth"]).abs().max() < 0.1 * reference["depth"].abs().max()


def test_attn_mask_falls_back_to_the_original(model, images):
    N = NUM_FRAMES * (1 + (IMAGE_HW[0] // 14) * (IMAGE_HW[1] // 14))
    mask = torch.ones(1, N, N, dtype=torch.bool)
    with torch.no_grad():
        want = model.backbone(images, attn_mask=mask)[0][0][0]
        with sk.accelerate(model, preset=PRESET, adapter="da3", r_q=2, r_kv=2) as handle:
            got = model.backbone(images, attn_mask=mask)[0][0][0]
    assert handle.stats.fallbacks == {"attn_mask": 4}
    assert handle.stats.total_asym == 0
    assert torch.equal(got, want)


def test_grad_with_a_fused_backend_runs_the_asym_path(model, images):
    """Autograd on (the parameters require grad): the global layers run the fused path they run under no_grad,
    never the original SDPA, so training and inference compute one function."""
    pytest.importorskip("triton")
    if os.environ.get("TRITON_INTERPRET", "0") in ("", "0"):
        pytest.skip(
            "the model is on the CPU: backend='triton' needs the interpreter (tests/test_train_da3.py "
            "trains it on the GPU)"
        )
    images = images[:, :3, :, :42, :56]  # 3 frames of 3 x 4 patches: the interpreter runs one program at a time
    with sk.accelerate(model, preset=PRESET, adapter="da3", r_q=2, r_kv=2, backend="triton") as handle:
        out = model(images)["depth"]
        with torch.no_grad():
            want = model(images)["depth"]
    assert handle.stats.total_asym == 8 and not handle.stats.fallbacks
    assert out.requires_grad
    torch.testing.assert_close(out.detach(), want)


def test_reused_plans_across_adjacent_layers(model, images):
    with sk.accelerate(model, preset=PRESET, adapter="da3", r_q=2, r_kv=2, reuse_plan=2) as handle:
        out = _run(model, images)
    assert (handle.stats.plans_built, handle.stats.plans_reused) == (2, 2)
    assert handle.stats.total_asym == 4
    assert torch.isfinite(out["depth"]).all()


def test_nested_handles_newest_wins_and_any_removal_order(model, images, reference):
    original = F.scaled_dot_product_attention
    outer = sk.accelerate(model, preset=PRESET, adapter="da3", r_q=2, r_kv=2)
    inner = sk.accelerate(model, preset=PRESET, adapter="da3", r_q=1, r_kv=1, multiplier=1)
    out = _run(model, images)
    assert inner.stats.total_asym == 4 and outer.stats.total_asym == 0
    torch.testing.assert_close(out, reference)
    inner.remove()
    assert F.scaled_dot_product_attention is not original  # outer still active
    _run(model, images)
    assert outer.stats.total_asym == 4
    outer.remove()
    assert F.scaled_dot_product_attention is original
    out = _run(model, images)
    assert torch.equal(out["depth"], reference["depth"])


def test_da3_giant_structure_fits_the_da3_preset(monkeypatch):
    # The Giant's module tree on the meta device (no weights allocated); its init calls .item() on a
    # linspace, which must stay on the CPU. The 3DGS branch is dropped: it imports evo.
    cfg, create_object = load_da3_config("da3-giant")
    for key in ("gs_head", "gs_adapter"):
        cfg.pop(key, None)
    linspace = torch.linspace
    monkeypatch.setattr(torch, "linspace", lambda *a, **k: linspace(*a, **{**k, "device": "cpu"}))
    with torch.device("meta"):
        giant = create_object(cfg)
    monkeypatch.undo()
    layout = find_layout(giant)
    blocks = giant.backbone.pretrained.blocks
    assert layout.num_layers == 14 == sk.get_preset("da3").num_layers
    assert [layout.attention[i] for i in range(14)] == [blocks[i].attn for i in range(13, 40, 2)]
    with sk.accelerate(giant, preset="da3") as handle:
        assert handle.active and handle.settings.preset.name == "da3"


# ----------------------------------------------------------------------------- low_memory's host pool
@pytest.mark.parametrize("block_bytes", [1000, 1 << 20])
def test_offload_through_the_host_pool_is_bit_identical(model, monkeypatch, block_bytes):
    # The CPU runs the same byte copies into pool blocks that offload runs on CUDA (rows straddle 1,000-byte
    # blocks; one 1 MiB block holds a whole layer), so what the heads read back must be the same bits.
    monkeypatch.setattr(da3.LowMemoryHandle, "offload_devices", ("cuda", "cpu"))
    video = torch.rand(1, 10, 3, *IMAGE_HW, generator=torch.Generator().manual_seed(3))
    want = _run(model, video)
    pool = da3.HostPool(block_bytes)
    with da3.low_memory(model, frames_per_chunk=8, offload=True, host_pool=pool) as handle:
        got = _run(model, video)
        assert handle.chunks_run == 2
    assert_identical(got, want, f"host pool of {block_bytes}-byte blocks")
    vit = model.backbone.pretrained
    layer_bytes = 10 * (1 + 20) * 2 * vit.embed_dim * 4
    offloaded = len(model.backbone.out_layers) - 1
    assert pool.blocks == offloaded * -(-layer_bytes // block_bytes) and pool.pinned_bytes == pool.blocks * block_bytes
    assert len(pool._free) == pool.blocks  # every block came back when the forward's kept layers were freed


def test_host_pool_grows_only_for_a_larger_frame_count(model, monkeypatch):
    monkeypatch.setattr(da3.LowMemoryHandle, "offload_devices", ("cuda", "cpu"))
    pool = da3.HostPool(4096)
    sizes = []
    with da3.low_memory(model, frames_per_chunk=8, offload=True, host_pool=pool):
        for frames in (4, 9, 4, 9):
            video = torch.rand(1, frames, 3, *IMAGE_HW, generator=torch.Generator().manual_seed(frames))
            _run(model, video)
            sizes.append(pool.blocks)
    assert sizes[0] < sizes[1] == sizes[2] == sizes[3], sizes  # reused across calls and frame counts
    with da3.low_memory(model, frames_per_chunk=8, offload=True) as handle:
        _run(model, video)
        assert handle.host_pool.blocks > 0
    assert handle.host_pool.blocks == 0  # a pool of the handle's own is let go on remove()
    pool.reserve(pool.blocks * pool.block_bytes + 1)  # one block more; nothing when already held
    pool.reserve(10)
    assert pool.blocks == sizes[-1] + 1 and len(pool._free) == pool.blocks
    with pytest.raises(TypeError, match="host_pool"):
        da3.low_memory(model, offload=True, host_pool=object())
    with pytest.raises(ValueError, match="block_bytes"):
        da3.HostPool(0)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_offload_pool_on_cuda_is_bit_identical_pinned_and_reused():
    # bf16 autocast at DA3's resolution; 1 MiB pinned blocks (rows straddle them), copies on the side stream.
    net = build_da3_small().cuda()
    pool = da3.HostPool(1 << 20)
    blocks = []
    with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16):
        for frames in (24, 16, 24):
            video = synthetic_video(frames, 378, 504, device="cuda", seed=frames)
            want = {k: net(video)[k].clone() for k in OUTPUT_KEYS}
            with da3.low_memory(net, frames_per_chunk=8, offload=True, host_pool=pool):
                got = {k: v.clone() for k, v in net(video).items() if k in OUTPUT_KEYS}
            torch.cuda.synchronize()
            assert_identical(got, want, f"cuda, S={frames}")
            blocks.append(pool.blocks)
    assert blocks[0] > 0 and blocks[0] == blocks[1] == blocks[2]  # pinned once, reused at 16 and 24 frames
    assert all(b.is_pinned() for b in pool._free) and len(pool._free) == pool.blocks
