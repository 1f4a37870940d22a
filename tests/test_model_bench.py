"""bench-model on a CPU: DA3-Small at a tiny size, a few frame counts, reduction forced by overrides."""

from __future__ import annotations

import csv
import functools
import importlib.util
import os
import runpy
import sys
from pathlib import Path

import pytest
import torch

from spark3r_kernels import model_bench
from spark3r_kernels.__main__ import main

pytest.importorskip("depth_anything_3", reason="install with .ci/install_models.sh")

# --no-expandable-segments: the in-process runs leave this process's CUDA allocator settings alone
TINY = ["--model", "da3-small", "--size", "56x42", "--repeats", "1", "--r-q", "2", "--r-kv", "2", "--no-progress",
        "--no-expandable-segments"]  # fmt: skip


ROOT = Path(__file__).resolve().parents[1]
# model_bench.Row's leading fields (model, card, torch version, dtype, width, height, frames, tokens per frame)
ROW = ("da3-small", "CPU", "2", "float32", 56, 42, 2, 13)


def _rows(out) -> list[dict]:
    return list(csv.DictReader((out / "model_da3-small.csv").open()))


def _frames_and_modes(rows) -> list[tuple[str, str]]:
    return [(r["frames"], r["mode"]) for r in rows]


def test_bench_model_writes_csv_and_png_with_sane_numbers(tmp_path, capsys):
    out = tmp_path / "bm"
    assert main(["bench-model", *TINY, "--device", "cpu", "--frames", "2", "4", "--out", str(out)]) == 0
    rows = _rows(out)
    assert _frames_and_modes(rows) == [("2", "dense"), ("2", "spark3r"), ("4", "dense"), ("4", "spark3r")]
    for r in rows:
        assert r["status"] == "ok" and r["finite"] == "True", r
        assert float(r["total_s"]) > 0 and float(r["first_call_s"]) > 0
        assert 0 < float(r["global_attn_s"]) < float(r["total_s"])
        assert 0 < float(r["attn_core_s"]) < float(r["global_attn_s"])  # between DA3's qkv and proj
        assert abs(float(r["global_attn_s"]) + float(r["rest_s"]) - float(r["total_s"])) < 1e-3 * float(r["total_s"])
        assert (r["width"], r["height"], r["tokens_per_frame"]) == ("56", "42", "13")
        assert r["card"].startswith("CPU")
        # One-time costs of the first call: CPU has no pinned memory or cudaMalloc to count (empty), the
        # interpreter compiles nothing, and a warm call builds no merge layout.
        assert r["first_pinned_s"] == r["first_mallocs"] == r["steady_mallocs"] == ""
        assert r["first_compiles"] == r["steady_compiles"] == "0" and int(r["first_layouts"]) >= 0
    fast = [r for r in rows if r["mode"] == "spark3r"]
    assert all(float(r["asym_calls"]) == 4 and r["fallbacks"] == "0" for r in fast)  # 4 global layers
    assert all(float(r["speedup"]) > 0 and (r["r_q"], r["r_kv"]) == ("2", "2") for r in fast)
    assert fast[0]["cold"] == "True" and fast[1]["cold"] == "False"
    assert "da3 schedule scaled to 4 layers" in fast[0]["note"]
    assert (out / "model_da3-small.png").stat().st_size > 1000
    text = capsys.readouterr().out
    assert "CPU timings are noisy" in text and "paper (Spark3R" in text
    assert text.count("first call ") >= 4 and "Triton compiles 0 (0.00 s), merge layouts" in text


@pytest.mark.parametrize(
    ("user_setting", "flag", "expected"),
    [
        (None, True, "expandable_segments:True"),  # unset: long videos get expandable segments
        ("garbage_collection_threshold:0.8", True, "garbage_collection_threshold:0.8"),  # the user's setting stands
        (None, False, None),  # --no-expandable-segments: PyTorch's default
    ],
    ids=["unset", "user-set", "switched-off"],
)
def test_bench_model_asks_for_expandable_segments_unless_configured(monkeypatch, user_setting, flag, expected):
    if user_setting is None:
        monkeypatch.delenv(model_bench._ALLOC_CONF, raising=False)
    else:
        monkeypatch.setenv(model_bench._ALLOC_CONF, user_setting)
    # On a process whose CUDA is not initialized only the variable changes (read at the first allocation).
    monkeypatch.setattr(torch.cuda, "is_initialized", lambda: False)
    assert model_bench._prefer_expandable_segments(flag) == expected
    assert os.environ.get(model_bench._ALLOC_CONF) == expected


