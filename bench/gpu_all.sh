#!/usr/bin/env bash
# One device call: GPU parity suite, the benchmark table (Triton and CUDA columns), then each kernel's own
# bench script. Every stage has its own time limit so a slow one cannot take the rest down; logs go to $OUT
# (at most 8 files come back: keep it so).
#   usage (device machine): bash bench/gpu_all.sh          stages: STAGES="tests cudatests table cudabench attn match"
#   SKIP_CUDA_BUILD=1: no CUDA extension (Triton only); TABLE_TIMEOUT=s: the table stage's limit (default 150);
#   CUDA_VARIANTS=0,9,10,11,12,13: the attention variants bench/gpu_cuda.py times;
#   TRITON_TESTS_TIMEOUT=s (default 170: on an H200 the suite had not finished at 100 s)
set -uo pipefail
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1
OUT=${OUT:-bench/out}
mkdir -p "$OUT" /tmp/spark3r_bench
STAGES=${STAGES:-"tests cudatests table cudabench attn match"}
t0=$(date +%s)
stamp() { echo "[gpu_all +$(( $(date +%s) - t0 ))s] $*"; }
want() { [[ " $STAGES " == *" $1 "* ]]; }

{ nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm --format=csv
  python -c "import torch, triton; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'triton', triton.__version__)"
  nvcc --version | tail -1; } 2>&1

# The CUDA extension compiles on the CPUs while the GPU runs the Triton stages.
if [[ ${SKIP_CUDA_BUILD:-0} == 1 ]]; then echo "CUDA build skipped" >/tmp/spark3r_bench/cuda_build.log; build_pid=$BASHPID
else ( python -c "import torch; from spark3r_kernels.cuda import _build; _build.load(torch.device('cuda')); print('cuda extension built')" \
  >/tmp/spark3r_bench/cuda_build.log 2>&1 ) &
build_pid=$!
fi

if want tests; then
  stamp "GPU parity tests (Triton)"
  timeout ${TRITON_TESTS_TIMEOUT:-170} python -m pytest -q -p no:cacheprovider tests/test_triton_attention.py tests/test_triton_matching.py \
    tests/test_triton_merge.py 2>&1 | tail -40 >"$OUT/pytest_triton.log"
  tail -5 "$OUT/pytest_triton.log"
fi
stamp "waiting for the CUDA build"
[[ $build_pid != "$BASHPID" ]] && wait $build_pid; cat /tmp/spark3r_bench/cuda_build.log | tail -5
if want cudatests; then
  stamp "GPU parity tests (CUDA backend)"
  SPARK3R_SKIP_CSRC_COMPILE=1 timeout 90 python -m pytest -q -p no:cacheprovider tests/test_cuda_backend.py 2>&1 \
    | tail -30 >"$OUT/pytest_cuda.log"
  tail -5 "$OUT/pytest_cuda.log"
  stamp "wgmma attention diagnosis"  # appended to pytest_cuda.log: at most 8 files come back
  timeout 40 python bench/gpu_wgmma_check.py 2>&1 | tail -20 | tee -a "$OUT/pytest_cuda.log"
fi
if want table; then
  stamp "benchmark table"
  backends="triton"; grep -q "cuda extension built" /tmp/spark3r_bench/cuda_build.log && backends="triton cuda"
  # fixed Triton attention config (128x128, 8 warps, 2 stages): autotuning every shape would not fit here
  SPARK3R_TRITON_AUTOTUNE=0 timeout ${TABLE_TIMEOUT:-150} python -m spark3r_kernels bench --backends $backends --dense-frames 100 200 --out "$OUT" 2>&1 | tee "$OUT/table.log" | tail -45
fi
if want cudabench; then
  stamp "CUDA backend script (parity tests + timing)"
  timeout 100 python bench/gpu_cuda.py --quick --out /tmp/spark3r_bench --test-timeout 50 --variants ${CUDA_VARIANTS:-0,9,10,11,12,13} \
    2>&1 | tail -70 >"$OUT/gpu_cuda.log"
  tail -30 "$OUT/gpu_cuda.log"
fi
if want attn; then
  stamp "Triton attention script"
  timeout 80 python bench/gpu_attention.py --out /tmp/spark3r_bench 2>&1 | tail -60 >"$OUT/gpu_attention.log"
  tail -25 "$OUT/gpu_attention.log"
fi
if want match; then
  stamp "Triton matching script"
  timeout 60 python bench/gpu_matching.py --out /tmp/spark3r_bench 2>&1 | tail -60 >"$OUT/gpu_matching.log"
  tail -25 "$OUT/gpu_matching.log"
fi
stamp "done"
