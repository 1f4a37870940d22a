"""Plug Spark3R into real models without editing their code: :func:`accelerate`.

>>> handle = sk.accelerate(model, preset="vggt", r_q=2, r_kv=8)   # also a context manager
>>> model(images)                                                  # global attention runs asym_sdpa
>>> handle.remove()                                                # the model is exactly as before

One adapter per model family (``vggt``, ``pi3``, ``da3``, ``vggt_omega``) finds the global-attention modules
by duck-typing the module tree; :mod:`.dispatcher` hooks them and switches ``scaled_dot_product_attention``.
"""

from __future__ import annotations

from types import ModuleType

from torch import nn

from ..schedule import Preset, get_preset
from . import da3, pi3, vggt, vggt_omega
from .base import ModelLayout
from .dispatcher import (
    AccelerationHandle,
    AccelerationSettings,
    DispatchStats,
    GlobalAttentionContext,
    current_context,
    make_settings,
    passthrough_calls,
)

__all__ = [
    "ADAPTERS",
    "AccelerationHandle",
    "AccelerationSettings",
    "DispatchStats",
    "GlobalAttentionContext",
    "ModelLayout",
    "accelerate",
    "current_context",
    "find_layout",
    "passthrough_calls",
]

ADAPTERS: dict[str, ModuleType] = {a.NAME: a for a in (vggt, pi3, da3, vggt_omega)}


def _adapter_name(name: str) -> str:
    key = name.lower().replace("-", "_")
    if key not in ADAPTERS:
        raise ValueError(f"unknown model family {name!r}; allowed: {sorted(ADAPTERS)}")
    return key


def find_layout(model: nn.Module, family: str | None = None) -> ModelLayout:
    """The :class:`ModelLayout` of ``model`` from adapter ``family`` (``None``: the first adapter that fits).

    Raises ``ValueError`` listing what each adapter looks for when none fits.
    """
    if not isinstance(model, nn.Module):
        raise TypeError(f"model must be a torch.nn.Module, got {type(model).__name__}")
    names = [_adapter_name(family)] if family is not None else list(ADAPTERS)
    for name in names:
        layout = ADAPTERS[name].find_layout(model)
        if layout is not None:
            return layout
    wanted = "; ".join(f"{n}: {ADAPTERS[n].DESCRIPTION}" for n in names)
    raise ValueError(f"{type(model).__name__} does not look like a supported model ({wanted})")


def _checked_preset(layout: ModelLayout, preset: str | Preset | None, call: str = "sk.accelerate") -> Preset:
    """``preset`` (default: the family's), checked against the model's global layers; ``call`` names the function
    in the hint."""
    chosen = get_preset(layout.family if preset is None else preset)
    if chosen.num_layers != layout.num_layers:
        skip = f", skip={layout.skipped}" if layout.skipped else ""
        raise ValueError(
            f"preset {chosen.name!r} schedules {chosen.num_layers} global layers but this {layout.family} model "
            f"has {layout.num_layers} cross-frame blocks (another size or config?); pass a schedule of its own, "
            f"e.g. {call}(model, preset=sk.Preset({layout.num_layers}, high=(...){skip}, multiplier=3), "
            f"adapter={layout.family!r}), with the high-sensitivity layers from spark3r_kernels.probe"
        )
    return chosen


def accelerate(
    model: nn.Module,
    preset: str | Preset | None = None,
    *,
    adapter: str | None = None,
    **overrides,
) -> AccelerationHandle:
    """Make ``model``'s global attention run Spark3R's ``asym_sdpa`` until the handle is removed.

    Parameters
    ----------
    model : nn.Module
        A VGGT, pi3, Depth-Anything-3 or VGGT-Omega model (or a wrapper holding one); found by duck-typing.
    preset : {"vggt", "pi3", "da3", "vggt_omega"}, Preset or None
        Layer-adaptive schedule. A name also selects the adapter; ``None`` uses the detected family's preset.
        Its ``num_layers`` must equal the model's number of cross-frame blocks.
    adapter : str, optional
        Model family, when ``preset`` is a custom ``Preset`` and detection should not guess.
    **overrides
        ``r_q``, ``r_kv`` (base factors; ``None``: the length rule of each input), ``multiplier``,
        ``group_size``, ``backend``, ``protect_first_frame`` (default: the adapter's), ``reuse_plan``
        (one merge plan for that many adjacent layers; a speed option, 1 = off), ``fused_prologue`` (the q/k
        LayerNorm and RoPE of the attention modules as one kernel: ``True`` global attention, ``"all"`` also
        frame attention, ``False`` off; default: the adapter's, ``"all"`` for DA3, VGGT and pi3, ``True`` for
        VGGT-Omega (CUDA tensors); on reduced global layers it also projects K/V for the kept frames only
        and applies ``proj`` to the merged rows, the same output up to GEMM rounding; ``handle.prologue``
        and ``handle.stats.prologue`` say what ran), ``fp8_matching`` (a speed option: match each layer on the
        8-bit metric of its q, :func:`spark3r_kernels.quantize_metric`; default ``False``).

    Returns
    -------
    AccelerationHandle
        ``.remove()`` restores the model and the patched SDPA symbols exactly; usable as a context manager.
        ``.stats`` counts asym calls per layer, skipped layers and fallbacks to the original SDPA (calls with
        ``attn_mask``, ``dropout_p > 0``, ``is_causal``, ``enable_gqa``), and under
        ``"requires grad: reference asym path"`` the training calls that ran on the reference backend
        without being asked to (CPU, or inputs no fused kernel runs).

    Notes
    -----
    Training: the model's mode is left alone, and a forward with autograd on runs the same reduced attention
    as inference, differentiable: with ``backend="auto"`` on a GPU the fused Triton/CUDA forward and the
    fused Triton backward (head dims 32/64/128; float16, bfloat16, float32), elsewhere the reference. Gradients
    reach every parameter they reach without the switch. The merge plan is a constant of each step (no
    gradient through the matching). Activation checkpointing (``torch.utils.checkpoint``, reentrant or not) of
    blocks inside the model works: a block recomputed during the backward reuses the context and merge plans
    of the forward being differentiated (``stats.recomputed`` counts those calls).
    """
    layout = find_layout(model, adapter if adapter is not None else preset if isinstance(preset, str) else None)
    chosen = _checked_preset(layout, preset)
    settings = make_settings(chosen, overrides, layout.protect_first_frame)
    return AccelerationHandle(model, layout, settings)
