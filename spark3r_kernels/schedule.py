"""Reduction schedules: the paper's length rules (Eqs. 4, 5) and the layer-adaptive presets (4.4)."""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["PRESETS", "Preset", "check_factor", "get_preset", "layer_r_kv", "reduction_factors", "resolve_factors"]


def _check_num_frames(num_frames: int, name: str = "num_frames") -> int:
    if isinstance(num_frames, bool) or not isinstance(num_frames, int):
        raise TypeError(f"{name} must be an int, got {type(num_frames).__name__} ({num_frames!r})")
    if num_frames < 1:
        raise ValueError(f"{name} must be >= 1, got {num_frames}")
    return num_frames


def check_factor(value: object, name: str) -> int:
    """A reduction factor (or multiplier): an int >= 1; an integral float is accepted as its int."""
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer() and value >= 1:
            return int(value)
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return value


def reduction_factors(num_frames: int) -> tuple[int, int]:
    """Length-adaptive ``(r_q, r_kv)`` for a sequence of ``num_frames`` frames.

    ``r_q``: 1 if S <= 100, 2 if S <= 300, 3 if S <= 500, else 4 (paper Eq. 4).
    ``r_kv``: 1 if S <= 100, else ``ceil(S / 40)`` (paper Eq. 5).
    """
    S = _check_num_frames(num_frames)
    if S <= 100:
        return 1, 1
    r_q = 2 if S <= 300 else 3 if S <= 500 else 4
    return r_q, math.ceil(S / 40)


@dataclass(frozen=True)
class Preset:
    """A layer-adaptive KV schedule over a model's cross-frame attention layers.

    Parameters
    ----------
    num_layers : int
        Number of cross-frame ("global") attention layers, indexed ``0 .. num_layers-1``.
    high : iterable of int
        High-sensitivity layers: they keep the base ``r_kv``.
    skip : iterable of int
        Layers left unaccelerated (plain attention), e.g. VGGT-Omega's register-attention blocks.
    multiplier : int
        ``l``: low-sensitivity layers use ``l * r_kv`` (paper default 3).
    name : str
        Shown in messages.
    """

    num_layers: int
    high: frozenset[int]
    skip: frozenset[int] = frozenset()
    multiplier: int = 3
    name: str = "custom"

    def __init__(self, num_layers: int, high=(), skip=(), multiplier: int = 3, name: str = "custom"):
        if isinstance(num_layers, bool) or not isinstance(num_layers, int) or num_layers < 1:
            raise ValueError(f"Preset num_layers must be a positive int, got {num_layers!r}")
        high_set, skip_set = frozenset(int(i) for i in high), frozenset(int(i) for i in skip)
        for label, layers in (("high", high_set), ("skip", skip_set)):
            bad = sorted(i for i in layers if not 0 <= i < num_layers)
            if bad:
                raise ValueError(f"Preset {label} layers {bad} are outside 0..{num_layers - 1}")
        if high_set & skip_set:
            raise ValueError(f"Preset layers {sorted(high_set & skip_set)} are both high-sensitivity and skipped")
        check_factor(multiplier, "multiplier")
        object.__setattr__(self, "num_layers", num_layers)
        object.__setattr__(self, "high", high_set)
        object.__setattr__(self, "skip", skip_set)
        object.__setattr__(self, "multiplier", int(multiplier))
        object.__setattr__(self, "name", name)

    def r_kv(self, layer: int, r_kv: int, multiplier: int | None = None) -> int | None:
        """KV factor of ``layer`` for base ``r_kv``; ``None`` when the layer is not accelerated."""
        return layer_r_kv(self, layer, r_kv, multiplier)


PRESETS: dict[str, Preset] = {
    "vggt": Preset(24, high=range(11, 17), name="vggt"),
    "pi3": Preset(18, high=range(11, 17), name="pi3"),
    "da3": Preset(14, high=range(3, 13), name="da3"),
    "vggt_omega": Preset(24, high=(10, 11, 12, 13, 15, 16, 17, 21), skip=(2, 6, 9, 14, 20), name="vggt_omega"),
}


def get_preset(preset: str | Preset) -> Preset:
    """Resolve a preset name (``"vggt"``, ``"pi3"``, ``"da3"``, ``"vggt_omega"``) or pass a Preset through."""
    if isinstance(preset, Preset):
        return preset
    if isinstance(preset, str):
        key = preset.lower().replace("-", "_")
        if key in PRESETS:
            return PRESETS[key]
        raise ValueError(f"unknown preset={preset!r}; allowed: {sorted(PRESETS)} or a spark3r_kernels.Preset")
    raise TypeError(f"preset must be a str or spark3r_kernels.Preset, got {type(preset).__name__}")


def layer_r_kv(preset: str | Preset, layer: int, r_kv: int, multiplier: int | None = None) -> int | None:
    """Layer-adaptive KV factor (paper 4.4).

    Returns ``r_kv`` for high-sensitivity layers, ``multiplier * r_kv`` for the others (also when
    ``r_kv == 1``), and ``None`` for a skipped layer (run plain attention there). ``multiplier=None``
    uses the preset's own (3 for the built-in presets).
    """
    p = get_preset(preset)
    if isinstance(layer, bool) or not isinstance(layer, int):
        raise TypeError(f"layer must be an int, got {type(layer).__name__} ({layer!r})")
    if not 0 <= layer < p.num_layers:
        raise ValueError(f"layer={layer} is out of range for preset {p.name!r}: allowed 0..{p.num_layers - 1}")
    r_kv = check_factor(r_kv, "r_kv")
    mult = p.multiplier if multiplier is None else check_factor(multiplier, "multiplier")
    if layer in p.skip:
        return None
    if layer in p.high:
        return r_kv
    return mult * r_kv


def resolve_factors(
    num_frames: int,
    r_q: object = None,
    r_kv: object = None,
    *,
    preset: object = None,
    layer: object = None,
    multiplier: object = None,
) -> tuple[int, int, bool]:
    """The factors one global layer runs with: ``(r_q, r_kv, accelerated)``.

    ``r_q``/``r_kv`` left at ``None`` follow the length rule of ``num_frames`` (the whole video's count);
    with ``preset`` and ``layer`` they are base values and ``r_kv`` becomes the layer-adaptive one.
    ``accelerated`` is False for a layer the preset leaves alone (plain attention there). Every argument
    is checked, whatever the layer.
    """
    r_q = None if r_q is None else check_factor(r_q, "r_q")
    r_kv = None if r_kv is None else check_factor(r_kv, "r_kv")
    if multiplier is not None:
        check_factor(multiplier, "multiplier")
    if (preset is None) != (layer is None):
        raise ValueError(
            f"preset and layer go together (got preset={preset!r}, layer={layer!r}): the layer-adaptive "
            "rule needs the layer's index among the preset's global layers"
        )
    auto_rq, auto_rkv = reduction_factors(num_frames)
    r_q = auto_rq if r_q is None else r_q
    r_kv = auto_rkv if r_kv is None else r_kv
    if preset is None:
        return r_q, r_kv, True
    layer_kv = layer_r_kv(preset, layer, r_kv, multiplier)
    return (r_q, r_kv, False) if layer_kv is None else (r_q, layer_kv, True)