def test_cost_probe_counts_compiles_and_layouts_and_restores_the_hooks():
    from triton import knobs

    from spark3r_kernels import plan
    from spark3r_kernels.plan import merge_layout

    layout_builders = (plan._layout_host, plan._layout_on_device)
    seen = []
    knobs.runtime.jit_post_compile_hook = lambda **kw: seen.append(kw["key"])  # someone else's hook
    try:
        probe = model_bench._CostProbe(torch.device("cpu"))
        before = probe.read()
        key = object()
        assert knobs.runtime.jit_cache_hook(key=key) is None  # never skips the compile
        knobs.runtime.jit_post_compile_hook(key=key)
        merge_layout(num_frames=97, tokens_per_frame=13, patch_hw=(3, 4), num_special=1, r_q=2)  # a new layout
        merge_layout(num_frames=97, tokens_per_frame=13, patch_hw=(3, 4), num_special=1, r_q=2)  # cached
        delta = probe.delta(before, probe.read())
        assert (delta["compiles"], delta["layouts"]) == (1, 1) and delta["compile_s"] >= 0
        assert delta["layout_s"] > 0  # the one build timed, the cached call not
        assert delta["pinned_s"] is None and delta["pinned_hidden_s"] == 0.0  # no CUDA, no pool
        assert seen == [key]  # the earlier hook still ran
        probe.remove()
        assert knobs.runtime.jit_cache_hook is None and knobs.runtime.jit_post_compile_hook is not None
        assert plan._layout_on_device is layout_builders[1] and plan._layout_host is layout_builders[0]
        row = model_bench.Row("m", "c", "t", "d", 1, 1, 1, 1, "spark3r", total_s=1.0, first_call_s=3.5)
        row.first_compiles, row.first_compile_s, row.first_layouts, row.steady_compiles = 2, 1.25, 1, 0
        assert model_bench.cost_line(row) == (
            "first call +2.50 s: Triton compiles 2 (1.25 s), merge layouts 1, not attributed +1.25 s | "
            "steady: compiles 0"
        )
    finally:
        knobs.runtime.jit_post_compile_hook = None


def test_dense_oom_becomes_a_row_and_an_estimate(tmp_path, monkeypatch, capsys):
    real_forward = model_bench._forward
    message = (
        "CUDA out of memory. Tried to allocate 37.50 GiB. GPU 0 has a total capacity of 79.19 GiB of which "
        "12.31 GiB is free. Of the allocated memory 61.02 GiB is allocated by PyTorch, and 1.2 GiB is reserved"
    )

    def forward(model, images, st):
        if torch.nn.functional.scaled_dot_product_attention is torch._C._nn.scaled_dot_product_attention:
            raise torch.OutOfMemoryError(message)  # dense: SDPA is not switched
        return real_forward(model, images, st)

    monkeypatch.setattr(model_bench, "_forward", forward)
    out = tmp_path / "oom"
    assert main(["bench-model", *TINY, "--frames", "3", "--out", str(out)]) == 0
    rows = _rows(out)
    assert [(r["mode"], r["status"]) for r in rows] == [("dense", "OOM"), ("spark3r", "ok"), ("dense", "estimate")]
    oom, fast, est = rows
    assert "tried to allocate 37.50 GiB" in oom["note"] and "of 79.19 GiB" in oom["note"]
    assert oom["total_s"] == ""
    assert "one dense global-attention layer" in est["note"] and "dense ran out of memory" in est["note"]
    assert float(est["global_attn_s"]) > 0 and float(est["rest_s"]) == pytest.approx(float(fast["rest_s"]), rel=1e-3)
    assert float(fast["speedup"]) == pytest.approx(float(est["total_s"]) / float(fast["total_s"]), rel=1e-3)
    assert fast["note"].startswith("vs dense estimate")
    assert "Traceback" not in capsys.readouterr().err


