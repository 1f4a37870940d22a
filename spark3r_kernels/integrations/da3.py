"""Depth-Anything-3 adapter: ``backbone.pretrained.blocks[i].attn`` for ``i >= alt_start`` and odd ``i``.

DA3-Giant (40 blocks, ``alt_start = 13``) has 14 global layers; smaller configs have fewer (DA3-Small: 4),
so the ``"da3"`` preset fits Giant only and others need a ``Preset`` of their own. One special token per
frame (the camera token written over the class token), patch 14. With S >= 3 frames DA3 moves its chosen
reference view to frame 0 before the global layers, so frame 0 stays protected. The images are read from
the backbone's input (``(B, S, 3, H, W)``), whichever wrapper (API class, nested model) holds it.
"""

from __future__ import annotations

from torch import nn

from .base import ModelLayout, by_name_sdpa_sites, iter_candidates

NAME = "da3"
DESCRIPTION = "a module with .backbone.pretrained.blocks and .backbone.pretrained.alt_start != -1 (DA3's DinoV2)"
PATCH_SIZE = 14


def find_layout(model: nn.Module) -> ModelLayout | None:
    for root in iter_candidates(model):
        backbone = getattr(root, "backbone", None)
        vit = getattr(backbone, "pretrained", None)
        blocks = getattr(vit, "blocks", None)
        alt_start = getattr(vit, "alt_start", -1)
        if not isinstance(blocks, nn.ModuleList) or not isinstance(alt_start, int) or alt_start < 0:
            continue
        if not all(hasattr(b, "attn") for b in blocks):
            continue
        global_blocks = [i for i in range(len(blocks)) if i >= alt_start and i % 2 == 1]
        attention = {layer: blocks[i].attn for layer, i in enumerate(global_blocks)}
        patch = getattr(vit, "patch_size", PATCH_SIZE)
        registers = getattr(vit, "num_register_tokens", 0)
        return ModelLayout(
            family=NAME,
            num_layers=len(attention),
            attention=attention,
            input_module=backbone,
            patch_size=patch if isinstance(patch, int) else PATCH_SIZE,
            num_special=1 + (registers if isinstance(registers, int) else 0),
            protect_first_frame=True,
            sdpa_sites=by_name_sdpa_sites(attention.values()),
        )
    return None
