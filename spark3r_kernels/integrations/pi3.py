"""pi3 adapter: ``decoder[i].attn`` for odd ``i`` (18 global layers of 36 blocks), 5 register tokens, patch 14.

The register tokens are shared by all frames and there is no reference frame, so frame 0 is merged like
any other (``protect_first_frame=False`` by default). pi3 imports ``scaled_dot_product_attention`` by name
into ``pi3.models.layers.attention``: that module attribute is patched (found from the attention class's
module), as well as ``torch.nn.functional``'s. pi3 casts q and k to v's dtype itself. Pi3X's
cross-attention modules are not hooked and keep the original SDPA. The even blocks attend within each frame
(``frame_attention``). The fused q/k prologue is on by default in both (``fused_prologue="all"``): it
mirrors pi3's ``FlashAttentionRope`` and ``RoPE2D`` (the RoPE in v's dtype, rounded where pi3 rounds, so the
fused q/k equal pi3's own), and pi3's eager LayerNorm + RoPE passes cost more than its attention at 1,000
frames (bench/RESULTS.md, whole model).
"""

from __future__ import annotations

import dataclasses

from torch import nn

from .base import ModelLayout, first_layout, int_attr

NAME = "pi3"
DESCRIPTION = "a module with .decoder (a ModuleList, odd blocks attend across frames), .register_token, .encoder"
PATCH_SIZE = 14
NUM_SPECIAL = 5


def find_layout(model: nn.Module) -> ModelLayout | None:
    return first_layout(model, _layout_of)


def _layout_of(root: nn.Module) -> ModelLayout | None:
    decoder = getattr(root, "decoder", None)
    if not isinstance(decoder, nn.ModuleList) or len(decoder) < 2:
        return None
    if not (hasattr(root, "register_token") and hasattr(root, "encoder")):
        return None
    patch_size, num_special = int_attr(root, "patch_size", PATCH_SIZE), int_attr(root, "patch_start_idx", NUM_SPECIAL)
    layers = {i // 2: i for i in range(1, len(decoder), 2)}  # the odd blocks attend across frames
    layout = ModelLayout.of_blocks(
        NAME,
        decoder,
        layers,
        root,
        patch_size=patch_size,
        num_special=num_special,
        protect_first_frame=False,
        fused_prologue="all",
    )
    if layout is None:
        return None
    frames = {i: decoder[i].attn for i in range(0, len(decoder), 2)}  # the even blocks, within each frame
    return dataclasses.replace(layout, frame_attention=frames)
