"""The SDPA switch: hooks set a context on the model's global-attention modules, a patched
``scaled_dot_product_attention`` reads it.

How one call flows::

    model(images)
      input_module pre-hook        -> records (B, S, (H, W)) of this forward
      global attn module pre-hook  -> pushes a GlobalAttentionContext (layer, S, P, patch grid, ...)
        model calls scaled_dot_product_attention(q, k, v)   # the patched symbol
          dispatcher: context on top of the stack -> handle.dispatch(...) -> asym_sdpa
                      no context (frame attention, heads, ...) -> the original SDPA, untouched
      global attn module post-hook -> pops its context (also when the forward raises)

A module whose forward the fused q/k prologue runs (:mod:`.prologue`) asks :meth:`AccelerationHandle.reduced_call`
instead, and on a reduced layer hands :meth:`AccelerationHandle.compute_projected` the K/V of the kept frames
only and its ``proj`` (which then runs on the merged rows); same factors, same plans, same stats.

Training: grad-requiring calls run the same asymmetric path as inference (the fused kernels forward and
backward wherever they run the inputs, else the reference), so ``model.train()`` computes the function that
``model.eval()`` does; only SDPA's extras (dropout, masks, ...) go to the original, counted in the stats.
Activation checkpointing (``torch.utils.checkpoint``) recomputes a block during the backward, outside the
model's forward: a global-attention pre-hook that fires then reuses its layer's context (and merge plans) of
the latest forward, so the recomputation computes what the forward did.

Patches are reference-counted per symbol: the first active handle installs a dispatcher in place of the
original object, the last one to go puts the very same object back. Several handles (on several models, or
nested on one model: the most recent wins) are safe in any order. Contexts live on a per-thread stack.

The checks and rules come from :mod:`spark3r_kernels.problem` (validation, the autocast rule, SDPA's extras),
:mod:`spark3r_kernels.schedule` (the layer's factors) and :mod:`spark3r_kernels.backends`; the attention
itself is :func:`spark3r_kernels.api.run_asym` of the validated problem. The whole path traces under
``torch.compile`` without a graph break.
"""

from __future__ import annotations

import threading
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import nn

from .. import api, backends
from ..plan import MergePlan
from ..problem import (
    FLOAT_DTYPES,
    asym_problem,
    autocast_dtype,
    autocast_qkv,
    check_bool,
    check_int,
    needs_grad,
    sdpa_extras,
)
from ..schedule import Preset, check_factor, get_preset, resolve_factors
from .base import ModelLayout, frames_and_size
from .prologue import PrologueStats, check_option
from .prologue import install as install_prologue

__all__ = [
    "AccelerationHandle",
    "AccelerationSettings",
    "DispatchStats",
    "GlobalAttentionContext",
    "current_context",
    "passthrough_calls",
]

# The stats key of grad-requiring calls that ran the asym path on the reference backend unasked.
REFERENCE_GRAD = "requires grad: reference asym path"
_SDPA_ARGS = ("query", "key", "value", "attn_mask", "dropout_p", "is_causal", "scale", "enable_gqa")


# ----------------------------------------------------------------------------- the context
@dataclass(frozen=True, eq=False)
class GlobalAttentionContext:
    """Everything the dispatcher knows about the global-attention call in progress.

    It is built by the pre-hook of one global-attention module, from the model input of the current forward
    and the adapter's facts, and is what an extension (e.g. a frame-parallel mode that shards frames over
    GPUs) reads to compute the attention differently: override :meth:`AccelerationHandle.compute`.

    Attributes
    ----------
    handle : AccelerationHandle
        The handle whose hooks pushed this context (settings, stats, plan cache).
    module : nn.Module
        The global-attention module being run.
    layer : int
        Its index in the model's list of cross-frame blocks (docs/spec.md, section 4).
    batch_size, num_frames : int
        ``B`` and ``S`` of the model input.
    image_hw : (int, int)
        ``(H, W)`` of the input images.
    patch_hw : (int, int)
        Patch grid ``(h, w) = (H // patch, W // patch)``.
    num_special : int
        Special tokens at the start of every frame.
    tokens_per_frame : int
        ``P = num_special + h * w``; the attention must see ``N = S * P`` tokens (checked).
    """

    handle: AccelerationHandle
    module: nn.Module
    layer: int
    batch_size: int
    num_frames: int
    image_hw: tuple[int, int]
    patch_hw: tuple[int, int]
    num_special: int
    tokens_per_frame: int

    @property
    def num_tokens(self) -> int:
        return self.num_frames * self.tokens_per_frame


