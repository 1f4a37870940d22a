"""Whole-model benchmark: ``python -m spark3r_kernels bench-model`` (also ``spark3r bench-model``).

Builds a real reconstruction model from its own package with random weights (timing does not depend on
the weights), feeds it synthetic video-like frames, and times it dense and with ``sk.accelerate`` in the
same process on the same card, per frame count:

- total seconds per forward (median of ``--repeats``) and the first call at that frame count on its own;
- seconds inside the hooked global-attention modules (CUDA events around them) vs everything else;
- peak memory (``torch.cuda.max_memory_allocated``, reset per row), split into backbone and heads;
- speedup over dense, accelerated calls per forward (``handle.stats``) and whether every output is finite;
- what the first call at a frame count paid once (pinned host memory, cudaMalloc, compiles, merge layouts).

``--reserve`` (on by default with ``--memory offload``) pays the memory growth once, before the timed rows, for
the longest frame count: the offload host pool sized from the model's config and one accelerated forward there
(the CUDA caching allocator keeps its segments for every shorter forward). A ``reserve`` row records that
one-time cost; the first calls after it pay about one steady call.

Dense rows that do not fit say ``OOM`` with what they tried to allocate; with ``--dense-estimate`` (or
automatically after an OOM, or above ``--dense-max-frames``) the dense time is estimated as one dense
global-attention layer timed at that frame count times the number of global layers, plus the accelerated
run's measured time outside global attention, and labelled ``estimate``. Writes ``model_<name>.csv`` and,
with matplotlib, ``model_<name>.png`` (speedup vs frames; where the accelerated time goes).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import functools
import gc
import itertools
import os
import re
import statistics
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import torch
from torch import nn

from .backends import BACKENDS
from .benchmark import PLOT_INSTALL_HINT, Spans, agg_figure, device_name, matplotlib_available, plots_skipped

__all__ = [
    "MODELS",
    "ModelSpec",
    "ModelUnavailableError",
    "Row",
    "TensorBytes",
    "build_model",
    "main",
    "parse_size",
    "preset_for",
    "scaled_da3_preset",
    "synthetic_video",
]

_DTYPES = {"bfloat16": torch.bfloat16, "float16": torch.float16, "float32": torch.float32}
GIB = 1024**3

# Whole-model speedups at ~1,000 frames in the Spark3R paper (single NVIDIA H20, bf16, TUM-dynamics): dense s,
# accelerated s. Shown beside ours; another card, data and weights, so a reference point, not a target to equal.
PAPER = {
    "vggt": (993.7, 38.4),
    "pi3": (739.4, 32.2),
    "da3": (870.8, 54.0),
    "vggt_omega": (448.7, 28.7),
}


class ModelUnavailableError(RuntimeError):
    """The model's package is not installed (or cannot build the network); the message says how to get it."""


@dataclass(frozen=True)
class ModelSpec:
    """How to build one benchmarkable model.

    ``size`` is the model's usual input ``(width, height)`` for 4:3 video: DA3's input processor resizes the
    long side to 504 and the short side to a multiple of the patch (504 x 378); VGGT's preprocessing gives
    518 x 392; pi3 is run at VGGT's size; VGGT-Omega (patch 16) at 512 x 384.
    """

    name: str
    family: str
    size: tuple[int, int]
    patch: int
    builder: Callable[[torch.device], nn.Module]
    install: str


@contextlib.contextmanager
def _quiet_da3_logger() -> Iterator[None]:
    """DA3 prints an INFO line per forward (reference-view selection): keep the progress bar readable."""
    try:
        from depth_anything_3.utils import logger as da3_logger
    except ImportError:
        yield
        return
    old = da3_logger.logger.level
    if "DA3_LOG_LEVEL" not in os.environ:
        da3_logger.logger.level = da3_logger.LOG_LEVELS["WARN"]
    try:
        yield
    finally:
        da3_logger.logger.level = old


def _da3_builder(config: str) -> Callable[[torch.device], nn.Module]:
    def build(device: torch.device) -> nn.Module:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                from depth_anything_3.cfg import create_object, load_config
                from depth_anything_3.registry import MODEL_REGISTRY
        except ImportError as exc:
            raise ModelUnavailableError(
                f"cannot import depth_anything_3 ({exc}). {MODELS['da3-giant'].install}"
            ) from exc
        cfg = load_config(MODEL_REGISTRY[config])
        for key in ("gs_head", "gs_adapter"):  # the 3D-Gaussian branch imports optional packages; not timed
            cfg.pop(key, None)
        with _quiet_da3_logger(), warnings.catch_warnings(), torch.device(device):
            warnings.simplefilter("ignore")
            # Built on the target device: initialising the Giant's 1.1 B parameters there takes seconds.
            return create_object(cfg)

    return build


def _import_builder(
    module: str, cls: str, install: str, init: tuple[str, str] | None = None
) -> Callable[[torch.device], nn.Module]:
    """``init``: ``(module, function)`` applied to every submodule after construction (``model.apply``), for
    models whose constructor leaves parameters uninitialised and expects a checkpoint over them."""

    def build(device: torch.device) -> nn.Module:
        try:
            mod = __import__(module, fromlist=[cls])
            model_cls = getattr(mod, cls)
            init_fn = getattr(__import__(init[0], fromlist=[init[1]]), init[1]) if init else None
        except (ImportError, AttributeError) as exc:
            raise ModelUnavailableError(f"cannot import {module}.{cls} ({exc}). {install}") from exc
        # Building under the device context skips a host copy of the weights; the final .to() moves what
        # the context cannot place (buffers made by legacy constructors such as torch.FloatTensor(list)).
        with torch.device(device):
            model = model_cls()
            if init_fn is not None:
                model.apply(init_fn)
        return model.to(device)

    return build


_DA3_INSTALL = (
    "Depth-Anything-3 is on PyPI: `pip install --no-deps depth-anything-3==0.1.1 einops omegaconf addict` "
    "(the network builds offline from its configs; see .ci/install_models.sh)."
)
_VGGT_INSTALL = (
    "VGGT is not on PyPI: `pip install git+https://github.com/facebookresearch/vggt` "
    "(or clone it and `pip install -e .`)."
)
_PI3_INSTALL = (
    "pi3 is not on PyPI: `git clone https://github.com/yyfz/Pi3`, `pip install -r Pi3/requirements.txt`, and "
    "put the clone on PYTHONPATH (the package is `pi3`)."
)
_OMEGA_INSTALL = (
    "VGGT-Omega is not on PyPI: install its `vggt_omega` package from the authors' source release (a clone on "
    "PYTHONPATH or `pip install -e .` in it)."
)
# VGGT-Omega's constructor leaves the qkv bias masks uninitialised (torch.empty; a checkpoint fills them):
# without its own ViT initialisation every token is NaN from the first block on, so no two tokens match, the
# query merge reduces nothing, and the accelerated timings would not be those of the real path.
_OMEGA_INIT = ("vggt_omega.models.layers.vision_transformer", "init_weights_vit")

MODELS: dict[str, ModelSpec] = {
    **{
        name: ModelSpec(name, "da3", (504, 378), 14, _da3_builder(name), _DA3_INSTALL)
        for name in ("da3-giant", "da3-large", "da3-base", "da3-small")
    },
    "vggt": ModelSpec(
        "vggt", "vggt", (518, 392), 14, _import_builder("vggt.models.vggt", "VGGT", _VGGT_INSTALL), _VGGT_INSTALL
    ),
    "pi3": ModelSpec(
        "pi3", "pi3", (518, 392), 14, _import_builder("pi3.models.pi3", "Pi3", _PI3_INSTALL), _PI3_INSTALL
    ),
    "vggt-omega": ModelSpec(
        "vggt-omega",
        "vggt_omega",
        (512, 384),
        16,
        _import_builder("vggt_omega.models.vggt_omega", "VGGTOmega", _OMEGA_INSTALL, init=_OMEGA_INIT),
        _OMEGA_INSTALL,
    ),
}


def build_model(name: str, device: torch.device | str, seed: int = 0) -> nn.Module:
    """The network ``name`` (a key of :data:`MODELS`) with random weights (seeded), in eval mode on ``device``.

    Raises ``ModelUnavailableError`` with install instructions when its package is missing.
    """
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; allowed: {sorted(MODELS)}")
    torch.manual_seed(seed)
    return MODELS[name].builder(torch.device(device)).eval()


