#!/usr/bin/env bash
# Installs what the model and figure tests (tests/test_da3_model.py, test_probe.py, test_study.py) need on a
# clean CPU machine: the Depth-Anything-3 network and matplotlib (probe and study write PNG plots), then
# checks that the network builds.
#
# depth-anything-3 declares ~20 dependencies (xformers, numpy<2, gradio, open3d, ...) that serve its app
# and CUDA paths; building the network offline from its configs imports only the four pinned below. So it
# goes in last and with --no-deps, which also skips pip's check of the environment; the line before it
# passes --no-warn-conflicts for the same reason. Without both, pip lists every undeclared dependency of
# depth-anything-3 as a "dependency conflict" although nothing the tests use is missing. What *is* needed
# is checked at the end: the DA3-Small network is built from its config, as the tests do.
set -euo pipefail
PYTHON="${PYTHON:-python}"
"$PYTHON" -m pip install --quiet --no-warn-conflicts \
  "einops==0.8.2" "omegaconf==2.4.0" "addict==2.4.0" "PyYAML==6.0.4" "matplotlib==3.11.2"
"$PYTHON" -m pip install --quiet --no-deps "depth-anything-3==0.1.1"
"$PYTHON" - <<'PY'
import warnings

warnings.simplefilter("ignore")
from depth_anything_3.cfg import create_object, load_config  # noqa: E402
from depth_anything_3.registry import MODEL_REGISTRY  # noqa: E402

net = create_object(load_config(MODEL_REGISTRY["da3-small"]))
print(f"depth-anything-3: the DA3-Small network builds ({sum(p.numel() for p in net.parameters()) / 1e6:.1f}M parameters)")
PY