class _State(threading.local):
    def __init__(self) -> None:
        # (handle, module, context or None) per active global-attention forward, innermost last.
        self.stack: list[tuple[object, nn.Module, GlobalAttentionContext | None]] = []
        # True while the asym path runs: SDPA calls made by our own backends go to the original.
        self.busy = False


_STATE = _State()
_LOCK = threading.Lock()
_PASSTHROUGH = Counter()


def current_context() -> GlobalAttentionContext | None:
    """The context of the innermost global-attention module running on this thread, if any."""
    if not _STATE.stack or _STATE.busy:
        return None
    return _STATE.stack[-1][2]


def passthrough_calls() -> int:
    """How many of the models' patched-SDPA calls went straight to the original (no global context)."""
    return _PASSTHROUGH["calls"]


# ----------------------------------------------------------------------------- symbol patching
class _Patch:
    def __init__(self, owner: object, name: str) -> None:
        self.owner, self.name = owner, name
        self.original = getattr(owner, name)
        self.refs = 0
        original = self.original

        def scaled_dot_product_attention(*args, **kwargs):
            ctx = current_context()
            if ctx is None:
                if not _STATE.busy:  # calls made by our own backends are not the model's
                    _PASSTHROUGH["calls"] += 1
                return original(*args, **kwargs)
            return ctx.handle.dispatch(original, ctx, args, kwargs)

        scaled_dot_product_attention.__doc__ = (
            "spark3r_kernels dispatcher in place of scaled_dot_product_attention: global-attention calls of "
            "an accelerated model run asym_sdpa, every other call runs the original.\n\n"
            + (getattr(original, "__doc__", None) or "")
        )
        scaled_dot_product_attention.__wrapped__ = original
        scaled_dot_product_attention._spark3r_original = original
        self.dispatcher = scaled_dot_product_attention


_PATCHES: dict[tuple[int, str], _Patch] = {}


def _acquire(owner: object, name: str) -> tuple[int, str]:
    key = (id(owner), name)
    with _LOCK:
        patch = _PATCHES.get(key)
        if patch is None:
            patch = _PATCHES[key] = _Patch(owner, name)
            setattr(owner, name, patch.dispatcher)
        patch.refs += 1
    return key


def _release(key: tuple[int, str]) -> None:
    with _LOCK:
        patch = _PATCHES[key]
        patch.refs -= 1
        if patch.refs:
            return
        del _PATCHES[key]
        if getattr(patch.owner, patch.name) is patch.dispatcher:
            setattr(patch.owner, patch.name, patch.original)
        else:
            warnings.warn(
                f"{getattr(patch.owner, '__name__', patch.owner)}.{patch.name} was replaced by someone else while "
                "spark3r_kernels had it patched; leaving the newer object in place (it falls back to the "
                "original SDPA whenever no accelerated model is running)",
                RuntimeWarning,
                stacklevel=3,
            )


