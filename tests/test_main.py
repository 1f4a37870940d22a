"""The command line: the main job and the benchmark table run on a CPU with small shapes."""

import csv

import pytest

from spark3r_kernels.__main__ import main


def test_demo_runs_and_reports_every_mode(capsys):
    assert main(["demo", "--frames", "12", "--grid", "4", "--heads", "2", "--repeats", "1"]) == 0
    text = capsys.readouterr().out
    for mode in ("dense", "Q-only", "KV-only", "Q+KV"):
        assert mode in text
    assert "S=12 <= 100: the schedule reduces nothing; showing r_q=2, r_kv=4" in text


def test_default_command_is_demo(capsys, monkeypatch):
    import spark3r_kernels.__main__ as cli

    seen = {}

    def fake_demo(argv):
        seen["argv"] = argv
        return 0

    monkeypatch.setattr(cli, "demo", fake_demo)
    assert cli.main(["--frames", "3"]) == 0
    assert seen["argv"] == ["--frames", "3"]


def test_unknown_command(capsys):
    assert main(["train"]) == 2
    assert "unknown command 'train'" in capsys.readouterr().err


def test_bench_table_on_cpu(tmp_path, capsys):
    out = tmp_path / "bench"
    assert main(["bench", "--cases", "6:2:3", "--dense-frames", "6", "--grid", "4", "--out", str(out)]) == 0
    rows = list(csv.DictReader((out / "results.csv").open()))
    impls = {r["impl"] for r in rows}
    assert {"dense SDPA", "plain PyTorch asym"} <= impls
    assert all(float(r["ms"]) > 0 for r in rows)
    assert all(r["card"].startswith("CPU") and r["torch"] for r in rows)
    assert (out / "time_vs_frames.png").stat().st_size > 1000
    assert "ceilings: matmul" in capsys.readouterr().out


@pytest.mark.parametrize("flag", ["--device", "--backend", "--dtype"])
def test_demo_flags_are_known(flag):
    from spark3r_kernels.__main__ import _demo_parser

    assert flag in _demo_parser().format_help()