def parse_size(text: str, patch: int) -> tuple[int, int]:
    """``"504x378"`` -> ``(width, height)``; both must be positive multiples of ``patch``."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX*]\s*(\d+)\s*", text)
    if match is None:
        raise ValueError(f"--size must be WIDTHxHEIGHT (e.g. 504x378), got {text!r}")
    width, height = int(match.group(1)), int(match.group(2))
    for label, value in (("width", width), ("height", height)):
        if value < patch or value % patch:
            low, high = max(patch, value // patch * patch), (value // patch + 1) * patch
            raise ValueError(
                f"--size {label} {value} is not a positive multiple of the patch size {patch} (try {low} or {high})"
            )
    return width, height


def synthetic_video(
    frames: int, height: int, width: int, *, device: torch.device | str = "cpu", seed: int = 0
) -> torch.Tensor:
    """``(1, frames, 3, height, width)`` in [0, 1]: a textured scene panning slowly, with a light flicker.

    The camera moves ``width / 128`` pixels per frame (at least one) and turns back at the scene's edge, so
    neighbouring frames overlap as in a real video (what token merging exploits) at any length; never constant.
    """
    gen = torch.Generator().manual_seed(seed)
    size = (height, 2 * width)
    scene = torch.zeros(1, 3, *size)
    for cell, weight in ((32, 0.55), (8, 0.3), (1, 0.15)):  # blobs, texture, fine grain (like a photo)
        coarse = torch.rand(1, 3, max(2, size[0] // cell), max(2, size[1] // cell), generator=gen)
        scene += weight * torch.nn.functional.interpolate(coarse, size=size, mode="bilinear", align_corners=False)
    scene = scene.to(device)
    speed = max(1, width // 128)
    shifts = [width - abs(width - (f * speed) % (2 * width)) for f in range(frames)]  # 0 .. width and back
    gains = 0.95 + 0.05 * torch.sin(torch.arange(frames, dtype=torch.float32) * 0.3)
    video = torch.stack([scene[0, :, :, s : s + width] for s in shifts])  # (S, 3, H, W)
    return (video * gains.to(device).view(frames, 1, 1, 1)).clamp_(0, 1).unsqueeze(0)


def scaled_da3_preset(num_layers: int):
    """The ``"da3"`` schedule (Giant, 14 global layers, high = 3..12) stretched to ``num_layers`` layers.

    A layer is high-sensitivity when its relative depth ``(i + 0.5) / num_layers`` falls where the Giant's
    high layers lie (``[3/14, 13/14)``). No published schedule exists for the smaller DA3 sizes; this keeps
    the same shape (early and last layers reduced most) and is labelled in the output.
    """
    from .schedule import Preset, get_preset

    giant = get_preset("da3")
    if num_layers == giant.num_layers:
        return giant
    lo, hi = min(giant.high) / giant.num_layers, (max(giant.high) + 1) / giant.num_layers
    high = [i for i in range(num_layers) if lo <= (i + 0.5) / num_layers < hi]
    return Preset(num_layers, high=high, name=f"da3 scaled to {num_layers} layers")


# ----------------------------------------------------------------------------- measurement helpers
class _AttentionTimer(Spans):
    """Seconds spent inside a set of modules (span ``module``): CUDA events around each call (summed after a
    sync), or perf_counter on the CPU. Hooks of its own; they never change what the modules compute.

    Where a module has ``qkv`` and ``proj`` children (DA3, VGGT, pi3 attention), the span from the end of
    ``qkv`` to the start of ``proj`` is timed too (span ``core``): the attention core (q/k norm, RoPE, SDPA or
    asym_sdpa), what token reduction shortens; the projections around it scale with the tokens like the rest of
    the model. Not while a fused prologue runs the modules (:meth:`without_core`): it projects only the rows
    the reduction reads, and does so only for a ``qkv``/``proj`` without hooks, so timing the core there would
    time a slower path than the user runs.
    """

    def __init__(self, modules: list[nn.Module], device: torch.device) -> None:
        super().__init__(device)
        self._modules = modules
        self._hooks: list = []
        self._core_hooks: list = []
        self.has_core = bool(modules) and all(
            isinstance(getattr(m, "qkv", None), nn.Module) and isinstance(getattr(m, "proj", None), nn.Module)
            for m in modules
        )
        for module in modules:
            self._hooks.append(module.register_forward_pre_hook(lambda *a: self.start("module")))
            self._hooks.append(module.register_forward_hook(lambda *a: self.stop("module"), always_call=True))
        self._add_core_hooks()

    def _add_core_hooks(self) -> None:
        if self.has_core and not self._core_hooks:
            for module in self._modules:
                self._core_hooks.append(module.qkv.register_forward_hook(lambda *a: self.start("core")))
                self._core_hooks.append(module.proj.register_forward_pre_hook(lambda *a: self.stop("core")))

    @property
    def timing_core(self) -> bool:
        return bool(self._core_hooks)

    @contextlib.contextmanager
    def without_core(self, handle) -> Iterator[None]:
        """No ``core`` span while ``handle``'s fused prologue has modules to run (see the class docstring)."""
        prologue = getattr(handle, "prologue", None)
        if prologue is None or not prologue.fused_modules:
            yield
            return
        while self._core_hooks:
            self._core_hooks.pop().remove()
        try:
            yield
        finally:
            self._add_core_hooks()

    def seconds(self, kind: str = "module") -> float:
        return (self.ms(kind) or 0.0) / 1e3

    def remove(self) -> None:
        for hooks in (self._hooks, self._core_hooks):
            while hooks:
                hooks.pop().remove()


class _PhasePeaks:
    """Peak CUDA memory before / inside / after one module's forward (the backbone), per forward."""

    def __init__(self, module: nn.Module | None, device: torch.device) -> None:
        self.on = device.type == "cuda"
        self.device = device
        self.before = self.backbone = self.heads = 0
        self._hooks = []
        if self.on and module is not None:
            self._hooks.append(module.register_forward_pre_hook(self._pre))
            self._hooks.append(module.register_forward_hook(self._post, always_call=True))

    def start(self) -> None:
        if self.on:
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self.before = self.backbone = self.heads = 0

    def _pre(self, module, args):
        self.before = max(self.before, torch.cuda.max_memory_allocated(self.device))
        torch.cuda.reset_peak_memory_stats(self.device)

    def _post(self, module, args, output):
        self.backbone = max(self.backbone, torch.cuda.max_memory_allocated(self.device))
        torch.cuda.reset_peak_memory_stats(self.device)

    def stop(self) -> tuple[int, int, int]:
        """(overall, backbone, heads and everything after the backbone) peak bytes of this forward."""
        if not self.on:
            return 0, 0, 0
        torch.cuda.synchronize(self.device)
        after = torch.cuda.max_memory_allocated(self.device)
        if self._hooks:
            self.heads = after
            return max(self.before, self.backbone, self.heads), self.backbone, self.heads
        return after, 0, 0

    def remove(self) -> None:
        while self._hooks:
            self._hooks.pop().remove()


# What one forward paid once: (name, unit scale, CSV field of the first call, of the steady call or None).
COST_FIELDS = (
    ("pinned_s", "s", "first_pinned_s", "steady_pinned_s"),
    ("pinned_hidden_s", "s", "first_pinned_hidden_s", None),
    ("pinned_gib", "GiB", "first_pinned_gib", None),
    ("mallocs", "", "first_mallocs", "steady_mallocs"),
    ("malloc_gib", "GiB", "first_malloc_gib", None),
    ("alloc_retries", "", "first_alloc_retries", "steady_alloc_retries"),
    ("compiles", "", "first_compiles", "steady_compiles"),
    ("compile_s", "s", "first_compile_s", None),
    ("layouts", "", "first_layouts", None),
    ("layout_s", "s", "first_layout_s", None),
)


class _CostProbe:
    """Counts what a forward pays once, to attribute a first call's extra time (cumulative; diff two readings).

    - ``pinned_s`` / ``pinned_gib``: time in CUDA's pinned host allocation and bytes pinned (torch's
      ``host_memory_stats``; :class:`~spark3r_kernels.integrations.da3.HostPool` allocates through it), and
      ``pinned_hidden_s``, the part the pool pinned ahead while the GPU was busy (not on the critical path);
    - ``mallocs`` / ``malloc_gib`` / ``alloc_retries``: cudaMalloc calls and bytes of the caching allocator's
      new segments, and its retries after a failed cudaMalloc (each frees every cached block after a sync);
    - ``compiles`` / ``compile_s``: Triton kernels compiled or loaded from the disk cache (JIT hooks);
    - ``layouts`` / ``layout_s``: merge layouts built (host index lists of a new frame count or grid, made into
      device tensors) and the seconds that took (the layout builders are wrapped while the probe is active).
    """

    def __init__(self, device: torch.device, pool=None) -> None:
        self.cuda = device.type == "cuda"
        self.device = device
        self.pool = pool
        self.compiles = 0
        self.compile_s = 0.0
        self.layout_s = 0.0
        self._started: dict = {}
        self._saved = None
        self._wrap_layout_builders()
        try:
            from triton import knobs
        except ImportError:  # no Triton: nothing compiles
            return
        self._knobs = knobs.runtime
        self._saved = (self._knobs.jit_cache_hook, self._knobs.jit_post_compile_hook)
        before, after = self._saved

        def pre(*args, **kwargs):
            self._started[id(kwargs.get("key"))] = time.perf_counter()
            return before(*args, **kwargs) if before else None

        def post(*args, **kwargs):
            t0 = self._started.pop(id(kwargs.get("key")), None)
            self.compiles += 1
            self.compile_s += 0.0 if t0 is None else time.perf_counter() - t0
            return after(*args, **kwargs) if after else None

        self._knobs.jit_cache_hook, self._knobs.jit_post_compile_hook = pre, post

    def _wrap_layout_builders(self) -> None:
        """Time the misses of the two cached layout builders (host lists; device tensors): the outermost call
        that built something counts, so a device build that builds its host lists is counted once."""
        from . import plan

        self._plan = plan
        self._layout_saved = (plan._layout_host, plan._layout_on_device)
        depth = [0]

        def timed(fn):
            def wrapper(*args):
                if depth[0]:
                    return fn(*args)
                misses = fn.cache_info().misses
                depth[0] += 1
                t0 = time.perf_counter()
                try:
                    return fn(*args)
                finally:
                    depth[0] -= 1
                    if fn.cache_info().misses != misses:
                        self.layout_s += time.perf_counter() - t0

            wrapper.cache_info, wrapper.cache_clear = fn.cache_info, fn.cache_clear
            return wrapper

        plan._layout_host, plan._layout_on_device = (timed(fn) for fn in self._layout_saved)

    def read(self) -> dict:
        from .plan import _layout_on_device

        out = dict.fromkeys(name for name, *_ in COST_FIELDS)
        out.update(compiles=self.compiles, compile_s=self.compile_s, layouts=_layout_on_device.cache_info().misses)
        out["layout_s"] = self.layout_s
        out["pinned_hidden_s"] = self.pool.hidden_s if self.pool is not None else 0.0
        if self.cuda:
            dev = torch.cuda.memory_stats(self.device)
            stats = getattr(torch.cuda, "host_memory_stats", None)  # torch >= 2.7; else the pool's own count
            host = stats() if stats is not None else {}
            pool = self.pool
            pool_s, pool_bytes = (0, 0)
            if pool is not None:
                pool_s, pool_bytes = pool.blocking_s + pool.hidden_s + pool.reserve_s, pool.pinned_bytes
            out.update(
                pinned_s=host["host_alloc_time.total"] / 1e6 if "host_alloc_time.total" in host else pool_s,
                pinned_gib=host.get("allocated_bytes.allocated", pool_bytes) / GIB,
                mallocs=dev.get("num_device_alloc", 0),
                malloc_gib=dev.get("reserved_bytes.all.allocated", 0) / GIB,
                alloc_retries=dev.get("num_alloc_retries", 0),
            )
        return out

    @staticmethod
    def delta(before: dict, after: dict) -> dict:
        return {k: None if after[k] is None else after[k] - before[k] for k in after}

    def remove(self) -> None:
        if self._saved is not None:
            self._knobs.jit_cache_hook, self._knobs.jit_post_compile_hook = self._saved
            self._saved = None
        if self._layout_saved is not None:
            self._plan._layout_host, self._plan._layout_on_device = self._layout_saved
            self._layout_saved = None