def test_dense_above_max_frames_is_estimated_and_low_memory_rows(tmp_path):
    out = tmp_path / "est"
    argv = ["bench-model", *TINY, "--frames", "3", "--dense-max-frames", "2", "--memory", "low", "--out", str(out)]
    assert main(argv) == 0
    rows = _rows(out)
    assert [(r["mode"], r["memory"], r["status"]) for r in rows] == [
        ("spark3r", "low", "ok"),
        ("dense", "low", "estimate"),
    ]
    assert "above --dense-max-frames 2" in rows[1]["note"]


def test_oom_message_and_needed_size():
    text = model_bench.describe_oom(
        "CUDA out of memory. Tried to allocate 2.00 GiB. GPU 0 has a total capacity of 79.10 GiB of which "
        "1.5 GiB is free. Including non-PyTorch memory, this process has 77.6 GiB memory in use. Of the "
        "allocated memory 75.00 GiB is allocated by PyTorch"
    )
    assert text == "OOM: tried to allocate 2.00 GiB, with 75.00 GiB allocated, free 1.5 GiB, of 79.10 GiB"
    assert model_bench.describe_oom("something else\nmore") == "OOM: something else"
    st = model_bench._Settings.__new__(model_bench._Settings)
    st.history = {("dense", "default"): [(100, 15.0), (200, 29.0)]}
    assert model_bench._needed_gib(st, ("dense", "default"), 1000) == pytest.approx(141.0)


def test_sizes_presets_and_video():
    assert model_bench.parse_size("504x378", 14) == (504, 378)
    with pytest.raises(ValueError, match="height 380 is not a positive multiple of the patch size 14.*378 or 392"):
        model_bench.parse_size("504x380", 14)
    with pytest.raises(ValueError, match="WIDTHxHEIGHT"):
        model_bench.parse_size("504", 14)
    assert model_bench.MODELS["da3-giant"].size == (504, 378)
    assert sorted(model_bench.scaled_da3_preset(4).high) == [1, 2, 3]
    assert sorted(model_bench.scaled_da3_preset(8).high) == [2, 3, 4, 5, 6]
    assert model_bench.scaled_da3_preset(14).name == "da3"
    video = model_bench.synthetic_video(5, 28, 42)
    assert video.shape == (1, 5, 3, 28, 42)
    assert video.min() >= 0 and video.max() <= 1 and video.std() > 0.05
    step = (video[0, 1:] - video[0, :-1]).abs().mean()
    assert 0 < step < 0.75 * (video[0, 0] - video[0, 0].roll(21, -1)).abs().mean()  # neighbours alike, not equal


@pytest.mark.parametrize("name", ["vggt", "pi3", "vggt-omega"])
def test_models_from_source_say_how_to_install(name, capsys):
    module = {"vggt": "vggt", "pi3": "pi3", "vggt-omega": "vggt_omega"}[name]
    try:
        __import__(module)
        pytest.skip(f"{module} is installed here")
    except ImportError:
        pass
    with pytest.raises(model_bench.ModelUnavailableError, match="not on PyPI"):
        model_bench.build_model(name, "cpu")
    assert main(["bench-model", "--model", name, "--frames", "2", "--no-progress"]) == 2
    assert "not on PyPI" in capsys.readouterr().err


def test_vggt_omega_is_built_with_its_own_initialisation(monkeypatch):
    """Its constructor leaves the qkv bias masks as torch.empty: the benchmark's model must be finite, or
    nothing merges and the accelerated row times another path than a checkpoint's."""
    omega = pytest.importorskip("vggt_omega.models.vggt_omega", reason="VGGT-Omega is not installed")
    monkeypatch.setattr(omega, "VGGTOmega", functools.partial(omega.VGGTOmega, embed_dim=64))
    model = model_bench.build_model("vggt-omega", "cpu")
    tensors = dict(model.named_parameters()) | dict(model.named_buffers())
    assert any(name.endswith("bias_mask") for name in tensors)
    assert all(torch.isfinite(t).all() for t in tensors.values()), [
        n for n, t in tensors.items() if not t.isfinite().all()
    ]


