"""Backends: their names, what each can run, the static ``"auto"`` rule, and their modules.

Every backend is a module exposing the same four functions, validated inputs in (docs/spec.md):

- ``frame_stride_attention(q, k, v, *, num_frames, r_kv, scale) -> (B, H, Lq, D)``
- ``cosine_matches(metric, layout) -> (scores (B, n_src) fp32, best_dst (B, n_src) int64, finite (B, N) bool)``
- ``merge(x, plan)`` (0 in a row without members) and ``unmerge(y, plan)``

What a backend cannot run is decided here, once, before any kernel starts (:func:`unsupported`): kernels
assume their inputs fit. ``"auto"`` never times anything at run time: CPU tensors get ``"torch"``; CUDA
tensors get the per-op entry of :data:`AUTO_CUDA_BACKEND`, which records what ``bench/RESULTS.md`` measured
fastest, or the next backend that can run the inputs. ``SPARK3R_BACKEND`` overrides ``"auto"``.

Dtypes: the fused kernels run float32, float16 and bfloat16 (:data:`KERNEL_DTYPES`); the reference also takes
float64 (``gradcheck``), which ``"auto"`` routes to it and an explicit fused backend refuses with a ``TypeError``.

``"cuda"`` runs attention with the Triton kernel, which was faster than the csrc attention kernels on every
card measured and runs on every arch; so for attention ``"cuda"`` accepts what ``"triton"`` accepts on a GPU.

Inputs that require grad need a backend with a backward for the op (:data:`BACKWARD`, filled by
:mod:`spark3r_kernels.ops`): the reference has one for every op, and ``"triton"`` and ``"cuda"`` have the fused
Triton backward kernels (csrc has no backward: ``"cuda"`` trains with its merge and unmerge kernels and the
Triton attention). So ``"auto"`` picks the same fused backend with or without grad.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable

import torch

from .triton._interpreter import interpreting  # os only: Triton itself is imported by the kernel modules

__all__ = [
    "AUTO_CUDA_BACKEND",
    "BACKENDS",
    "BACKWARD",
    "KERNEL_DTYPES",
    "OPS",
    "check_name",
    "function",
    "has_backward",
    "requested",
    "resolve",
    "unsupported",
]

BACKENDS = ("auto", "torch", "triton", "cuda")
OPS = ("plan", "merge", "unmerge", "attention")

# Per op and GPU architecture (compute capability major); the None entry serves every other arch.
# Keep in step with bench/RESULTS.md. A "cuda" entry falls back to "triton" where the extension can neither
# load nor be built (no nvcc / ninja), and any entry to the next backend that can run the inputs.
AUTO_CUDA_BACKEND: dict[int | None, dict[str, str]] = {
    9: {"attention": "triton", "plan": "triton", "merge": "triton", "unmerge": "triton"},
    None: {"attention": "triton", "plan": "triton", "merge": "triton", "unmerge": "triton"},
}

# Head dims the fused attention kernels are built for; the reference takes any.
FUSED_HEAD_DIMS = (32, 64, 128)
# Dtypes the fused kernels run; the reference takes any floating dtype (float64 for gradcheck).
KERNEL_DTYPES = (torch.float32, torch.float16, torch.bfloat16)
_HALF = (torch.float16, torch.bfloat16)
# The 8-bit matching metric (``quantize_metric``): the plan of the reference and of Triton take it too.
FP8_METRIC = torch.float8_e4m3fn
# Triton attention puts b*H on grid axis 1, which CUDA caps at 65,535 programs.
_MAX_GRID_Y = 65535

# (op, backend) -> backward formula; see spark3r_kernels.ops.register_backward for each op's signature.
BACKWARD: dict[tuple[str, str], Callable] = {}

_MODULES = {"torch": "spark3r_kernels.reference", "triton": "spark3r_kernels.triton", "cuda": "spark3r_kernels.cuda"}
_FUNCTIONS: dict[tuple[str, str], Callable] = {}


def function(backend: str, name: str) -> Callable:
    """Backend ``backend``'s ``name`` (e.g. ``"merge"``): its module is imported on first use, once."""
    fn = _FUNCTIONS.get((backend, name))
    if fn is None:
        fn = _FUNCTIONS[(backend, name)] = getattr(importlib.import_module(_MODULES[backend]), name)
    return fn


def check_name(backend: object, argument: str = "backend") -> str:
    """``backend`` itself when it is one of :data:`BACKENDS`, else a ``ValueError`` naming ``argument``."""
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise ValueError(f"unknown {argument}={backend!r}; allowed: {', '.join(map(repr, BACKENDS))}")
    return backend


