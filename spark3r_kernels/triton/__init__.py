"""Triton backend: fused inference kernels (on CPU only under ``TRITON_INTERPRET=1``).

Each op lives in its own module (kernel + launcher); they are imported on first use so that
``import spark3r_kernels`` never imports Triton.
"""

from __future__ import annotations

import importlib

_OWNERS = {
    "frame_stride_attention": ".attention",
    "cosine_matches": ".matching",
    "quantize_metric": ".matching",
    "merge": ".merge_unmerge",
    "unmerge": ".merge_unmerge",
    "qk_prologue": ".norm_rope",
}

__all__ = sorted(_OWNERS)


def __getattr__(name: str):
    if name in _OWNERS:
        return getattr(importlib.import_module(_OWNERS[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
