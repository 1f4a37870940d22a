"""The benchmark table's harness: the CSV without matplotlib, timing without Triton on a GPU, and the hang guard."""

from __future__ import annotations

import csv
import subprocess
import sys
import textwrap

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


def _run_guarded(body: str) -> subprocess.CompletedProcess:
    code = textwrap.dedent(
        """
        import time
        from spark3r_kernels.benchmark import hang_guard
        report = lambda: print("table so far: 2 rows")
        """
    ) + textwrap.dedent(body)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)


def test_hang_guard_reports_and_ends_a_process_whose_block_never_finishes():
    # time.sleep releases the GIL as a CUDA synchronize does; the main thread never gets past it.
    done = _run_guarded(
        """
        with hang_guard(0.5, "S=1000 ws unroll 2", report):
            time.sleep(30)
        print("after the block")
        """
    )
    assert done.returncode == benchmark.HANG_EXIT_CODE, done.stderr
    assert "[hang] S=1000 ws unroll 2: not finished after" in done.stdout
    assert "table so far: 2 rows" in done.stdout
    assert "after the block" not in done.stdout


def test_hang_guard_leaves_a_block_that_finishes_alone():
    done = _run_guarded(
        """
        for _ in range(3):
            with hang_guard(0.3, "fast", report):
                time.sleep(0.01)
        time.sleep(0.6)  # past every guard's deadline: none of them fires once its block is done
        print("after the blocks")
        """
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "after the blocks"


def test_hang_guard_ends_the_process_even_when_the_report_raises():
    done = _run_guarded(
        """
        def failing_report():
            raise SystemExit(1)
        with hang_guard(0.3, "hung", failing_report):
            time.sleep(30)
        """
    )
    assert done.returncode == benchmark.HANG_EXIT_CODE
    assert "[hang] report: SystemExit" in done.stdout


def test_hang_guard_refuses_a_non_positive_deadline():
    with pytest.raises(ValueError, match="seconds must be positive, got 0"), benchmark.hang_guard(0, "x"):
        pass
