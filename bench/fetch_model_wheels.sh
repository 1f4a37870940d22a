#!/usr/bin/env bash
# Downloads the Depth-Anything-3 network and the three pure-Python packages it builds with into .whl/, for a GPU
# machine without a package registry: bench/gpu_all.sh installs .whl/*.whl there (model tests, bench-model).
# The pins are .ci/install_models.sh's; PyYAML, the fourth, comes with the GPU image's PyTorch stack.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PYTHON="${PYTHON:-python}"
mkdir -p .whl
"$PYTHON" -m pip download --quiet --no-deps --only-binary=:all: --dest .whl \
  "einops==0.8.2" "omegaconf==2.4.0" "addict==2.4.0" "depth-anything-3==0.1.1"
ls .whl