def test_bad_arguments_are_reported(capsys):
    assert main(["bench-model", "--model", "da3-small", "--size", "50x42"]) == 2
    assert "multiple of the patch size 14" in capsys.readouterr().err
    assert main(["bench-model", "--model", "pi3", "--memory", "low"]) == 2
    assert "pi3 keeps no per-layer outputs" in capsys.readouterr().err
    assert main(["bench-model", "--frames", "0"]) == 2
    for argv, message in (
        (["--reserve", "pool"], "needs --memory offload"),
        (["--reserve", "segment", "--reserve-gib", "4"], "needs a CUDA device"),
        (["--reserve-gib", "4", "--memory", "offload"], "block size of --reserve segment"),
        (["--reserve-frames", "0", "--memory", "offload"], "--reserve-frames must be >= 1, got 0"),
        (["--reserve-frames", "10"], "need a --reserve"),
        (["--reserve-background"], "need a --reserve"),
        (["--pin-threads", "3"], "power of two up to 128, got 3"),
        (["--pin-threads", "8"], "needs a CUDA device"),
        (["--memory-limit-gib", "70"], "needs a CUDA device, got --device cpu"),
    ):
        assert main(["bench-model", "--model", "da3-small", "--device", "cpu", *argv]) == 2, argv
        assert message in capsys.readouterr().err, argv


def test_memory_limit_caps_the_allocator_at_that_share_of_the_card(monkeypatch):
    # An H200 standing in for an 80 GB card: the fraction is the cap over the card's memory, checked first.
    calls = []
    props = type("Props", (), {"total_memory": 140 * 2**30})()
    monkeypatch.setattr(torch.cuda, "get_device_properties", lambda device: props)
    monkeypatch.setattr(torch.cuda, "set_per_process_memory_fraction", lambda f, d: calls.append((f, d)))
    cuda = torch.device("cuda", 0)
    assert model_bench._cap_memory(cuda, 78.5) == 78.5
    assert calls == [(78.5 / 140, cuda)]
    for bad in (0.0, -1.0, 140.5):
        with pytest.raises(ValueError, match=rf"at most the card's 140.0 GiB, got {bad:g}"):
            model_bench._cap_memory(cuda, bad)
    assert len(calls) == 1


def test_accelerate_model_example_reduces_by_default(monkeypatch, capsys):
    example = ROOT / "python" / "examples" / "accelerate_model.py"
    monkeypatch.setattr(sys, "argv", [str(example), "--device", "cpu", "--size", "42", "--reps", "1", "--warmup", "0"])
    runpy.run_path(str(example), run_name="__main__")
    text = capsys.readouterr().out
    assert "S=16 <= 100: the length rule reduces nothing; using r_q=2, r_kv=4" in text
    assert "base factors r_q=2, r_kv=4; asym calls per layer: {0: 1, 1: 1, 2: 1, 3: 1}" in text
    assert "CPU timings are noisy" in text


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_bench_model_on_cuda_reports_memory_and_phases(tmp_path):
    out = tmp_path / "gpu"
    argv = ["bench-model", "--model", "da3-small", "--frames", "8", "24", "--size", "224x168", "--repeats", "1"]
    argv += ["--r-q", "2", "--r-kv", "2", "--memory", "default", "offload", "--no-progress", "--out", str(out)]
    assert main([*argv, "--reserve", "none"]) == 0  # each frame count's first call pays its own growth
    rows = _rows(out)
    assert [(r["frames"], r["mode"], r["memory"]) for r in rows] == [
        ("8", "dense", "offload"),
        ("8", "spark3r", "default"),
        ("8", "spark3r", "offload"),
        ("24", "dense", "offload"),
        ("24", "spark3r", "default"),
        ("24", "spark3r", "offload"),
    ]
    for r in rows:
        assert r["status"] == "ok" and r["finite"] == "True", r
        assert float(r["peak_gib"]) >= max(float(r["peak_backbone_gib"]), float(r["peak_heads_gib"])) > 0
        assert r["card"] == torch.cuda.get_device_name()
    fast = {(r["frames"], r["memory"]): r for r in rows if r["mode"] == "spark3r"}
    assert all(float(r["asym_calls"]) == 4 for r in fast.values())
    assert float(fast["24", "offload"]["peak_gib"]) < float(fast["24", "default"]["peak_gib"])