def cost_line(row: Row) -> str:
    """The first call's one-time costs against the steady call's, in one line (empty without numbers); for a
    ``reserve`` row, what the reserve paid."""

    def part(prefix: str, fmt: str, **fields) -> str:
        values = {k: getattr(row, f"{prefix}_{f}") for k, f in fields.items()}
        return "" if None in values.values() else fmt.format(**values)

    first = [
        part(
            "first",
            "pinned {p:.2f} s ({g:.1f} GiB; {h:.2f} s of it pinned ahead, hidden behind GPU work)",
            p="pinned_s",
            g="pinned_gib",
            h="pinned_hidden_s",
        ),
        part("first", "cudaMalloc {n} ({g:.1f} GiB), retries {r}", n="mallocs", g="malloc_gib", r="alloc_retries"),
        part("first", "Triton compiles {n} ({t:.2f} s), merge layouts {m}", n="compiles", t="compile_s", m="layouts")
        + ("" if row.first_layout_s is None or row.first_layouts is None else f" ({row.first_layout_s:.2f} s)"),
    ]
    steady = [
        part("steady", "pinned {p:.2f} s", p="pinned_s"),
        part("steady", "cudaMalloc {n}, retries {r}", n="mallocs", r="alloc_retries"),
        part("steady", "compiles {n}", n="compiles"),
    ]
    if not any(first):
        return ""
    if row.mode == "reserve":
        return f"one-time reserve paid: {', '.join(x for x in first if x)}"
    extra = ""
    if row.first_call_s is not None and row.total_s is not None:
        extra = f" {row.first_call_s - row.total_s:+.2f} s"
        # What the timed costs leave of the difference: cudaMalloc (counted, not timed), libraries' per-shape
        # plans, noise. Pinning ahead ran beside the GPU, so only the blocking part counts.
        blocking = (row.first_pinned_s or 0.0) - (row.first_pinned_hidden_s or 0.0)
        timed = blocking + (row.first_compile_s or 0.0) + (row.first_layout_s or 0.0)
        first.append(f"not attributed {row.first_call_s - row.total_s - timed:+.2f} s")
    return f"first call{extra}: {', '.join(x for x in first if x)} | steady: {', '.join(x for x in steady if x)}"


class TensorBytes:
    """Peak bytes of tensor storage allocated while active, for CPU memory profiles (no CUDA needed).

    A ``TorchDispatchMode`` that adds every new storage an op returns and subtracts it when the storage is
    freed (storages keep their Python object, so a finaliser fires on free). Storages that exist before entry
    (weights, inputs) are not counted. ``by_module`` tells which module was running at the peak.

    >>> with TensorBytes(model) as tb:
    ...     model(images)
    >>> tb.peak, tb.peak_module
    """

    def __init__(self, model: nn.Module | None = None, exclude: tuple[torch.Tensor, ...] = ()) -> None:
        self.model = model
        self.exclude = exclude
        self.live = 0
        self.peak = 0
        self.peak_module = ""
        self.by_module: dict[str, int] = {}

    def __enter__(self) -> TensorBytes:
        import weakref

        from torch.utils._python_dispatch import TorchDispatchMode
        from torch.utils._pytree import tree_flatten

        tracker = self
        known = set()
        if self.model is not None:
            known |= {id(t.untyped_storage()) for t in (*self.model.parameters(), *self.model.buffers())}
        known |= {id(t.untyped_storage()) for t in self.exclude}
        self._pinned = [t.untyped_storage() for t in self.exclude]  # keep ids valid while active
        sizes: dict[int, int] = {}
        stack = ["(top)"]
        names = {m: n or "(model)" for n, m in self.model.named_modules()} if self.model is not None else {}

        def free(key: int) -> None:
            tracker.live -= sizes.pop(key, 0)

        class Mode(TorchDispatchMode):
            def __torch_dispatch__(self, func, types, args=(), kwargs=None):
                out = func(*args, **(kwargs or {}))
                for t in tree_flatten(out)[0]:
                    if isinstance(t, torch.Tensor) and not t.is_meta:
                        storage = t.untyped_storage()
                        key = id(storage)
                        if key in sizes or key in known or storage.nbytes() == 0:
                            continue
                        sizes[key] = storage.nbytes()
                        tracker.live += storage.nbytes()
                        weakref.finalize(storage, free, key)
                if tracker.live > tracker.peak:
                    tracker.peak = tracker.live
                    tracker.peak_module = stack[-1]
                where = stack[-1]
                tracker.by_module[where] = max(tracker.by_module.get(where, 0), tracker.live)
                return out

        def pre(module, args):
            stack.append(names.get(module, type(module).__name__))

        def post(module, args, output):
            if len(stack) > 1:
                stack.pop()

        self._hooks = [
            torch.nn.modules.module.register_module_forward_pre_hook(pre),
            torch.nn.modules.module.register_module_forward_hook(post, always_call=True),
        ]
        self._mode = Mode()
        self._mode.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._mode.__exit__(*exc)
        for hook in self._hooks:
            hook.remove()
        self._pinned = []


def _all_finite(output) -> bool:
    """Whether every floating-point tensor in a (nested) model output is finite."""
    if isinstance(output, torch.Tensor):
        return not output.is_floating_point() or bool(torch.isfinite(output).all())
    if isinstance(output, dict):
        return all(_all_finite(v) for v in output.values())
    if isinstance(output, (list, tuple)):
        return all(_all_finite(v) for v in output)
    return True


_OOM_SIZES = re.compile(r"Tried to allocate ([\d.]+ [KMGT]?i?B)")
_OOM_FREE = re.compile(r"([\d.]+ [KMGT]?i?B) is free")
_OOM_CAPACITY = re.compile(r"total capacity of ([\d.]+ [KMGT]?i?B)")
_OOM_ALLOCATED = re.compile(r"([\d.]+ [KMGT]?i?B) is allocated by PyTorch")


def _is_oom(exc: BaseException) -> bool:
    """An allocation failure: torch's OutOfMemoryError, or a library's (cuBLAS/cuDNN) failed workspace alloc."""
    if isinstance(exc, torch.OutOfMemoryError):
        return True
    text = str(exc)
    return isinstance(exc, RuntimeError) and ("out of memory" in text or "ALLOC_FAILED" in text)


def describe_oom(message: str) -> str:
    """One line from a ``torch.OutOfMemoryError`` message: what was asked for against what the card had."""
    parts = []
    for label, pattern in (
        ("tried to allocate", _OOM_SIZES),
        ("with", _OOM_ALLOCATED),
        ("free", _OOM_FREE),
        ("of", _OOM_CAPACITY),
    ):
        found = pattern.search(message)
        if found:
            parts.append(f"{label} {found.group(1)}" + (" allocated" if label == "with" else ""))
    return "OOM: " + (", ".join(parts) if parts else message.strip().splitlines()[0][:160])


# ----------------------------------------------------------------------------- rows
@dataclass
class Row:
    """One CSV row: one model, frame count, mode (dense / spark3r) and memory option.

    A ``reserve`` row (``--reserve``) is the one-time cost paid before the timed rows for ``frames`` frames:
    ``total_s`` all of it, ``reserve_pin_s`` the host pool's pinning, ``first_call_s`` the warm-up forward (with
    ``--reserve forward``), the ``first_*`` costs what it paid. Every row after it has ``reserved_frames`` set.
    ``pool_gib`` / ``cache_gib``: the offload host pool and the CUDA caching allocator's reserved segments after
    the row (constant across rows when nothing grew).
    """

    model: str
    card: str
    torch: str
    dtype: str
    width: int
    height: int
    frames: int
    tokens_per_frame: int
    mode: str
    memory: str = "default"
    kernels: str = "env"  # the SPARK3R_*_KERNEL choice of a spark3r row (--kernels); "env": the process's own
    status: str = "ok"
    total_s: float | None = None
    global_attn_s: float | None = None
    rest_s: float | None = None
    global_share: float | None = None
    attn_core_s: float | None = None
    core_share: float | None = None
    first_call_s: float | None = None
    first_over_steady: float | None = None
    first_pinned_s: float | None = None
    first_pinned_hidden_s: float | None = None
    first_pinned_gib: float | None = None
    first_mallocs: int | None = None
    first_malloc_gib: float | None = None
    first_alloc_retries: int | None = None
    first_compiles: int | None = None
    first_compile_s: float | None = None
    first_layouts: int | None = None
    first_layout_s: float | None = None
    steady_pinned_s: float | None = None
    steady_mallocs: int | None = None
    steady_alloc_retries: int | None = None
    steady_compiles: int | None = None
    cold: bool = False
    peak_gib: float | None = None
    peak_backbone_gib: float | None = None
    peak_heads_gib: float | None = None
    needed_gib: float | None = None
    speedup: float | None = None
    r_q: int | None = None
    r_kv: int | None = None
    asym_calls: float | None = None
    prologue_calls: float | None = None  # fused q/k prologue calls per forward (global and frame attention)
    reduced_calls: float | None = None  # of those, global layers that projected only what the reduction reads
    fallbacks: int | None = None
    finite: bool | None = None
    repeats: int = 0
    reserved_frames: int | None = None
    reserve_pin_s: float | None = None
    pool_gib: float | None = None
    cache_gib: float | None = None
    note: str = ""


def _fmt(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def write_csv(rows: list[Row], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    names = [f.name for f in fields(Row)]
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=names)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _fmt(v) for k, v in asdict(row).items()})


def read_csv(path: Path) -> list[Row]:
    """Rows back from a CSV written by :func:`write_csv` (to plot again without rerunning)."""
    kinds = {f.name: str(f.type) for f in fields(Row)}
    rows = []
    with Path(path).open(newline="") as fh:
        for record in csv.DictReader(fh):
            values = {}
            for name, text in record.items():
                kind = kinds.get(name)
                if kind is None:
                    continue
                if text == "" and "None" in kind:
                    values[name] = None
                elif kind.startswith("bool"):
                    values[name] = text == "True"
                elif kind.startswith("int"):
                    values[name] = int(text)
                elif kind.startswith("float"):
                    values[name] = float(text)
                else:
                    values[name] = text
            rows.append(Row(**values))
    return rows


def _title(rows: list[Row]) -> str:
    r = rows[0] if rows else None
    return f"{r.model} on {r.card}, {r.width}x{r.height}, {r.dtype}" if r else ""


