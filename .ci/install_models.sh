#!/usr/bin/env bash
# Installs what the model and figure tests (tests/test_da3_model.py, test_probe.py, test_study.py) need on a
# clean CPU machine: the Depth-Anything-3 network and matplotlib (probe and study write PNG plots).
# depth-anything-3 goes in without its dependencies: its declared ones (xformers, numpy<2, gradio, ...) serve
# the app and the CUDA path; building the network offline from its configs imports only these four.
set -euo pipefail
PYTHON="${PYTHON:-python}"
"$PYTHON" -m pip install --quiet --no-deps "depth-anything-3==0.1.1"
"$PYTHON" -m pip install --quiet "einops==0.8.2" "omegaconf==2.4.0" "addict==2.4.0" "PyYAML==6.0.4"
"$PYTHON" -m pip install --quiet "matplotlib==3.11.2"
"$PYTHON" - <<'PY'
import warnings

warnings.simplefilter("ignore")
from depth_anything_3.cfg import load_config  # noqa: E402
from depth_anything_3.registry import MODEL_REGISTRY  # noqa: E402

load_config(MODEL_REGISTRY["da3-small"])
print("depth-anything-3 network config loads")
PY
