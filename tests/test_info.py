"""``python -m spark3r_kernels info``: the report states what the ops would run, by the ops' own rules."""

from __future__ import annotations

import json

import pytest
import torch

from spark3r_kernels import info
from spark3r_kernels.__main__ import main

tfa = pytest.importorskip("spark3r_kernels.triton.attention")
from spark3r_kernels.triton import _gluon  # noqa: E402
from spark3r_kernels.triton import attention_backward as ab  # noqa: E402
from spark3r_kernels.triton import matching as tmatch  # noqa: E402


@pytest.fixture(autouse=True)
def clean_environment(monkeypatch):
    for name in info.ENVIRONMENT_VARIABLES:
        if name != "TRITON_INTERPRET":
            monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(_gluon, "_FAILED", {})


def test_text_report_on_the_cpu(capsys):
    assert main(["info", "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    assert f"torch {torch.__version__}" in out
    assert "device: cpu" in out
    assert "attention -> torch" in out  # backend="auto" on CPU tensors: the reference
    assert "frame-stride attention forward: D=64: triton, D=128: triton" in out
    assert "Gluon not here: it runs on a CUDA device only" in out
    assert "8-bit matching (opt-in: quantize_metric, accelerate(fp8_matching=True)): the reference (torch)" in out
    assert "issue" not in out.lower()


def test_json_report_reflects_the_environment(monkeypatch, capsys):
    monkeypatch.setenv("SPARK3R_ATTENTION_KERNEL", "warp_specialized")
    monkeypatch.setenv("SPARK3R_MATCHING_KERNEL", "bogus")
    assert main(["info", "--json", "--dtype", "float16", "--device", "cpu"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["dtype"] == "float16" and report["torch"] == torch.__version__
    assert report["backend_auto"] == {"plan": "torch", "merge": "torch", "unmerge": "torch", "attention": "torch"}
    attention, matching = report["kernels"]["attention"], report["kernels"]["matching"]
    assert attention["value"] == "warp_specialized" and attention["runs"] == {"D=64": "triton", "D=128": "triton"}
    # A bad variable value is reported (the op would raise the same ValueError), not a crash of the report.
    assert matching["runs"] is None and "SPARK3R_MATCHING_KERNEL" in matching["why"]
    assert report["environment"]["SPARK3R_MATCHING_KERNEL"] == "bogus"


def test_kernel_choices_follow_the_ops_rules(monkeypatch):
    """On a device the Gluon kernels could run on (faked): defaults per head dim, tested releases, preferences,
    a family that failed to compile."""
    monkeypatch.setattr(tfa, "hopper_gluon_unsupported", lambda x: None)
    monkeypatch.setattr(_gluon.triton, "__version__", "3.6.0")
    monkeypatch.setattr(tfa, "WARP_SPECIALIZED_BY_DEFAULT", (64,))
    monkeypatch.setattr(tmatch, "WARP_SPECIALIZED_BY_DEFAULT", True)
    kernels = info.report("cpu")["kernels"]
    assert kernels["attention"]["runs"] == {"D=64": "warp_specialized", "D=128": "triton"}
    assert kernels["matching"]["runs"] == "warp_specialized"
    assert kernels["backward"]["runs"] == {"D=64": "triton", "D=128": "triton"}  # no backward default
    monkeypatch.setenv(ab.KERNEL_VARIABLE, "warp_specialized")  # preferred: wherever it can run (D = 64 only)
    assert info.report("cpu")["kernels"]["backward"]["runs"] == {"D=64": "warp_specialized", "D=128": "triton"}
    monkeypatch.setattr(_gluon.triton, "__version__", "3.7.0")  # an untested release: no Gluon default
    kernels = info.report("cpu")["kernels"]
    assert kernels["attention"]["runs"] == {"D=64": "triton", "D=128": "triton"}
    assert kernels["backward"]["runs"]["D=64"] == "warp_specialized"  # the variable still selects it
    _gluon._FAILED["backward"] = "PTXASError: ..."
    entry = info.report("cpu")["kernels"]["backward"]
    assert entry["runs"]["D=64"] == "triton" and "failed to compile" in entry["gluon_unavailable_because"]


def test_bad_arguments_are_usage_errors(monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert main(["info", "--device", "cuda:0"]) == 2
    assert "torch.cuda.is_available() is False" in capsys.readouterr().err
    assert main(["info", "--device", "gpu7"]) == 2
    assert main(["info", "--dtype", "int8"]) == 2


def test_auto_backends_on_a_gpu_follow_the_ops_resolution(monkeypatch):
    """On a (faked) Hopper GPU the report's backend per op is what the ops resolve: the fused backend for every
    op at the models' head dims, the reference for a head dim the kernels do not cover."""
    from spark3r_kernels import backends

    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: (9, 0))
    cuda = torch.device("cuda", 0)
    want = {op: backends.AUTO_CUDA_BACKEND[9][op] for op in backends.OPS}
    assert info.auto_backends("auto", cuda, torch.bfloat16) == want
    assert info.auto_backends("auto", cuda, torch.bfloat16, head_dim=80)["attention"] == "torch"
    assert info.auto_backends("auto", torch.device("cpu"), torch.bfloat16) == dict.fromkeys(backends.OPS, "torch")


@pytest.mark.parametrize("capability, says", [((9, 0), "8-bit tensor cores (sm_90)"), ((8, 0), "float16 (sm_80")])
def test_fp8_matching_line_follows_the_architecture(monkeypatch, capability, says):
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: capability)
    assert says in info._fp8_matching_state(torch.device("cuda", 0), None)
    assert "no Triton" in info._fp8_matching_state(torch.device("cuda", 0), "not installed")
