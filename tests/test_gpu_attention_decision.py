"""The decision block of ``bench/gpu_attention.py``: from one GPU run's rows, which warp-specialized schedule to
make the default, and whether it beats the Triton kernel. It must only ever pick a schedule that matched SDPA."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def decision():
    spec = importlib.util.spec_from_file_location("gpu_attention", ROOT / "bench" / "gpu_attention.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.decision


def _rows(shape, cudnn, triton, schedules):
    rows = [
        {"shape": shape, "impl": "cudnn SDPA (gathered K/V)", "ms": cudnn, "tflops": 400.0},
        {"shape": shape, "impl": "ours default 128x128 w8 s2 r128", "ms": triton, "tflops": 440.0, "ok": True},
    ]
    for (unroll, fma_every), (ms, ok) in schedules.items():
        rows.append({"shape": shape, "impl": f"ws {unroll} {fma_every}", "ms": ms, "tflops": 500.0, "ok": ok,
                     "ws_schedule": [unroll, fma_every]})  # fmt: skip
    return rows


def test_the_fastest_schedule_that_matched_on_every_shape(decision):
    rows = _rows(
        "S=200 r_q=2 r_kv=5 D=64", 73.0, 68.0, {(1, 0): (60.0, True), (2, 8): (50.0, False), (2, 0): (55.0, True)}
    )
    rows += _rows(
        "S=1000 r_q=4 r_kv=25 D=64", 186.0, 175.0, {(1, 0): (150.0, True), (2, 8): (120.0, True), (2, 0): (140.0, True)}
    )
    rows += _rows("S=200 r_q=2 r_kv=5 D=128", 55.0, 67.0, {(1, 0): (50.0, True)})
    lines = decision(rows)
    # (2, 8) is fastest at S=1000 but failed parity at S=200: never picked over every shape.
    assert "S=200 r_q=2 r_kv=5 D=64: fastest passing schedule UNROLL=2 FMA_EVERY=0: 55.00 ms" in lines[0]
    assert "1.33x cuDNN's throughput, 1.24x the Triton kernel's" in lines[0]
    assert "UNROLL=2 FMA_EVERY=8" in lines[1]
    assert "D=128: fastest passing schedule UNROLL=1 FMA_EVERY=0" in lines[2] and "1.10x cuDNN" in lines[2]
    assert lines[3].startswith("[decision] D=64, 2 shapes: UNROLL=2 FMA_EVERY=0 is fastest in all (195.0 ms)")
    assert lines[3].endswith("faster than the Triton kernel on each: True")


def test_no_passing_schedule_and_slower_than_triton(decision):
    rows = _rows("S=200 r_q=2 r_kv=5 D=64", 73.0, 68.0, {(1, 0): (70.0, True)})
    rows += _rows("S=1000 r_q=4 r_kv=75 D=64", 66.0, 61.0, {(1, 0): (50.0, False)})
    lines = decision(rows)
    assert lines[1] == "[decision] S=1000 r_q=4 r_kv=75 D=64: no warp-specialized schedule matched SDPA"
    assert lines[2] == "[decision] D=64, 2 shapes: no schedule matched SDPA on all of them"  # (1, 0) failed once
    lines = decision(rows[:3])  # the first shape alone: it passed there, but is slower than the Triton kernel
    assert lines[1].endswith("faster than the Triton kernel on each: False")
    assert decision(rows[:2]) == ["[decision] the warp-specialized kernel ran on no shape here"]
    # With the Gluon kernel as the default, the Triton kernel is timed as "ours Triton kernel".
    gluon_default = [dict(r, impl="ours default warp-specialized (Gluon)") if r["impl"].startswith("ours default")
                     else r for r in rows[:3]]  # fmt: skip
    gluon_default.append({"shape": rows[0]["shape"], "impl": "ours Triton kernel", "ms": 80.0, "tflops": 1.0})
    assert decision(gluon_default)[1].endswith("faster than the Triton kernel on each: True")
    crashed = rows[:3] + rows[3:5]  # the second shape's schedule raised: no row of it
    assert "S=1000 r_q=4 r_kv=75 D=64: no warp-specialized schedule matched SDPA" in decision(crashed)[1]


def test_a_shape_cut_by_the_budget_is_said_so_and_left_out_of_the_choice(decision):
    first, second = "S=200 r_q=2 r_kv=5 D=64", "S=1000 r_q=4 r_kv=25 D=64"
    rows = _rows(first, 73.0, 68.0, {(1, 0): (60.0, True), (2, 0): (55.0, True)})
    # The second shape's time ran out after its default schedule: the others were never timed.
    rows += _rows(second, 186.0, 175.0, {(1, 0): (150.0, True)})
    skipped = [(second, "ours ws unroll 2, exp2 on FMA none")]
    lines = decision(rows, skipped)
    assert lines[1] == f"[decision] {second}: not every run was timed (ours ws unroll 2, exp2 on FMA none)"
    # Only the complete shape decides; without the skipped list, (1, 0) would have "won" as the one in common.
    assert lines[-1].startswith("[decision] D=64, 1 shapes: UNROLL=2 FMA_EVERY=0 is fastest in all (55.0 ms)")
    assert decision(rows)[-1].startswith("[decision] D=64, 2 shapes: UNROLL=1 FMA_EVERY=0")
    # Cut before any schedule: not timed, which is not "no schedule matched SDPA".
    cut = rows[:4] + rows[4:6]
    skipped = [(second, "ours warp-specialized (Gluon)")]
    assert f"[decision] {second}: no warp-specialized schedule was timed (budget or errors)" in decision(cut, skipped)
