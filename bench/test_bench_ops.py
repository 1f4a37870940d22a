"""pytest-benchmark microbenchmarks of every op and backend: ``python -m pytest bench/ --benchmark-only``.

Shapes are CPU-sized unless a GPU is present (then VGGT-shaped at S=200). Not part of the test suite
(``testpaths = tests``); results: ``--benchmark-json``/``--benchmark-autosave``.
"""

import pytest
import torch

import spark3r_kernels as sk
from spark3r_kernels.synthetic import video_like_qkv

ON_GPU = torch.cuda.is_available()
DEVICE = "cuda" if ON_GPU else "cpu"
S, GRID, HEADS = (200, 37, 16) if ON_GPU else (24, 6, 2)
R_Q, R_KV = 2, 5
BACKENDS = ["torch", "triton", "cuda"] if ON_GPU else ["torch"]


@pytest.fixture(scope="module")
def problem():
    q, k, v = video_like_qkv(
        1, HEADS, S, 5 + GRID * GRID, 64, device=DEVICE, dtype=torch.bfloat16 if ON_GPU else torch.float32
    )
    plan = sk.plan_merge(q, num_frames=S, r_q=R_Q, backend="torch")
    return q, k, v, plan


def _run(benchmark, fn):
    def call():
        out = fn()
        if ON_GPU:
            torch.cuda.synchronize()
        return out

    return benchmark(call)


# "cuda" runs attention with the Triton kernel: timed once, as "triton".
@pytest.mark.parametrize("backend", [b for b in BACKENDS if b != "cuda"])
def test_bench_frame_stride_attention(benchmark, problem, backend):
    q, k, v, plan = problem
    q_m = sk.merge(q, plan, backend="torch")
    _run(benchmark, lambda: sk.frame_stride_attention(q_m, k, v, num_frames=S, r_kv=R_KV, backend=backend))


@pytest.mark.parametrize("backend", BACKENDS)
def test_bench_plan_merge(benchmark, problem, backend):
    q, _, _, _ = problem
    _run(benchmark, lambda: sk.plan_merge(q, num_frames=S, r_q=R_Q, backend=backend))


@pytest.mark.parametrize("backend", BACKENDS)
def test_bench_merge_unmerge(benchmark, problem, backend):
    q, _, _, plan = problem
    _run(benchmark, lambda: sk.unmerge(sk.merge(q, plan, backend=backend), plan, backend=backend))


@pytest.mark.parametrize("backend", BACKENDS)
def test_bench_asym_sdpa(benchmark, problem, backend):
    q, k, v, _ = problem
    _run(benchmark, lambda: sk.asym_sdpa(q, k, v, num_frames=S, r_q=R_Q, r_kv=R_KV, backend=backend))