def plot(rows: list[Row], path: Path, title: str) -> bool:
    """Speedup vs frames, and a stacked bar of the accelerated time (global attention vs rest). False
    (nothing written) without matplotlib."""
    if not matplotlib_available():
        return False
    fast = [r for r in rows if r.mode == "spark3r" and r.status == "ok"]
    fig = agg_figure((11, 4.2))
    ax1, ax2 = fig.subplots(1, 2)
    for memory, kernels in sorted({(r.memory, r.kernels) for r in fast}):
        pts = sorted(
            (r.frames, r.speedup, r.note.startswith("vs dense estimate"))
            for r in fast
            if (r.memory, r.kernels) == (memory, kernels)
        )
        pts = [p for p in pts if p[1] is not None]
        if pts:
            label = f"spark3r ({memory} memory{'' if kernels == 'env' else f', {kernels} kernels'})"
            ax1.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=label)
            est = [p for p in pts if p[2]]
            if est:
                ax1.plot([p[0] for p in est], [p[1] for p in est], "o", mfc="none", ms=11, color="gray")
    family = next((MODELS[r.model].family for r in rows if r.model in MODELS), None)
    if family in PAPER and max((r.frames for r in rows), default=0) >= 500:
        dense, accel = PAPER[family]
        ax1.plot([1000], [dense / accel], "*", ms=12, color="crimson", label="paper (H20, ~1,000 frames)")
    ax1.axhline(1.0, color="gray", lw=0.8)
    ax1.set_xlabel("frames")
    ax1.set_ylabel("speedup over dense (x)")
    ax1.set_title(
        "whole-model speedup" + (" (circled: vs dense estimate)" if any("estimate" in r.note for r in fast) else "")
    )
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    bars = sorted({r.frames for r in fast})
    memory0, kernels0 = (fast[0].memory, fast[0].kernels) if fast else ("default", "env")
    by_frames = {r.frames: r for r in fast if (r.memory, r.kernels) == (memory0, kernels0)}
    xs = list(range(len(bars)))
    attn = [by_frames[f].global_attn_s or 0.0 for f in bars if f in by_frames]
    rest = [by_frames[f].rest_s or 0.0 for f in bars if f in by_frames]
    core = [by_frames[f].attn_core_s for f in bars if f in by_frames]
    if attn:
        ax2.bar(xs[: len(attn)], rest, label="everything else", color="#9bb7d4")
        if all(c is not None for c in core):
            proj = [a - c for a, c in zip(attn, core, strict=True)]
            ax2.bar(xs[: len(attn)], proj, bottom=rest, label="global attention: projections", color="#fdb863")
            base = [r + p for r, p in zip(rest, proj, strict=True)]
            ax2.bar(xs[: len(attn)], core, bottom=base, label="global attention: core", color="#d95f02")
        else:
            ax2.bar(xs[: len(attn)], attn, bottom=rest, label="global attention", color="#d95f02")
        for x, a, r in zip(xs, attn, rest, strict=False):
            share = a / (a + r) if a + r > 0 else 0.0
            ax2.text(x, a + r, f"{100 * share:.0f}%", ha="center", va="bottom", fontsize=8)
        ax2.set_xticks(xs[: len(attn)], [str(f) for f in bars if f in by_frames])
    ax2.set_xlabel("frames")
    ax2.set_ylabel("seconds per forward (spark3r)")
    kernels_note = "" if kernels0 == "env" else f", {kernels0} kernels"
    ax2.set_title(f"where the accelerated time goes ({memory0} memory{kernels_note})")
    ax2.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return True


# ----------------------------------------------------------------------------- progress
class _Progress:
    """A one-line progress bar on stderr (no dependency): forwards done of those planned, with elapsed time."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total = max(total, 1)
        self.done = 0
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.t0 = time.perf_counter()
        self.label = ""

    def _draw(self, end: str = "") -> None:
        if not self.enabled:
            return
        width = 24
        filled = int(width * min(self.done, self.total) / self.total)
        elapsed = time.perf_counter() - self.t0
        bar = "#" * filled + "." * (width - filled)
        line = f"[{bar}] {self.done}/{self.total} forwards, {elapsed:6.0f} s  {self.label}"
        if self.tty:
            sys.stderr.write("\r" + line[:150].ljust(150) + end)
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()

    def start(self, label: str) -> None:
        self.label = label
        if self.tty:
            self._draw()

    def step(self) -> None:
        self.done += 1
        self._draw()

    def close(self) -> None:
        if self.enabled and self.tty:
            sys.stderr.write("\n")
            sys.stderr.flush()


# ----------------------------------------------------------------------------- the run
@dataclass
class _Settings:
    spec: ModelSpec
    device: torch.device
    dtype: torch.dtype
    width: int
    height: int
    repeats: int
    overrides: dict
    dense: bool
    dense_estimate: bool
    dense_max_frames: int | None
    memory: list[str]
    frames_per_chunk: int
    dense_memory: str | None
    cold: bool
    cpu_memory: bool
    kernels: list[str] = field(default_factory=lambda: ["env"])
    card: str = ""
    preset: object = None
    preset_note: str = ""
    layout: object = None
    progress: _Progress | None = None
    host_pool: object = None
    probe: _CostProbe | None = None
    first_accelerated_done: bool = False
    history: dict = field(default_factory=dict)
    reserve: str = "none"  # resolved --reserve: none, pool, forward or segment
    reserve_frames: int | None = None
    reserve_gib: float | None = None
    reserve_background: bool = False
    pin_threads: int = 0
    reserved: int | None = None  # frames reserved ahead, once the reserve ran

    @property
    def keep_cache(self) -> bool:
        """With a reserve, the allocators keep their caches between frame counts (as a long-running process
        does); without, they are emptied so that every frame count's first call shows its own growth."""
        return self.reserve != "none"


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _free_memory(device: torch.device, keep_cache: bool = False) -> None:
    gc.collect()
    if device.type == "cuda" and not keep_cache:
        torch.cuda.empty_cache()
        # Pinned host blocks outside the offload pool stay cached (sized to a power of two): give them back
        # between frame counts. The pool's own blocks are in use by the pool, so they stay for the next count.
        empty_host = getattr(getattr(torch, "accelerator", None), "empty_host_cache", None)
        if callable(empty_host):
            empty_host()


# --memory options per model family, and why a family has none.
_MEMORY_OPTIONS = {"da3": ("low", "offload"), "vggt": ("low",), "vggt_omega": ("low",)}
_NO_MEMORY_OPTION = {
    "pi3": "pi3 keeps no per-layer outputs (its heads read only its last two decoder layers), so low has "
    "nothing to drop; run --memory default",
}


def _check_memory_options(spec: ModelSpec, wanted: set[str]) -> None:
    """``ValueError`` when ``spec``'s family has no such ``--memory`` option, saying which it has."""
    allowed = _MEMORY_OPTIONS.get(spec.family, ())
    bad = sorted(wanted - set(allowed))
    if not bad:
        return
    why = _NO_MEMORY_OPTION.get(spec.family)
    if why is None:
        why = f"{spec.name} takes --memory {' / '.join(('default', *allowed))}"
        if "offload" in bad:
            why += " (offload to host memory is implemented for Depth-Anything-3 only)"
    raise ValueError(f"--memory {'/'.join(bad)} is not available for {spec.name}: {why}")


def _low_memory(model: nn.Module, family: str, option: str, frames_per_chunk: int, host_pool=None):
    """The family's memory opt-in as a handle (``.remove()`` / context manager)."""
    if family == "da3":
        from .integrations.da3 import low_memory

        offload = option == "offload"
        return low_memory(model, frames_per_chunk=frames_per_chunk, offload=offload, host_pool=host_pool)
    from .integrations import vggt, vggt_omega

    return {"vggt": vggt, "vggt_omega": vggt_omega}[family].low_memory(model)


@contextlib.contextmanager
def _memory_option(model: nn.Module, option: str, st: _Settings) -> Iterator[None]:
    if option == "default":
        yield
        return
    with _low_memory(model, st.spec.family, option, st.frames_per_chunk, st.host_pool):
        yield


@contextlib.contextmanager
def _oom_into(messages: list[str]) -> Iterator[None]:
    """Run the block; an allocation failure in it is appended to ``messages`` instead of raised."""
    try:
        yield
    except (torch.OutOfMemoryError, RuntimeError) as exc:
        if not _is_oom(exc):
            raise
        messages.append(str(exc))


def _forward(model: nn.Module, images: torch.Tensor, st: _Settings):
    use_autocast = st.dtype != torch.float32
    with torch.no_grad(), torch.autocast(st.device.type, dtype=st.dtype, enabled=use_autocast):
        return model(images)


def _call(model, images, st: _Settings, label: str, tracker=None) -> tuple[float, bool, dict]:
    """One forward: seconds, whether its outputs are finite, and what it paid once (``_CostProbe`` delta)."""
    st.progress.start(label)
    _sync(st.device)
    before = st.probe.read()
    with tracker if tracker is not None else contextlib.nullcontext():
        t0 = time.perf_counter()
        out = _forward(model, images, st)
        _sync(st.device)
        seconds = time.perf_counter() - t0
    costs = _CostProbe.delta(before, st.probe.read())
    finite = _all_finite(out)
    del out
    st.progress.step()
    return seconds, finite, costs


def _timed_calls(model, images, st: _Settings, timer: _AttentionTimer, phases: _PhasePeaks, label: str) -> dict:
    """``repeats`` timed forwards: medians of the total and global-attention time, peak memory, finiteness,
    and the last call's one-time costs (none, once warm)."""
    calls = []
    timing_core = timer.timing_core
    for i in range(st.repeats):
        timer.clear()
        phases.start()
        tracker = TensorBytes(model, exclude=(images,)) if st.cpu_memory and st.device.type == "cpu" else None
        seconds, finite, costs = _call(model, images, st, f"{label}: timed call {i + 1}/{st.repeats}", tracker)
        peaks = phases.stop()
        calls.append((seconds, timer.seconds(), timer.seconds("core"), finite, tracker.peak if tracker else 0, peaks))
    total, attn, core = (statistics.median(c[k] for c in calls) for k in range(3))
    on_gpu = st.device.type == "cuda"
    peak, backbone, head = (max(c[5][k] for c in calls) for k in range(3))
    peak = peak if on_gpu else max(c[4] for c in calls)
    m = {
        "total_s": total,
        "global_attn_s": attn,
        "rest_s": max(total - attn, 0.0),
        "global_share": attn / total if total > 0 else None,
        "attn_core_s": core if timing_core else None,
        "core_share": core / total if timing_core and total > 0 else None,
        "peak_gib": peak / GIB if peak else None,
        "peak_backbone_gib": backbone / GIB if on_gpu and backbone else None,
        "peak_heads_gib": head / GIB if on_gpu and head else None,
        "finite": all(c[3] for c in calls),
    }
    m.update({s_field: costs[name] for name, _, _, s_field in COST_FIELDS if s_field})
    return m


