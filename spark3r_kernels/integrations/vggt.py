"""VGGT adapter: ``aggregator.global_blocks[i].attn`` (24 global layers), 5 special tokens, patch 14.

VGGT's attention calls ``F.scaled_dot_product_attention``; under bf16 autocast it hands fp32 q, k (after its
q/k norm and RoPE) and a bf16 v, which the dispatcher casts as autocast does. Frame 0 is the reference frame.
"""

from __future__ import annotations

from torch import nn

from .base import ModelLayout, first_layout, int_attr

NAME = "vggt"
DESCRIPTION = "a module with .aggregator.global_blocks (VGGT: 24 blocks, each with .attn)"
PATCH_SIZE = 14
NUM_SPECIAL = 5  # 1 camera + 4 register tokens per frame


def find_layout(model: nn.Module) -> ModelLayout | None:
    return first_layout(model, _layout_of)


def _layout_of(root: nn.Module) -> ModelLayout | None:
    agg = getattr(root, "aggregator", None)
    blocks = getattr(agg, "global_blocks", None)
    if not isinstance(blocks, nn.ModuleList) or not hasattr(agg, "frame_blocks"):
        return None
    # VGGT-Omega's aggregator also has global_blocks in old releases, with per-block attention modes.
    if hasattr(agg, "global_attn_modes") or hasattr(agg, "inter_frame_blocks"):
        return None
    patch_size, num_special = int_attr(agg, "patch_size", PATCH_SIZE), int_attr(agg, "patch_start_idx", NUM_SPECIAL)
    layers = {i: i for i in range(len(blocks))}
    frames = agg.frame_blocks if isinstance(agg.frame_blocks, nn.ModuleList) else None
    return ModelLayout.of_blocks(
        NAME,
        blocks,
        layers,
        agg,
        patch_size=patch_size,
        num_special=num_special,
        fused_prologue=True,
        frame_blocks=frames,
    )
