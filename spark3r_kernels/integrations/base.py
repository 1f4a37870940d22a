"""What an adapter tells the dispatcher about one model family: :class:`ModelLayout`.

An adapter is a module exposing ``NAME`` (its preset name), ``DESCRIPTION`` (the module paths it looks
for, shown in error messages) and ``find_layout(model) -> ModelLayout | None``, which duck-types the
module tree (no third-party import, no copied code). Everything model-specific lives there; the
dispatcher only reads the layout. The common steps are here: :func:`first_layout` tries the model and each
submodule, :meth:`ModelLayout.of_blocks` builds the layout of a list of blocks with ``.attn`` modules.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import torch
from torch import nn

__all__ = ["ModelLayout", "by_name_sdpa_sites", "first_layout", "frames_and_size", "int_attr", "iter_candidates"]

SDPA_NAME = "scaled_dot_product_attention"


@dataclass(frozen=True, eq=False)
class ModelLayout:
    """Facts about one model instance that the dispatcher needs.

    Attributes
    ----------
    family : str
        Adapter name (``"vggt"``, ``"pi3"``, ``"da3"``, ``"vggt_omega"``); also the default preset.
    num_layers : int
        Number of blocks in the model's list of cross-frame blocks (docs/spec.md, section 4), checked against the
        preset's ``num_layers``.
    attention : dict[int, nn.Module]
        Layer index (position in that list) -> the attention module whose SDPA call is global. Blocks that
        attend across frames but not over the full token grid (VGGT-Omega's register attention) are absent.
    input_module : nn.Module
        The module whose forward receives the images, ``(B, S, 3, H, W)`` or ``(S, 3, H, W)``.
    patch_size : int
        Pixels per patch side: the patch grid is ``(H // patch_size, W // patch_size)``.
    num_special : int
        Special tokens at the start of every frame in the global attention.
    protect_first_frame : bool
        Default of the merge option: ``True`` where frame 0 is the model's reference frame.
    sdpa_sites : tuple of (module, attribute name)
        Where the model looks up ``scaled_dot_product_attention`` at call time; patched while a handle is
        active. ``torch.nn.functional`` is always one; a module that imported the function by name is another.
    skipped : tuple of int
        Cross-frame blocks the adapter leaves alone (e.g. VGGT-Omega's register-attention layers).
    fused_prologue : bool or "all"
        Default of the ``fused_prologue`` option (:mod:`.prologue`): ``"all"`` (global and frame attention) or
        ``True`` (global attention) where the attention modules are the DINOv2-style ``Attention`` with
        LayerNorm q/k norms and 2-D RoPE that the fused kernel mirrors, ``False`` elsewhere.
    frame_attention : dict[int, nn.Module]
        The frame (per-frame, local) attention modules, by the index of their block in the model's list of
        blocks that holds them (DA3 ``blocks[i]``, VGGT ``frame_blocks[i]``); the ``fused_prologue="all"`` option
        fuses their prologue too. Empty where the adapter does not list them.
    """

    family: str
    num_layers: int
    attention: dict[int, nn.Module]
    input_module: nn.Module
    patch_size: int
    num_special: int
    protect_first_frame: bool = True
    sdpa_sites: tuple[tuple[object, str], ...] = field(default=())
    skipped: tuple[int, ...] = ()
    fused_prologue: bool | str = False
    frame_attention: dict[int, nn.Module] = field(default_factory=dict)

    @classmethod
    def of_blocks(
        cls,
        family: str,
        blocks: nn.ModuleList,
        layers: dict[int, int],
        input_module: nn.Module,
        *,
        patch_size: int,
        num_special: int,
        protect_first_frame: bool = True,
        num_layers: int | None = None,
        skipped: tuple[int, ...] = (),
        fused_prologue: bool | str = False,
        frame_blocks: nn.ModuleList | None = None,
    ) -> ModelLayout | None:
        """The layout whose global attention modules are ``blocks[layers[i]].attn`` for layer ``i``, or ``None``
        when a block lacks ``.attn`` (not the model family expected). ``num_layers`` defaults to the number of
        layers; the SDPA sites are found from the attention modules' classes. ``frame_blocks``: the blocks of
        frame attention, whose ``.attn`` modules become ``frame_attention``."""
        if not all(hasattr(b, "attn") for b in blocks):
            return None
        attention = {layer: blocks[i].attn for layer, i in layers.items()}
        num_layers = len(attention) if num_layers is None else num_layers
        sites = by_name_sdpa_sites(attention.values())
        frames = {} if frame_blocks is None else {i: b.attn for i, b in enumerate(frame_blocks) if hasattr(b, "attn")}
        return cls(
            family,
            num_layers,
            attention,
            input_module,
            patch_size,
            num_special,
            protect_first_frame,
            sites,
            skipped,
            fused_prologue,
            frames,
        )

    def patch_grid(self, image_hw: tuple[int, int]) -> tuple[int, int]:
        """``(h, w)`` patch grid of an ``(H, W)`` image."""
        return image_hw[0] // self.patch_size, image_hw[1] // self.patch_size

    def tokens_per_frame(self, image_hw: tuple[int, int]) -> int:
        """``P = num_special + h * w`` tokens per frame in the global attention."""
        h, w = self.patch_grid(image_hw)
        return self.num_special + h * w


def iter_candidates(model: nn.Module) -> Iterator[nn.Module]:
    """The model itself, then its submodules (a wrapper such as DA3's API class holds the network)."""
    yield model
    for _, module in model.named_modules():
        if module is not model:
            yield module


def first_layout(model: nn.Module, layout_of: Callable[[nn.Module], ModelLayout | None]) -> ModelLayout | None:
    """``layout_of`` of the model itself, else of the first submodule it recognises (see :func:`iter_candidates`)."""
    for root in iter_candidates(model):
        layout = layout_of(root)
        if layout is not None:
            return layout
    return None


def int_attr(module: nn.Module, name: str, default: int) -> int:
    """``module.name`` when it is an int (not a bool), else ``default``: model attributes read for the layout."""
    value = getattr(module, name, default)
    return value if isinstance(value, int) and not isinstance(value, bool) else default


def by_name_sdpa_sites(attention_modules) -> tuple[tuple[object, str], ...]:
    """``torch.nn.functional`` plus every module defining one of the attention classes (or a base class)
    that holds its own global ``scaled_dot_product_attention`` (``from torch.nn.functional import ...``)."""
    sites: list[tuple[object, str]] = [(torch.nn.functional, SDPA_NAME)]
    seen = {id(torch.nn.functional)}
    for module in attention_modules:
        for cls in type(module).__mro__:
            mod = sys.modules.get(cls.__module__)
            if mod is None or id(mod) in seen:
                continue
            seen.add(id(mod))
            if callable(getattr(mod, SDPA_NAME, None)):
                sites.append((mod, SDPA_NAME))
    return tuple(sites)


def _image_tensor(args: tuple, kwargs: dict) -> torch.Tensor | None:
    for value in args:
        if isinstance(value, torch.Tensor):
            return value
    for key in ("images", "imgs", "x", "image"):
        value = kwargs.get(key)
        if isinstance(value, torch.Tensor):
            return value
        if isinstance(value, dict) and isinstance(value.get("images"), torch.Tensor):
            return value["images"]
    for value in args:
        if isinstance(value, dict) and isinstance(value.get("images"), torch.Tensor):
            return value["images"]
    return None


def frames_and_size(args: tuple, kwargs: dict, what: str) -> tuple[int, int, tuple[int, int]]:
    """``(B, S, (H, W))`` from a forward call's images: ``(B, S, 3, H, W)`` or ``(S, 3, H, W)`` (B = 1).

    Raises ``ValueError`` naming ``what`` (the module) when no such tensor is among the arguments.
    """
    images = _image_tensor(args, kwargs)
    if images is None or images.dim() not in (4, 5):
        got = "no tensor" if images is None else f"a tensor of shape {tuple(images.shape)}"
        raise ValueError(
            f"spark3r_kernels.accelerate reads the frame count from the images passed to {what}, expected "
            f"(B, S, 3, H, W) or (S, 3, H, W), got {got}"
        )
    if images.dim() == 4:
        S, _, H, W = images.shape
        return 1, int(S), (int(H), int(W))
    B, S, _, H, W = images.shape
    return int(B), int(S), (int(H), int(W))