def _with_first(m: dict, first: tuple[float, bool, dict]) -> dict:
    seconds, finite, costs = first
    m.update({f_field: costs[name] for name, _, f_field, _ in COST_FIELDS})
    m["first_call_s"] = seconds
    m["first_over_steady"] = seconds / m["total_s"] if m["total_s"] > 0 else None
    m["finite"] = finite and m["finite"]
    return m


def _needed_gib(st: _Settings, key: tuple, frames: int) -> float | None:
    """Peak memory extrapolated linearly in frames from the completed rows of the same mode."""
    pts = sorted(st.history.get(key, []))
    if len(pts) >= 2:
        (f0, p0), (f1, p1) = pts[-2], pts[-1]
        if f1 != f0:
            return p1 + (p1 - p0) * (frames - f1) / (f1 - f0)
    if len(pts) == 1 and pts[0][0] > 0:
        return pts[0][1] * frames / pts[0][0]
    return None


def _finish(row: Row, st: _Settings, m: dict | None, oom: list[str], done_before: int) -> Row:
    """Fill ``row`` from the measurements, or mark it OOM (with the extrapolated need) after a failure."""
    key = (row.mode, row.memory)
    _memory_state(row, st)
    if oom:
        _free_memory(st.device)
        st.progress.done = done_before + 1 + st.repeats  # the forwards that will not run count as done
        row.status = "OOM"
        row.needed_gib = _needed_gib(st, key, row.frames)
        need = (
            row.needed_gib and f"; about {row.needed_gib:.1f} GiB needed (extrapolated from the smaller frame counts)"
        )
        row.note = describe_oom(oom[0]) + (need or "")
        return row
    for name, value in m.items():
        setattr(row, name, value)
    if row.peak_gib:
        st.history.setdefault(key, []).append((row.frames, row.peak_gib))
    return row


def _memory_state(row: Row, st: _Settings) -> None:
    """What the row leaves allocated for the next: the reserve it runs after, the host pool, the CUDA cache."""
    row.reserved_frames = st.reserved
    pool = st.host_pool
    if pool is not None:
        row.pool_gib = pool.blocks * pool.block_bytes / GIB
    if st.device.type == "cuda":
        row.cache_gib = torch.cuda.memory_reserved(st.device) / GIB


def _notes(*parts: str) -> str:
    return "; ".join(p for p in parts if p)


def gluon_fallbacks() -> str:
    """The Gluon kernel families that failed to compile in this process, whose Triton kernels ran instead: a row
    timed with ``SPARK3R_*_KERNEL=warp_specialized`` must say when it holds Triton numbers."""
    try:
        from .triton import _gluon
    except ImportError:  # no Triton here: no Gluon kernel either
        return ""
    failed = dict(_gluon._FAILED)
    return ("Gluon fell back to Triton: " + ", ".join(f"{k} ({v})" for k, v in failed.items())) if failed else ""


# --kernels: "env" leaves the process's variables; the others set every family's variable for a row.
KERNEL_CHOICES = ("env", "auto", "triton", "warp_specialized")
KERNEL_VARIABLES = ("SPARK3R_ATTENTION_KERNEL", "SPARK3R_MATCHING_KERNEL", "SPARK3R_BACKWARD_KERNEL")


@contextlib.contextmanager
def kernel_choice(choice: str, variables: tuple[str, ...] = KERNEL_VARIABLES) -> Iterator[None]:
    """The ``SPARK3R_*_KERNEL`` ``variables`` (default: every Triton kernel family's) set to ``choice`` inside the
    block (they are read per call), restored after; ``"env"`` changes nothing."""
    if choice not in KERNEL_CHOICES:
        raise ValueError(f"kernel choice must be one of {KERNEL_CHOICES}, got {choice!r}")
    if choice == "env":
        yield
        return
    saved = {name: os.environ.get(name) for name in variables}
    os.environ.update(dict.fromkeys(variables, choice))
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _accelerated(model: nn.Module, st: _Settings):
    """``sk.accelerate`` of the benchmark's settings (a fresh handle: its stats count this block's calls)."""
    from .integrations import accelerate

    return accelerate(model, preset=st.preset, adapter=st.spec.family, **st.overrides)


def _accelerated_row(row: Row, st: _Settings) -> Row:
    """The factors an accelerated row runs (the CLI's or the length rule's) and whether it is the process's
    first accelerated forward (``cold``: it pays every one-time compile and autotune)."""
    from .schedule import reduction_factors

    auto_rq, auto_rkv = reduction_factors(row.frames)
    row.r_q = st.overrides.get("r_q") or auto_rq
    row.r_kv = st.overrides.get("r_kv") or auto_rkv
    row.cold = not st.first_accelerated_done
    st.first_accelerated_done = True
    return row


def _run_reserve(
    model: nn.Module, st: _Settings, timer: _AttentionTimer, phases: _PhasePeaks, longest: int
) -> list[Row]:
    """Pay once, before the timed rows, what a first call at up to ``frames`` frames would grow (``--reserve``):
    the offload host pool sized from the model's config (``HostPool.reserve_for``) and, with ``forward``, one
    accelerated forward there per ``--memory`` option (the CUDA caching allocator's segments, that length's
    layouts), or, with ``segment``, one device block of ``--reserve-gib`` allocated and freed (a cached segment
    that later allocations split). One ``reserve`` row each (the first one also holds the pool's pinning)."""
    from .integrations.da3 import LowMemoryHandle

    frames = st.reserve_frames or longest
    pool = st.host_pool if st.device.type in LowMemoryHandle.offload_devices else None
    background = st.reserve_background and pool is not None
    mark, t_mark = st.probe.read(), time.perf_counter()  # where the next row's costs start
    if pool is not None:
        st.progress.start(f"reserve: pinning the offload host pool for {frames} frames")
        pool.reserve_for(model, frames, (st.width, st.height), background=background)
    pin_s = None if pool is None or background else time.perf_counter() - t_mark
    rows: list[Row] = []

    def pin_note() -> str:
        nonlocal pin_s
        if pool is None:
            return ""
        if background:
            pool.wait()  # it pinned while the step below ran: this row's time includes what is left of it
            pin_s = pool.reserve_s
        gib = pool.blocks * pool.block_bytes / GIB
        how = [
            f"{pin_s / gib:.3f} s/GiB" if gib else "",
            f"cudaHostRegister, pages touched on {st.pin_threads} threads" if st.pin_threads else "",
            "on a background thread, beside the step below" if background else "",
        ]
        how = _notes(*how)
        return f"host pool for {frames} frames: {gib:.2f} GiB pinned in {pin_s:.2f} s" + (f" ({how})" if how else "")

    def add_row(memory: str, note: str, oom: list[str], forward: tuple | None = None) -> Row:
        nonlocal mark, t_mark
        if not rows:
            note = _notes(pin_note(), note)
        row = _new_row(st, frames, "reserve", memory)
        row.repeats = 0
        row.total_s = time.perf_counter() - t_mark
        costs = _CostProbe.delta(mark, st.probe.read())
        for name, _, f_field, _ in COST_FIELDS:
            setattr(row, f_field, costs[name])
        if not rows:
            row.reserve_pin_s = pin_s
        if forward is not None:
            row.first_call_s, row.finite = forward[0], forward[1]
        row.note = note
        if oom:
            row.status = "OOM"
            row.note = _notes(note, describe_oom(oom[0]))
            _free_memory(st.device)
        _memory_state(row, st)
        rows.append(row)
        mark, t_mark = st.probe.read(), time.perf_counter()
        return row

    if st.reserve == "pool":
        add_row("offload", "", [])
    elif st.reserve == "segment":
        oom: list[str] = []
        st.progress.start(f"reserve: one {st.reserve_gib:g} GiB device segment")
        t0 = time.perf_counter()
        with _oom_into(oom):
            block = torch.empty(int(st.reserve_gib * GIB), dtype=torch.uint8, device=st.device)
            _sync(st.device)
            del block  # cached by the allocator: later allocations split it
        note = f"one {st.reserve_gib:g} GiB device block allocated and freed in {time.perf_counter() - t0:.2f} s"
        add_row(st.memory[-1], note, oom)
    else:  # forward
        images = synthetic_video(frames, st.height, st.width, device=st.device, seed=frames)
        for memory in st.memory:
            oom, first, cold = [], None, not st.first_accelerated_done
            phases.start()
            label = f"reserve: one accelerated forward at {frames} frames ({memory})"
            with (
                _oom_into(oom),
                _memory_option(model, memory, st),
                _accelerated(model, st) as handle,
                timer.without_core(handle),  # the path the timed rows run
            ):
                first = _call(model, images, st, label)
            peak = phases.stop()[0]
            note = f"one accelerated forward at {frames} frames ({memory} memory)"
            if first is not None:
                note += f" {first[0]:.2f} s" + (", with this process's one-time compiles/autotune (cold)" * cold)
            row = _accelerated_row(add_row(memory, note, oom, first), st)  # r_q, r_kv, cold
            row.peak_gib = peak / GIB if peak else None
        del images
    st.reserved = frames
    kept = "kept for every frame count up to it" if frames >= longest else f"longer ones than {frames} frames grow"
    for row in rows:
        row.reserved_frames = frames
        row.note = _notes(row.note, f"paid once, before the timed rows ({kept})")
    _free_memory(st.device, keep_cache=True)
    return rows


def _run_dense(model, images, st, timer, phases, frames, memory) -> Row:
    row, oom, m = _new_row(st, frames, "dense", memory), [], None
    done_before = st.progress.done
    label = f"S={frames} dense"
    with _oom_into(oom), _memory_option(model, memory, st):
        first = _call(model, images, st, f"{label}: first call")
        m = _with_first(_timed_calls(model, images, st, timer, phases, label), first)
    return _finish(row, st, m, oom, done_before)


