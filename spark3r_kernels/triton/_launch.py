"""What a launch of a kernel that builds tensor descriptors on the device needs, shared by the Triton launchers
and the Gluon ones (each Gluon launcher can be called on its own, and they import nothing from the Triton
kernels' modules)."""

from __future__ import annotations

import contextlib

import torch
import triton


def on_device(x: torch.Tensor):
    """Triton launches on the current device, and the descriptors' scratch is allocated there: make it x's."""
    return torch.cuda.device(x.device) if x.is_cuda else contextlib.nullcontext()


def _tma_scratch(size: int, alignment: int, stream: int | None) -> torch.Tensor:
    # Called inside the launch, under the launcher's on_device(...): "cuda" is the launch's device.
    return torch.empty(size, dtype=torch.int8, device="cuda")


def ensure_tma_allocator() -> None:
    """Device-side tensor descriptors need a scratch allocator; install one unless the user set their own."""
    try:
        from triton.runtime._allocation import NullAllocator, _allocator
    except ImportError:  # layout of a future Triton: set ours unconditionally
        triton.set_allocator(_tma_scratch)
        return
    if isinstance(_allocator.get(), NullAllocator):
        triton.set_allocator(_tma_scratch)
