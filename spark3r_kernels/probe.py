"""Layer-sensitivity probe (paper 4.4): which global layers tolerate aggressive KV pruning.

Protocol: every global layer at a base ``r_kv`` (32), then one target layer raised (to 256) with the others
held at the base; the degradation ratio of a layer is the error of its raised run over the error of the base
run. Layers above the threshold (1.05x) are high-sensitivity: they keep the base ``r_kv`` in the resulting
preset, the others get ``multiplier * r_kv``.

>>> result = probe_layer_sensitivity(model, run=lambda m: m(images), error=my_metric, out="probe/")
>>> handle = sk.accelerate(model, preset=result.preset)

``run(model)`` runs the user's model on probing data (wrap it in ``torch.no_grad()`` as inference does) and
returns whatever ``error(output, reference)`` needs; ``reference`` is ``run(model)`` without acceleration,
computed once (ignore it when the metric compares to ground truth). Writes ``sensitivity.csv``,
``sensitivity.png`` (bars per layer and the threshold line, like the paper's Figure 5; needs matplotlib, else
a warning says how to get it) and ``preset.txt``.
"""

from __future__ import annotations

import csv
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch import nn

from .benchmark import agg_figure, matplotlib_available, plots_skipped
from .integrations import accelerate, find_layout
from .schedule import Preset

__all__ = ["ProbeResult", "probe_layer_sensitivity"]


@dataclass
class ProbeResult:
    """Outcome of :func:`probe_layer_sensitivity`.

    Attributes
    ----------
    family : str
        Adapter of the probed model.
    num_layers : int
        Cross-frame blocks of the model (the preset's ``num_layers``).
    skipped : tuple of int
        Blocks the adapter leaves alone (not probed, skipped in the preset).
    base_r_kv, probe_r_kv : int
    base_error : float
        Error of the run with every layer at ``base_r_kv``.
    errors : dict[int, float]
        Layer -> error with that layer raised to ``probe_r_kv``.
    threshold : float
        Degradation ratio above which a layer is high-sensitivity.
    multiplier : int
        ``l`` of the resulting preset.
    paths : dict[str, Path]
        Files written (``csv``, ``png``, ``preset``; no ``png`` without matplotlib), empty without ``out``.
    """

    family: str
    num_layers: int
    skipped: tuple[int, ...]
    base_r_kv: int
    probe_r_kv: int
    base_error: float
    errors: dict[int, float]
    threshold: float
    multiplier: int
    paths: dict[str, Path]

    @property
    def ratios(self) -> dict[int, float]:
        """Layer -> degradation ratio ``errors[layer] / base_error``."""
        return {layer: _ratio(err, self.base_error) for layer, err in self.errors.items()}

    @property
    def high(self) -> tuple[int, ...]:
        """High-sensitivity layers (ratio above the threshold), ascending."""
        return tuple(sorted(layer for layer, r in self.ratios.items() if r > self.threshold))

    @property
    def preset(self) -> Preset:
        """The ready schedule: high layers keep ``r_kv``, the others get ``multiplier * r_kv``."""
        return Preset(
            self.num_layers, high=self.high, skip=self.skipped, multiplier=self.multiplier, name=f"{self.family}-probed"
        )

    def preset_code(self) -> str:
        """The preset as Python source, e.g. ``sk.Preset(24, high=(11, 12), multiplier=3)``."""
        skip = f", skip={self.skipped}" if self.skipped else ""
        return f"sk.Preset({self.num_layers}, high={self.high}{skip}, multiplier={self.multiplier})"


def _ratio(err: float, base: float) -> float:
    if base > 0:
        return err / base
    return 1.0 if err <= 0 else math.inf