def _new_row(st: _Settings, frames: int, mode: str, memory: str) -> Row:
    return Row(
        model=st.spec.name,
        card=st.card,
        torch=torch.__version__,
        dtype=str(st.dtype).replace("torch.", ""),
        width=st.width,
        height=st.height,
        frames=frames,
        tokens_per_frame=st.layout.tokens_per_frame((st.height, st.width)),
        mode=mode,
        memory=memory,
        repeats=st.repeats,
    )


class _Capture:
    """Holds the inputs of one call of a module (to time it again, dense, for the estimate)."""

    def __init__(self, module: nn.Module) -> None:
        self.module = module
        self.args = self.kwargs = None
        self._hook = module.register_forward_pre_hook(self._pre, with_kwargs=True)

    def _pre(self, module, args, kwargs):
        if self.args is None:
            self.args, self.kwargs = args, dict(kwargs)

    def remove(self) -> None:
        if self._hook is not None:
            self._hook.remove()
            self._hook = None


def _time_dense_layer(capture: _Capture, st: _Settings) -> float:
    """Median seconds of one dense call of the captured global-attention module at the captured inputs."""
    times = []
    for _ in range(1 + st.repeats):
        _sync(st.device)
        t0 = time.perf_counter()
        with torch.no_grad(), torch.autocast(st.device.type, dtype=st.dtype, enabled=st.dtype != torch.float32):
            out = capture.module(*capture.args, **capture.kwargs)
        _sync(st.device)
        times.append(time.perf_counter() - t0)
        del out
    return statistics.median(times[1:]) if len(times) > 1 else times[0]


def _run_accelerated(model, images, st, timer, phases, frames, memory, want_estimate, kernels="env"):
    """The spark3r row at ``frames`` under the kernel choice ``kernels`` (and, if asked, one dense global layer
    timed on the inputs the first accelerated call gave that layer). Returns (row, seconds of the dense layer or
    None)."""
    row = _accelerated_row(_new_row(st, frames, "spark3r", memory), st)
    row.kernels = kernels
    label = f"S={frames} spark3r ({memory}{'' if kernels == 'env' else ', ' + kernels + ' kernels'})"
    oom, layer_oom, m, layer_s, capture = [], [], None, None, None
    done_before = st.progress.done

    with _oom_into(oom), _memory_option(model, memory, st), kernel_choice(kernels):
        with _accelerated(model, st) as handle, timer.without_core(handle):
            capture = _Capture(st.layout.attention[min(st.layout.attention)]) if want_estimate else None
            try:
                first = _call(model, images, st, f"{label}: first call")
            finally:
                if capture is not None:
                    capture.remove()
        if capture is not None and capture.args is not None:
            # Outside the handle: the module's own (dense) attention, on the inputs it had at this S.
            st.progress.start(f"S={frames}: one dense global layer (for the estimate)")
            with _oom_into(layer_oom):
                layer_s = _time_dense_layer(capture, st)
            capture.args = capture.kwargs = None
            _free_memory(st.device, st.keep_cache)
        with _accelerated(model, st) as handle, timer.without_core(handle):
            m = _with_first(_timed_calls(model, images, st, timer, phases, label), first)
            m["asym_calls"] = handle.stats.total_asym / st.repeats
            prologue = handle.stats.prologue
            m["prologue_calls"] = prologue.total_fused / st.repeats
            m["reduced_calls"] = sum(prologue.reduced.values()) / st.repeats
            m["fallbacks"] = handle.stats.total_fallbacks
    if capture is not None:
        capture.args = capture.kwargs = None
    _finish(row, st, m, oom, done_before)
    if oom:
        return row, None
    notes = ["first call includes this process's one-time compiles/autotune (cold)" if row.cold else ""]
    notes.append(
        "no dense estimate: " + describe_oom(layer_oom[0])[5:] + " in one dense global layer" if layer_oom else ""
    )
    # A Triton-only row ran no Gluon kernel: an earlier row's fallback says nothing of it.
    row.note = _notes(*notes, st.preset_note, "" if kernels == "triton" else gluon_fallbacks())
    return row, layer_s


def _again_if_fragmented(st: _Settings, run_row: Callable[..., tuple[Row, float | None]], *args) -> tuple:
    """``run_row(*args)``, and once more when it ran out of memory while the CUDA cache was kept between frame
    counts: ``(row, seconds of the dense layer or None)``.

    A kept cache holds the segments of earlier, differently sized forwards; a large block can then fail to
    fit between them although the same forward fits in the same memory from an empty cache. The failed row
    has emptied the cache (:func:`_finish`), so the second run measures what fits; its note says it ran again
    and why, and its first call pays the allocator's growth again.
    """
    done_before = st.progress.done
    row, layer_s = run_row(*args)
    if row.status != "OOM" or not st.keep_cache:
        return row, layer_s
    first_failure = row.note
    st.progress.done = done_before
    row, layer_s = run_row(*args)
    again = f"ran again from an emptied CUDA cache (with the earlier rows' cache kept: {first_failure})"
    row.note = _notes(again, row.note)
    return row, layer_s


def _estimate_row(st: _Settings, frames: int, fast: Row, layer_s: float, memory: str, why: str) -> Row:
    row = _new_row(st, frames, "dense", memory)
    layers = len(st.layout.attention)
    row.status = "estimate"
    row.global_attn_s = layers * layer_s
    row.rest_s = fast.rest_s
    row.total_s = row.global_attn_s + (row.rest_s or 0.0)
    row.global_share = row.global_attn_s / row.total_s if row.total_s else None
    row.note = (
        f"estimate ({why}): one dense global-attention layer timed at {frames} frames ({layer_s:.3f} s) x "
        f"{layers} layers + the accelerated run's measured time outside global attention ({fast.rest_s:.3f} s)"
    )
    return row


def _real_dense(options, frames: int) -> bool:
    """Whether the dense row at ``frames`` runs whole (not estimated); ``options``: the settings or the CLI args."""
    cap = options.dense_max_frames
    return options.dense and not options.dense_estimate and (cap is None or frames <= cap)


def run(
    st: _Settings, model: nn.Module, frame_counts: list[int], on_rows: Callable[[list[Row]], None] | None = None
) -> list[Row]:
    """Every row of the benchmark, in order (dense then spark3r per frame count). ``on_rows(rows)`` is called
    after each frame count (the CLI rewrites the CSV, so a run stopped early keeps what it measured)."""
    rows: list[Row] = []
    layout = st.layout
    timer = _AttentionTimer([layout.attention[i] for i in sorted(layout.attention)], st.device)
    backbone = layout.input_module if layout.input_module is not model else None
    phases = _PhasePeaks(backbone, st.device)
    dense_memory = st.dense_memory or st.memory[-1]  # default: the last listed, so dense fits where it can
    if "offload" in (*st.memory, dense_memory) and st.host_pool is None:
        from .integrations.da3 import HostPool

        # One pool for every row: a frame count pins only what the larger earlier ones did not.
        st.host_pool = HostPool()
    st.probe = _CostProbe(st.device, st.host_pool)
    try:
        if st.reserve != "none":
            rows.extend(_run_reserve(model, st, timer, phases, max(frame_counts)))
            if on_rows is not None:
                on_rows(rows)
        for n, frames in enumerate(frame_counts):
            images = synthetic_video(frames, st.height, st.width, device=st.device, seed=frames)
            want_real_dense = _real_dense(st, frames)
            dense_row = None
            order = ["dense", "spark3r"]
            if st.cold and n == 0:
                order = ["spark3r", "dense"]
            fast_rows: list[Row] = []
            layer_s = None
            for what in order:
                if what == "dense" and want_real_dense:
                    dense = functools.partial(_run_dense, model, images, st, timer, phases, frames, dense_memory)
                    dense_row = _again_if_fragmented(st, lambda dense=dense: (dense(), None))[0]
                    rows.append(dense_row)
                elif what == "spark3r":
                    for memory, kernels in itertools.product(st.memory, st.kernels):
                        # The estimate needs the dense row's fate: with --cold the dense row runs after, so an
                        # OOM there is not estimated at the first frame count.
                        need_estimate = st.dense and (
                            not want_real_dense or (dense_row is not None and dense_row.status == "OOM")
                        )
                        accelerated = functools.partial(
                            _run_accelerated, model, images, st, timer, phases, frames, memory
                        )
                        want_layer = need_estimate and layer_s is None
                        fast, ls = _again_if_fragmented(st, accelerated, want_layer, kernels)
                        layer_s = layer_s if ls is None else ls
                        fast_rows.append(fast)
                        rows.append(fast)
                        if on_rows is not None:  # a run cut short between rows keeps each one it finished
                            on_rows(rows)
            if st.dense and (dense_row is None or dense_row.status == "OOM") and layer_s is not None:
                why = (
                    "dense ran out of memory"
                    if dense_row is not None
                    else (
                        "--dense-estimate" if st.dense_estimate else f"above --dense-max-frames {st.dense_max_frames}"
                    )
                )
                base = next((r for r in fast_rows if r.status == "ok"), None)
                if base is not None:
                    dense_row = _estimate_row(st, frames, base, layer_s, dense_memory, why)
                    rows.append(dense_row)
            if dense_row is not None and dense_row.total_s:
                for fast in fast_rows:
                    if fast.status == "ok" and fast.total_s:
                        fast.speedup = dense_row.total_s / fast.total_s
                        if dense_row.status == "estimate":
                            fast.note = _notes("vs dense estimate", fast.note)
            del images
            if on_rows is not None:
                on_rows(rows)
            _free_memory(st.device, st.keep_cache)
    finally:
        timer.remove()
        phases.remove()
        st.probe.remove()
        if st.host_pool is not None:
            st.host_pool.clear()
        st.progress.close()
    return rows


