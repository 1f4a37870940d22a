"""The layer-sensitivity probe on a real Depth-Anything-3 network (DA3-Small: 4 global layers, CPU-sized).

6 frames with base r_kv = 2 (frames 0, 2, 4 kept) and probe r_kv = 6 (frame 0 only) stand in for the paper's
32 -> 256, which would need hundreds of frames.
"""

from __future__ import annotations

import csv

import pytest
import torch
from helpers import build_da3_small

import spark3r_kernels as sk
from spark3r_kernels.integrations import current_context, find_layout
from spark3r_kernels.probe import ProbeResult, probe_layer_sensitivity, write_probe

pytest.importorskip("depth_anything_3", reason="install with .ci/install_models.sh")


@pytest.fixture(scope="module")
def model() -> torch.nn.Module:
    return build_da3_small()


@pytest.fixture(scope="module")
def images() -> torch.Tensor:
    gen = torch.Generator().manual_seed(2)
    base = torch.rand(1, 1, 3, 42, 42, generator=gen)
    drift = torch.rand(1, 1, 3, 42, 42, generator=gen)
    t = torch.linspace(0, 1, 6).view(1, 6, 1, 1, 1)
    return (base * (1 - 0.3 * t) + 0.3 * t * drift).clamp(0, 1)


def _run(images):
    def run(model):
        with torch.no_grad():
            return model(images)["depth"]

    return run


def _rel_error(out, ref):
    return ((out - ref).norm() / ref.norm()).item()


def test_probe_sweeps_every_global_layer_and_writes_its_files(model, images, tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("probe")
    seen: dict[int, list[int]] = {}

    def record(module, args, output):
        # Registered before the probe's own hooks, so it runs while the layer's context is still set.
        ctx = current_context()
        if ctx is None:  # the unaccelerated reference run
            return
        s = ctx.handle.settings
        seen.setdefault(ctx.handle.settings.preset.name, []).append(sk.layer_r_kv(s.preset, ctx.layer, s.r_kv))

    hooks = [m.register_forward_hook(record) for m in find_layout(model).attention.values()]
    try:
        result = probe_layer_sensitivity(
            model, _run(images), _rel_error, base_r_kv=2, probe_r_kv=6, threshold=1.05, out=tmp_path
        )
    finally:
        for h in hooks:
            h.remove()
    # The base run holds every layer at 2; run t raises layer t alone to 6.
    assert seen["probe-base"] == [2, 2, 2, 2]
    for t in range(4):
        assert seen[f"probe-{t}"] == [6 if i == t else 2 for i in range(4)]

    assert result.family == "da3" and sorted(result.errors) == [0, 1, 2, 3]
    assert result.base_error > 0 and all(e > 0 for e in result.errors.values())
    for layer, ratio in result.ratios.items():
        assert ratio == pytest.approx(result.errors[layer] / result.base_error)
    assert result.high == tuple(layer for layer in range(4) if result.ratios[layer] > 1.05)
    preset = result.preset
    assert (preset.num_layers, preset.high, preset.multiplier) == (4, frozenset(result.high), 3)

    with (tmp_path / "sensitivity.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["layer"] for r in rows] == ["base", "0", "1", "2", "3"]
    for r in rows[1:]:
        assert float(r["degradation_ratio"]) == pytest.approx(result.ratios[int(r["layer"])], rel=1e-4)
        assert int(r["high_sensitivity"]) == (int(r["layer"]) in result.high)
    assert (tmp_path / "sensitivity.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    code = (tmp_path / "preset.txt").read_text().splitlines()[-1]
    parsed = eval(code, {"sk": sk})
    assert (parsed.num_layers, parsed.high, parsed.skip, parsed.multiplier) == (4, preset.high, preset.skip, 3)

    # The ready preset plugs straight into accelerate.
    with sk.accelerate(model, preset=preset, adapter="da3", r_q=1, r_kv=2) as handle:
        _run(images)(model)
    assert handle.stats.total_asym == 4


def test_probe_argument_errors(model, images):
    with pytest.raises(ValueError, match="multiple of base_r_kv"):
        probe_layer_sensitivity(model, _run(images), _rel_error, base_r_kv=4, probe_r_kv=6)
    with pytest.raises(ValueError, match="not global layers"):
        probe_layer_sensitivity(model, _run(images), _rel_error, base_r_kv=2, probe_r_kv=4, layers=[7])
    with pytest.raises(RuntimeError, match="never reached"):
        probe_layer_sensitivity(model, lambda m: torch.zeros(1), lambda o, r: 0.0, base_r_kv=2, probe_r_kv=4)


def test_write_probe_without_matplotlib_keeps_csv_and_preset(tmp_path, no_matplotlib):
    result = ProbeResult(
        family="da3", num_layers=4, skipped=(), base_r_kv=2, probe_r_kv=6, base_error=0.5,
        errors={0: 0.5, 1: 0.6, 2: 0.51, 3: 0.9}, threshold=1.05, multiplier=3, paths={},
    )  # fmt: skip
    with pytest.warns(UserWarning, match="pip install matplotlib"):
        paths = write_probe(result, tmp_path)
    assert sorted(paths) == ["csv", "preset"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["preset.txt", "sensitivity.csv"]
    assert result.high == (1, 3)
    assert "high=(1, 3)" in (tmp_path / "preset.txt").read_text()
