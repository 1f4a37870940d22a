"""Frame-parallel mode of the model switch: each rank runs the model on its own frames, the global layers
call :func:`spark3r_kernels.distributed.asym_sdpa` (only the kept frames' K/V crosses the wire).

>>> dist.init_process_group("nccl")                       # one process per GPU
>>> handle = accelerate_frame_parallel(model, preset="da3", frame_offset=offset)
>>> out = model(images[:, offset : offset + count], ref_view_strategy="first")   # this rank's frames
>>> handle.remove()

Every rank must call the model together (the global layers are collectives), with contiguous chunks that
tile the video; chunk boundaries at multiples of ``group_size`` keep query merging rank-local and make every
rank's output equal to the single-process accelerated model's output on those frames. One small all-gather
of chunk sizes runs per forward (not per layer). Set ``handle.frame_offset`` before a forward on another chunk.

Training (``model.train()``, autograd on) works: the global layers' backward returns the gradients of the kept
K/V each rank received to their owners (:func:`spark3r_kernels.distributed.asym_sdpa`). Each rank's loss covers
its own frames, so the parameters' gradients must be summed (or averaged) over the group, as DDP does; the sum
equals the single-process accelerated model's gradient of the whole video's loss (the sum of the ranks'). Every
rank must run the backward (it is a collective). Activation checkpointing of the global blocks works: the
recomputation reuses the forward's chunk layout and re-runs the K/V all-gather inside the backward.

Besides the global layers, models exchange other things across frames. Each adapter's policy states them and
handles them, or refuses with a clear error (see :data:`POLICIES` and each policy's ``crosses_frames``):

- VGGT: frame 0 gets its own camera and register tokens. Handled: on ranks whose chunk does not start at
  global frame 0, every frame gets the "other frames" tokens during the aggregator's forward. Refused: the
  camera head (its trunk attends over all frames' camera tokens) and the track head (queries from one frame)
  -- run ``model.aggregator`` frame-parallel, then the heads on tokens gathered with
  :func:`spark3r_kernels.distributed.all_gather_frames`, or build the model without those heads.
- pi3: nothing beyond the global blocks (shared register tokens, no reference frame, heads decode each
  frame separately, as read from pi3's code; pi3 is not installable here, tested on a pi3-shaped tree only).
- Depth-Anything-3: the reference view is chosen from all frames (``ref_view_strategy="saddle_balanced"`` by
  default) and frame 0 gets the reference camera token. Handled with ``ref_view_strategy="first"`` (global
  frame 0 is the reference: reorder the video to put the wanted view first): the camera tokens are set by
  global frame index. Refused: other strategies for S >= 3, camera conditioning (``extrinsics``: its encoder
  attends across frames), ``infer_gs`` (not checked).
- VGGT-Omega: refused (its register-attention blocks attend across frames and stay on the original SDPA).

Only the public API of the package and the dispatcher's extension point (:meth:`AccelerationHandle.compute`)
are used.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from .. import api
from .. import distributed as skd
from ..schedule import Preset, resolve_factors
from . import _checked_preset, find_layout
from .base import ModelLayout, iter_candidates
from .dispatcher import AccelerationHandle, AccelerationSettings, GlobalAttentionContext, _bind_sdpa, make_settings

__all__ = ["POLICIES", "FrameParallelHandle", "FrameParallelPolicy", "accelerate_frame_parallel"]


@dataclass(frozen=True)
class FrameParallelPolicy:
    """What one model family exchanges across frames besides its global attention, and how it is handled.

    Attributes
    ----------
    family : str
    crosses_frames : str
        Stated for users and error messages.
    install : callable or None
        ``install(handle) -> list of hook handles``: hooks that make the rank-local run match the whole-video
        run (they are removed with the handle).
    refused : str or None
        When set, frame-parallel mode is refused for this family with this reason.
    """

    family: str
    crosses_frames: str
    install: Callable[[FrameParallelHandle], list] | None = None
    refused: str | None = None


class FrameParallelHandle(AccelerationHandle):
    """An :class:`AccelerationHandle` whose global layers attend across ranks (frame-parallel mode).

    Attributes
    ----------
    frame_offset : int
        Global index of this rank's first frame; set it before a forward on another chunk.
    group : ProcessGroup or None
    chunks : FrameChunks or None
        The chunk layout of the forward in progress (exchanged once per forward).
    policy : FrameParallelPolicy
    """

    def __init__(
        self,
        model: nn.Module,
        layout: ModelLayout,
        settings: AccelerationSettings,
        *,
        frame_offset: int,
        group=None,
        policy: FrameParallelPolicy,
    ) -> None:
        self.frame_offset = frame_offset
        self.group = group
        self.policy = policy
        self.chunks: skd.FrameChunks | None = None
        super().__init__(model, layout, settings)

    def _install(self) -> None:
        super()._install()
        if self.policy.install is not None:
            try:
                self._hooks.extend(self.policy.install(self))
            except Exception:
                self.remove()
                raise

    def _input_pre_hook(self, module, args, kwargs):
        super()._input_pre_hook(module, args, kwargs)
        _, S, _ = self._frames[-1]
        # Once per forward, not per layer: the layers then run without any host sync for the layout.
        self.chunks = skd.frame_chunks(S, self.frame_offset, group=self.group)

    def dispatch(self, original: Callable, ctx: GlobalAttentionContext, args: tuple, kwargs: dict):
        reason = self._fallback_reason(_bind_sdpa(args, kwargs))
        if reason is not None:
            # The original SDPA would see this rank's frames only: a silently different model.
            raise ValueError(
                f"{self.layout.family} global layer {ctx.layer}: this call cannot run frame-parallel ({reason}); "
                "the original SDPA would attend to this rank's frames only. Run it with sk.accelerate on one GPU"
            )
        return super().dispatch(original, ctx, args, kwargs)

    def compute(self, ctx, q, k, v, *, r_q: int, r_kv: int, scale: float | None) -> torch.Tensor:
        chunks = self.chunks
        if chunks is None or chunks.local_frames != ctx.num_frames:
            raise RuntimeError("frame-parallel layer ran without this forward's chunk layout (model input not seen)")
        s = self.settings
        # The dispatcher derived r_q, r_kv from this rank's frame count; the method's defaults use the video's.
        # (The preset has no skipped layer here: accelerate_frame_parallel refuses those.)
        r_q, r_kv, _ = resolve_factors(
            chunks.num_frames, s.r_q, s.r_kv, preset=s.preset, layer=ctx.layer, multiplier=s.multiplier
        )
        options = dict(self.layer_options(ctx), frame_offset=chunks.frame_offset, group=self.group, chunks=chunks)
        if s.fp8_matching and r_q > 1:
            options["metric"] = api.quantize_metric(q, backend=s.backend)
        return skd.asym_sdpa(q, k, v, r_q=r_q, r_kv=r_kv, scale=scale, **options)

    def __repr__(self) -> str:
        return f"FrameParallel{super().__repr__()[:-1]}, frame_offset={self.frame_offset})"


# ----------------------------------------------------------------------------- per-family policies
def _root_of(handle: FrameParallelHandle, attr: str) -> nn.Module | None:
    """The module of the model tree whose ``attr`` is the layout's input module (VGGT's model, DA3's net)."""
    for m in iter_candidates(handle.model):
        if getattr(m, attr, None) is handle.layout.input_module:
            return m
    return None


