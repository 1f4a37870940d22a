"""VGGT adapter: ``aggregator.global_blocks[i].attn`` (24 global layers), 5 special tokens, patch 14.

VGGT's attention calls ``F.scaled_dot_product_attention``; under bf16 autocast it hands fp32 q, k (after its
q/k norm and RoPE) and a bf16 v, which the dispatcher casts as autocast does. Frame 0 is the reference frame.
"""

from __future__ import annotations

from collections.abc import Iterable

from torch import nn

from .base import ModelLayout, first_layout, int_attr
from .keep_layers import KeptLayersHandle, keep_read_layers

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
        # Global and frame attention, as for DA3: every VGGT block (frame and global) has the q/k LayerNorm and
        # 2-D RoPE the kernel mirrors, so fusing both saves the eager fp32 passes in all 48 attention modules.
        fused_prologue="all",
        frame_blocks=frames,
    )


def low_memory(model: nn.Module, *, keep: Iterable[int] = ()) -> KeptLayersHandle:
    """Run VGGT over long videos in less memory, with bit-identical outputs, until removed.

    >>> with sk.integrations.vggt.low_memory(model):   # composes with sk.accelerate
    ...     out = model(images)                        # same tensors, lower peak memory

    The aggregator keeps the ``cat([frame, global])`` output of each of its 24 layers for the heads (fp32
    ``(B, S, P, 2C)`` under bf16 autocast: 8.5 MB per frame and layer at 518 x 392); the heads read four
    (the DPT heads' ``intermediate_layer_idx`` ``[4, 11, 17, 23]``; the camera head reads the last). While active,
    only the layers the model's heads read (found from the instance, see
    :func:`~spark3r_kernels.integrations.keep_layers.find_read_layers`) plus ``keep`` are stored; the others
    become empty ``(B, S, P, 0)`` tensors as soon as their block has run. Only storage changes, never an op,
    so every output is bit-identical. At 518 x 392 under bf16 autocast the tensor shapes put the peak
    (reached in the last global block) at about 228 MiB per frame without it (23 stored layers) and 66 MiB
    with it (3 stored layers; the rest is that block's working set, the patch tokens and the images), i.e.
    about 69 GiB at 1,000 frames with the 4.7 GiB of fp32 weights. Without gradients the blocks' MLPs also
    run their GELU in place (:mod:`~spark3r_kernels.integrations.lean_mlp`): one ``tokens x 4C`` buffer
    less at an MLP's peak, 7.9 GiB at 1,000 frames in bf16 (computed). VGGT's heads already run over chunks
    of 8 frames, so they are left alone.

    Parameters
    ----------
    model : nn.Module
        A VGGT model (or a wrapper holding one): a module with ``.aggregator`` (VGGT's Aggregator).
    keep : iterable of int
        More aggregator layers to store in full (for a head of your own that reads them).

    Returns
    -------
    KeptLayersHandle
        ``.kept_layers`` / ``.dropped_layers``; ``.remove()`` restores the aggregator; a context manager.
        While active, calling the aggregator alone returns width-0 tensors for the dropped layers.

    Raises
    ------
    ValueError
        No VGGT aggregator in ``model``; a layer index out of range; applied twice to one model; the
        aggregator's output is not the list of per-layer outputs this relies on (another implementation).
    """
    return keep_read_layers(model, NAME, keep=keep)
