#!/usr/bin/env bash
# CI step: prove every csrc/ file compiles (sm_90a, sm_90, sm_80) with warnings as errors for our code.
#
# Runs on a CPU-only machine: needs nvcc (the one `which nvcc` finds) and the installed torch wheel's headers,
# passed with -isystem so that only our own code is held to -Werror. Prints the ptxas resource report
# (registers, shared memory, spills) of every kernel. Object files go to a temporary folder.
#
# Environment: PYTHON (default: python) is the interpreter whose torch provides the headers;
# SPARK3R_CSRC_JOBS (default: number of cores) files are compiled in parallel.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
py="${PYTHON:-python}"
nvcc_bin="$(command -v nvcc || true)"
if [[ -z "$nvcc_bin" ]]; then
  echo "compile_csrc.sh: nvcc not found on PATH; install the CUDA toolkit (nvcc) to compile csrc/" >&2
  exit 2
fi

out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT

includes=()
while IFS= read -r dir; do includes+=("-isystem" "$dir"); done < <(
  "$py" -c "from torch.utils.cpp_extension import include_paths; print('\n'.join(include_paths()))"
)
# CPU-only torch wheels ship the c10/cuda headers but not the header CMake generates for them.
mkdir -p "$out/shim/c10/cuda/impl"
printf '#pragma once\n#define C10_CUDA_BUILD_SHARED_LIBS\n' >"$out/shim/c10/cuda/impl/cuda_cmake_macros.h"
includes+=("-isystem" "$out/shim")

common=(
  -std=c++17 -O3 -c
  -gencode=arch=compute_90a,code=sm_90a
  -gencode=arch=compute_90,code=sm_90
  -gencode=arch=compute_80,code=sm_80
  -Werror all-warnings
  -Xcompiler -Wall,-Wextra,-Werror
  -Xptxas -v
  # The macros torch.utils.cpp_extension passes to nvcc, so CI sees what the JIT / setup.py build sees.
  -D__CUDA_NO_HALF_OPERATORS__ -D__CUDA_NO_HALF_CONVERSIONS__ -D__CUDA_NO_BFLOAT16_CONVERSIONS__
  -D__CUDA_NO_HALF2_OPERATORS__ --expt-relaxed-constexpr
  -DTORCH_EXTENSION_NAME=spark3r_cuda_ci -D_GLIBCXX_USE_CXX11_ABI=1
  -DSPARK3R_SM90A=1  # the gencode list has sm_90a: the wgmma GEMM is compiled in
  "${includes[@]}"
)

echo "compile_csrc.sh: $("$nvcc_bin" --version | tail -1)"
export nvcc_bin out
export common_flags="${common[*]}"
compile_one() {
  local src="$1" log
  log="$out/$(basename "$src").log"
  # shellcheck disable=SC2086
  if "$nvcc_bin" $common_flags "$src" -o "$out/$(basename "$src").o" >"$log" 2>&1; then
    echo "=== $src: OK"
    # Keep the report short: one line per kernel and arch (registers / smem / spills).
    grep -E "Compiling entry|registers|spill" "$log" | sed -E 's/^ptxas info *: //' || true
  else
    echo "=== $src: FAILED" >&2
    cat "$log" >&2
    return 1
  fi
}
export -f compile_one

jobs="${SPARK3R_CSRC_JOBS:-$(nproc)}"
printf '%s\n' "$root"/csrc/*.cu "$root"/csrc/*.cpp | xargs -P "$jobs" -I{} bash -c 'compile_one "$@"' _ {}
echo "compile_csrc.sh: all csrc/ files compiled for sm_90a, sm_90 and sm_80"
