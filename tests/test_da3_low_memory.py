"""integrations.da3.low_memory on a real Depth-Anything-3 network (DA3-Small, random weights, CPU-sized).

The opt-in only changes where intermediate tensors live (kept layers once, heads over chunks of frames,
outputs written in place), so every output must be bit-identical to the model's own code: torch.equal, not
a tolerance. Frame counts cover the short path (S = 2: no reference-view reordering, one head batch), chunks
that do and do not divide S, and a chunk longer than S.
"""

from __future__ import annotations

import time

import pytest
import torch
from helpers import assert_identical, build_da3_small, cuda_peaks, tensor_peaks

import spark3r_kernels as sk
from spark3r_kernels.integrations import da3, lean_mlp
from spark3r_kernels.model_bench import TensorBytes, synthetic_video

pytest.importorskip("depth_anything_3", reason="install with .ci/install_models.sh")

HEIGHT, WIDTH = 42, 56  # a 3 x 4 patch grid: P = 13 tokens per frame
SIZE = (WIDTH, HEIGHT)  # (width, height), as low_memory and HostPool take it
PRESET = sk.Preset(4, high=(1, 2))
OFFLOAD = dict(frames_per_chunk=8, offload=True)


@pytest.fixture(scope="module")
def model() -> torch.nn.Module:
    return build_da3_small()


def _video(frames: int) -> torch.Tensor:
    return synthetic_video(frames, HEIGHT, WIDTH, seed=frames)


def _overrides(model) -> list:
    return [
        (m, name)
        for m in model.modules()
        for name in ("get_intermediate_layers", "_process_depth_head")
        if name in m.__dict__
    ]


