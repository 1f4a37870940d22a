"""integrations.vggt.low_memory / vggt_omega.low_memory: keep only the aggregator layers the heads read.

The opt-in only changes which per-layer outputs the aggregator stores, so every output must be bit-identical
to the model's own code (torch.equal, not a tolerance). VGGT and VGGT-Omega are not on PyPI, so CI runs
module trees of their shape: an aggregator that builds its list of ``cat([frame, global])`` layer outputs
inside its forward through ``_process_frame_attention`` / ``_process_global_attention`` (as VGGT's does),
DPT-like heads with ``intermediate_layer_idx`` that run over chunks of frames, a camera head reading the last
layer, and a track head whose feature extractor is such a DPT head. Where the real packages are importable
(a clone on PYTHONPATH), the same checks run on the real models at tiny sizes.
"""

from __future__ import annotations

import csv
import functools
import sys
import types

import pytest
import torch
from helpers import DIM, Attention, assert_identical, cuda_peaks, embed_tokens, tensor_peaks
from torch import nn

import spark3r_kernels as sk
from spark3r_kernels import model_bench
from spark3r_kernels.__main__ import main
from spark3r_kernels.integrations import keep_layers, vggt, vggt_omega

HEIGHT, WIDTH = 28, 42  # a 2 x 3 patch grid: P = 5 + 6 = 11 tokens per frame


