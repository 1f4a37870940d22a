"""Backend choice: ``"torch"`` (reference), ``"triton"``, ``"cuda"`` and the static ``"auto"`` rule.

Every backend is a module exposing the same four functions, already-validated inputs in:

- ``frame_stride_attention(q, k, v, *, num_frames, r_kv, scale) -> (B, H, Lq, D)``
- ``cosine_matches(metric, layout) -> (scores (B, n_src) fp32, best_dst (B, n_src) int64)``
- ``merge(x, plan)`` and ``unmerge(y, plan)``

``"auto"`` never times anything at run time: CPU tensors (and inputs that require grad) get
``"torch"``; CUDA tensors get the per-op entry of :data:`AUTO_CUDA_BACKEND`, which records what
``bench/RESULTS.md`` measured fastest. ``SPARK3R_BACKEND`` overrides ``"auto"``.
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType

import torch

__all__ = ["AUTO_CUDA_BACKEND", "BACKENDS", "OPS", "backend_module", "resolve_backend"]

BACKENDS = ("auto", "torch", "triton", "cuda")
OPS = ("attention", "match", "merge", "unmerge")

# Per op and GPU architecture (compute capability major); the None entry serves every other arch.
# Keep in step with bench/RESULTS.md.
# Hopper (9), NVIDIA H200, 2026-12-15, one run: attention Triton 436-439 TF/s vs CUDA 356-363; matching CUDA
# (wgmma) 30.9 ms vs Triton 41.0 ms at S=1000; merge equal (1.37 ms); unmerge Triton 0.92 vs CUDA 1.04 ms.
# A "cuda" entry falls back to "triton" where the extension can neither load nor be built (no nvcc / ninja).
AUTO_CUDA_BACKEND: dict[int | None, dict[str, str]] = {
    9: {"attention": "triton", "match": "cuda", "merge": "triton", "unmerge": "triton"},
    None: {"attention": "triton", "match": "triton", "merge": "triton", "unmerge": "triton"},
}

_MODULES = {
    "torch": "spark3r_kernels.reference",
    "triton": "spark3r_kernels.triton",
    "cuda": "spark3r_kernels.cuda",
}


def backend_module(name: str) -> ModuleType:
    """Import (lazily) the module implementing backend ``name``."""
    return importlib.import_module(_MODULES[name])


def _check_name(backend: object, argument: str = "backend") -> str:
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise ValueError(f"unknown {argument}={backend!r}; allowed: {', '.join(map(repr, BACKENDS))}")
    return backend


def _cuda_loadable() -> bool:
    from spark3r_kernels.cuda import _build

    return _build.loadable()


def _triton_interpreter_on() -> bool:
    return os.environ.get("TRITON_INTERPRET", "0") not in ("", "0")


def resolve_backend(backend: str, op: str, *tensors: torch.Tensor | None) -> str:
    """Concrete backend for ``op`` on ``tensors`` (raises ``ValueError`` when it cannot run them)."""
    _check_name(backend)
    present = [t for t in tensors if t is not None]
    device = present[0].device
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in present)
    if backend == "auto":
        env = os.environ.get("SPARK3R_BACKEND")
        if env:
            backend = _check_name(env, "SPARK3R_BACKEND (environment variable)")
    if backend == "auto":
        if device.type != "cuda" or needs_grad:
            return "torch"
        major = torch.cuda.get_device_capability(device)[0]
        choice = AUTO_CUDA_BACKEND.get(major, AUTO_CUDA_BACKEND[None])[op]
        if choice == "cuda" and not _cuda_loadable():
            choice = "triton"
        return choice
    if backend == "torch":
        return backend
    if needs_grad:
        raise ValueError(
            f"backend={backend!r} is inference-only but an input requires grad; use backend='torch' "
            "(differentiable) or backend='auto' (which picks it), or run under torch.no_grad()"
        )
    if backend == "cuda" and device.type != "cuda":
        raise ValueError(f"backend='cuda' needs CUDA tensors, got tensors on {device}; use backend='torch' on CPU")
    if backend == "triton" and device.type != "cuda" and not (device.type == "cpu" and _triton_interpreter_on()):
        raise ValueError(
            f"backend='triton' needs CUDA tensors (or CPU tensors with TRITON_INTERPRET=1 set before "
            f"import), got tensors on {device}; use backend='torch' on CPU"
        )
    return backend