@pytest.mark.parametrize(("frames", "frames_per_chunk"), [(2, 8), (10, 8), (16, 8), (12, 16)])
def test_outputs_are_bit_identical(model, frames, frames_per_chunk):
    images = _video(frames)
    with torch.no_grad():
        want = model(images)
        with da3.low_memory(model, frames_per_chunk=frames_per_chunk) as handle:
            got = model(images)
    assert_identical(got, want, f"S={frames}, frames_per_chunk={frames_per_chunk}")
    chunks = 0 if frames <= 8 else -(-frames // frames_per_chunk)
    assert handle.chunks_run == chunks
    assert not handle.active and _overrides(model) == []
    assert torch.isfinite(got["depth"]).all()


def test_bf16_autocast_ray_pose_and_exported_layers_are_bit_identical(model):
    images = _video(10)
    kwargs = dict(export_feat_layers=[3, 6], use_ray_pose=True)  # the ray maps are used: not dropped
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        torch.manual_seed(0)  # the ray-pose solver samples (RANSAC): same seed, same samples
        want = model(images, **kwargs)
        with da3.low_memory(model, frames_per_chunk=8):
            torch.manual_seed(0)
            got = model(images, **kwargs)
    assert_identical(got, want, "bf16 autocast, use_ray_pose, export_feat_layers")
    assert set(got["aux"]) == {"feat_layer_3", "feat_layer_6"}


def test_composes_with_accelerate(model):
    images = _video(10)
    with torch.no_grad(), sk.accelerate(model, preset=PRESET, adapter="da3", r_q=2, r_kv=2) as handle:
        want = model(images)
        with da3.low_memory(model, frames_per_chunk=8):
            got = model(images)
    assert handle.stats.total_asym == 8
    assert_identical(got, want, "accelerated")


def test_peak_memory_drops_by_at_least_half_a_copy_of_the_kept_layers(model):
    frames = 16
    images = _video(frames)
    trackers = tensor_peaks(model, images, lambda m: da3.low_memory(m, frames_per_chunk=8))
    peaks = {option: tracker.peak for option, tracker in trackers.items()}
    vit = model.backbone.pretrained
    tokens = 1 + (HEIGHT // 14) * (WIDTH // 14)
    one_copy = len(model.backbone.out_layers) * frames * tokens * 2 * vit.embed_dim * 4  # fp32 (1, S, P, 2C)
    assert peaks["default"] - peaks["low"] >= 0.5 * one_copy, (peaks, one_copy)


def test_tensor_bytes_counts_live_storage():
    keep = torch.ones(10)
    with TensorBytes(exclude=(keep,)) as tracker:
        a = torch.empty(1000, dtype=torch.float32) + 1  # the empty (4 kB) and the sum (4 kB)
        b = a * 2
        del a
        c = b + 1
        del b, c
    assert tracker.peak >= 8000 and tracker.peak < 20000
    assert tracker.live == 0


def test_errors_are_clear(model, monkeypatch):
    with pytest.raises(ValueError, match="multiple of the head's own chunk of 8 frames.*got 12"):
        da3.low_memory(model, frames_per_chunk=12)
    with pytest.raises(ValueError, match="positive int"):
        da3.low_memory(model, frames_per_chunk=0)
    with pytest.raises(TypeError, match="offload must be a bool"):
        da3.low_memory(model, offload="yes")
    with pytest.raises(ValueError, match="holds no Depth-Anything-3 network"):
        da3.low_memory(torch.nn.Linear(2, 2))
    with da3.low_memory(model), pytest.raises(ValueError, match="applied twice"):
        da3.low_memory(model)
    assert _overrides(model) == []
    monkeypatch.setitem(da3._MIRRORED_SOURCES, "get_intermediate_layers", "0" * 16)
    with pytest.raises(ValueError, match="mirrors depth-anything-3 0.1.1.*differs"):
        da3.low_memory(model)
    assert _overrides(model) == []


def test_backbone_alone_returns_the_kept_layers_object(model):
    images = _video(4)
    with torch.no_grad(), da3.low_memory(model):
        feats, aux = model.backbone(images)
    assert isinstance(feats, da3._KeptLayers) and aux == []
    with torch.no_grad():
        want, _ = model.backbone(images)
    got = feats.materialise()
    for (g, g_cam), (w, w_cam) in zip(got, want, strict=True):
        assert torch.equal(g, w) and torch.equal(g_cam, w_cam)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("offload", [False, True])
def test_bit_identical_and_lower_peak_on_cuda(offload):
    # On the GPU: bf16 autocast at DA3's own resolution, outputs equal and the peak lower.
    model = build_da3_small().cuda()
    images = synthetic_video(24, 378, 504, device="cuda")
    with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16):
        outs, peaks = cuda_peaks(model, images, lambda m: da3.low_memory(m, frames_per_chunk=8, offload=offload))
    assert_identical(outs["low"], outs["default"], f"cuda, offload={offload}")
    one_copy = len(model.backbone.out_layers) * 24 * (1 + 27 * 36) * 2 * model.backbone.pretrained.embed_dim * 4
    assert peaks["default"] - peaks["low"] >= 0.5 * one_copy, (peaks, one_copy)


# ----------------------------------------------------------------------------- reserving the host pool ahead
def _pool_state(pool: da3.HostPool) -> tuple:
    return pool.blocks, pool.pinned_bytes, len(pool._free), pool.blocking_s, pool.hidden_s


@pytest.mark.parametrize(
    ("frames", "block_bytes", "autocast"), [(10, 1000, False), (9, 1 << 20, False), (10, 4096, True)]
)
def test_reserve_for_sizes_the_pool_as_offload_fills_it(model, monkeypatch, frames, block_bytes, autocast):
    # The CPU runs offload's own byte copies into pool blocks (offload_devices), so the blocks a forward takes
    # are the real ones: the reservation computed from the config must be exactly that, and by hand:
    # 3 offloaded layers (out_layers 5, 7, 9 of [5, 7, 9, 11]) x S x 13 tokens x 2 x 384 channels x fp32.
    monkeypatch.setattr(da3.LowMemoryHandle, "offload_devices", ("cuda", "cpu"))
    layer_bytes = frames * 13 * 2 * 384 * 4
    assert da3.HostPool.offloaded_layers(model, frames, SIZE) == [[layer_bytes] * 3]
    reserved = da3.HostPool(block_bytes)
    need = reserved.reserve_for(model, frames, SIZE)
    assert need == 3 * -(-layer_bytes // block_bytes) == reserved.blocks and reserved.reserve_s > 0
    assert reserved.pinned_bytes == need * block_bytes and reserved.blocking_s == reserved.hidden_s == 0
    grown = da3.HostPool(block_bytes)
    autocast_on = torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast)
    with torch.no_grad(), autocast_on, da3.low_memory(model, **OFFLOAD, host_pool=grown):
        model(_video(frames))
    assert grown.blocks == need and grown.pinned_bytes == reserved.pinned_bytes  # fp32 tokens under autocast too
    assert da3.HostPool(block_bytes).reserve_for(model, frames, (HEIGHT, WIDTH)) == need  # order cannot matter


def test_after_a_reserve_no_call_up_to_that_length_grows_and_outputs_stay_identical(model, monkeypatch):
    monkeypatch.setattr(da3.LowMemoryHandle, "offload_devices", ("cuda", "cpu"))
    wants = {}
    with torch.no_grad():
        for frames in (12, 5, 9):
            wants[frames] = model(_video(frames))
    pool = da3.HostPool(4096)
    with torch.no_grad(), da3.low_memory(model, **OFFLOAD, host_pool=pool, reserve_frames=12, size=SIZE) as handle:
        assert handle.host_pool is pool and pool.blocks == pool.blocks_needed(model, 12, SIZE) > 0
        reserved = _pool_state(pool)
        for frames in (12, 5, 9, 12):  # the longest first, shorter ones, the longest again
            got = model(_video(frames))
            assert_identical(got, wants[frames], f"S={frames} after a reserve for 12 frames")
            assert _pool_state(pool) == reserved, frames  # no block pinned, none lost, no time spent
        model(_video(13))  # one frame more than reserved grows the pool: the check above can fail
        assert pool.blocks > reserved[0] and pool.blocking_s > 0


def test_a_reserve_made_by_low_memory_is_released_with_it_and_skipped_on_cpu(model, monkeypatch):
    with da3.low_memory(model, offload=True, reserve_frames=8, size=SIZE) as handle:
        assert handle.host_pool.blocks == 0  # offload is off for a model on the CPU: nothing to pin
    monkeypatch.setattr(da3.LowMemoryHandle, "offload_devices", ("cuda", "cpu"))
    with da3.low_memory(model, offload=True, reserve_frames=8, size=SIZE) as handle:
        assert handle.host_pool.blocks == 3  # 3 layers of 8 x 13 x 768 x 4 bytes, under one 128 MiB block each
    assert handle.host_pool.blocks == 0 and handle.host_pool._free == []


class _SlowPool(da3.HostPool):
    """Pins slowly (as CUDA does: ~0.1 s per 128 MiB block), so a background reservation is still running."""

    delay = 0.02

    def _pin_one(self, generation: int) -> bool:
        time.sleep(self.delay)
        return super()._pin_one(generation)


def test_background_reservation_hands_blocks_over_as_they_come(model, monkeypatch):
    monkeypatch.setattr(da3.LowMemoryHandle, "offload_devices", ("cuda", "cpu"))
    images = _video(10)
    with torch.no_grad():
        want = model(images)
    pool = _SlowPool(10_000)
    need = pool.blocks_needed(model, 10, SIZE)  # 3 layers x 40 blocks: ~2.4 s at 0.02 s a block
    with (
        torch.no_grad(),
        da3.low_memory(model, **OFFLOAD, host_pool=pool, reserve_frames=10, size=SIZE, reserve_in_background=True),
    ):
        assert pool.reserving and pool.blocks < need  # returned at once, still pinning
        got = model(images)  # the offloaded layers wait for the blocks they need, and take them
    assert_identical(got, want, "background reservation")
    pool.wait()
    assert not pool.reserving and pool.blocks == need and len(pool._free) == need  # pinned exactly the target
    assert pool.reserve_s > 0 and pool.hidden_s == 0


def test_clear_stops_a_background_reservation_and_errors_reach_wait(model):
    pool = _SlowPool(1000)
    pool.reserve(10_000_000, background=True)  # 10,000 blocks: 200 s at 0.02 s each
    assert pool.reserving
    pool.clear()
    assert not pool.reserving and pool.blocks == 0 and pool._free == []
    pool.reserve(3000)  # the pool works on after it: a foreground reservation of 3 blocks
    assert pool.blocks == 3

    class Failing(da3.HostPool):
        def _pin_one(self, generation):
            if self.blocks == 2:
                raise RuntimeError("CUDA error: out of memory (pinned)")
            return super()._pin_one(generation)

    failing = Failing(1000)
    failing.reserve(5000, background=True)
    with pytest.raises(RuntimeError, match="background reservation failed: CUDA error: out of memory"):
        failing.wait()
    assert failing.blocks == 2 and not failing.reserving
    failing.wait()  # the error is reported once


def test_reserve_arguments_are_checked_before_anything_is_installed(model):
    bad = [
        (dict(offload=True, reserve_frames=-1, size=SIZE), ValueError, "frames must be >= 1, got -1"),
        (dict(offload=True, reserve_frames=0, size=SIZE), ValueError, "frames must be >= 1, got 0"),
        (dict(offload=True, reserve_frames="10", size=SIZE), TypeError, "frames must be an int"),
        (dict(offload=True, reserve_frames=2.5, size=SIZE), TypeError, "frames must be an int"),
        (dict(offload=True, reserve_frames=True, size=SIZE), TypeError, "frames must be an int"),
        (dict(reserve_frames=10, size=SIZE), ValueError, "pass offload=True with it"),
        (dict(offload=True, reserve_frames=10), ValueError, r"needs size=\(width, height\)"),
        (dict(offload=True, size=SIZE), ValueError, "pass reserve_frames with it"),
        (dict(offload=True, reserve_frames=10, size=(50, 42)), ValueError, "multiples of the patch 14, got"),
        (dict(offload=True, reserve_frames=10, size=(56,)), TypeError, r"size must be \(width, height\)"),
        (dict(offload=True, reserve_frames=10, size=(56.0, 42)), TypeError, "two ints"),
        (dict(offload=True, reserve_frames=10, size=SIZE, reserve_in_background=1), TypeError, "must be a bool"),
    ]
    for kwargs, kind, match in bad:
        with pytest.raises(kind, match=match):
            da3.low_memory(model, **kwargs)
        assert _overrides(model) == [], kwargs
    pool = da3.HostPool()
    with pytest.raises(ValueError, match="holds no Depth-Anything-3 network"):
        pool.reserve_for(torch.nn.Linear(2, 2), 10, SIZE)
    with pytest.raises(TypeError, match="model must be a torch.nn.Module"):
        pool.reserve_for("model", 10, SIZE)
    with pytest.raises(TypeError, match="dtype must be a torch.dtype"):
        pool.reserve_for(model, 10, SIZE, dtype="float32")
    with pytest.raises(TypeError, match="background must be a bool"):
        pool.reserve_for(model, 10, SIZE, background="yes")
    assert pool.blocks == 0
    assert pool.blocks_needed(model, 10, SIZE, dtype=torch.bfloat16) == 3  # 2-byte tokens: half the bytes
    assert da3.HostPool(1000).blocks_needed(model, 10, SIZE, dtype=torch.bfloat16) == 3 * 200


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("background", [False, True])
def test_reserve_on_cuda_pins_what_offload_takes(background):
    # bf16 autocast at DA3's resolution (fp32 tokens): the reservation is what the forwards take, nothing is
    # pinned after it at 24 or 16 frames, the blocks are page-locked and the outputs equal the model's own.
    model = build_da3_small().cuda()
    pool = da3.HostPool(1 << 20)
    with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16):
        wants = {f: model(synthetic_video(f, 378, 504, device="cuda", seed=f)) for f in (24, 16)}
        with da3.low_memory(
            model, **OFFLOAD, host_pool=pool, reserve_frames=24, size=(504, 378), reserve_in_background=background
        ):
            for frames in (24, 16, 24):
                got = model(synthetic_video(frames, 378, 504, device="cuda", seed=frames))
                torch.cuda.synchronize()
                assert_identical(got, wants[frames], f"cuda, reserved, S={frames}")
        pool.wait()
    layer_bytes = 24 * (1 + 27 * 36) * 2 * model.backbone.pretrained.embed_dim * 4
    assert pool.blocks == 3 * -(-layer_bytes // (1 << 20)) and pool.hidden_s == 0
    assert background or pool.blocking_s == 0  # a background reservation may still have been pinning at 24
    assert all(b.is_pinned() for b in pool._free) and len(pool._free) == pool.blocks


def _saved_bytes_and_grads(model, images, **low_memory):
    """Bytes autograd saves for the backward of one training forward, and the parameters' gradients."""
    saved = []

    def pack(t):
        saved.append(t.numel() * t.element_size())
        return t

    model.zero_grad(set_to_none=True)
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        handle = da3.low_memory(model, **low_memory) if low_memory else None
        out = model(images)
    loss = out["depth"].mean() + out["depth_conf"].mean()
    loss.backward()
    if handle is not None:
        handle.remove()
    return sum(saved), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def test_training_through_the_chunked_head_recomputes_it(model, monkeypatch):
    # With grad, each head chunk is recomputed in the backward: the same gradients, and the head's
    # activations are no longer saved for every frame at once.
    images = _video(24)
    model.train()
    try:
        own_bytes, want = _saved_bytes_and_grads(model, images)
        low_bytes, got = _saved_bytes_and_grads(model, images, frames_per_chunk=8)
    finally:
        model.eval()
    assert sorted(got) == sorted(want) and any(n.startswith("head.") for n in got)
    for name in want:
        torch.testing.assert_close(got[name], want[name], atol=1e-6, rtol=1e-4, msg=lambda m, n=name: f"{n}: {m}")
    assert low_bytes < 0.6 * own_bytes, (low_bytes, own_bytes)
    # offload keeps bytes in host memory, which no gradient can flow through: refused with grad
    monkeypatch.setattr(da3.LowMemoryHandle, "offload_devices", ("cuda", "cpu"))
    refused = r"low_memory\(offload=True\) keeps the head's layers as bytes"
    with pytest.raises(ValueError, match=refused), da3.low_memory(model, **OFFLOAD):
        model(images[:, :2])


# ----------------------------------------------------------------------------- the token MLPs' transients
def _mlps():
    from depth_anything_3.model.dinov2.layers.mlp import Mlp
    from depth_anything_3.model.dinov2.layers.swiglu_ffn import SwiGLUFFNFused

    torch.manual_seed(0)
    return {"gelu": Mlp(48, 192), "swiglu": SwiGLUFFNFused(48, 192)}


@pytest.mark.parametrize("kind", ["gelu", "swiglu"])
@pytest.mark.parametrize("autocast", [False, True])
def test_lean_mlp_is_bit_identical_and_frees_the_activation_copy(kind, autocast):
    mlp = _mlps()[kind].eval()
    x = torch.randn(3, 333, 48)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        with TensorBytes(exclude=(x, *mlp.parameters())) as own:
            expected = mlp(x)
        with TensorBytes(exclude=(x, *mlp.parameters())) as lean:
            got = lean_mlp.lean_mlp_forward(mlp, kind, x)
    assert torch.equal(got, expected)
    hidden = mlp.fc1.out_features if kind == "gelu" else mlp.w3.in_features
    one_copy = x.shape[0] * x.shape[1] * hidden * got.element_size()
    # GELU's own peak is fc1's output and its activated copy; the lean one's is fc1's output beside fc2's
    # (and autocast's casts of x and the weights)
    assert own.peak - lean.peak >= 0.6 * one_copy, (own.peak, lean.peak, one_copy)
    if kind == "swiglu":  # 4 hidden-sized buffers at once down to 3
        assert own.peak - lean.peak >= one_copy, (own.peak, lean.peak, one_copy)


@pytest.mark.parametrize("kind", ["gelu", "swiglu"])
def test_lean_mlp_runs_the_module_own_forward_when_gradients_flow(kind):
    mlp = _mlps()[kind]
    x = torch.randn(2, 5, 48, requires_grad=True)
    lean_mlp.lean_mlp_forward(mlp, kind, x).sum().backward()  # in place on a saved input would raise here
    own = x.grad.clone()
    x.grad = None
    mlp(x).sum().backward()
    assert torch.equal(x.grad, own)


def test_low_memory_runs_every_block_mlp_lean_and_restores_them(model):
    vit = model.backbone.pretrained
    with da3.low_memory(model, frames_per_chunk=8) as handle:
        assert handle.lean_mlps == len(vit.blocks) > 0
        assert all("forward" in block.mlp.__dict__ for block in vit.blocks)
    assert not any("forward" in block.mlp.__dict__ for block in vit.blocks)
