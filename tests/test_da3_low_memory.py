"""integrations.da3.low_memory on a real Depth-Anything-3 network (DA3-Small, random weights, CPU-sized).

The opt-in only changes where intermediate tensors live (kept layers once, heads over chunks of frames,
outputs written in place), so every output must be bit-identical to the model's own code: torch.equal, not
a tolerance. Frame counts cover the short path (S = 2: no reference-view reordering, one head batch), chunks
that do and do not divide S, and a chunk longer than S.
"""

from __future__ import annotations

import pytest
import torch
from helpers import build_da3_small

import spark3r_kernels as sk
from spark3r_kernels.integrations import da3
from spark3r_kernels.model_bench import TensorBytes, synthetic_video

pytest.importorskip("depth_anything_3", reason="install with .ci/install_models.sh")

HEIGHT, WIDTH = 42, 56  # a 3 x 4 patch grid: P = 13 tokens per frame
PRESET = sk.Preset(4, high=(1, 2))


@pytest.fixture(scope="module")
def model() -> torch.nn.Module:
    return build_da3_small()


def _video(frames: int) -> torch.Tensor:
    return synthetic_video(frames, HEIGHT, WIDTH, seed=frames)


def _assert_identical(got, want, what: str) -> None:
    assert sorted(got.keys()) == sorted(want.keys()), what
    for key in want:
        a, b = got[key], want[key]
        if isinstance(b, torch.Tensor):
            assert a.dtype == b.dtype and a.shape == b.shape, f"{what}: {key}"
            assert torch.equal(a, b), f"{what}: {key} differs"
        elif isinstance(b, dict):
            _assert_identical(a, b, f"{what}: {key}")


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
    _assert_identical(got, want, f"S={frames}, frames_per_chunk={frames_per_chunk}")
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
    _assert_identical(got, want, "bf16 autocast, use_ray_pose, export_feat_layers")
    assert set(got["aux"]) == {"feat_layer_3", "feat_layer_6"}


def test_composes_with_accelerate(model):
    images = _video(10)
    with torch.no_grad(), sk.accelerate(model, preset=PRESET, adapter="da3", r_q=2, r_kv=2) as handle:
        want = model(images)
        with da3.low_memory(model, frames_per_chunk=8):
            got = model(images)
    assert handle.stats.total_asym == 8
    _assert_identical(got, want, "accelerated")


def test_peak_memory_drops_by_at_least_half_a_copy_of_the_kept_layers(model):
    frames = 16
    images = _video(frames)
    peaks = {}
    with torch.no_grad():
        for option in ("default", "low"):
            handle = da3.low_memory(model, frames_per_chunk=8) if option == "low" else None
            with TensorBytes(model, exclude=(images,)) as tracker:
                model(images)
            if handle is not None:
                handle.remove()
            peaks[option] = tracker.peak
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
    peaks = {}
    with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16):
        for option in ("default", "low"):
            handle = da3.low_memory(model, frames_per_chunk=8, offload=offload) if option == "low" else None
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            base = torch.cuda.memory_allocated()
            out = model(images)
            torch.cuda.synchronize()
            peaks[option] = torch.cuda.max_memory_allocated() - base
            if handle is not None:
                handle.remove()
                got = out
            else:
                want = out
    _assert_identical(got, want, f"cuda, offload={offload}")
    one_copy = len(model.backbone.out_layers) * 24 * (1 + 27 * 36) * 2 * model.backbone.pretrained.embed_dim * 4
    assert peaks["default"] - peaks["low"] >= 0.5 * one_copy, (peaks, one_copy)