def test_without_matplotlib_the_csv_is_written_and_the_plot_explained(tmp_path, monkeypatch):
    row = model_bench.Row(*ROW, "spark3r", total_s=1.0, speedup=2.0)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib raises ImportError
    assert model_bench.plot([row], tmp_path / "x.png", "t") is False
    assert not (tmp_path / "x.png").exists()
    model_bench.write_csv([row], tmp_path / "x.csv")
    assert list(csv.DictReader((tmp_path / "x.csv").open()))[0]["speedup"] == "2"


def test_plot_again_from_the_csv(tmp_path, monkeypatch):
    import matplotlib

    def no_backend_switch(*args, **kwargs):
        raise AssertionError("the plot must not switch the caller's matplotlib backend")

    monkeypatch.setattr(matplotlib, "use", no_backend_switch)
    fast = dict(total_s=1.0, global_attn_s=0.2, rest_s=0.8, speedup=2.0, cold=True, finite=True, asym_calls=4.0)
    rows = [model_bench.Row(*ROW, "dense", total_s=2.0, global_attn_s=1.0), model_bench.Row(*ROW, "spark3r", **fast)]
    model_bench.write_csv(rows, tmp_path / "m.csv")
    back = model_bench.read_csv(tmp_path / "m.csv")
    assert back[1].speedup == 2.0 and back[1].cold is True and back[1].frames == 2 and back[0].peak_gib is None
    assert main(["bench-model", "--plot", str(tmp_path / "m.csv")]) == 0
    assert (tmp_path / "m.png").stat().st_size > 1000


