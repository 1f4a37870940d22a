"""Keep only the aggregator layers a VGGT-family model's heads read: :func:`keep_read_layers`.

VGGT's aggregator returns the outputs of all its alternating-attention layers, each ``cat([frame, global])``
tokens ``(B, S, P, 2C)`` (fp32 under bf16 autocast: 8.5 MB per frame at 518 x 392), and keeps them to the end
of the forward, while its heads read four of them (the DPT heads' ``intermediate_layer_idx``, ``[4, 11, 17,
23]``; the camera head reads the last). That list grows by about 0.2 GB per frame, which is what stops 1,000
frames on one 80 GB card. The aggregator builds that list itself, so the layers cannot be filtered from
outside after the fact; instead the two methods that run one frame / one global step are wrapped (instance
attributes shadowing the class methods, removed again by :meth:`KeptLayersHandle.remove`) and return an empty
``(B, S, P, 0)`` tensor in the place of each intermediate no head reads. The aggregator's own ``torch.cat``
then stores an empty tensor for that layer, so the list keeps its length and indices, the read layers are
the same tensors computed by the same ops, and every output is bit-identical. A head that reads a dropped
layer fails loudly (a width-0 tensor), never silently.

VGGT-Omega already stores ``None`` for the layers outside its ``aggregator.cached_layer_indices``; there the
handle narrows that set to the layers the heads read (the released config caches exactly those, so nothing
changes for it). pi3 keeps no per-layer list (only its last two decoder layers): nothing to drop.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable

import torch
from torch import nn

from .base import int_attr, iter_candidates
from .lean_mlp import lean_mlp_forward, lean_mlp_modules

__all__ = ["KeptLayersHandle", "find_read_layers", "keep_read_layers"]

_VGGT_STEPS = ("_process_frame_attention", "_process_global_attention")


def _is_vggt_aggregator(agg: object) -> bool:
    return (
        isinstance(agg, nn.Module)
        and isinstance(getattr(agg, "frame_blocks", None), nn.ModuleList)
        and isinstance(getattr(agg, "global_blocks", None), nn.ModuleList)
        and all(callable(getattr(type(agg), name, None)) for name in _VGGT_STEPS)
    )


def _is_omega_aggregator(agg: object) -> bool:
    return (
        isinstance(agg, nn.Module)
        and isinstance(getattr(agg, "frame_blocks", None), nn.ModuleList)
        and isinstance(getattr(agg, "cached_layer_indices", None), (set, frozenset, list, tuple))
    )


_KINDS = {"vggt": _is_vggt_aggregator, "vggt_omega": _is_omega_aggregator}
_WANTED = {
    "vggt": "a module with .aggregator (.frame_blocks, .global_blocks, ._process_frame_attention and "
    "._process_global_attention: VGGT's Aggregator)",
    "vggt_omega": "a module with .aggregator (.frame_blocks and .cached_layer_indices: VGGT-Omega's Aggregator)",
}


def _find_root(model: nn.Module, family: str) -> tuple[nn.Module, nn.Module] | None:
    """``(network, aggregator)``: the first module (the model or a submodule) whose ``.aggregator`` fits."""
    is_kind = _KINDS[family]
    for root in iter_candidates(model):
        agg = getattr(root, "aggregator", None)
        if is_kind(agg):
            return root, agg
    return None


def _num_layers(agg: nn.Module) -> int:
    return int_attr(agg, "depth", len(agg.frame_blocks))


def _as_layer(value: object, num_layers: int, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{what} must hold ints, got {value!r} ({type(value).__name__})")
    if not -num_layers <= value < num_layers:
        raise ValueError(f"{what} holds layer {value}, outside the aggregator's {num_layers} layers")
    return value % num_layers


def find_read_layers(model: nn.Module, aggregator: nn.Module, num_layers: int) -> tuple[int, ...]:
    """Aggregator layers the heads of ``model`` read, sorted, negative indices resolved.

    Every module outside the aggregator with an ``intermediate_layer_idx`` (VGGT's DPT depth / point heads,
    the track head's feature extractor; VGGT-Omega's dense head) adds its indices; the last layer is always
    read (VGGT's and VGGT-Omega's camera heads, and VGGT-Omega's forward, take ``aggregated_tokens_list[-1]``).
    """
    inside = {id(m) for m in aggregator.modules()}
    read = {num_layers - 1}
    for name, module in model.named_modules():
        if id(module) in inside:
            continue
        indices = getattr(module, "intermediate_layer_idx", None)
        if indices is None:
            continue
        what = f"{name or type(model).__name__}.intermediate_layer_idx"
        if not isinstance(indices, Iterable) or isinstance(indices, (str, bytes)):
            raise TypeError(f"{what} must be a list of ints, got {indices!r}")
        read.update(_as_layer(i, num_layers, what) for i in indices)
    return tuple(sorted(read))


class KeptLayersHandle:
    """Active :func:`keep_read_layers` on one aggregator; ``.remove()`` (or ``with``) restores it.

    Attributes
    ----------
    family : str
        ``"vggt"`` or ``"vggt_omega"``.
    num_layers : int
        Layers in the aggregator's output list.
    kept_layers : tuple of int
        Layers stored in full (what the heads read plus ``keep``).
    dropped_layers : tuple of int
        Layers stored as an empty tensor (VGGT) or ``None`` (VGGT-Omega) while active.
    calls : int
        Aggregator forwards run while active.
    lean_mlps : int
        The aggregator's block MLPs that run without their activation's copy while no gradient flows
        (:mod:`~spark3r_kernels.integrations.lean_mlp`; bit-identical).
    """

    def __init__(self, family: str, network: nn.Module, aggregator: nn.Module, kept: tuple[int, ...]) -> None:
        self.family = family
        self.network = network
        self.aggregator = aggregator
        self.num_layers = _num_layers(aggregator)
        self.kept_layers = kept
        self.dropped_layers = tuple(i for i in range(self.num_layers) if i not in kept)
        self.calls = 0
        self._methods: list[str] = []
        self._lean: list[nn.Module] = []
        self._hooks: list = []
        self._saved_cache: object = None
        self._active = False
        try:
            self._install()
        except Exception:
            self.remove()
            raise
        self._active = True

    @property
    def active(self) -> bool:
        return self._active

    def __enter__(self) -> KeptLayersHandle:
        return self

    def __exit__(self, *exc) -> None:
        self.remove()

    def __repr__(self) -> str:
        return (
            f"KeptLayersHandle({self.family}, kept layers {list(self.kept_layers)} of {self.num_layers}, "
            f"calls={self.calls}, active={self.active})"
        )

    def remove(self) -> None:
        """Take the wrappers off (idempotent): the aggregator runs and stores exactly as before."""
        while self._hooks:
            self._hooks.pop().remove()
        while self._methods:
            self.aggregator.__dict__.pop(self._methods.pop(), None)
        while self._lean:
            self._lean.pop().__dict__.pop("forward", None)
        if self._saved_cache is not None:
            self.aggregator.cached_layer_indices = self._saved_cache
            self._saved_cache = None
        self._active = False

    # -- installation
    def _install(self) -> None:
        agg = self.aggregator
        if self.family == "vggt":
            for name in _VGGT_STEPS:
                if name in agg.__dict__:
                    raise ValueError(f"{type(agg).__name__}.{name} is already overridden (low_memory applied twice?)")
            for name in _VGGT_STEPS:
                agg.__dict__[name] = self._wrap_step(getattr(type(agg), name).__get__(agg))
                self._methods.append(name)
        else:
            cached = agg.cached_layer_indices
            if getattr(agg, "_spark3r_kept_layers", None) is not None:
                raise ValueError(f"{type(agg).__name__}.cached_layer_indices is already narrowed (applied twice?)")
            self._saved_cache = cached
            agg.cached_layer_indices = type(cached)(i for i in cached if i % self.num_layers in self.kept_layers)
            # A marker, so that a second handle on the same aggregator is refused (removed with the handle).
            agg.__dict__["_spark3r_kept_layers"] = self.kept_layers
            self._methods.append("_spark3r_kept_layers")
        for module, kind in lean_mlp_modules(agg):
            if "forward" in module.__dict__:
                raise ValueError(f"{type(module).__name__}.forward is already overridden (low_memory applied twice?)")
            module.__dict__["forward"] = functools.partial(lean_mlp_forward, module, kind)
            self._lean.append(module)
        self._hooks.append(agg.register_forward_hook(self._check_output))

    @property
    def lean_mlps(self) -> int:
        return len(self._lean)

    def _wrap_step(self, original):
        kept = set(self.kept_layers)

        def step(tokens, *args, **kwargs):
            tokens, next_idx, intermediates = original(tokens, *args, **kwargs)
            # The step ran blocks next_idx - len(intermediates) .. next_idx - 1, one intermediate each.
            first = next_idx - len(intermediates)
            intermediates = [
                t if first + j in kept else t.new_empty((*t.shape[:-1], 0)) for j, t in enumerate(intermediates)
            ]
            return tokens, next_idx, intermediates

        return step

    def _check_output(self, module, args, output) -> None:
        self.calls += 1
        layers = output[0] if isinstance(output, tuple) and output else None
        if not isinstance(layers, list) or len(layers) != self.num_layers:
            got = type(layers).__name__ if not isinstance(layers, list) else f"a list of {len(layers)}"
            raise ValueError(
                f"low_memory expects {type(module).__name__} to return ([{self.num_layers} layer outputs], ...), "
                f"got {got}: a different implementation, whose outputs cannot be promised bit-identical"
            )
        for i in self.kept_layers:
            t = layers[i]
            if not isinstance(t, torch.Tensor) or t.dim() == 0 or t.shape[-1] == 0:
                raise ValueError(
                    f"low_memory kept layer {i} but {type(module).__name__} returned "
                    f"{None if t is None else tuple(getattr(t, 'shape', ()))} for it: a different implementation"
                )


def keep_read_layers(model: nn.Module, family: str, *, keep: Iterable[int] = ()) -> KeptLayersHandle:
    """Store only the aggregator layers ``model``'s heads read (plus ``keep``) until the handle is removed.

    Parameters
    ----------
    model : nn.Module
        A VGGT or VGGT-Omega model (or a wrapper holding one); found by duck-typing.
    family : {"vggt", "vggt_omega"}
    keep : iterable of int
        More layers to store in full (e.g. for a head of your own that reads them); negative indices count
        from the end. VGGT-Omega stores at most the layers of its own ``cached_layer_indices``.

    Returns
    -------
    KeptLayersHandle
        ``.kept_layers``, ``.dropped_layers``; ``.remove()`` restores the aggregator; a context manager.

    Raises
    ------
    ValueError
        No such aggregator in ``model``; a layer index outside the aggregator; applied twice to one model.
    TypeError
        ``model`` is not a module, or ``keep`` / a head's ``intermediate_layer_idx`` holds non-ints.
    """
    if family not in _KINDS:
        raise ValueError(f"family must be one of {sorted(_KINDS)}, got {family!r}")
    if not isinstance(model, nn.Module):
        raise TypeError(f"model must be a torch.nn.Module, got {type(model).__name__}")
    found = _find_root(model, family)
    if found is None:
        raise ValueError(f"{type(model).__name__} holds no {family} aggregator ({_WANTED[family]})")
    network, agg = found
    num_layers = _num_layers(agg)
    if isinstance(keep, (str, bytes)) or not isinstance(keep, Iterable):
        raise TypeError(f"keep must be an iterable of ints, got {keep!r}")
    extra = {_as_layer(i, num_layers, "keep") for i in keep}
    kept = set(find_read_layers(network, agg, num_layers)) | extra
    if family == "vggt_omega":
        # Narrowing only: a layer the model does not cache stays uncached (its own heads say so if they need it).
        kept &= {i % num_layers for i in agg.cached_layer_indices}
    return KeptLayersHandle(family, network, agg, tuple(sorted(kept)))
