#!/usr/bin/env bash
# Installs what the model tests (tests/test_da3_model.py, tests/test_probe.py) need on a clean CPU machine.
# depth-anything-3 goes in without its dependencies: its declared ones (xformers, numpy<2, gradio, ...) serve
# the app and the CUDA path; building the network offline from its configs imports only these four.
set -euo pipefail
PYTHON="${PYTHON:-python}"
"$PYTHON" -m pip install --quiet --no-deps "depth-anything-3==0.1.1"
"$PYTHON" -m pip install --quiet "einops==0.8.2" "omegaconf==2.4.0" "addict==2.4.0" "PyYAML==6.0.4"
"$PYTHON" - <<'PY'
import warnings

warnings.simplefilter("ignore")
from depth_anything_3.cfg import load_config  # noqa: E402
from depth_anything_3.registry import MODEL_REGISTRY  # noqa: E402

load_config(MODEL_REGISTRY["da3-small"])
print("depth-anything-3 network config loads")
PY