def test_gpu_layer_profile_smoke(tmp_path, capsys, monkeypatch):
    # bench/gpu_layer_profile.py at tiny shapes on the CPU (reference backend: the interpreter's kernels would
    # take most of a minute): every stage, the anchor and the real DA3-Small block get a row, two files written.
    # The script sets TRITON_INTERPRET for a CPU run; monkeypatch restores it, so that on a GPU machine the
    # worker's later tests do not take their CUDA kernels for interpreted ones.
    monkeypatch.setenv("TRITON_INTERPRET", os.environ.get("TRITON_INTERPRET", "0"))
    path = ROOT / "bench" / "gpu_layer_profile.py"
    spec = importlib.util.spec_from_file_location("gpu_layer_profile", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)  # nothing runs at import
    assert script.main(["--smoke", "--backends", "torch", "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["layer_profile.csv", "layer_profile.txt"]
    rows = list(csv.DictReader((tmp_path / "layer_profile.csv").open()))
    stages = {(r["section"], r["layer"], r["stage"]) for r in rows}
    for layer in ("0", "3"):
        for stage in ("matching", "select (plan_from_matches)", "merge", "attention", "unmerge"):
            assert ("asym", layer, stage) in stages
        assert ("anchor", layer, "math SDPA (gathered)") in stages
        assert ("block", layer, "asym_sdpa (dispatcher compute)") in stages
    assert ("block", "3", "dense: attention module") in stages
    timed = [float(r["ms"]) for r in rows if r["ms"]]
    assert timed and all(t > 0 for t in timed)
    block = {r["stage"]: float(r["ms"]) for r in rows if r["section"] == "block" and r["layer"] == "3" and r["ms"]}
    assert block["block"] >= block["attention module"] >= block["asym_sdpa (dispatcher compute)"] > 0
    text = capsys.readouterr().out
    assert "top ops (CPU), run_asym torch" in text and "dispatcher got: q torch.float32" in text


def test_reserve_is_paid_once_before_the_rows_and_recorded(tmp_path, monkeypatch, capsys):
    # --memory offload reserves by default: the pool sized for the longest frame count (the CPU runs offload's
    # copies here, so the pool is really used) and one accelerated forward there, as a "reserve" row first.
    from spark3r_kernels import plan
    from spark3r_kernels.integrations import da3

    monkeypatch.setattr(da3.LowMemoryHandle, "offload_devices", ("cuda", "cpu"))
    plan._layout_on_device.cache_clear()  # earlier tests of this process built the 4-frame layout already
    plan._layout_host.cache_clear()
    out = tmp_path / "reserve"
    argv = ["bench-model", *TINY, "--device", "cpu", "--frames", "2", "4", "--memory", "offload", "--out", str(out)]
    assert main(argv) == 0
    rows = _rows(out)
    assert _frames_and_modes(rows) == [
        ("4", "reserve"),
        ("2", "dense"),
        ("2", "spark3r"),
        ("4", "dense"),
        ("4", "spark3r"),
    ]
    reserve = rows[0]
    assert reserve["status"] == "ok" and reserve["finite"] == "True" and reserve["cold"] == "True"
    assert float(reserve["total_s"]) >= float(reserve["first_call_s"]) > 0 and float(reserve["reserve_pin_s"]) > 0
    assert reserve["first_over_steady"] == "" and reserve["repeats"] == "0"
    assert "host pool for 4 frames" in reserve["note"] and "one accelerated forward at 4 frames" in reserve["note"]
    assert "paid once, before the timed rows" in reserve["note"]
    assert reserve["first_layouts"] == "1" and float(reserve["first_layout_s"]) > 0  # the 4-frame layout
    # 3 offloaded layers of DA3-Small, each under one 128 MiB block: 0.375 GiB, never grown after the reserve
    assert float(reserve["pool_gib"]) == pytest.approx(3 * 128 / 1024)
    for r in rows:
        assert r["reserved_frames"] == "4" and r["pool_gib"] == reserve["pool_gib"], r
    fast = [r for r in rows if r["mode"] == "spark3r"]
    assert all(r["status"] == "ok" and r["cold"] == "False" and float(r["first_call_s"]) > 0 for r in fast)
    assert fast[1]["first_layouts"] == "0"  # the reserve built the 4-frame layout
    text = capsys.readouterr().out
    assert "one-time reserve paid:" in text
    assert "after the one-time reserve for 4 frames" in text and "first/steady 2 offload" in text
    back = model_bench.read_csv(out / "model_da3-small.csv")
    assert back[0].mode == "reserve" and back[0].reserved_frames == 4 and back[0].reserve_pin_s > 0


def test_reserve_verdict_reads_the_rows():
    def row(frames, mode, **kw):
        return model_bench.Row("m", "c", "t", "d", 1, 1, frames, 1, mode, memory="offload", **kw)

    rows = [
        row(1000, "reserve", total_s=40.0, reserved_frames=1000),
        row(200, "spark3r", total_s=3.5, first_over_steady=1.03, first_pinned_gib=0.0, first_mallocs=0),
        row(1000, "spark3r", total_s=16.0, first_over_steady=1.12, first_pinned_gib=0.0, first_mallocs=2),
    ]
    line = model_bench.reserve_verdict(rows)
    assert line.startswith("after the one-time reserve for 1000 frames (40.00 s): first/steady 200 offload 1.03x")
    assert "(target <= 1.10: NOT met)" in line and "made 2 cudaMalloc calls (the reserve did not cover all)" in line
    rows[2].first_over_steady, rows[2].first_mallocs = 1.01, 0
    line = model_bench.reserve_verdict(rows)
    assert "target <= 1.10: met" in line and "pinned 0.00 GiB and made 0 cudaMalloc calls (nothing grew)" in line
    assert model_bench.reserve_verdict(rows[1:]) == ""


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("reserve", ["forward", "pool"])
def test_reserve_on_cuda_removes_the_first_calls_growth(tmp_path, reserve):
    # The allocator-stats check of the reserve: after it, no first call at or below the reserved length pins
    # host memory (the pool was sized from the config); with a warm-up forward, no accelerated first call
    # cudaMallocs either (the caching allocator keeps the longest forward's segments and splits them).
    out = tmp_path / reserve
    argv = ["bench-model", "--model", "da3-small", "--frames", "8", "24", "16", "--size", "224x168"]
    argv += ["--repeats", "1", "--r-q", "2", "--r-kv", "2", "--memory", "offload", "--reserve", reserve]
    assert main([*argv, "--no-progress", "--out", str(out)]) == 0
    rows = _rows(out)
    assert _frames_and_modes(rows)[0] == ("24", "reserve")
    pool = rows[0]["pool_gib"]
    assert float(pool) > 0 and float(rows[0]["reserve_pin_s"]) > 0
    for r in rows[1:]:
        assert r["status"] == "ok" and r["finite"] == "True", r
        assert float(r["first_pinned_gib"]) == 0 and r["pool_gib"] == pool, r  # the pool grew nothing
    fast = [r for r in rows if r["mode"] == "spark3r"]
    if reserve == "forward":
        assert [int(r["first_mallocs"]) for r in fast] == [0, 0, 0], fast
        for before, r in zip(rows, rows[1:], strict=False):
            if r["mode"] == "spark3r":  # its first and timed calls left the allocator's segments as they were
                assert r["cache_gib"] == before["cache_gib"], (before, r)


def test_bench_model_fused_prologue_option_reaches_accelerate(tmp_path, capsys, monkeypatch):
    from spark3r_kernels.integrations import prologue
    from spark3r_kernels.triton._interpreter import interpreting

    installed = []
    real_install = prologue.install

    def spy(handle, option=True, **kwargs):
        fused = real_install(handle, option, **kwargs)
        installed.append((option, fused is not None and len(fused.fused_modules)))
        return fused

    monkeypatch.setattr("spark3r_kernels.integrations.dispatcher.install_prologue", spy)
    out = tmp_path / "bm"
    argv = ["bench-model", *TINY, "--device", "cpu", "--frames", "4", "--fused-prologue", "on", "--out", str(out)]
    assert main(argv) == 0
    assert "fused q/k prologue: True" in capsys.readouterr().out
    rows = _rows(out)
    assert [r["mode"] for r in rows] == ["dense", "spark3r"] and all(r["status"] == "ok" for r in rows)
    # DA3-Small: 4 layers; a CPU model is fused only where the kernel can run on CPU (the interpreter)
    fused = 4 if interpreting() else 0
    assert installed and all(option is True and count == fused for option, count in installed)
    # The CSV says how many fused prologue calls a forward made, and how many ran reduced (r_kv = 2: all four).
    # The benchmark's own timing hooks must not turn the reduced projections off: no core span there.
    assert float(rows[1]["prologue_calls"]) == fused and float(rows[1]["reduced_calls"]) == fused
    assert (rows[1]["attn_core_s"] == "") == bool(fused) and rows[0]["attn_core_s"] != ""


def test_row_that_fails_with_a_kept_cache_runs_again_from_an_empty_one(tmp_path, monkeypatch):
    # With a reserve the CUDA cache is kept between frame counts, and its segments can leave no block large
    # enough for a longer forward that fits from an empty cache: that row runs once more, and says so.
    real_forward = model_bench._forward
    accelerated_calls = []

    def forward(model, images, st):
        if torch.nn.functional.scaled_dot_product_attention is not torch._C._nn.scaled_dot_product_attention:
            accelerated_calls.append(images.shape)
            if len(accelerated_calls) == 2:  # the row's first call, after the reserve's forward
                raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 7.42 GiB.")
        return real_forward(model, images, st)

    monkeypatch.setattr(model_bench, "_forward", forward)
    out = tmp_path / "again"
    argv = ["bench-model", *TINY, "--device", "cpu", "--frames", "3", "--reserve", "forward", "--no-dense"]
    assert main([*argv, "--out", str(out)]) == 0
    reserve, fast = _rows(out)
    assert (reserve["mode"], fast["mode"], fast["status"], fast["finite"]) == ("reserve", "spark3r", "ok", "True")
    assert fast["note"].startswith("ran again from an emptied CUDA cache")
    assert "tried to allocate 7.42 GiB" in fast["note"]
    assert len(accelerated_calls) == 1 + 1 + 1 + 1  # reserve, the failed first call, the first call again, 1 repeat


def test_bench_model_fp8_matching_option_reaches_accelerate(tmp_path, capsys, monkeypatch):
    """``--fp8-matching``: the accelerated rows plan every reduced layer on the 8-bit metric (DA3-Small: 4 global
    layers a forward), and the summary says so."""
    from spark3r_kernels import api

    quantized = []
    real = api.quantize_metric
    monkeypatch.setattr(api, "quantize_metric", lambda x, **kw: quantized.append(x.shape) or real(x, **kw))
    out = tmp_path / "bm"
    argv = ["bench-model", *TINY, "--device", "cpu", "--frames", "4", "--no-dense", "--fp8-matching", "--out", str(out)]
    assert main(argv) == 0
    assert "8-bit matching" in capsys.readouterr().out
    rows = _rows(out)
    assert [r["mode"] for r in rows] == ["spark3r"] and rows[0]["status"] == "ok"
    forwards = 2  # the first call and one repeat
    assert len(quantized) == 4 * forwards


def test_bench_model_kernels_option_runs_each_choice_under_its_variables(tmp_path, capsys, monkeypatch):
    """``--kernels env triton``: per frame count one spark3r row per choice, the SPARK3R_*_KERNEL variables set
    for the row's forwards only (the process's own for ``env``), each row compared with the same dense run."""
    seen = []
    real_forward = model_bench._forward

    def forward(model, images, st):
        if torch.nn.functional.scaled_dot_product_attention is not torch._C._nn.scaled_dot_product_attention:
            seen.append(tuple(os.environ.get(name) for name in model_bench.KERNEL_VARIABLES))
        return real_forward(model, images, st)

    monkeypatch.setattr(model_bench, "_forward", forward)
    monkeypatch.setenv("SPARK3R_MATCHING_KERNEL", "auto")
    monkeypatch.delenv("SPARK3R_ATTENTION_KERNEL", raising=False)
    out = tmp_path / "bm"
    argv = ["bench-model", *TINY, "--device", "cpu", "--frames", "3", "--kernels", "env", "triton", "--out", str(out)]
    assert main(argv) == 0
    rows = _rows(out)
    assert [(r["mode"], r["kernels"]) for r in rows] == [("dense", "env"), ("spark3r", "env"), ("spark3r", "triton")]
    assert all(r["status"] == "ok" and r["finite"] == "True" and float(r["speedup"]) > 0 for r in rows[1:])
    backward = os.environ.get("SPARK3R_BACKWARD_KERNEL")
    env, triton = (None, "auto", backward), ("triton",) * 3
    assert seen == [env, env, triton, triton]  # first call + 1 repeat per row
    # Restored after the rows: the process's own settings
    assert os.environ.get("SPARK3R_ATTENTION_KERNEL") is None and os.environ["SPARK3R_MATCHING_KERNEL"] == "auto"
    text = capsys.readouterr().out
    assert " kernels " in text.splitlines()[next(i for i, t in enumerate(text.splitlines()) if "frames" in t)]
    assert (out / "model_da3-small.png").exists() or "matplotlib" in text


def test_kernel_choice_refuses_an_unknown_name_and_restores_on_error(monkeypatch):
    monkeypatch.setenv("SPARK3R_ATTENTION_KERNEL", "auto")
    unknown = r"kernel choice must be one of .*got 'gluon'"
    with pytest.raises(ValueError, match=unknown), model_bench.kernel_choice("gluon"):
        pass
    with pytest.raises(RuntimeError), model_bench.kernel_choice("warp_specialized"):
        assert os.environ["SPARK3R_BACKWARD_KERNEL"] == "warp_specialized"
        raise RuntimeError
    assert os.environ["SPARK3R_ATTENTION_KERNEL"] == "auto"