# ----------------------------------------------------------------------------- settings and stats
@dataclass(frozen=True)
class AccelerationSettings:
    """What :func:`spark3r_kernels.accelerate` was asked for (the ``overrides``).

    Attributes
    ----------
    preset : Preset
        Layer-adaptive schedule over the model's cross-frame blocks.
    r_q, r_kv : int or None
        Base reduction factors; ``None`` takes the length rule ``reduction_factors(S)`` of each input.
    multiplier : int or None
        ``l`` of the layer rule (``None``: the preset's, 3).
    group_size : int
        Frames per query-matching group (20).
    backend : str
        ``"auto"``, ``"torch"``, ``"triton"`` or ``"cuda"``.
    protect_first_frame : bool
        Never merge frame 0 (the adapter's default: ``True`` except for pi3, which has no reference frame).
    reuse_plan : int
        Speed option: one merge plan serves this many adjacent layers (layers ``k*n .. k*n + n - 1``); 1 builds
        a plan per layer, as the method does.
    fused_prologue : bool, "all" or None
        Run the attention modules' q/k LayerNorm and RoPE as one fused kernel (:mod:`.prologue`): ``True`` on
        the global-attention modules, ``"all"`` also on frame attention, ``False`` off; ``None`` takes the
        adapter's default (``"all"`` for DA3, VGGT and pi3, ``True`` for VGGT-Omega; CUDA tensors only).
    fp8_matching : bool
        Speed option: match on the 8-bit metric of each layer's q (:func:`spark3r_kernels.quantize_metric`)
        instead of q itself (docs/spec.md, section 1b); off by default.
    """

    preset: Preset
    r_q: int | None = None
    r_kv: int | None = None
    multiplier: int | None = None
    group_size: int = 20
    backend: str = "auto"
    protect_first_frame: bool = True
    reuse_plan: int = 1
    fused_prologue: bool | str | None = None
    fp8_matching: bool = False


@dataclass
class DispatchStats:
    """Counters of a handle (host integers: counting never syncs the GPU).

    Attributes
    ----------
    asym_calls : Counter[int]
        Layer -> calls that ran the asymmetric path.
    skipped_calls : Counter[int]
        Layer -> calls of layers the preset leaves alone (plain SDPA).
    fallbacks : Counter[str]
        Reason -> calls handed to the original SDPA because they carry what the method does not cover
        (``"attn_mask"``, ``"dropout_p"``, ...), and under ``"requires grad: reference asym path"`` the
        grad-requiring calls that ran the asym path on the reference backend although the settings did not
        ask for it (``backend="auto"`` on CPU, or on a GPU for inputs no fused kernel runs: head dim not
        32/64/128, float64): correct, but slow, and it materializes the attention scores.
    plans_built, plans_reused : int
        Merge plans computed, and layers served by an earlier layer's plan (``reuse_plan > 1``).
    recomputed : int
        Calls made while autograd ran a backward (activation checkpointing recomputing a block); each also
        counts in ``asym_calls`` (or wherever the call went).
    prologue : PrologueStats
        The fused q/k prologue: ``prologue.fused`` (layer -> calls), ``prologue.frame_fused`` and
        ``prologue.fallbacks`` (reason -> calls that ran the module's own forward, e.g. ``"requires grad"``).
    """

    asym_calls: Counter = field(default_factory=Counter)
    skipped_calls: Counter = field(default_factory=Counter)
    fallbacks: Counter = field(default_factory=Counter)
    plans_built: int = 0
    plans_reused: int = 0
    recomputed: int = 0
    prologue: PrologueStats = field(default_factory=PrologueStats)

    @property
    def total_asym(self) -> int:
        return sum(self.asym_calls.values())

    @property
    def total_fallbacks(self) -> int:
        return sum(self.fallbacks.values())

    def reset(self) -> None:
        self.asym_calls.clear()
        self.skipped_calls.clear()
        self.fallbacks.clear()
        self.plans_built = self.plans_reused = self.recomputed = 0
        self.prologue.reset()


def _bind_sdpa(args: tuple, kwargs: dict) -> dict:
    bound = dict(zip(_SDPA_ARGS, args, strict=False))
    bound.update(kwargs)
    return bound