def reserve_verdict(rows: list[Row], target: float = 1.1) -> str:
    """One line: after the one-time reserve, what the first accelerated calls at up to the reserved frame count
    cost against the steady ones, and whether they still pinned or cudaMalloc'd anything (empty without a
    reserve)."""
    reserves = [r for r in rows if r.mode == "reserve"]
    if not reserves:
        return ""
    frames = reserves[0].frames
    spent = sum(r.total_s or 0.0 for r in reserves)
    after = [
        r
        for r in rows
        if r.mode == "spark3r" and r.status == "ok" and r.first_over_steady is not None and r.frames <= frames
    ]
    if not after:
        return f"one-time reserve for {frames} frames: {spent:.2f} s; no accelerated row at or below it ran"
    ratios = ", ".join(f"{r.frames} {r.memory} {r.first_over_steady:.2f}x" for r in after)
    worst = max(r.first_over_steady for r in after)
    line = (
        f"after the one-time reserve for {frames} frames ({spent:.2f} s): first/steady {ratios} (target <= "
        f"{target:.2f}: {'met' if worst <= target else 'NOT met'})"
    )
    pinned = [r.first_pinned_gib for r in after if r.first_pinned_gib is not None]
    mallocs = [r.first_mallocs for r in after if r.first_mallocs is not None]
    if pinned or mallocs:
        line += (
            f"; those first calls pinned {sum(pinned):.2f} GiB and made {sum(mallocs)} cudaMalloc calls "
            f"({'nothing grew' if not any(pinned) and not any(mallocs) else 'the reserve did not cover all'})"
        )
    return line


def _pct(value: float | None) -> float | None:
    return None if value is None else 100 * value


# The summary table: (header, width, format, value of a row).
_COLUMNS = (
    ("frames", 6, "d", lambda r: r.frames),
    ("mode", 8, "", lambda r: r.mode),
    ("memory", 8, "", lambda r: r.memory),
    ("status", 9, "", lambda r: r.status),
    ("total s", 9, ".3f", lambda r: r.total_s),
    ("attn s", 8, ".3f", lambda r: r.global_attn_s),
    ("rest s", 8, ".3f", lambda r: r.rest_s),
    ("attn %", 7, ".1f", lambda r: _pct(r.global_share)),
    ("core %", 7, ".1f", lambda r: _pct(r.core_share)),
    ("first s", 8, ".3f", lambda r: r.first_call_s),
    ("1st/st", 7, ".2f", lambda r: r.first_over_steady),
    ("peak GiB", 9, ".2f", lambda r: r.peak_gib),
    ("speedup", 8, "", lambda r: None if r.speedup is None else f"{r.speedup:.2f}x"),
    ("asym/fwd", 9, ".1f", lambda r: r.asym_calls),
    ("finite", 6, "", lambda r: "" if r.finite is None else str(r.finite)),
)
_LEFT = ("mode", "memory", "kernels", "status")


