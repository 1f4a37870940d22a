"""``bench/gpu_all.sh``, the one command a scarce GPU session runs: it must parse, document every stage it
has, and write its summary even when a stage cannot run (here: no GPU, no stage chosen or an unknown one)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "gpu_all.sh"

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def _stages_run() -> set[str]:
    return set(re.findall(r"\bwant (\w+)", SCRIPT.read_text()))


def _stages_documented() -> set[str]:
    header = SCRIPT.read_text().split("\nset -uo pipefail", 1)[0]
    section = header.split("# Stages:", 1)[1].split("# Limits", 1)[0]
    return set(re.findall(r"^#   (\w+) ", section, flags=re.MULTILINE))


def test_script_parses():
    subprocess.run(["bash", "-n", str(SCRIPT)], check=True)


def test_every_stage_is_documented_in_the_header():
    run, documented = _stages_run(), _stages_documented()
    assert {"build", "tests", "table", "gluon", "finetune"} <= run
    assert run == documented, f"undocumented: {run - documented}; documented but absent: {documented - run}"


def test_every_timeout_variable_is_documented():
    text = SCRIPT.read_text()
    header = text.split("\nset -uo pipefail", 1)[0]
    used = set(re.findall(r"\$\{(\w+_TIMEOUT):-", text))
    assert used and all(name in header for name in used), sorted(n for n in used if n not in header)


def test_a_run_without_stages_still_writes_its_summary(tmp_path):
    out = tmp_path / "out"
    env = {**os.environ, "OUT": str(out), "STAGES": "nonexistent", "BUDGET": "30"}
    proc = subprocess.run(["bash", str(SCRIPT)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    summary = (out / "summary.txt").read_text()
    assert "== gpu_all summary" in summary and "stage" in summary


@pytest.mark.parametrize(
    ("earlier", "expected", "absent"),
    [
        ("attention", "SPARK3R_ATTENTION_KERNEL=warp_specialized", "SPARK3R_MATCHING_KERNEL"),
        ("matching", "SPARK3R_MATCHING_KERNEL=warp_specialized", "SPARK3R_ATTENTION_KERNEL"),
    ],
)
def test_a_split_run_carries_the_earlier_calls_parity_into_the_model_stage(tmp_path, earlier, expected, absent):
    """A run split over calls: the model stage prefers only the Gluon families an earlier call passed (an unknown
    model makes the stage itself fail at once: what matters is the variables it was started with)."""
    out = tmp_path / "out"
    env = {
        **os.environ,
        "OUT": str(out),
        "STAGES": "gluonmodel",
        "BUDGET": "60",
        "GLUON_PASSED_EARLIER": earlier,
        "GLUON_MODEL_ARGS": "--model no-such-model",
    }
    proc = subprocess.run(["bash", str(SCRIPT)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    started = [line for line in proc.stdout.splitlines() if "gluonmodel:" in line]
    assert started and expected in started[0] and absent not in started[0], proc.stdout[-2000:]
