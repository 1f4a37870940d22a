"""Running the compiled kernels, unchanged, under Triton's CPU interpreter (``TRITON_INTERPRET=1``).

The interpreter executes a kernel's Python body with NumPy arrays; every scalar (a kernel argument, a
loaded value, a reduction) is a 1-element array, and Triton 3.6 turns one into a Python int for a loop
bound (``tl.range(0, n)``) with ``int(array)``. NumPy 2.4 refuses that conversion for arrays with a
dimension (it was deprecated since 1.25), so every loop with a run-time trip count raised ``TypeError``.
Newer Triton converts through the array's single element instead; :func:`install` applies the same
conversion to an interpreter that lacks it. The kernels therefore keep the loops the GPU compiles
(``tl.range`` with run-time bounds, software-pipelined there) instead of interpreter-only variants.
"""

from __future__ import annotations

import os

__all__ = ["install", "interpreting"]


def interpreting() -> bool:
    """True when Triton kernels run under the interpreter (read when a kernel module is imported)."""
    return os.environ.get("TRITON_INTERPRET", "0") not in ("", "0")


def _int_of_one_element_array_fails() -> bool:
    import numpy as np

    try:
        int(np.ones(1, dtype=np.int32))
    except TypeError:
        return True
    return False


def install() -> None:
    """Make scalar tensors usable as ``range`` bounds in the interpreter (idempotent, no-op when not needed)."""
    if not interpreting() or not _int_of_one_element_array_fails():
        return
    try:
        from triton.runtime import interpreter
    except ImportError:  # a Triton without the interpreter module: nothing to adapt
        return
    patch_tensor = getattr(interpreter, "_patch_lang_tensor", None)
    if patch_tensor is None or getattr(patch_tensor, "_scalar_index", False):
        return

    def _patch_lang_tensor(tensor, scope):
        patch_tensor(tensor, scope)
        # The interpreter's scope restores attributes in reverse order: this override is undone first.
        scope.set_attr(tensor, "__index__", lambda self: int(self.handle.data.item()))

    _patch_lang_tensor._scalar_index = True
    interpreter._patch_lang_tensor = _patch_lang_tensor