def _check_positive_int(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return value


def probe_layer_sensitivity(
    model: nn.Module,
    run: Callable[[nn.Module], Any],
    error: Callable[[Any, Any], float],
    *,
    adapter: str | None = None,
    base_r_kv: int = 32,
    probe_r_kv: int = 256,
    r_q: int = 1,
    threshold: float = 1.05,
    multiplier: int = 3,
    layers: list[int] | None = None,
    out: str | Path | None = None,
    **overrides,
) -> ProbeResult:
    """Sweep each global layer from ``base_r_kv`` to ``probe_r_kv`` and measure the degradation.

    Parameters
    ----------
    model : nn.Module
        A model an adapter recognises (see :func:`spark3r_kernels.accelerate`).
    run : callable ``run(model) -> output``
        Runs the model on the probing data.
    error : callable ``error(output, reference) -> float``
        The error metric (lower is better); ``reference`` is the unaccelerated output.
    adapter : str, optional
        Model family, when detection should not guess.
    base_r_kv, probe_r_kv : int
        KV factors of the base run and of the raised layer (paper: 32 and 256); ``probe_r_kv`` must be a
        multiple of ``base_r_kv``. Use inputs with more than ``base_r_kv`` frames, or nothing changes.
    r_q : int
        Query factor of every run (1: probe the KV path alone, as the paper does).
    threshold : float
        Degradation ratio above which a layer is high-sensitivity (1.05).
    multiplier : int
        ``l`` of the resulting preset (3).
    layers : list of int, optional
        Layers to probe (default: every global layer of the model); the others count as low-sensitivity.
    out : path, optional
        Folder for ``sensitivity.csv``, ``sensitivity.png`` and ``preset.txt``.
    **overrides
        Passed to :func:`spark3r_kernels.accelerate` (``group_size``, ``backend``, ...).

    Returns
    -------
    ProbeResult with the errors, the ratios, the high-sensitivity layers and the ready ``preset``.
    """
    base_r_kv = _check_positive_int(base_r_kv, "base_r_kv")
    probe_r_kv = _check_positive_int(probe_r_kv, "probe_r_kv")
    _check_positive_int(multiplier, "multiplier")
    if probe_r_kv % base_r_kv:
        raise ValueError(f"probe_r_kv={probe_r_kv} must be a multiple of base_r_kv={base_r_kv}")
    for name in ("preset", "r_kv"):
        if name in overrides:
            raise TypeError(f"probe_layer_sensitivity sets {name} itself; do not pass it")
    layout = find_layout(model, adapter)
    targets = sorted(layout.attention) if layers is None else sorted(set(layers))
    unknown = [t for t in targets if t not in layout.attention]
    if unknown:
        raise ValueError(f"layers {unknown} are not global layers of this model; allowed: {sorted(layout.attention)}")
    skipped = tuple(layout.skipped)
    everyone = [i for i in range(layout.num_layers) if i not in skipped]

    def measure(preset: Preset, what: str) -> float:
        with accelerate(model, preset=preset, adapter=layout.family, r_q=r_q, r_kv=base_r_kv, **overrides) as h:
            output = run(model)
        if h.stats.total_asym == 0:
            raise RuntimeError(
                f"the {what} run never reached the model's global attention through SDPA (fallbacks: "
                f"{dict(h.stats.fallbacks)}); check that run(model) calls the model"
            )
        value = float(error(output, reference))
        if math.isnan(value):
            raise ValueError(f"error(output, reference) returned NaN in the {what} run")
        return value

    reference = run(model)
    base = Preset(layout.num_layers, high=everyone, skip=skipped, multiplier=1, name="probe-base")
    base_error = measure(base, "base")
    mult = probe_r_kv // base_r_kv
    errors = {}
    for t in targets:
        raised = Preset(
            layout.num_layers, high=[i for i in everyone if i != t], skip=skipped, multiplier=mult, name=f"probe-{t}"
        )
        errors[t] = measure(raised, f"layer {t}")
    result = ProbeResult(
        family=layout.family,
        num_layers=layout.num_layers,
        skipped=skipped,
        base_r_kv=base_r_kv,
        probe_r_kv=probe_r_kv,
        base_error=base_error,
        errors=errors,
        threshold=float(threshold),
        multiplier=multiplier,
        paths={},
    )
    if out is not None:
        result.paths = write_probe(result, out)
    return result


def write_probe(result: ProbeResult, out: str | Path) -> dict[str, Path]:
    """Write ``sensitivity.csv``, ``sensitivity.png`` and ``preset.txt`` under ``out``; returns their paths.

    Without matplotlib the PNG is skipped (a ``UserWarning`` says how to install it) and ``"png"`` is not in
    the returned dict.
    """
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {"csv": folder / "sensitivity.csv", "png": folder / "sensitivity.png", "preset": folder / "preset.txt"}
    ratios, high = result.ratios, set(result.high)
    with paths["csv"].open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["layer", "r_kv", "error", "degradation_ratio", "high_sensitivity"])
        w.writerow(["base", result.base_r_kv, f"{result.base_error:.6g}", "1", ""])
        for layer in sorted(result.errors):
            w.writerow(
                [layer, result.probe_r_kv, f"{result.errors[layer]:.6g}", f"{ratios[layer]:.6g}", int(layer in high)]
            )
    paths["preset"].write_text(
        f"# {result.family}: layers whose ratio exceeds {result.threshold}x when raised from r_kv="
        f"{result.base_r_kv} to {result.probe_r_kv}\n{result.preset_code()}\n"
    )
    if matplotlib_available():
        _plot(result, paths["png"])
    else:
        warnings.warn(plots_skipped([paths.pop("png")]), UserWarning, stacklevel=2)
    return paths


def _plot(result: ProbeResult, path: Path) -> None:
    layers = sorted(result.errors)
    ratios = result.ratios
    values = [min(ratios[layer], 1e6) for layer in layers]
    fig = agg_figure((max(6.0, 0.35 * len(layers) + 2), 3.2))
    ax = fig.add_subplot(1, 1, 1)
    colors = ["tab:orange" if ratios[layer] > result.threshold else "tab:blue" for layer in layers]
    ax.bar([str(layer) for layer in layers], values, color=colors)
    ax.axhline(result.threshold, color="red", linestyle="--", linewidth=1, label=f"{result.threshold:g}x threshold")
    ax.set_xlabel("global layer")
    ax.set_ylabel("degradation ratio")
    ax.set_title(f"{result.family}: KV sensitivity, r_kv {result.base_r_kv} -> {result.probe_r_kv} on one layer")
    low = min(min(values, default=1.0), 1.0)
    ax.set_ylim(bottom=max(0.0, low - 0.05 * abs(low)))
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
