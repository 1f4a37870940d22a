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
    assert (
        main(["bench", "--cases", "6:2:3", "--dense-frames", "6", "--grid", "4", "--device", "cpu", "--out", str(out)])
        == 0
    )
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


COMMANDS = ("demo", "bench", "study", "bench-model", "build", "info")


@pytest.mark.parametrize("flag", ["--help", "-h", "help"])
def test_help_lists_every_command(flag, capsys):
    assert main([flag]) == 0
    text = capsys.readouterr().out
    for command in COMMANDS:
        assert f"\n  {command} " in text, command
    assert "issue" not in text.lower()


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_its_own_help(command, capsys):
    assert main([command, "--help"]) == 0
    assert f"usage: python -m spark3r_kernels {command}" in capsys.readouterr().out


def test_help_of_one_command(capsys):
    assert main(["help", "bench-model"]) == 0
    assert "usage: python -m spark3r_kernels bench-model" in capsys.readouterr().out


def test_unknown_command_lists_the_allowed_ones(capsys):
    assert main(["bench_model"]) == 2
    err = capsys.readouterr().err
    assert "unknown command 'bench_model'" in err
    for command in COMMANDS:
        assert command in err


def test_usage_errors_return_2_not_a_traceback(capsys):
    assert main(["bench-model", "--model", "nope"]) == 2
    assert "invalid choice" in capsys.readouterr().err


def test_build_without_a_gpu_says_so(monkeypatch, capsys):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert main(["build"]) == 1
    assert "nothing to build" in capsys.readouterr().err


@pytest.mark.parametrize("verbose", [False, True])
def test_build_calls_the_cuda_builder(verbose, monkeypatch, capsys):
    # With a GPU: spark3r_kernels.cuda.build(device, verbose=...) builds (or loads) the extension.
    import torch

    import spark3r_kernels.cuda as cuda_pkg

    calls = []

    def fake(device=None, *, verbose=False):
        calls.append((device, verbose))
        return "/cache/spark3r/abc-sm90a"

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "Fake GPU")
    monkeypatch.setattr(cuda_pkg, "build", fake)
    assert main(["build", "--verbose"] if verbose else ["build"]) == 0
    assert calls == [(torch.device("cuda", 0), verbose)]
    out = capsys.readouterr().out
    assert "Fake GPU" in out and "/cache/spark3r/abc-sm90a" in out
    assert main(["build", "--device", "cuda:1"]) == 0
    assert calls[-1] == (torch.device("cuda", 1), False)


def test_build_failure_is_one_message(monkeypatch, capsys):
    import torch

    import spark3r_kernels.cuda as cuda_pkg

    def failing(device=None, *, verbose=False):
        raise cuda_pkg.BuildError("building the cuda backend needs ninja: `pip install ninja`")

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "Fake GPU")
    monkeypatch.setattr(cuda_pkg, "build", failing)
    assert main(["build"]) == 1
    err = capsys.readouterr().err
    assert "needs ninja" in err and "Traceback" not in err


def test_build_passes_the_device_to_the_loader(monkeypatch):
    import torch

    from spark3r_kernels.cuda import _build

    seen = []
    monkeypatch.setattr(_build, "load", lambda device=None, *, verbose=False: seen.append((device, verbose)) or "lib")
    assert _build.build("cuda:1", verbose=True) == "lib" and _build.build() == "lib"
    assert seen == [(torch.device("cuda", 1), True), (None, False)]
