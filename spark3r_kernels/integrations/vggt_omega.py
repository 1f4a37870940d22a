"""VGGT-Omega adapter: ``aggregator.inter_frame_blocks`` (24), of which the ``"global"`` ones (19) are hooked.

The register-attention blocks (2, 6, 9, 14, 20; ``inter_frame_attention_types[i] == "register"``) attend
only over the per-frame camera and register tokens: they are left alone and keep the original SDPA. Layer
indices are positions in the 24-block list (the ``"vggt_omega"`` preset skips the five). 17 special tokens
(1 camera + 16 register), patch 16; frame 0 is the reference frame. Early releases named the list
``global_blocks`` with modes ``"all"`` / ``"specials"`` in ``global_attn_modes``: both are recognised.

Note: with random weights the model outputs NaN until its ViT initialisation is applied (its qkv bias masks
are ``torch.empty``). The fused q/k prologue is on by default in the global layers (``fused_prologue=True``):
their q/k LayerNorm runs in the kernel and the reduced layers project only the rows they use. The frame
layers take their DINOv3 RoPE from tables, which the kernel does not mirror, so ``"all"`` adds nothing there.
"""

from __future__ import annotations

from collections.abc import Iterable

from torch import nn

from .base import ModelLayout, first_layout, int_attr
from .keep_layers import KeptLayersHandle, keep_read_layers

NAME = "vggt_omega"
DESCRIPTION = (
    "a module with .aggregator.inter_frame_blocks and .inter_frame_attention_types "
    "(or .global_blocks and .global_attn_modes)"
)
PATCH_SIZE = 16
NUM_SPECIAL = 17  # 1 camera + 16 register tokens per frame
_GLOBAL_MODES = ("global", "all")


def _blocks_and_modes(agg: nn.Module):
    names = (("inter_frame_blocks", "inter_frame_attention_types"), ("global_blocks", "global_attn_modes"))
    for blocks_name, modes_name in names:
        blocks = getattr(agg, blocks_name, None)
        modes = getattr(agg, modes_name, None)
        if isinstance(blocks, nn.ModuleList) and modes is not None and len(modes) == len(blocks):
            return blocks, list(modes)
    return None, None


def find_layout(model: nn.Module) -> ModelLayout | None:
    return first_layout(model, _layout_of)


def _layout_of(root: nn.Module) -> ModelLayout | None:
    agg = getattr(root, "aggregator", None)
    blocks, modes = (None, None) if agg is None else _blocks_and_modes(agg)
    if blocks is None:
        return None
    layers = {i: i for i in range(len(blocks)) if modes[i] in _GLOBAL_MODES}
    skipped = tuple(i for i in range(len(blocks)) if i not in layers)
    special = int_attr(agg, "patch_token_start", int_attr(agg, "patch_start_idx", NUM_SPECIAL))
    patch_size = int_attr(agg, "patch_size", PATCH_SIZE)
    return ModelLayout.of_blocks(
        NAME,
        blocks,
        layers,
        agg,
        patch_size=patch_size,
        num_special=special,
        num_layers=len(blocks),
        skipped=skipped,
        fused_prologue=True,
    )


def low_memory(model: nn.Module, *, keep: Iterable[int] = ()) -> KeptLayersHandle:
    """Store only the aggregator layers VGGT-Omega's heads read, with bit-identical outputs, until removed.

    VGGT-Omega's aggregator already stores ``None`` for the layers outside ``cached_layer_indices``; this
    narrows that set to the layers the heads read (the dense head's ``intermediate_layer_idx`` and the last)
    plus ``keep``. The released config caches exactly ``(4, 11, 17, 23)``, which is what its heads read, so
    there it changes nothing: its memory per frame is the aggregator's working set, not kept layers.

    Parameters
    ----------
    model : nn.Module
        A VGGT-Omega model (or a wrapper holding one): ``.aggregator`` with ``.cached_layer_indices``.
    keep : iterable of int
        More layers to keep cached (only among those the model caches itself).

    Returns
    -------
    KeptLayersHandle
        ``.kept_layers`` / ``.dropped_layers``; ``.remove()`` restores ``cached_layer_indices``.

    Raises
    ------
    ValueError
        No VGGT-Omega aggregator in ``model``; a layer index out of range; applied twice to one model.
    """
    return keep_read_layers(model, NAME, keep=keep)
