"""Gluon, Triton's dialect with explicit layouts, shared memory, barriers and partitions (Triton >= 3.5), and the
Hopper ops of the warp-specialized kernels, imported in one place. On an older Triton ``GLUON_AVAILABLE`` is
False and the names are None: only the Triton kernels run, and no Gluon kernel is defined."""

from __future__ import annotations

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

__all__ = [
    "GLUON_AVAILABLE",
    "async_copy",
    "fence_async_shared",
    "gl",
    "gluon",
    "mbarrier",
    "tma",
    "warpgroup_mma",
    "warpgroup_mma_wait",
]