def _vggt_install(handle: FrameParallelHandle) -> list:
    agg = handle.layout.input_module
    names = [
        name
        for name in ("camera_token", "register_token")
        if isinstance(p := getattr(agg, name, None), torch.Tensor) and p.dim() >= 2 and p.shape[1] == 2
    ]

    def pre(module, args):
        if handle.frame_offset > 0:  # global frame 0 is elsewhere: all frames here are "other" frames
            for name in names:
                p = getattr(module, name)
                # An instance attribute shadows the parameter (nn.Module looks parameters up only when normal
                # lookup fails) for this forward: slot 1 in both slots, as a differentiable view, so that in
                # training the gradient of every frame here reaches slot 1, where the whole-video run puts it.
                module.__dict__[name] = p[:, 1:2].expand_as(p)

    def post(module, args, output):
        for name in names:
            module.__dict__.pop(name, None)

    hooks = [agg.register_forward_pre_hook(pre), agg.register_forward_hook(post, always_call=True)]
    root = _root_of(handle, "aggregator")
    if root is not None:
        heads = [n for n in ("camera_head", "track_head") if getattr(root, n, None) is not None]

        def refuse_heads(module, args):
            if heads:
                raise ValueError(
                    f"VGGT frame-parallel mode cannot run {' and '.join(heads)} rank-locally: the camera head's "
                    "trunk attends over every frame's camera token and the track head follows query points "
                    "from one frame through all. Call model.aggregator(images) on each rank (accelerated), "
                    "gather the tokens the heads need with sk.distributed.all_gather_frames, then run the heads; "
                    "or build VGGT with enable_camera=False, enable_track=False"
                )

        hooks.append(root.register_forward_pre_hook(refuse_heads))
    return hooks


