"""Triton backend: fused inference kernels (on CPU only under ``TRITON_INTERPRET=1``).

Each op lives in its own module (kernel + launcher); they are imported on first use so that
``import spark3r_kernels`` never imports Triton.
"""

from __future__ import annotations

import importlib

_OWNERS = {
    "frame_stride_attention": ".attention",
    "cosine_matches": ".matching",
    "merge": ".merge",
    "unmerge": ".merge",
}

__all__ = sorted(_OWNERS)


def __getattr__(name: str):
    if name in _OWNERS:
        return getattr(importlib.import_module(_OWNERS[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ``merge`` names both a submodule and a function. The first import of the submodule sets the package
# attribute ``merge`` to the module, shadowing the lazy lookup above (``backend_module("triton").merge``
# then returned a module). Binding the two functions here, after that import, keeps them the attributes.
from .merge import merge, unmerge  # noqa: E402, F401
