"""What a plain ``pip install spark3r_kernels`` promises: the reference backend and the commands work without
the optional extras (Triton, matplotlib), and the metadata matches the files it names."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import spark3r_kernels

ROOT = Path(__file__).resolve().parents[1]

# Runs in a fresh interpreter where importing triton or matplotlib fails, as in an environment without them.
_WITHOUT_EXTRAS = r"""
import sys
for name in ("triton", "matplotlib"):
    sys.modules[name] = None
import torch
import spark3r_kernels as sk
from spark3r_kernels.synthetic import video_like_qkv

q, k, v = video_like_qkv(1, 2, 8, 5 + 36, 16, seed=1)
dense = torch.nn.functional.scaled_dot_product_attention(q, k, v)
same = sk.asym_sdpa(q, k, v, num_frames=8, r_q=1, r_kv=1)
assert (same - dense).abs().max().item() < 1e-5
out = sk.asym_sdpa(q, k, v, num_frames=8, r_q=2, r_kv=2)
assert out.shape == q.shape and torch.isfinite(out).all()
assert sk.plan_merge(q, num_frames=8, r_q=2).num_rows < q.shape[2]
from spark3r_kernels.study import main
assert main(["--frames", "8", "--grid", "6", "--heads", "2", "--head-dim", "8", "--factors", "1,2",
             "--device", "cpu", "--out", sys.argv[1]]) == 0
print("ok without triton and matplotlib")
"""


def test_reference_backend_and_study_run_without_triton_or_matplotlib(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    done = subprocess.run(
        [sys.executable, "-c", _WITHOUT_EXTRAS, str(tmp_path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "ok without triton and matplotlib" in done.stdout
    assert "pip install matplotlib" in done.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["error_vs_reduction.csv", "merge_distance.csv"]


def test_metadata_matches_the_files_it_names():
    tomllib = pytest.importorskip("tomllib")
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    project = meta["project"]
    assert project["version"] == spark3r_kernels.__version__
    assert project["license"] == "Apache-2.0" and project["license-files"] == ["LICENSE"]
    license_text = (ROOT / "LICENSE").read_text()
    assert "Apache License" in license_text and "Version 2.0, January 2004" in license_text
    assert "END OF TERMS AND CONDITIONS" in license_text  # the full text, not a stub
    assert "py.typed" in meta["tool"]["setuptools"]["package-data"]["spark3r_kernels"]
    assert (ROOT / "spark3r_kernels" / "py.typed").is_file()
    # Triton and matplotlib are extras: the reference backend needs only torch.
    assert [re.split(r"[<>=!~ ;\[]", d)[0] for d in project["dependencies"]] == ["torch"]
    extras = project["optional-dependencies"]
    assert any(d.startswith("triton>=") for d in extras["triton"])
    assert any(d.startswith("matplotlib") for d in extras["plot"])
    changelog = (ROOT / "CHANGELOG.md").read_text()
    assert f"## {spark3r_kernels.__version__}" in changelog and "## Unreleased" in changelog


def test_nothing_points_outside_the_repository():
    # The docs and code ship to users: no path into the workplace that produced them.
    pattern = re.compile(r"\.\./shared/|/work/|shared/(SPEC|KERNEL_NOTES|ARCHITECTURE)")
    suffixes = {".py", ".md", ".sh", ".toml", ".cu", ".cuh", ".cpp", ".h", ".txt", ".cfg"}
    skip_dirs = {"build", "dist", "results", "__pycache__", "out"}
    hits = []
    for folder, dirs, files in os.walk(ROOT):
        dirs[:] = [d for d in dirs if d not in skip_dirs and not d.endswith(".egg-info")
                   and (not d.startswith(".") or d == ".ci")]  # fmt: skip
        for name in files:
            path = Path(folder, name)
            if path.suffix not in suffixes or path == Path(__file__).resolve():
                continue
            lines = path.read_text(errors="ignore").splitlines()
            hits += [f"{path.relative_to(ROOT)}:{i}" for i, line in enumerate(lines, 1) if pattern.search(line)]
    assert not hits, hits
