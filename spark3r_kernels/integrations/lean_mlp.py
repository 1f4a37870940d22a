"""Token MLPs without their activation's copy: the memory opt-ins' (``low_memory``) inference forward.

A ViT block's MLP runs over every token of the video at once. At 1,000 frames its hidden activations are the
largest tensors of the forward (DA3-Giant: 7.4 GiB per ``tokens x hidden`` buffer in bf16), and the module's own
forward holds one more of them than it needs: the activation's out-of-place result beside its input.

- GELU (``fc1 -> act -> drop -> fc2 -> drop``, DINOv2's ``Mlp``, as in DA3 and VGGT): the activation runs in
  place on fc1's output, so one buffer instead of two is live while it runs.
- SwiGLU (``w12 -> silu(x1) * x2 -> w3``, DINOv2's ``SwiGLUFFN`` and ``SwiGLUFFNFused`` without xformers, as in
  DA3-Giant): silu runs in place on the first half of w12's output and w12's output is freed before w3, so the
  peak is 3 hidden-sized buffers instead of 4 and w3 runs beside ``hidden`` alone.

The elementwise kernels are the same ones in place or not, and the GEMMs see the same contiguous inputs, so
the outputs are bit-identical. Only modules whose ``forward`` is the source text this mirrors (by digest) are
changed; any other implementation keeps its own forward. Autograd needs the activations' inputs: with
gradients flowing the module's own forward runs.
"""

from __future__ import annotations

import hashlib
import inspect
from collections.abc import Iterator

import torch
from torch import nn

__all__ = ["MIRRORED_MLPS", "lean_mlp_forward", "lean_mlp_modules"]

# sha256[:16] of the mirrored forward's source: DINOv2's Mlp.forward (the same text in depth-anything-3 0.1.1
# and VGGT) and SwiGLUFFN.forward (depth-anything-3 0.1.1).
MIRRORED_MLPS = {"5b4f91546b38f7ad": "gelu", "62d771469d627c5b": "swiglu"}


def _source_digest(fn) -> str | None:
    try:
        return hashlib.sha256(inspect.getsource(fn).encode()).hexdigest()[:16]
    except (OSError, TypeError):
        return None


def lean_mlp_modules(root: nn.Module) -> Iterator[tuple[nn.Module, str]]:
    """``(module, kind)`` for every MLP under ``root`` whose forward is one this module mirrors."""
    digests: dict[type, str | None] = {}
    for module in root.modules():
        cls = type(module)
        if cls not in digests:
            forward = getattr(cls, "forward", None)
            digests[cls] = _source_digest(forward) if forward is not None else None
        kind = MIRRORED_MLPS.get(digests[cls] or "")
        if kind is not None:
            yield module, kind


def lean_mlp_forward(mlp: nn.Module, kind: str, x: torch.Tensor) -> torch.Tensor:
    """``mlp(x)`` with the same ops on the same tensors, without the activation's out-of-place copy.

    x: (..., C) tokens; ``kind`` is ``"gelu"`` or ``"swiglu"`` (from :func:`lean_mlp_modules`).
    """
    needs_grad = torch.is_grad_enabled() and (x.requires_grad or any(p.requires_grad for p in mlp.parameters()))
    if needs_grad:
        return type(mlp).forward(mlp, x)
    if kind == "gelu":
        h = mlp.fc1(x)
        act = mlp.act  # another activation than nn.GELU: the module's own call
        h = torch.ops.aten.gelu_(h, approximate=act.approximate) if type(act) is nn.GELU else act(h)
        return mlp.drop(mlp.fc2(mlp.drop(h)))
    x12 = mlp.w12(x)
    x1, x2 = x12.chunk(2, dim=-1)
    hidden = torch.nn.functional.silu(x1, inplace=True) * x2
    del x12, x1, x2
    return mlp.w3(hidden)