class Block(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(DIM), nn.LayerNorm(DIM)
        self.attn = Attention()
        self.mlp = nn.Sequential(nn.Linear(DIM, 4 * DIM), nn.GELU(), nn.Linear(4 * DIM, DIM))

    def forward(self, x, pos=None):
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class Aggregator(nn.Module):
    """VGGT's shape: the per-layer output list is a local of forward, filled by the two step methods."""

    def __init__(self, depth: int = 24, aa_block_size: int = 1) -> None:
        super().__init__()
        self.patch_size, self.patch_start_idx = 14, 5
        self.depth, self.aa_block_size = depth, aa_block_size
        self.aa_order, self.aa_block_num = ["frame", "global"], depth // aa_block_size
        self.patch_embed = nn.Conv2d(3, DIM, 14, 14)
        self.special = nn.Parameter(torch.randn(1, 5, DIM))
        self.frame_blocks = nn.ModuleList(Block() for _ in range(depth))
        self.global_blocks = nn.ModuleList(Block() for _ in range(depth))

    def forward(self, images):
        tokens, B, S = embed_tokens(images, self.patch_embed, self.special)
        _, P, C = tokens.shape
        frame_idx = global_idx = 0
        output_list = []
        for _ in range(self.aa_block_num):
            for kind in self.aa_order:
                if kind == "frame":
                    tokens, frame_idx, frame_inter = self._process_frame_attention(tokens, B, S, P, C, frame_idx)
                else:
                    tokens, global_idx, global_inter = self._process_global_attention(tokens, B, S, P, C, global_idx)
            for i in range(len(frame_inter)):
                output_list.append(torch.cat([frame_inter[i], global_inter[i]], dim=-1))
        return output_list, self.patch_start_idx

    def _process_frame_attention(self, tokens, B, S, P, C, idx, pos=None):
        return self._run_blocks(self.frame_blocks, tokens.reshape(B * S, P, C), (B, S, P, C), idx, pos)

    def _process_global_attention(self, tokens, B, S, P, C, idx, pos=None):
        return self._run_blocks(self.global_blocks, tokens.reshape(B, S * P, C), (B, S, P, C), idx, pos)

    def _run_blocks(self, blocks, tokens, shape, idx, pos):
        """One step: ``aa_block_size`` blocks from ``idx``, each one's output an intermediate of ``shape``."""
        out = []
        for _ in range(self.aa_block_size):
            tokens = blocks[idx](tokens, pos=pos)
            idx += 1
            out.append(tokens.view(shape))
        return tokens, idx, out


class DPTLike(nn.Module):
    """Reads ``intermediate_layer_idx`` (patch tokens only), over chunks of frames like VGGT's DPT head."""

    def __init__(self, intermediate_layer_idx=(4, 11, 17, 23), frames_chunk_size: int = 2) -> None:
        super().__init__()
        self.intermediate_layer_idx = list(intermediate_layer_idx)
        self.frames_chunk_size = frames_chunk_size
        self.norm = nn.LayerNorm(2 * DIM)
        self.projects = nn.ModuleList(nn.Linear(2 * DIM, 3) for _ in self.intermediate_layer_idx)

    def forward(self, tokens_list, patch_start_idx):
        S = tokens_list[self.intermediate_layer_idx[0]].shape[1]
        chunks = []
        for f0 in range(0, S, self.frames_chunk_size):
            out = 0
            for proj, i in zip(self.projects, self.intermediate_layer_idx, strict=True):
                out = out + proj(self.norm(tokens_list[i][:, f0 : f0 + self.frames_chunk_size, patch_start_idx:]))
            chunks.append(out)
        return torch.cat(chunks, dim=1)


class CameraLike(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.norm, self.fc = nn.LayerNorm(2 * DIM), nn.Linear(2 * DIM, 9)

    def forward(self, tokens_list):
        return self.fc(self.norm(tokens_list[-1][:, :, 0]))


class TrackLike(nn.Module):
    def __init__(self, intermediate_layer_idx=(4, 11, 17, 23)) -> None:
        super().__init__()
        self.feature_extractor = DPTLike(intermediate_layer_idx)

    def forward(self, tokens_list, patch_start_idx, query_points):
        feats = self.feature_extractor(tokens_list, patch_start_idx)  # (B, S, N, 3)
        return feats.mean(2, keepdim=True) * query_points.sum(-1, keepdim=True)[:, None]


class VGGTLike(nn.Module):
    def __init__(self, depth=24, aa_block_size=1, depth_idx=(4, 11, 17, 23), point_idx=(4, 11, 17, 23), track=True):
        super().__init__()
        self.aggregator = Aggregator(depth, aa_block_size)
        self.camera_head = CameraLike()
        self.depth_head = DPTLike(depth_idx) if depth_idx is not None else None
        self.point_head = DPTLike(point_idx) if point_idx is not None else None
        self.track_head = TrackLike() if track else None

    def forward(self, images, query_points=None):
        if images.dim() == 4:
            images = images[None]
        tokens_list, start = self.aggregator(images)
        out = {"pose_enc": self.camera_head(tokens_list)}
        if self.depth_head is not None:
            out["depth"] = self.depth_head(tokens_list, start)
        if self.point_head is not None:
            out["world_points"] = self.point_head(tokens_list, start)
        if self.track_head is not None and query_points is not None:
            out["track"] = self.track_head(tokens_list, start, query_points)
        return out


class OmegaAggregator(nn.Module):
    """VGGT-Omega's shape: ``None`` in the output list for layers outside ``cached_layer_indices``."""

    def __init__(self, cached=(4, 11, 17, 23)) -> None:
        super().__init__()
        self.patch_size, self.patch_token_start, self.depth = 16, 17, 24
        self.patch_embed = nn.Conv2d(3, DIM, 16, 16)
        self.special = nn.Parameter(torch.randn(1, 17, DIM))
        self.frame_blocks = nn.ModuleList(Block() for _ in range(24))
        self.inter_frame_blocks = nn.ModuleList(Block() for _ in range(24))
        self.inter_frame_attention_types = ["global"] * 24
        self.cached_layer_indices = set(cached)

    def forward(self, images):
        tokens, B, S = embed_tokens(images, self.patch_embed, self.special)
        _, P, C = tokens.shape
        outputs = []
        for i in range(self.depth):
            tokens = self.frame_blocks[i](tokens.view(B * S, P, C))
            frame = tokens.view(B, S, P, C)
            tokens = self.inter_frame_blocks[i](tokens.view(B, S * P, C)).view(B, S, P, C)
            outputs.append(torch.cat([frame, tokens], dim=-1) if i in self.cached_layer_indices else None)
        return outputs, self.patch_token_start


class OmegaLike(nn.Module):
    def __init__(self, cached=(4, 11, 17, 23)) -> None:
        super().__init__()
        self.aggregator = OmegaAggregator(cached)
        self.camera_head = CameraLike()
        self.dense_head = DPTLike()

    def forward(self, images):
        tokens_list, start = self.aggregator(images)
        return {"pose_enc": self.camera_head(tokens_list), "depth": self.dense_head(tokens_list, start)}


def _video(B, S, H=HEIGHT, W=WIDTH, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(B, S, 3, H, W, generator=gen)


def _overrides(agg: nn.Module) -> list[str]:
    return [
        n for n in ("_process_frame_attention", "_process_global_attention", "_spark3r_kept_layers") if n in vars(agg)
    ]


def _stored_bytes(model: nn.Module, run) -> tuple[int, list[int]]:
    """Bytes of the layer outputs the aggregator returns during ``run()``, and the widths of its entries."""
    seen = []
    hook = model.aggregator.register_forward_hook(lambda m, a, out: seen.append(out[0]))
    try:
        run()
    finally:
        hook.remove()
    layers = seen[-1]
    stored = [t for t in layers if t is not None]
    return sum(t.untyped_storage().nbytes() for t in stored), [-1 if t is None else t.shape[-1] for t in layers]


# ----------------------------------------------------------------------------- VGGT: exactness
@pytest.mark.parametrize(
    ("B", "S", "kw", "kept"),
    [
        (1, 3, {}, (4, 11, 17, 23)),
        (1, 1, {}, (4, 11, 17, 23)),  # one frame
        (2, 5, {}, (4, 11, 17, 23)),  # B > 1, head chunks with a short last chunk
        (1, 4, {"aa_block_size": 2}, (4, 11, 17, 23)),  # two blocks per step: two intermediates per call
        (1, 3, {"depth_idx": (-1, 2, -20, 9), "point_idx": None, "track": False}, (2, 4, 9, 23)),  # negative
        (1, 3, {"depth_idx": None, "point_idx": None, "track": False}, (23,)),  # camera head only
    ],
)
def test_outputs_are_bit_identical(B, S, kw, kept):
    torch.manual_seed(0)
    model = VGGTLike(**kw).eval()
    images = _video(B, S)
    query = torch.rand(B, 4, 2)
    with torch.no_grad():
        want = model(images, query_points=query)
        with vggt.low_memory(model) as handle:
            got = model(images, query_points=query)
    assert_identical(got, want, f"B={B} S={S} {kw}")
    assert handle.kept_layers == kept
    assert handle.dropped_layers == tuple(i for i in range(24) if i not in kept)
    assert handle.calls == 1 and not handle.active and _overrides(model.aggregator) == []


def test_unbatched_input_training_mode_and_gradients_are_identical():
    torch.manual_seed(1)
    model = VGGTLike(track=False).train()
    images = _video(1, 3)[0]  # (S, 3, H, W)
    want = model(images)
    want_grads = torch.autograd.grad(sum(v.sum() for v in want.values()), list(model.parameters()), allow_unused=True)
    with vggt.low_memory(model):
        got = model(images)
        got_grads = torch.autograd.grad(sum(v.sum() for v in got.values()), list(model.parameters()), allow_unused=True)
    assert_identical(got, want, "train mode")
    assert_identical(got_grads, want_grads, "gradients")


def test_composes_with_accelerate_either_order():
    torch.manual_seed(2)
    model = VGGTLike(track=False).eval()
    images = _video(1, 6)
    with torch.no_grad():
        with sk.accelerate(model, preset="vggt", r_q=2, r_kv=2, multiplier=1) as handle:
            want = model(images)
            with vggt.low_memory(model) as low:
                got = model(images)
        assert handle.stats.total_asym == 2 * 24
        with vggt.low_memory(model), sk.accelerate(model, preset="vggt", r_q=2, r_kv=2, multiplier=1) as second:
            again = model(images)
        assert second.stats.total_asym == 24
        dense = model(images)
    assert_identical(got, want, "accelerated + low_memory")
    assert_identical(again, want, "low_memory then accelerate")
    assert low.calls == 1 and not torch.equal(dense["depth"], want["depth"])  # the reduction did run


# ----------------------------------------------------------------------------- VGGT: memory
def test_only_the_read_layers_are_stored():
    torch.manual_seed(3)
    model = VGGTLike().eval()
    images = _video(1, 4)
    B, S, P = 1, 4, 5 + (HEIGHT // 14) * (WIDTH // 14)
    layer = B * S * P * 2 * DIM * 4  # one fp32 (B, S, P, 2C) layer output
    with torch.no_grad():
        full, full_widths = _stored_bytes(model, lambda: model(images))
        with vggt.low_memory(model):
            low, low_widths = _stored_bytes(model, lambda: model(images))
    assert full == 24 * layer and low == 4 * layer
    assert full_widths == [2 * DIM] * 24
    assert low_widths == [2 * DIM if i in (4, 11, 17, 23) else 0 for i in range(24)]


def test_peak_tensor_memory_drops_by_the_dropped_layers():
    torch.manual_seed(4)
    model = VGGTLike(track=False).eval()
    frames = 8
    images = _video(1, frames)
    P = 5 + (HEIGHT // 14) * (WIDTH // 14)
    layer = frames * P * 2 * DIM * 4
    trackers = tensor_peaks(model, images, vggt.low_memory)
    peaks = {option: tracker.peak for option, tracker in trackers.items()}
    agg_peaks = {option: tracker.by_module["aggregator"] for option, tracker in trackers.items()}
    # At the end of the aggregator the default stores 24 layers, the opt-in 4: 20 layers fewer at its peak.
    assert agg_peaks["default"] - agg_peaks["low"] >= 19 * layer, (agg_peaks, layer)
    assert peaks["default"] - peaks["low"] >= 19 * layer, (peaks, layer)


def test_aggregator_alone_returns_empty_tensors_for_dropped_layers():
    torch.manual_seed(5)
    model = VGGTLike().eval()
    images = _video(2, 3)
    with torch.no_grad():
        want, start = model.aggregator(images)
        with vggt.low_memory(model, keep=[0, -2]) as handle:
            got, got_start = model.aggregator(images)
    assert handle.kept_layers == (0, 4, 11, 17, 22, 23) and got_start == start
    for i, (g, w) in enumerate(zip(got, want, strict=True)):
        if i in handle.kept_layers:
            assert torch.equal(g, w), i
        else:
            assert g.shape == (*w.shape[:-1], 0) and g.untyped_storage().nbytes() == 0, i


def test_a_head_reading_a_dropped_layer_fails_loudly():
    torch.manual_seed(6)
    model = VGGTLike(track=False).eval()
    images = _video(1, 2)
    with vggt.low_memory(model), torch.no_grad():
        model.depth_head.intermediate_layer_idx[0] = 5  # changed after the handle read the heads
        with pytest.raises(RuntimeError):
            model(images)


def test_errors_and_removal():
    model = VGGTLike().eval()
    with pytest.raises(ValueError, match="holds no vggt aggregator"):
        vggt.low_memory(nn.Linear(2, 2))
    with pytest.raises(TypeError, match="model must be a torch.nn.Module"):
        vggt.low_memory("model")
    with pytest.raises(ValueError, match="keep holds layer 24, outside the aggregator's 24 layers"):
        vggt.low_memory(model, keep=[24])
    with pytest.raises(TypeError, match="keep must hold ints"):
        vggt.low_memory(model, keep=[1.0])
    with pytest.raises(TypeError, match="keep must be an iterable"):
        vggt.low_memory(model, keep=3)
    model.depth_head.intermediate_layer_idx = [4, 30]
    with pytest.raises(ValueError, match="depth_head.intermediate_layer_idx holds layer 30"):
        vggt.low_memory(model)
    model.depth_head.intermediate_layer_idx = [4, 11, 17, 23]
    with vggt.low_memory(model) as handle, pytest.raises(ValueError, match="applied twice"):
        vggt.low_memory(model)
    assert "kept layers [4, 11, 17, 23] of 24" in repr(handle)
    assert _overrides(model.aggregator) == []
    handle.remove()  # idempotent
    with pytest.raises(ValueError, match="family must be one of"):
        keep_layers.keep_read_layers(model, "pi3")


def test_another_aggregator_output_is_refused():
    class Different(Aggregator):
        def forward(self, images):  # returns the layers as a tuple: not the structure low_memory relies on
            layers, start = super().forward(images)
            return tuple(layers), start

    model = VGGTLike(track=False).eval()
    model.aggregator = Different()
    with vggt.low_memory(model), torch.no_grad(), pytest.raises(ValueError, match="a different implementation"):
        model(_video(1, 2))


def test_found_inside_a_wrapper():
    class Wrapper(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = VGGTLike(depth_idx=(1, 2, 3, 4), point_idx=None, track=False)

        def forward(self, images):
            return self.net(images)

    torch.manual_seed(7)
    model = Wrapper().eval()
    images = _video(1, 2)
    with torch.no_grad():
        want = model(images)
        with vggt.low_memory(model) as handle:
            got = model(images)
    assert handle.network is model.net and handle.kept_layers == (1, 2, 3, 4, 23)
    assert_identical(got, want, "wrapper")


# ----------------------------------------------------------------------------- VGGT-Omega
@pytest.mark.parametrize(("cached", "kept"), [((4, 11, 17, 23), (4, 11, 17, 23)), (tuple(range(24)), (4, 11, 17, 23))])
def test_omega_narrows_its_cache_to_the_read_layers(cached, kept):
    torch.manual_seed(8)
    model = OmegaLike(cached).eval()
    images = _video(1, 3, 32, 48)
    with torch.no_grad():
        want = model(images)
        full, _ = _stored_bytes(model, lambda: model(images))
        with vggt_omega.low_memory(model) as handle:
            got = model(images)
            low, widths = _stored_bytes(model, lambda: model(images))
            with pytest.raises(ValueError, match="applied twice"):
                vggt_omega.low_memory(model)
    assert_identical(got, want, f"omega cached={cached}")
    assert handle.kept_layers == kept and handle.calls == 2
    assert widths == [2 * DIM if i in kept else -1 for i in range(24)]
    assert low == full * len(kept) // len(cached)
    assert model.aggregator.cached_layer_indices == set(cached) and _overrides(model.aggregator) == []
    with pytest.raises(ValueError, match="holds no vggt_omega aggregator"):
        vggt_omega.low_memory(VGGTLike())


# ----------------------------------------------------------------------------- bench-model plumbing
def _fake_spec(monkeypatch, name: str, builder) -> None:
    import dataclasses

    monkeypatch.setitem(model_bench.MODELS, name, dataclasses.replace(model_bench.MODELS[name], builder=builder))


def test_bench_model_memory_low_runs_vggt_rows(tmp_path, monkeypatch):
    def build(device):
        torch.manual_seed(0)
        return VGGTLike(track=False).to(device)

    _fake_spec(monkeypatch, "vggt", build)
    out = tmp_path / "bm"
    argv = ["bench-model", "--model", "vggt", "--size", "42x28", "--frames", "3", "--repeats", "1", "--device", "cpu"]
    argv += ["--memory", "default", "low", "--r-q", "2", "--r-kv", "2", "--no-progress", "--out", str(out)]
    assert main(argv) == 0
    rows = list(csv.DictReader((out / "model_vggt.csv").open()))
    assert [(r["mode"], r["memory"], r["status"]) for r in rows] == [
        ("dense", "low", "ok"),
        ("spark3r", "default", "ok"),
        ("spark3r", "low", "ok"),
    ]
    assert all(r["finite"] == "True" for r in rows)
    assert [float(r["asym_calls"]) for r in rows[1:]] == [24, 24]


@pytest.mark.parametrize(
    ("name", "memory", "message"),
    [
        ("pi3", "low", "pi3 keeps no per-layer outputs"),
        ("vggt", "offload", "implemented for Depth-Anything-3 only"),
        ("vggt-omega", "offload", "implemented for Depth-Anything-3 only"),
    ],
)
def test_bench_model_refuses_memory_options_a_family_lacks(name, memory, message, monkeypatch, capsys):
    def build(device):
        raise AssertionError("refused before the model is built")

    _fake_spec(monkeypatch, name, build)
    assert main(["bench-model", "--model", name, "--memory", memory, "--frames", "2", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"--memory {memory} is not available for {name}" in err and message in err


# ----------------------------------------------------------------------------- the builder's device move
def test_import_builder_moves_legacy_constructor_buffers_to_the_device(monkeypatch):
    class LegacyBuffers(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.fc = nn.Linear(3, 3)
            # Legacy constructors ignore the torch.device context (VGGT's _resnet_mean is made like this).
            self.register_buffer("mean", torch.FloatTensor([0.485, 0.456, 0.406]).view(1, 3), persistent=False)
            self.register_buffer("scale", torch.ones(3))

    with torch.device("meta"):
        assert LegacyBuffers().mean.device.type == "cpu"  # what the builder has to correct
    fake = types.ModuleType("fake_legacy_models")
    fake.LegacyBuffers = LegacyBuffers
    monkeypatch.setitem(sys.modules, "fake_legacy_models", fake)
    build = model_bench._import_builder("fake_legacy_models", "LegacyBuffers", "install it")
    model = build(torch.device("meta"))
    tensors = dict(model.named_parameters()) | dict(model.named_buffers())
    assert sorted(tensors) == ["fc.bias", "fc.weight", "mean", "scale"]
    assert {name: t.device.type for name, t in tensors.items()} == dict.fromkeys(tensors, "meta")
    missing = model_bench._import_builder("fake_legacy_models", "NoSuchClass", "install it")
    with pytest.raises(model_bench.ModelUnavailableError, match="cannot import fake_legacy_models.NoSuchClass"):
        missing(torch.device("meta"))


# ----------------------------------------------------------------------------- the real models, where installed
@pytest.fixture
def hub_stub(monkeypatch):
    from helpers import stub_huggingface_hub

    stub_huggingface_hub(monkeypatch)


def _real_vggt(monkeypatch, embed_dim=64, **agg_kw):
    pytest.importorskip("einops")
    vggt_model = pytest.importorskip("vggt.models.vggt", reason="VGGT is not installed (clone on PYTHONPATH)")
    from vggt.models.aggregator import Aggregator as RealAggregator

    # Tiny: a conv patch embed (the DINOv2 one is 300 M parameters), width 64, the real 24-layer loop.
    small = functools.partial(RealAggregator, patch_embed="conv", num_heads=4, **agg_kw)
    monkeypatch.setattr(vggt_model, "Aggregator", small)
    torch.manual_seed(0)
    return vggt_model.VGGT(img_size=140, embed_dim=embed_dim).eval()


@pytest.mark.filterwarnings("ignore::FutureWarning")
@pytest.mark.parametrize("agg_kw", [{}, {"aa_block_size": 2}])
def test_real_vggt_outputs_are_bit_identical(hub_stub, monkeypatch, agg_kw):
    model = _real_vggt(monkeypatch, **agg_kw)
    images = _video(1, 3, 140, 154)  # the track head's 7-level correlation pyramid needs >= 128 pixels
    query = torch.rand(1, 5, 2) * 120
    with torch.no_grad():
        want = model(images, query_points=query)
        full, _ = _stored_bytes(model, lambda: model(images))
        with vggt.low_memory(model) as handle:
            got = model(images, query_points=query)
            low, _ = _stored_bytes(model, lambda: model(images))
            lean = handle.lean_mlps
    assert_identical(got, want, f"real VGGT {agg_kw}")
    assert torch.isfinite(got["depth"]).all() and torch.isfinite(got["track"]).all()
    assert handle.kept_layers == (4, 11, 17, 23) and low * 6 == full
    assert lean == 2 * 24  # every frame and global block's DINOv2 Mlp
    # bf16 autocast, accelerated: the opt-in composes and changes nothing either.
    bf16 = torch.autocast("cpu", dtype=torch.bfloat16)
    with torch.no_grad(), bf16, sk.accelerate(model, preset="vggt", r_q=2, r_kv=2) as acc:
        want = model(images)
        with vggt.low_memory(model):
            got = model(images)
    assert acc.stats.total_asym == 2 * 24
    assert_identical(got, want, "real VGGT, bf16 autocast, accelerated")


@pytest.mark.filterwarnings("ignore::FutureWarning")
def test_real_vggt_fused_prologue_equals_the_models_own(hub_stub, monkeypatch, device):
    """The fused q/k prologue (opt-in for VGGT) in every global layer of a real VGGT, with the reduced layers'
    K/V projected for the kept frames only and proj on the merged rows: the outputs of the model's own
    prologue, to fp32 rounding (under the interpreter on the CPU, the kernels on a GPU)."""
    from helpers import MODEL_FP32_TOL

    from spark3r_kernels.triton._interpreter import interpreting

    if device.type == "cpu" and not interpreting():
        pytest.skip("the fused prologue runs CUDA tensors, or CPU ones under TRITON_INTERPRET=1")
    model = _real_vggt(monkeypatch, embed_dim=128).to(device)  # 4 heads of 32 channels
    images = _video(1, 3, 140, 154).to(device)
    outs, stats = {}, {}
    with torch.no_grad():
        for mode in (False, True, "all"):
            with sk.accelerate(model, preset="vggt", r_q=2, r_kv=2, fused_prologue=mode) as handle:
                outs[mode] = model(images)
                stats[mode] = handle.stats
    assert stats[False].prologue.total_fused == 0
    for mode in (True, "all"):
        fused = stats[mode].prologue
        assert stats[mode].total_asym == stats[False].total_asym == 24
        assert dict(fused.fused) == dict.fromkeys(range(24), 1) and not fused.fallbacks
        assert sum(fused.reduced.values()) > 0  # the reduced layers ran reduced in the module
        # "all": the 24 frame-attention layers too (VGGT's frame blocks carry the same q/k norm and RoPE)
        assert dict(fused.frame_fused) == (dict.fromkeys(range(24), 1) if mode == "all" else {})
        for key in ("depth", "depth_conf", "world_points", "pose_enc"):
            torch.testing.assert_close(
                outs[mode][key], outs[False][key], **MODEL_FP32_TOL, msg=lambda m, k=key, f=mode: f"{f} {k}: {m}"
            )


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_real_vggt_omega_outputs_are_bit_identical(monkeypatch):
    omega = pytest.importorskip("vggt_omega.models.vggt_omega", reason="VGGT-Omega is not installed")
    from vggt_omega.models.aggregator import Aggregator as RealAggregator

    monkeypatch.setattr(omega, "Aggregator", functools.partial(RealAggregator, cached_layer_indices=tuple(range(24))))
    from vggt_omega.models.layers.vision_transformer import init_weights_vit

    torch.manual_seed(0)
    model = omega.VGGTOmega(embed_dim=64).eval()
    model.apply(init_weights_vit)  # its own ViT initialisation: without it the outputs are NaN
    images = _video(1, 2, 32, 48)
    with torch.no_grad():
        want = model(images)
        with vggt_omega.low_memory(model) as handle:
            got = model(images)
            _, widths = _stored_bytes(model, lambda: model(images))
    assert handle.kept_layers == (4, 11, 17, 23)
    assert [i for i, w in enumerate(widths) if w != -1] == [4, 11, 17, 23]
    assert_identical(got, want, "real VGGT-Omega (every layer cached by its config)")
    assert torch.isfinite(got["depth"]).all()


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.filterwarnings("ignore::FutureWarning")
def test_real_vggt_on_cuda_bit_identical_and_lower_peak(hub_stub):
    # The full-size VGGT (random weights) at 518 x 392, bf16 autocast, accelerated: equal outputs, lower peak.
    pytest.importorskip("vggt.models.vggt", reason="VGGT is not installed (clone on PYTHONPATH)")
    model = model_bench.build_model("vggt", "cuda")
    frames = 16
    images = model_bench.synthetic_video(frames, 392, 518, device="cuda")
    with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16), sk.accelerate(model, preset="vggt"):
        outs, peaks = cuda_peaks(model, images, vggt.low_memory)
    assert_identical(outs["low"], outs["default"], "cuda")
    layer = frames * (5 + 37 * 28) * 2 * 1024 * 4
    assert peaks["default"] - peaks["low"] >= 18 * layer, (peaks, layer)


@pytest.mark.parametrize("autocast", [False, True])
def test_block_mlps_of_dinov2s_code_run_lean_and_stay_bit_identical(autocast):
    """VGGT's blocks hold DINOv2's Mlp (the same forward as DA3's copy, used here): low_memory runs it with
    GELU in place while no gradient flows, and takes that off again with the handle."""
    mlp_cls = pytest.importorskip("depth_anything_3.model.dinov2.layers.mlp").Mlp
    torch.manual_seed(0)
    model = VGGTLike().eval()
    for block in [*model.aggregator.frame_blocks, *model.aggregator.global_blocks]:
        block.mlp = mlp_cls(DIM, 4 * DIM)
    images = _video(2, 3)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        want = model(images)
        with vggt.low_memory(model) as handle:
            got = model(images)
            assert handle.lean_mlps == 48
    assert_identical(got, want, f"lean MLPs, autocast={autocast}")
    assert not any("forward" in vars(b.mlp) for b in model.aggregator.frame_blocks)
