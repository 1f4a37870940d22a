"""The benchmark table's harness: the CSV without matplotlib, and timing without Triton on a GPU."""

from __future__ import annotations

import csv
import sys

import pytest
import torch

from spark3r_kernels import benchmark
from spark3r_kernels.bench_suite import main

ARGS = ["--cases", "6:2:3", "--dense-frames", "6", "--grid", "4", "--device", "cpu"]


def test_bench_without_matplotlib_writes_the_csv_and_says_how_to_plot(tmp_path, capsys, no_matplotlib):
    assert main([*ARGS, "--out", str(tmp_path)]) == 0
    assert [p.name for p in tmp_path.iterdir()] == ["results.csv"]
    rows = list(csv.DictReader((tmp_path / "results.csv").open()))
    assert {"dense SDPA", "plain PyTorch asym"} <= {r["impl"] for r in rows}
    assert all(float(r["ms"]) > 0 for r in rows)
    text = capsys.readouterr().out
    assert "matplotlib is not installed: skipped" in text and "spark3r_kernels[plot]" in text


def test_plot_time_vs_frames_writes_a_png(tmp_path):
    pytest.importorskip("matplotlib")
    rows = [benchmark.ResultRow("end-to-end", impl, s, 2, 5, ms) for impl, s, ms in [("a", 10, 1.0), ("a", 20, 3.0)]]
    benchmark.plot_time_vs_frames(rows, tmp_path / "t.png", "title")
    assert (tmp_path / "t.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_environment_without_triton(monkeypatch):
    monkeypatch.setitem(sys.modules, "triton", None)
    env = benchmark.environment("cpu")
    assert env["triton"] == "-" and env["card"].startswith("CPU")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="times CUDA events")
def test_cuda_timing_without_triton(monkeypatch):
    monkeypatch.setitem(sys.modules, "triton", None)
    monkeypatch.setitem(sys.modules, "triton.testing", None)
    a = torch.randn(2048, 2048, device="cuda")
    ms = benchmark.time_ms(lambda: a @ a, device="cuda")
    assert 0 < ms < 50
