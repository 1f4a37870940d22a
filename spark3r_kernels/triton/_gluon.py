"""Gluon, Triton's dialect with explicit layouts, shared memory, barriers and partitions (Triton >= 3.5), and the
Hopper ops of the warp-specialized kernels, imported in one place. On an older Triton ``GLUON_AVAILABLE`` is
False and the names are None: only the Triton kernels run, and no Gluon kernel is defined.

Gluon is experimental: its API changes between Triton releases, and these kernels are written against Triton
3.6's. So where a Gluon kernel runs only because it is preferred (``SPARK3R_*_KERNEL=warp_specialized``) or is
a default, a failure to *compile* it (Triton's front end, its MLIR passes, ptxas, or a launch that does not fit
the SM's resources) is not the user's error: :func:`fall_back` warns once and the Triton kernel of that family
runs instead for the rest of the process. An explicit ``kernel="warp_specialized"`` raises it. Errors raised
while a compiled kernel runs are never caught.
"""

from __future__ import annotations

import traceback
import warnings

import triton

try:
    from triton.experimental import gluon
    from triton.experimental.gluon import language as gl
    from triton.experimental.gluon.language.nvidia.ampere import async_copy
    from triton.experimental.gluon.language.nvidia.hopper import (
        fence_async_shared,
        mbarrier,
        tma,
        warpgroup_mma,
        warpgroup_mma_wait,
    )

    GLUON_AVAILABLE = hasattr(gl, "warp_specialize")
except ImportError:
    gluon = gl = async_copy = fence_async_shared = mbarrier = tma = warpgroup_mma = warpgroup_mma_wait = None
    GLUON_AVAILABLE = False


def compile_failure(exc: BaseException) -> bool:
    """Whether ``exc`` was raised while Triton compiled (or fitted the resources of) a kernel, not while it ran."""
    try:
        from triton.compiler.errors import CompilationError
        from triton.runtime.errors import OutOfResources, PTXASError
    except ImportError:  # another Triton layout: judge by where it was raised
        pass
    else:
        if isinstance(exc, (CompilationError, OutOfResources, PTXASError)):
            return True
    # The MLIR pass managers raise plain RuntimeErrors from inside triton/compiler and the backends' compiler.py.
    frames = [f.filename.replace("\\", "/") for f in traceback.extract_tb(exc.__traceback__)]
    return any("/triton/compiler/" in f or ("/triton/backends/" in f and f.endswith("/compiler.py")) for f in frames)


# Releases whose Gluon API the kernels are written for and were tested on: a Gluon kernel is a default only on
# these (a compile that succeeds on another release is no proof that its layouts and barriers mean the same).
TESTED_TRITON_RELEASES = ("3.6",)


def tested_triton(version: str | None = None) -> bool:
    """Whether ``version`` (default: the installed Triton's) is one of :data:`TESTED_TRITON_RELEASES`."""
    parts = (version or triton.__version__).split(".")
    return ".".join(parts[:2]) in TESTED_TRITON_RELEASES


# family ("attention", "matching", "backward") -> why its Gluon kernel is not tried again in this process
_FAILED: dict[str, str] = {}


def failed(family: str) -> bool:
    """Whether the Gluon kernel of ``family`` failed to compile earlier in this process (it runs Triton now)."""
    return family in _FAILED


def fall_back(family: str, exc: BaseException) -> bool:
    """After the Gluon kernel of ``family`` raised ``exc``: True (warned once, recorded) if it was a compile
    failure, so the caller runs the Triton kernel instead; False if the caller must re-raise it."""
    if not compile_failure(exc):
        return False
    if family not in _FAILED:
        last_line = (str(exc).strip().splitlines() or [""])[-1][:300]  # Triton puts the message after the source
        _FAILED[family] = f"{type(exc).__name__}: {last_line}"
        warnings.warn(
            f"spark3r_kernels: the warp-specialized (Gluon) {family} kernel failed to compile on Triton "
            f"{triton.__version__} ({_FAILED[family]}); its Triton kernel runs instead in this process. "
            f"kernel='warp_specialized' raises the error itself.",
            RuntimeWarning,
            stacklevel=3,
        )
    return True


__all__ = [
    "GLUON_AVAILABLE",
    "TESTED_TRITON_RELEASES",
    "async_copy",
    "compile_failure",
    "failed",
    "fall_back",
    "fence_async_shared",
    "gl",
    "gluon",
    "mbarrier",
    "tested_triton",
    "tma",
    "warpgroup_mma",
    "warpgroup_mma_wait",
]
