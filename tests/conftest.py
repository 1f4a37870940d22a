"""Test set-up: on a machine without CUDA, Triton kernels run under its interpreter.

``@triton.jit`` reads TRITON_INTERPRET when a kernel is decorated, i.e. when the kernel module is
first imported, so it is set here, before any test imports spark3r_kernels.
"""

import os
import sys

import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


@pytest.fixture
def no_matplotlib(monkeypatch) -> None:
    """Make ``import matplotlib`` (and every submodule) fail as on a plain ``pip install``."""
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, "matplotlib", None)