# ----------------------------------------------------------------------------- the handle
class AccelerationHandle:
    """Spark3R acceleration of one model; returned by :func:`spark3r_kernels.accelerate`.

    While active, the model's global attention runs ``asym_sdpa``; :meth:`remove` (or leaving the ``with``
    block) takes every hook off and puts every patched symbol back, leaving the model exactly as before.

    Attributes
    ----------
    model : nn.Module
    layout : ModelLayout
        The adapter's facts about the model.
    settings : AccelerationSettings
    stats : DispatchStats
        Call counters (reset with ``stats.reset()``).
    """

    def __init__(self, model: nn.Module, layout: ModelLayout, settings: AccelerationSettings) -> None:
        self.model = model
        self.layout = layout
        self.settings = settings
        self.stats = DispatchStats()
        self._frames: list[tuple[int, int, tuple[int, int]] | None] = []
        # Layer -> the context its pre-hook built in the latest forward (None: no model input was seen), for a
        # recomputation of the layer during the backward (activation checkpointing).
        self._contexts: dict[int, GlobalAttentionContext | None] = {}
        self._plans: dict = {}
        self._hooks: list = []
        self._patch_keys: list[tuple[int, str]] = []
        self.prologue = None  # the FusedPrologue, when the fused q/k prologue is on
        self._install()

    # -- lifecycle
    @property
    def active(self) -> bool:
        return bool(self._hooks)

    def _install(self) -> None:
        lay = self.layout
        try:
            self._hooks.append(lay.input_module.register_forward_pre_hook(self._input_pre_hook, with_kwargs=True))
            self._hooks.append(lay.input_module.register_forward_hook(self._input_post_hook, always_call=True))
            for layer, module in sorted(lay.attention.items()):
                self._hooks.append(module.register_forward_pre_hook(self._attention_pre_hook(layer)))
                self._hooks.append(module.register_forward_hook(self._attention_post_hook, always_call=True))
            for owner, name in lay.sdpa_sites:
                self._patch_keys.append(_acquire(owner, name))
            # Registers itself in self._hooks: remove() takes it off with the hooks.
            self.prologue = install_prologue(self, self.settings.fused_prologue, stats=self.stats.prologue)
        except Exception:
            self.remove()
            raise

    def remove(self) -> None:
        """Take the hooks off and restore the patched SDPA symbols (idempotent)."""
        while self._hooks:
            self._hooks.pop().remove()
        while self._patch_keys:
            _release(self._patch_keys.pop())
        self._plans.clear()
        self._frames.clear()
        self._contexts.clear()

    def __enter__(self) -> AccelerationHandle:
        return self

    def __exit__(self, *exc) -> None:
        self.remove()

    def __repr__(self) -> str:
        s = self.settings
        return (
            f"AccelerationHandle({self.layout.family}, preset={s.preset.name!r}, global layers="
            f"{len(self.layout.attention)}/{self.layout.num_layers}, r_q={s.r_q}, r_kv={s.r_kv}, "
            f"backend={s.backend!r}, active={self.active})"
        )

    # -- hooks
    def _input_pre_hook(self, module, args, kwargs):
        self._frames.append(frames_and_size(args, kwargs, type(module).__name__))
        self._plans.clear()

    def _input_post_hook(self, module, args, output):
        # The plans of this forward stay until the next one starts: a block recomputed during the backward
        # (activation checkpointing) must merge as the forward did, also with ``reuse_plan > 1``, where the
        # backward recomputes the later layer of a pair first.
        if self._frames:
            self._frames.pop()

    def _attention_pre_hook(self, layer: int):
        def hook(module, args):
            if self._frames:
                B, S, image_hw = self._frames[-1]
                lay = self.layout
                ctx = GlobalAttentionContext(
                    handle=self,
                    module=module,
                    layer=layer,
                    batch_size=B,
                    num_frames=S,
                    image_hw=image_hw,
                    patch_hw=lay.patch_grid(image_hw),
                    num_special=lay.num_special,
                    tokens_per_frame=lay.tokens_per_frame(image_hw),
                )
                self._contexts[layer] = ctx
            elif torch._C._current_graph_task_id() != -1:
                # A backward runs and no model forward does: activation checkpointing recomputes this block. Its
                # context (frames, grid) is the latest forward's, the one being differentiated; the forward's
                # plans are still cached, so the recomputation computes exactly what the forward did.
                self.stats.recomputed += 1
                ctx = self._contexts.get(layer)
                if ctx is None:  # the forward had no model input either: the original SDPA, as then
                    self.stats.fallbacks["no model input seen"] += 1
            else:
                # The block runs outside the model's forward (called directly): no frame count to go by.
                ctx = self._contexts[layer] = None
                self.stats.fallbacks["no model input seen"] += 1
            _STATE.stack.append((self, module, ctx))

        return hook

    def _attention_post_hook(self, module, args, output):
        stack = _STATE.stack
        for i in range(len(stack) - 1, -1, -1):
            if stack[i][0] is self and stack[i][1] is module:
                del stack[i]
                break

    # -- dispatch
    def _fallback_reason(self, bound: dict) -> str | None:
        q, k, v = bound.get("query"), bound.get("key"), bound.get("value")
        if not all(isinstance(t, torch.Tensor) and t.dim() == 4 for t in (q, k, v)):
            return "not (B, H, N, D) tensors"
        extras = sdpa_extras(bound.get("attn_mask"), bound.get("dropout_p", 0.0), bound.get("is_causal", False), False)
        if extras:
            return next(iter(extras))
        if bound.get("enable_gqa", False) or q.shape[1] != k.shape[1]:
            return "enable_gqa"
        if q.shape[2] != k.shape[2]:
            return "cross-attention (q and k lengths differ)"
        dtype = autocast_dtype(q.device.type, q.dtype)
        if dtype not in FLOAT_DTYPES:
            return f"dtype {dtype}"
        return None

    def dispatch(self, original: Callable, ctx: GlobalAttentionContext, args: tuple, kwargs: dict):
        """Run one global SDPA call: the asym path, or ``original(*args, **kwargs)`` (counted) when the call
        is outside the method or the preset leaves the layer alone."""
        bound = _bind_sdpa(args, kwargs)
        reason = self._fallback_reason(bound)
        if reason is not None:
            self.stats.fallbacks[reason] += 1
            return original(*args, **kwargs)
        q, k, v = bound["query"], bound["key"], bound["value"]
        S, P = ctx.num_frames, ctx.tokens_per_frame
        if q.shape[2] != S * P:
            raise ValueError(
                f"{self.layout.family} global attention layer {ctx.layer} sees N={q.shape[2]} tokens, but the "
                f"input has S={S} frames of P = {ctx.num_special} special + {ctx.patch_hw[0]}x{ctx.patch_hw[1]} "
                f"patches = {P} tokens (N should be S*P = {S * P}); images must be (B, S, 3, H, W) with H and W "
                f"multiples of the patch size {self.layout.patch_size}"
            )
        r_q, r_kv, accelerated = self.layer_factors(ctx)
        if not accelerated:
            self.stats.skipped_calls[ctx.layer] += 1
            return original(*args, **kwargs)
        q, k, v = autocast_qkv(q, k, v)
        scale = bound.get("scale")
        _STATE.busy = True
        try:
            out = self.compute(ctx, q, k, v, r_q=r_q, r_kv=r_kv, scale=scale)
        finally:
            _STATE.busy = False
        self.stats.asym_calls[ctx.layer] += 1
        return out

    def layer_factors(self, ctx: GlobalAttentionContext) -> tuple[int, int, bool]:
        """``(r_q, r_kv, accelerated)`` of the layer in ``ctx`` for this input: the settings' base factors (or the
        length rule of ``ctx.num_frames``) after the preset's layer rule; ``accelerated`` is False for a layer the
        preset leaves alone. The one place a call's factors are resolved (SDPA dispatch and the fused module
        forward both ask here)."""
        s = self.settings
        return resolve_factors(ctx.num_frames, s.r_q, s.r_kv, preset=s.preset, layer=ctx.layer, multiplier=s.multiplier)

    def layer_options(self, ctx: GlobalAttentionContext) -> dict:
        """The ``asym_sdpa`` options of the layer in ``ctx`` besides its factors and scale."""
        s = self.settings
        return dict(
            num_frames=ctx.num_frames,
            patch_hw=ctx.patch_hw,
            num_special=ctx.num_special,
            group_size=s.group_size,
            protect_first_frame=s.protect_first_frame,
            backend=s.backend,
        )

    def compute(
        self,
        ctx: GlobalAttentionContext,
        q: torch.Tensor,
        k: torch.Tensor,
        v: torch.Tensor,
        *,
        r_q: int,
        r_kv: int,
        scale: float | None,
    ) -> torch.Tensor:
        """The reduced attention of one global layer: (B, H, N, D) q, k, v (one dtype) -> (B, H, N, D).

        Override this in a subclass to compute it another way (e.g. frames sharded over GPUs); ``ctx`` has
        the layer, the frame count and the token layout, ``r_kv`` is already the layer-adaptive factor.
        """
        s = self.settings
        p, q, k, v, _ = asym_problem(q, k, v, r_q=r_q, r_kv=r_kv, scale=scale, **self.layer_options(ctx))
        if p.backends.get("attention") == "torch" and needs_grad(q, k, v) and backends.requested(s.backend) != "torch":
            self.stats.fallbacks[REFERENCE_GRAD] += 1
        plan = None
        if (s.reuse_plan > 1 or s.fp8_matching) and p.r_q > 1 and p.accelerated and not p.empty:

            def build() -> MergePlan:
                return self.build_plan(ctx, q, p.r_q) if s.fp8_matching else api._plan(p, q)

            plan = self._shared_plan(ctx, q, p.r_q, build) if s.reuse_plan > 1 else build()
        return api.run_asym(p, q, k, v, plan=plan)

    def build_plan(self, ctx: GlobalAttentionContext, q: torch.Tensor, r_q: int) -> MergePlan:
        """The merge plan of layer ``ctx``'s (B, H, N, D) ``q``: from q itself, or from its 8-bit metric with
        ``fp8_matching``."""
        s = self.settings
        opts = self.layer_options(ctx)
        metric = api.quantize_metric(q, backend=s.backend) if s.fp8_matching else q
        return api.plan_merge(metric, r_q=r_q, **opts)

    def _shared_plan(self, ctx: GlobalAttentionContext, q: torch.Tensor, r_q: int, build: Callable) -> MergePlan:
        """The merge plan of ``q`` that layers ``k*n .. k*n + n - 1`` share (``reuse_plan = n > 1``): ``build()``
        for the first of them in a forward, the cached one for the others (counted in the stats)."""
        key = (ctx.layer // self.settings.reuse_plan, tuple(q.shape), q.device, r_q)
        plan = self._plans.get(key)
        if plan is None:
            plan = self._plans[key] = build()
            self.stats.plans_built += 1
        else:
            self.stats.plans_reused += 1
        return plan

    # -- the fused module forward's reduced call (integrations.prologue)
    @staticmethod
    def reduced_call(module: nn.Module, num_tokens: int) -> tuple[GlobalAttentionContext, int, int] | None:
        """``(ctx, r_q, r_kv)`` when the global-attention call ``module`` is running now would run reduced
        (``r_q > 1`` or ``r_kv > 1``) through :meth:`compute` of ``ctx.handle`` (the handle the SDPA dispatch
        would use: the innermost on this thread), so that ``ctx.handle.compute_projected`` can replace the
        module's SDPA and ``proj``; ``None`` where the SDPA dispatch must decide: no context
        (no model input seen, or ``module`` is not the innermost global-attention module), a layer the preset
        leaves alone, factors of 1, a token count the dispatch would refuse (its error is raised there), or a
        handle whose :meth:`compute` is overridden (e.g. frame-parallel: it computes the attention its own way)."""
        ctx = current_context()
        if ctx is None or ctx.module is not module:
            return None
        handle = ctx.handle
        if type(handle).compute is not AccelerationHandle.compute or num_tokens != ctx.num_tokens or not num_tokens:
            return None
        r_q, r_kv, accelerated = handle.layer_factors(ctx)
        if not accelerated or r_q == r_kv == 1:
            return None
        return ctx, r_q, r_kv

    def compute_projected(
        self,
        ctx: GlobalAttentionContext,
        q: torch.Tensor,
        k: torch.Tensor,
        v: torch.Tensor,
        project: Callable[[torch.Tensor], torch.Tensor],
        *,
        r_q: int,
        r_kv: int,
        scale: float | None = None,
    ) -> torch.Tensor:
        """One reduced global layer given only what the reduction reads, with the output projection inside:
        ``unmerge(project(attention(merge(q), k_kept, v_kept)))``, which equals ``project`` of the
        :meth:`compute` result, ``project(unmerge(y)) == unmerge(project(y))`` for a map of each row alone
        (a Linear): it then runs on the merged rows only.

        Parameters
        ----------
        ctx : GlobalAttentionContext
            From :meth:`reduced_call`; ``ctx.handle`` is this handle.
        q : (B, H, N, D)
            Every token's query, ``N = S * P``.
        k, v : (B, H, ceil(S / r_kv) * P, D)
            The keys and values of the kept frames only (``f % r_kv == 0``, frame 0 first, in frame order): the
            set and order the frame-stride attention reads from the full K/V, so attending over all of these
            (``r_kv = 1``) is the same attention; the pruned frames' K/V need not exist.
        project : callable
            ``(B, M, H * D) -> (B, M, C_out)``, applied to each row on its own (the module's ``proj`` Linear).
        r_q, r_kv : int
            The layer's factors (:meth:`reduced_call`).
        scale : float or None
            Logit scale (``1/sqrt(D)`` when ``None``).

        Returns
        -------
        (B, N, C_out): ``project``'s output of each token's row.

        Counts the call in ``stats.asym_calls`` (and plan reuse) as the SDPA dispatch counts a call it runs.
        """
        s = self.settings
        q, k, v = autocast_qkv(q, k, v)
        B, H, N, D = q.shape
        S, P = ctx.num_frames, ctx.tokens_per_frame
        kept = -(-S // r_kv)
        if tuple(k.shape) != (B, H, kept * P, D):
            raise ValueError(
                f"compute_projected: k and v must hold the {kept} kept frames of {P} tokens, (B, H, {kept * P}, D) = "
                f"{(B, H, kept * P, D)}; got k: {tuple(k.shape)}"
            )

        def build() -> MergePlan:
            return self.build_plan(ctx, q, r_q)

        _STATE.busy = True
        try:
            plan = None
            if r_q > 1:
                plan = self._shared_plan(ctx, q, r_q, build) if s.reuse_plan > 1 else build()
                q = api.merge(q, plan, backend=s.backend)
            y = api.frame_stride_attention(q, k, v, num_frames=kept, r_kv=1, scale=scale, backend=s.backend)
        finally:
            _STATE.busy = False
        out = project(y.transpose(1, 2).reshape(B, y.shape[2], H * D))  # under the model's autocast, as its proj runs
        if plan is not None:
            out = api.unmerge(out, plan, backend=s.backend)
        self.stats.asym_calls[ctx.layer] += 1
        return out


def make_settings(preset: str | Preset, overrides: dict, default_protect: bool) -> AccelerationSettings:
    """Validate ``accelerate``'s overrides into :class:`AccelerationSettings` (clear errors for typos)."""
    allowed = {f for f in AccelerationSettings.__dataclass_fields__ if f != "preset"}
    unknown = sorted(set(overrides) - allowed)
    if unknown:
        raise TypeError(f"unknown accelerate() option(s) {unknown}; allowed: {sorted(allowed)}")
    values = dict(overrides)
    values.setdefault("protect_first_frame", default_protect)
    for name in ("r_q", "r_kv", "multiplier"):
        if values.get(name) is not None:
            values[name] = check_factor(values[name], name)
    for name in ("group_size", "reuse_plan"):
        check_int(values.get(name, 1), name, 1)
    backends.check_name(values.get("backend", "auto"))
    values["fused_prologue"] = check_option(values.get("fused_prologue"))
    check_bool(values["protect_first_frame"], "protect_first_frame")
    if check_bool(values.get("fp8_matching", False), "fp8_matching") and values.get("backend") == "cuda":
        raise ValueError(
            "fp8_matching runs the Triton (or reference) matching, and backend='cuda' asks for the csrc one, "
            "which takes 16-bit metrics only; use backend='auto' or 'triton' with fp8_matching=True"
        )
    return AccelerationSettings(preset=get_preset(preset), **values)