def _cuda_loadable() -> bool:
    from spark3r_kernels.cuda import _build

    return _build.loadable()


def _dtype_unsupported(backend: str, op: str, dtype: torch.dtype) -> str | None:
    """Why ``backend`` cannot run ``op`` in ``dtype`` (a ``TypeError`` at the API), or ``None``."""
    if backend == "torch":
        return None
    if op == "plan" and dtype == FP8_METRIC:
        if backend == "cuda":
            return (
                f"backend='cuda' runs {op} in float16 or bfloat16 on tensor cores, got the 8-bit metric ({dtype}); "
                "use backend='triton' (8-bit tensor-core matching) or 'torch'"
            )
        return None
    if dtype not in KERNEL_DTYPES:
        return (
            f"backend={backend!r} runs {op} in float32, float16 or bfloat16, got {dtype}; use backend='torch' "
            "(any floating dtype, float64 included) or backend='auto' (which picks it)"
        )
    if backend == "cuda" and op == "plan" and dtype not in _HALF:
        return (
            f"backend='cuda' runs {op} in float16 or bfloat16 on tensor cores, got {dtype}; cast (e.g. under "
            "torch.autocast) or use backend='triton' / 'torch'"
        )
    return None


def unsupported(
    backend: str,
    op: str,
    device: torch.device,
    dtype: torch.dtype,
    *,
    head_dim: int = 0,
    batch_heads: int = 0,
    needs_grad: bool = False,
) -> str | None:
    """Why ``backend`` cannot run ``op`` on such inputs, or ``None`` when it can."""
    if backend == "torch":
        return None
    if needs_grad and not has_backward(backend, op):
        return (
            f"backend={backend!r} has no backward for {op} but an input requires grad; use backend='torch' "
            "(differentiable) or backend='auto' (which picks it), or run under torch.no_grad()"
        )
    if backend == "cuda" and device.type != "cuda":
        return f"backend='cuda' needs CUDA tensors, got tensors on {device}; use backend='torch' on CPU"
    if backend == "triton" and device.type != "cuda" and not (device.type == "cpu" and interpreting()):
        return (
            f"backend='triton' needs CUDA tensors (or CPU tensors with TRITON_INTERPRET=1 set before "
            f"import), got tensors on {device}; use backend='torch' on CPU"
        )
    reason = _dtype_unsupported(backend, op, dtype)
    if reason is not None:
        return reason
    if op == "attention" and head_dim not in FUSED_HEAD_DIMS:
        return (
            f"backend={backend!r} runs attention for head dims {FUSED_HEAD_DIMS}, got D={head_dim}; "
            "use backend='torch' (any head dim)"
        )
    # The Triton attention, which "cuda" runs too, puts b*H on grid axis 1.
    if op == "attention" and batch_heads > _MAX_GRID_Y:
        return f"backend={backend!r} runs attention for B * H <= {_MAX_GRID_Y}, got {batch_heads}; split the batch"
    return None


def requested(backend: str) -> str:
    """``backend`` after the ``SPARK3R_BACKEND`` override of ``"auto"`` (``backend`` passed :func:`check_name`)."""
    env = os.environ.get("SPARK3R_BACKEND") if backend == "auto" else None
    return check_name(env, "SPARK3R_BACKEND (environment variable)") if env else backend


def has_backward(backend: str, *ops: str) -> bool:
    """Whether ``backend`` can run these ops on inputs that require grad."""
    return backend in ("auto", "torch") or all((op, backend) in BACKWARD for op in ops)


def resolve(backend: str, op: str, device: torch.device, dtype: torch.dtype, **limits) -> str:
    """The concrete backend for ``op`` (``"torch"``, ``"triton"`` or ``"cuda"``); ``ValueError`` when the
    requested one cannot run the inputs (``TypeError`` when it is their dtype). ``backend`` is what
    :func:`requested` returned; ``limits`` are :func:`unsupported`'s (head dim, B * H, whether grad is needed)."""
    if backend != "auto":
        reason = unsupported(backend, op, device, dtype, **limits)
        if reason is not None:
            raise (TypeError if reason == _dtype_unsupported(backend, op, dtype) else ValueError)(reason)
        return backend
    if device.type != "cuda":
        return "torch"
    major = torch.cuda.get_device_capability(device)[0]
    choice = AUTO_CUDA_BACKEND.get(major, AUTO_CUDA_BACKEND[None])[op]
    for name in dict.fromkeys((choice, "triton", "torch")):
        if name == "cuda" and not _cuda_loadable():
            continue
        if unsupported(name, op, device, dtype, **limits) is None:
            return name
    return "torch"