def _da3_install(handle: FrameParallelHandle) -> list:
    backbone = handle.layout.input_module
    vit = getattr(backbone, "pretrained", None)
    camera_token = getattr(vit, "camera_token", None)

    def pre(module, args, kwargs):
        if kwargs.get("cam_token") is not None:
            raise ValueError(
                "Depth-Anything-3 camera conditioning (extrinsics/intrinsics) is not supported frame-parallel: "
                "its camera encoder's trunk attends across all frames' pose tokens"
            )
        chunks = handle.chunks
        strategy = kwargs.get("ref_view_strategy", "saddle_balanced")
        if chunks.num_frames >= 3 and strategy != "first":
            raise ValueError(
                f"Depth-Anything-3 picks its reference view from all frames (ref_view_strategy={strategy!r}), "
                "which frame-parallel ranks cannot do locally: pass ref_view_strategy='first' (global frame 0 "
                "is the reference; reorder the video to put the view you want first)"
            )
        if camera_token is None:
            raise ValueError("Depth-Anything-3 frame-parallel mode needs backbone.pretrained.camera_token")
        B, S = _da3_batch_frames(args, kwargs)
        is_ref = torch.arange(S, device=camera_token.device) + chunks.frame_offset == 0
        # The backbone puts camera_token[:, 0] on frame 0 and camera_token[:, 1] on the others: by GLOBAL index.
        cam = torch.where(is_ref.view(1, S, 1), camera_token[:, :1], camera_token[:, 1:2]).expand(B, S, -1)
        return args, {**kwargs, "cam_token": cam}

    hooks = [backbone.register_forward_pre_hook(pre, with_kwargs=True)]
    root = _root_of(handle, "backbone")
    if root is not None:

        def refuse_gs(module, args, kwargs):
            if kwargs.get("infer_gs", False):
                raise ValueError("Depth-Anything-3 infer_gs=True is not supported frame-parallel (not checked)")

        hooks.append(root.register_forward_pre_hook(refuse_gs, with_kwargs=True))
    return hooks


def _da3_batch_frames(args: tuple, kwargs: dict) -> tuple[int, int]:
    x = args[0] if args else kwargs.get("x")
    return int(x.shape[0]), int(x.shape[1])


POLICIES: dict[str, FrameParallelPolicy] = {
    "vggt": FrameParallelPolicy(
        "vggt",
        "frame 0's own camera and register tokens (handled: set by global frame index); the camera head's trunk "
        "over all camera tokens and the track head (refused: run them on gathered tokens)",
        install=_vggt_install,
    ),
    "pi3": FrameParallelPolicy(
        "pi3",
        "nothing besides the decoder's global blocks (register tokens shared by all frames, no reference frame, "
        "per-frame heads)",
    ),
    "da3": FrameParallelPolicy(
        "da3",
        "the reference-view choice over all frames and the reference camera token on frame 0 (handled with "
        "ref_view_strategy='first': tokens set by global frame index); camera conditioning and infer_gs "
        "(refused)",
        install=_da3_install,
    ),
    "vggt_omega": FrameParallelPolicy(
        "vggt_omega",
        "register-attention blocks over every frame's special tokens; frame 0's own camera/register tokens",
        refused=(
            "VGGT-Omega's register-attention blocks (layers 2, 6, 9, 14, 20) attend across frames over the "
            "special tokens and keep the original SDPA, which frame-parallel ranks would run on their own "
            "frames only; not supported yet"
        ),
    ),
}


def accelerate_frame_parallel(
    model: nn.Module,
    preset: str | Preset | None = None,
    *,
    frame_offset: int,
    group=None,
    adapter: str | None = None,
    **overrides,
) -> FrameParallelHandle:
    """Frame-parallel :func:`spark3r_kernels.accelerate`: this rank runs ``model`` on frames starting at
    ``frame_offset``; its global layers attend to every rank's kept frames.

    Parameters
    ----------
    model : nn.Module
        A VGGT, pi3 or Depth-Anything-3 model (VGGT-Omega is refused), found by duck-typing.
    preset, adapter, **overrides :
        As in :func:`spark3r_kernels.accelerate`; ``r_q``/``r_kv`` left at ``None`` follow the length rule of
        the GLOBAL frame count. ``reuse_plan`` and presets with skipped layers are refused (a skipped layer
        would attend to this rank's frames only).
    frame_offset : int
        Global index of this rank's first frame (change ``handle.frame_offset`` between forwards if needed).
    group : ProcessGroup, optional
        ``torch.distributed`` group of the ranks sharing the video (default: the world).

    Returns
    -------
    FrameParallelHandle (``.remove()`` or ``with``), as :class:`AccelerationHandle`.
    """
    if isinstance(frame_offset, bool) or not isinstance(frame_offset, int) or frame_offset < 0:
        raise ValueError(f"frame_offset must be an int >= 0 (this rank's first global frame), got {frame_offset!r}")
    layout = find_layout(model, adapter if adapter is not None else preset if isinstance(preset, str) else None)
    policy = POLICIES[layout.family]
    if policy.refused:
        raise ValueError(f"frame-parallel mode refused for {layout.family}: {policy.refused}")
    chosen = _checked_preset(layout, preset, call="accelerate_frame_parallel")
    if chosen.skip:
        raise ValueError(
            f"preset {chosen.name!r} leaves layers {sorted(chosen.skip)} on the original SDPA, which frame-parallel "
            "ranks would run on their own frames only; use a schedule without skipped layers"
        )
    if overrides.get("reuse_plan", 1) != 1:
        raise ValueError("reuse_plan is not supported in frame-parallel mode (one plan per layer)")
    settings = make_settings(chosen, overrides, layout.protect_first_frame)
    return FrameParallelHandle(model, layout, settings, frame_offset=frame_offset, group=group, policy=policy)