def _print_summary(rows: list[Row], st: _Settings) -> None:
    fused = st.overrides.get("fused_prologue")
    fused = "model default" if fused is None else fused
    print(
        f"\n{st.spec.name} on {st.card}: {st.width}x{st.height}, {str(st.dtype).replace('torch.', '')}"
        f"{' autocast' if st.dtype != torch.float32 else ''}, preset {getattr(st.preset, 'name', st.preset)}"
        f", fused q/k prologue: {fused}{', 8-bit matching' if st.overrides.get('fp8_matching') else ''}"
    )
    columns = _COLUMNS
    if any(r.kernels != "env" for r in rows):  # --kernels: which kernel choice each spark3r row ran
        kernels_column = ("kernels", 16, "", lambda r: r.kernels if r.mode == "spark3r" else "")
        columns = (*_COLUMNS[:3], kernels_column, *_COLUMNS[3:])
    print(" ".join(format(name, f"{'<' if name in _LEFT else '>'}{width}") for name, width, _, _ in columns))
    for r in rows:
        cells = []
        for name, width, spec, get in columns:
            value = get(r)
            text = "-" if value is None else format(value, spec)
            cells.append(format(text, f"{'<' if name in _LEFT else '>'}{width}"))
        print(" ".join(cells))
        if r.status in ("OOM", "estimate") or (r.note and r.cold) or r.mode == "reserve":
            print(f"{'':>6} note: {r.note}")
        if r.status == "ok" and cost_line(r):
            print(f"{'':>6} {cost_line(r)}")
    verdict = reserve_verdict(rows)
    if verdict:
        print(verdict)
    print(
        "attn = the global-attention modules (projections included), core = between their qkv and output "
        "projections (q/k norm, RoPE, attention); peak = CUDA max_memory_allocated of a timed forward (weights "
        "included; on CPU only with --cpu-memory: tensor bytes allocated during the forward); first call = "
        "what the first forward at that frame count paid that the steady one did not: pinned host allocation "
        "(and the part pinned ahead, hidden behind GPU work), cudaMalloc calls/GiB, allocator retries, Triton "
        "compiles, merge layouts built; reserve = the one-time cost paid before the timed rows (--reserve)"
    )
    family = st.spec.family
    if family in PAPER:
        dense, accel = PAPER[family]
        print(
            f"paper (Spark3R, single H20, ~1,000 frames, bf16): {dense} s -> {accel} s ({dense / accel:.1f}x); "
            f"ours above on {st.card}"
        )
    if st.device.type == "cpu":
        print("CPU timings are noisy (shared cores, no warm clocks): read them as a smoke test, not a benchmark.")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m spark3r_kernels bench-model",
        description=(
            "Time a whole reconstruction model (random weights) dense and with spark3r_kernels.accelerate on "
            "synthetic video, per frame count: total, global attention vs the rest, first call, peak memory."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--model", default="da3-giant", choices=sorted(MODELS), help="network to build")
    p.add_argument("--frames", type=int, nargs="+", default=[100, 200, 500, 1000], help="frame counts S")
    p.add_argument(
        "--size", default=None, help="WIDTHxHEIGHT, multiples of the patch (default: the model's usual size)"
    )
    p.add_argument("--device", default=None, help="cuda or cpu (default: cuda when available)")
    p.add_argument(
        "--dtype",
        default=None,
        choices=sorted(_DTYPES),
        help="autocast dtype; float32 runs without autocast (default: bfloat16 on CUDA, float32 on CPU)",
    )
    p.add_argument("--repeats", type=int, default=2, help="timed forwards per row after the first call (median)")
    p.add_argument("--out", default="bench/out", help="directory for model_<name>.csv and .png")
    p.add_argument("--dense", action=argparse.BooleanOptionalAction, default=True, help="also run the dense model")
    p.add_argument(
        "--expandable-segments",
        action=argparse.BooleanOptionalAction,
        default=True,
        help=f"set {_ALLOC_CONF}=expandable_segments:True for this process unless the variable is already set",
    )
    p.add_argument(
        "--dense-estimate",
        action="store_true",
        help="never run the dense model whole: estimate it (one dense global layer x layers + measured rest)",
    )
    p.add_argument(
        "--dense-max-frames",
        type=int,
        default=None,
        help="run dense whole up to this frame count and estimate it above (a dense 1,000-frame DA3-Giant "
        "forward takes minutes)",
    )
    p.add_argument(
        "--memory",
        nargs="+",
        default=["default"],
        choices=["default", "low", "offload"],
        help="memory option(s) for the accelerated rows, each run in turn: default (the model's own code), "
        "low (bit-identical outputs; DA3: integrations.da3.low_memory, kept layers once, heads in chunks; VGGT, "
        "VGGT-Omega: integrations.vggt.low_memory, only the aggregator layers the heads read are kept), offload "
        "(DA3 only: low + kept layers in pinned host memory). Dense rows use --dense-memory",
    )
    p.add_argument(
        "--dense-memory",
        default=None,
        choices=["default", "low", "offload"],
        help="memory option of the dense rows (default: the last --memory listed)",
    )
    p.add_argument("--frames-per-chunk", type=int, default=32, help="frames per head chunk for --memory low/offload")
    p.add_argument(
        "--cold",
        action="store_true",
        help="make this process's first forward the accelerated one (its first call then includes every "
        "one-time compile and autotune; build the CUDA extension first with `python -m spark3r_kernels build`)",
    )
    p.add_argument(
        "--reserve",
        default="auto",
        choices=["auto", "none", "pool", "forward", "segment"],
        help="what to pay once, before the timed rows, for the longest frame count (--reserve-frames): pool = pin "
        "the offload host pool for it (integrations.da3.HostPool.reserve_for; needs --memory offload); forward = "
        "pool + one accelerated forward there per --memory option (grows the CUDA caching allocator's segments "
        "once); segment = pool + one --reserve-gib device block allocated and freed (a cached segment that later "
        "allocations split); none = nothing, and the allocator caches are emptied between frame counts. A "
        "'reserve' row records the one-time cost; with a reserve the caches are kept between frame counts. "
        "auto: forward with --memory offload, else none",
    )
    p.add_argument(
        "--reserve-frames",
        type=int,
        default=None,
        help="frames the reserve is for; None: the largest --frames",
    )
    p.add_argument("--reserve-gib", type=float, default=None, help="device block of --reserve segment, in GiB")
    p.add_argument(
        "--reserve-background",
        action="store_true",
        help="pin the reserve's host pool on a background thread while its forward (or segment) runs",
    )
    p.add_argument(
        "--pin-threads",
        type=int,
        default=0,
        help="CUDA: pin host memory with cudaHostRegister after touching its pages on this many threads (a power "
        "of two; torch's pinned_use_cuda_host_register / pinned_num_register_threads allocator settings); "
        "0 = torch's default (cudaHostAlloc)",
    )
    p.add_argument(
        "--memory-limit-gib",
        type=float,
        default=None,
        help="cap what this process's CUDA allocator may hold, in GiB (torch.cuda.set_per_process_memory_fraction): "
        "whether a run fits a smaller card, measured on a larger one. An 80 GB H100 leaves about 78.5 GiB to "
        "tensors after its CUDA context",
    )
    p.add_argument("--cpu-memory", action="store_true", help="on CPU, measure peak tensor memory (slower)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--r-q", type=int, default=None, help="base query factor (default: the length rule)")
    p.add_argument("--r-kv", type=int, default=None, help="base key/value factor (default: the length rule)")
    p.add_argument("--multiplier", type=int, default=None, help="low-sensitivity layer multiplier (preset's)")
    p.add_argument("--backend", default="auto", choices=BACKENDS)
    p.add_argument("--reuse-plan", type=int, default=1, help="one merge plan for this many adjacent layers")
    p.add_argument(
        "--fp8-matching",
        action="store_true",
        help="sk.accelerate's fp8_matching: each layer matched on the 8-bit metric of its q (a speed option)",
    )
    p.add_argument(
        "--fused-prologue",
        choices=("default", "off", "on", "all"),
        default="default",
        help="sk.accelerate's fused_prologue: the q/k LayerNorm + RoPE as one kernel in the global-attention "
        "modules (on) or in every attention module (all); DA3 and VGGT. default: the model's (on for DA3 on "
        "CUDA, off for VGGT)",
    )
    p.add_argument(
        "--kernels",
        nargs="+",
        default=["env"],
        choices=KERNEL_CHOICES,
        help="kernel choice(s) for the spark3r rows, each run in turn at every frame count and --memory option: "
        "env (the SPARK3R_ATTENTION_KERNEL / _MATCHING_ / _BACKWARD_KERNEL variables as this process has them), "
        "or auto, triton, warp_specialized (all three variables set to it for the row; inputs a Gluon kernel "
        "cannot run take the Triton kernel). E.g. --kernels triton warp_specialized: the Gluon kernels and their "
        "Triton baseline on the same card, in one process",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plot", metavar="CSV", default=None, help="only draw the PNG of an earlier run's CSV")
    return p


# The _Settings fields that are the command line's own options.
_ARG_SETTINGS = (
    "repeats", "dense", "dense_estimate", "dense_max_frames", "memory", "frames_per_chunk", "dense_memory", "cold",
    "cpu_memory", "kernels",
)  # fmt: skip


def preset_for(family: str, layout) -> tuple[object, str]:
    """The family's preset, or (when the model's global layers differ from it: another size of the family, no
    published schedule) a stand-in and a note saying so: for DA3 :func:`scaled_da3_preset`, otherwise every
    layer at the base ``r_kv`` ("flat"). ``layout``: the model's :class:`~spark3r_kernels.integrations.ModelLayout`.
    """
    from .schedule import Preset, get_preset

    if get_preset(family).num_layers == layout.num_layers:
        return family, ""
    if family == "da3":
        preset = scaled_da3_preset(layout.num_layers)
        return preset, f"preset: da3 schedule scaled to {layout.num_layers} layers, high={sorted(preset.high)}"
    preset = Preset(layout.num_layers, high=sorted(layout.attention), skip=layout.skipped, name="flat")
    return preset, f"preset: flat (every layer at the base r_kv): {layout.num_layers} layers, not the preset's"


def _setup(args) -> tuple[_Settings, nn.Module, list[int]]:
    """Check the options, build the model and the settings; ``ValueError`` / ``ModelUnavailableError`` on bad input."""
    spec = MODELS[args.model]
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda but no CUDA device is available")
    width, height = parse_size(args.size, spec.patch) if args.size else spec.size
    bad = [f for f in args.frames if f < 1]
    if bad or args.repeats < 1:
        raise ValueError(f"--frames must be >= 1 (got {bad}) and --repeats >= 1 (got {args.repeats})")
    low = {*args.memory, args.dense_memory} & {"low", "offload"}
    _check_memory_options(spec, low)
    reserve = _resolve_reserve(args, device)
    card = device_name(device)
    if args.memory_limit_gib is not None:
        card += f" (capped at {_cap_memory(device, args.memory_limit_gib):g} GiB)"
    from .integrations import find_layout

    print(f"building {spec.name} (random weights) on {device} ...", file=sys.stderr, flush=True)
    model = build_model(spec.name, device, seed=args.seed)
    layout = find_layout(model, spec.family)
    if low:
        _low_memory(model, spec.family, "low", args.frames_per_chunk).remove()  # validates the options here
    preset, preset_note = preset_for(spec.family, layout)
    overrides = {"backend": args.backend, "reuse_plan": args.reuse_plan, "fp8_matching": args.fp8_matching}
    overrides["fused_prologue"] = {"default": None, "off": False, "on": True, "all": "all"}[args.fused_prologue]
    overrides.update({n: getattr(args, n) for n in ("r_q", "r_kv", "multiplier") if getattr(args, n) is not None})
    frame_counts = list(dict.fromkeys(args.frames))
    real_dense = sum(_real_dense(args, f) for f in frame_counts)
    kernels = list(dict.fromkeys(args.kernels))
    total = (1 + args.repeats) * (len(frame_counts) * len(args.memory) * len(kernels) + real_dense)
    total += len(args.memory) if reserve == "forward" else 0
    st = _Settings(
        spec=spec,
        device=device,
        dtype=_DTYPES[args.dtype or ("bfloat16" if device.type == "cuda" else "float32")],
        width=width,
        height=height,
        overrides=overrides,
        card=card,
        preset=preset,
        preset_note=preset_note,
        layout=layout,
        progress=_Progress(total, not args.no_progress),
        reserve=reserve,
        reserve_frames=args.reserve_frames,
        reserve_gib=args.reserve_gib,
        reserve_background=args.reserve_background,
        pin_threads=args.pin_threads,
        **{name: getattr(args, name) for name in _ARG_SETTINGS if name != "kernels"},
        kernels=kernels,
    )
    if args.pin_threads:
        _use_host_register(args.pin_threads)
    return st, model, frame_counts


def _cap_memory(device: torch.device, gib: float) -> float:
    """Limit the CUDA caching allocator of ``device`` to ``gib`` GiB (it empties its cache and retries before it
    raises out-of-memory, as on a card of that size); returns ``gib``. ``ValueError`` off CUDA, or when ``gib`` is
    not in (0, the card's memory]."""
    if device.type != "cuda":
        raise ValueError(f"--memory-limit-gib caps CUDA memory: it needs a CUDA device, got --device {device}")
    total = torch.cuda.get_device_properties(device).total_memory
    if not 0 < gib * 2**30 <= total:
        raise ValueError(f"--memory-limit-gib must be > 0 and at most the card's {total / 2**30:.1f} GiB, got {gib:g}")
    torch.cuda.set_per_process_memory_fraction(gib * 2**30 / total, device)
    return gib


def _resolve_reserve(args, device: torch.device) -> str:
    """``--reserve`` and its options checked; ``auto`` resolved (``forward`` with ``--memory offload``)."""
    offload = "offload" in (*args.memory, args.dense_memory)
    reserve = args.reserve
    if reserve == "auto":
        reserve = "forward" if offload else "none"
    if reserve == "pool" and not offload:
        raise ValueError("--reserve pool sizes the offload host pool ahead: it needs --memory offload")
    if reserve == "segment":
        if device.type != "cuda":
            raise ValueError("--reserve segment reserves CUDA memory: it needs a CUDA device")
        if args.reserve_gib is None or not args.reserve_gib > 0:
            raise ValueError(f"--reserve segment needs --reserve-gib > 0 (the block's size), got {args.reserve_gib}")
    elif args.reserve_gib is not None:
        raise ValueError("--reserve-gib is the block size of --reserve segment")
    if args.reserve_frames is not None and args.reserve_frames < 1:
        raise ValueError(f"--reserve-frames must be >= 1, got {args.reserve_frames}")
    if (args.reserve_frames is not None or args.reserve_background) and reserve == "none":
        raise ValueError("--reserve-frames / --reserve-background need a --reserve (pool, forward or segment)")
    threads = args.pin_threads
    if threads < 0 or threads > 128 or threads & (threads - 1):
        raise ValueError(f"--pin-threads must be 0 or a power of two up to 128, got {threads}")
    if threads and device.type != "cuda":
        raise ValueError("--pin-threads sets how CUDA pins host memory: it needs a CUDA device")
    return reserve


def _use_host_register(threads: int) -> str:
    """Make torch pin host memory with cudaHostRegister after ``threads`` threads touched its pages (instead of
    one cudaHostAlloc call, which faults and locks every page in one thread); returns the setting."""
    setting = f"pinned_use_cuda_host_register:True,pinned_num_register_threads:{threads}"
    setter = getattr(torch._C, "_accelerator_setAllocatorSettings", None)
    if setter is None:  # older torch
        setter = torch.cuda.memory._set_allocator_settings
    setter(setting)
    return setting


_ALLOC_CONF = "PYTORCH_CUDA_ALLOC_CONF"


def _prefer_expandable_segments(enabled: bool) -> str | None:
    """Ask PyTorch's CUDA caching allocator for expandable segments, unless the user configured it: the
    allocator setting this process runs with (``None``: PyTorch's default).

    At 1,000 frames a forward asks for blocks of several GiB; with fixed-size segments the memory freed by
    earlier, differently sized forwards can be split so that such a block does not fit although enough is free
    (DA3-Giant on an 80 GB card: 7.4 GiB asked with 16 GiB held but unallocated). Expandable segments grow one
    mapping instead. The variable is read when CUDA first allocates; if that already happened, the setting is
    applied to the segments made from now on.
    """
    if not enabled or _ALLOC_CONF in os.environ:
        return os.environ.get(_ALLOC_CONF)
    os.environ[_ALLOC_CONF] = "expandable_segments:True"
    if torch.cuda.is_initialized():
        set_settings = getattr(torch.cuda.memory, "_set_allocator_settings", None)
        if callable(set_settings):
            set_settings("expandable_segments:True")
    return os.environ[_ALLOC_CONF]


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.plot:
        rows = read_csv(Path(args.plot))
        png = Path(args.plot).with_suffix(".png")
        if not plot(rows, png, _title(rows)):
            print(f"error: drawing the plot needs matplotlib: {PLOT_INSTALL_HINT}", file=sys.stderr)
            return 2
        print(f"wrote {png}")
        return 0
    print(f"CUDA allocator: {_ALLOC_CONF}={_prefer_expandable_segments(args.expandable_segments) or '(default)'}")
    try:
        st, model, frame_counts = _setup(args)
    except (ValueError, ModelUnavailableError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    spec = st.spec
    out = Path(args.out)
    csv_path = out / f"model_{spec.name}.csv"
    with _quiet_da3_logger():
        rows = run(st, model, frame_counts, on_rows=lambda done: write_csv(done, csv_path))
    write_csv(rows, csv_path)
    _print_summary(rows, st)
    print(f"\nwrote {csv_path}")
    png = out / f"model_{spec.name}.png"
    if plot(rows, png, _title(rows)):
        print(f"wrote {png}")
    else:
        print(f"{plots_skipped([png])}; then `python -m spark3r_kernels bench-model --plot {csv_path}` draws it")
    bad_rows = [r for r in rows if r.finite is False]
    if bad_rows:
        print(
            f"warning: non-finite outputs in {len(bad_rows)} row(s) (random weights can overflow; the timings stand)",
            file=sys.stderr,
        )
    return 0
