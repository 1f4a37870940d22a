"""Depth-Anything-3 adapter: ``backbone.pretrained.blocks[i].attn`` for ``i >= alt_start`` and odd ``i``.

DA3-Giant (40 blocks, ``alt_start = 13``) has 14 global layers; smaller configs have fewer (DA3-Small: 4),
so the ``"da3"`` preset fits Giant only and others need a ``Preset`` of their own. One special token per
frame (the camera token written over the class token), patch 14. With S >= 3 frames DA3 moves its chosen
reference view to frame 0 before the global layers, so frame 0 stays protected. The images are read from
the backbone's input (``(B, S, 3, H, W)``), whichever wrapper (API class, nested model) holds it.
"""

from __future__ import annotations

import sys

import torch
from torch import nn

from .base import ModelLayout, by_name_sdpa_sites, int_attr, iter_candidates

NAME = "da3"
DESCRIPTION = "a module with .backbone.pretrained.blocks and .backbone.pretrained.alt_start != -1 (DA3's DinoV2)"
PATCH_SIZE = 14


def find_layout(model: nn.Module) -> ModelLayout | None:
    for root in iter_candidates(model):
        backbone = getattr(root, "backbone", None)
        vit = getattr(backbone, "pretrained", None)
        blocks = getattr(vit, "blocks", None)
        alt_start = getattr(vit, "alt_start", -1)
        if not isinstance(blocks, nn.ModuleList) or not isinstance(alt_start, int) or alt_start < 0:
            continue
        if not all(hasattr(b, "attn") for b in blocks):
            continue
        global_blocks = [i for i in range(len(blocks)) if i >= alt_start and i % 2 == 1]
        attention = {layer: blocks[i].attn for layer, i in enumerate(global_blocks)}
        return ModelLayout(
            family=NAME,
            num_layers=len(attention),
            attention=attention,
            input_module=backbone,
            patch_size=int_attr(vit, "patch_size", PATCH_SIZE),
            num_special=1 + int_attr(vit, "num_register_tokens", 0),
            protect_first_frame=True,
            sdpa_sites=by_name_sdpa_sites(attention.values()),
        )
    return None


# ----------------------------------------------------------------------------- memory at length
# What grows with the frame count outside attention, per frame (U = tokens per frame x width x 4 bytes, fp32):
#  - the four layers the DPT head reads (out_layers) are kept as cat([local, global]) tokens: 4 x 2U;
#  - get_intermediate_layers then builds their normalised copies (another 4 x 2U) while the camera-token views
#    it returns keep the un-normalised ones alive through the heads: 16U held from the last block to the end;
#  - the head runs in chunks of 8 frames but concatenates all chunk outputs (a second copy of every output map),
#    including the ray maps that the camera decoder path deletes right after;
#  - during the last global blocks, 3 kept layers (6U) sit beside the block's own temporaries.
# low_memory() keeps each kept layer once (un-normalised), normalises it chunk by chunk as the head reads it,
# writes head outputs into one preallocated map per key, drops the ray maps the model deletes anyway, and with
# offload=True moves all but the last kept layer to pinned host memory as they are produced. Every arithmetic
# op is the model's own on the same rows in the same order, so the outputs are bit-identical.

# The backbone loop below mirrors depth-anything-3 0.1.1 (DinoVisionTransformer._get_intermediate_layers_not_
# chunked + get_intermediate_layers); a different implementation is refused rather than silently diverging.
_MIRRORED_SOURCES = {
    "_get_intermediate_layers_not_chunked": "5e2e21b5dff28dcb",
    "get_intermediate_layers": "bd836f70760b73cd",
}


def _source_digest(fn) -> str | None:
    import hashlib
    import inspect

    try:
        return hashlib.sha256(inspect.getsource(fn).encode()).hexdigest()[:16]
    except (OSError, TypeError):
        return None


def _check_mirrored(vit: nn.Module) -> None:
    for name, digest in _MIRRORED_SOURCES.items():
        fn = getattr(type(vit), name, None)
        if fn is None or _source_digest(fn) != digest:
            try:
                from importlib.metadata import version

                installed = version("depth-anything-3")
            except Exception:  # noqa: BLE001 - only for the message
                installed = "unknown"
            raise ValueError(
                f"spark3r_kernels.integrations.da3.low_memory mirrors depth-anything-3 0.1.1's "
                f"{type(vit).__name__}.{name}; the installed one (depth-anything-3 {installed}) differs, so "
                f"bit-identical outputs cannot be promised: run without low_memory or install 0.1.1"
            )


def _head_chunk(head: nn.Module) -> int | None:
    """The head's own frame chunk (DualDPT/DPT ``forward(..., chunk_size=8)``); None when it has none."""
    import inspect

    try:
        param = inspect.signature(head.forward).parameters.get("chunk_size")
    except (TypeError, ValueError):
        return None
    value = None if param is None else param.default
    return value if isinstance(value, int) and not isinstance(value, bool) and value > 0 else None


class _KeptLayer:
    """One out-layer's tokens ``(B, S, P, D)`` as the backbone produced them, normalised on demand.

    ``tokens`` lives on the compute device, or in pinned host memory when offloaded (``device`` is where the
    rows are normalised). Not a tensor on purpose: code that expects DA3's normalised features fails loudly.
    """

    def __init__(self, vit: nn.Module, tokens: torch.Tensor, device: torch.device, copy_stream=None) -> None:
        self.vit = vit
        self.tokens = tokens
        self.device = device
        self.copy_stream = copy_stream
        self.shape = tuple(tokens.shape)
        # DA3 normalises inside the backbone, under the caller's autocast; the heads run with autocast off.
        # Normalising later under the same autocast state keeps every dtype decision the same.
        kind = device.type
        self.autocast = (kind, torch.is_autocast_enabled(kind), torch.get_autocast_dtype(kind))

    def _normalise(self, raw: torch.Tensor) -> torch.Tensor:
        vit, C = self.vit, self.vit.embed_dim
        kind, enabled, dtype = self.autocast
        with torch.autocast(kind, dtype=dtype, enabled=enabled):
            if raw.shape[-1] == C:
                out = vit.norm(raw)
            elif raw.shape[-1] == 2 * C:
                out = torch.cat([raw[..., :C], vit.norm(raw[..., C:])], dim=-1)
            else:
                raise ValueError(f"Invalid output shape: {tuple(raw.shape)}")
        return out[..., 1 + vit.num_register_tokens :, :]

    def rows(self, r0: int, r1: int) -> torch.Tensor:
        """Normalised patch tokens of flattened frames ``r0:r1`` (over B * S), shaped ``(1, r1 - r0, N, D)``."""
        B, S, P, D = self.shape
        raw = self.tokens.reshape(B * S, P, D)[r0:r1]
        if raw.device != self.device:
            if self.copy_stream is not None:
                torch.cuda.current_stream(self.device).wait_stream(self.copy_stream)
            raw = raw.to(self.device, non_blocking=True)
        return self._normalise(raw.unsqueeze(0))

    def full(self) -> torch.Tensor:
        """All frames normalised, ``(B, S, N, D)``: what DA3's get_intermediate_layers returns."""
        B, S = self.shape[:2]
        out = self.rows(0, B * S)
        return out.reshape(B, S, *out.shape[2:])


class _KeptLayers(tuple):
    """``((kept layer, camera tokens), ...)`` in the place of DA3's ``((features, camera tokens), ...)``."""

    @property
    def batch_frames(self) -> tuple[int, int]:
        B, S = self[0][0].shape[:2]
        return B, S

    def materialise(self) -> tuple:
        return tuple((layer.full(), cam) for layer, cam in self)


class LowMemoryHandle:
    """Active :func:`low_memory` on one or more DA3 networks; ``.remove()`` (or ``with``) restores them."""

    def __init__(self, nets: list[nn.Module], frames_per_chunk: int, offload: bool) -> None:
        self.nets = nets
        self.frames_per_chunk = frames_per_chunk
        self.offload = offload
        self.chunks_run = 0
        self._restore: list[tuple[object, str]] = []
        self._hooks: list = []
        self._ray_pose: list[bool] = []
        try:
            for net in nets:
                self._install(net)
        except Exception:
            self.remove()
            raise

    @property
    def active(self) -> bool:
        return bool(self._restore)

    def remove(self) -> None:
        """Take the overrides off (idempotent): the networks run DA3's own code again."""
        while self._hooks:
            self._hooks.pop().remove()
        while self._restore:
            owner, name = self._restore.pop()
            owner.__dict__.pop(name, None)

    def __enter__(self) -> LowMemoryHandle:
        return self

    def __exit__(self, *exc) -> None:
        self.remove()

    def __repr__(self) -> str:
        return (
            f"LowMemoryHandle({len(self.nets)} network(s), frames_per_chunk={self.frames_per_chunk}, "
            f"offload={self.offload}, active={self.active})"
        )

    # -- installation: instance attributes shadow the class methods; removing them restores DA3's own code
    def _set(self, owner: object, name: str, value) -> None:
        if name in owner.__dict__:
            raise ValueError(f"{type(owner).__name__}.{name} is already overridden (low_memory applied twice?)")
        owner.__dict__[name] = value
        self._restore.append((owner, name))

    def _install(self, net: nn.Module) -> None:
        import functools
        import inspect

        vit = net.backbone.pretrained
        self._set(vit, "get_intermediate_layers", functools.partial(self._intermediate_layers, vit))
        self._set(net, "_process_depth_head", functools.partial(self._depth_head, net))
        if hasattr(net, "_process_gs_head"):
            self._set(net, "_process_gs_head", functools.partial(self._gs_head, net))
        signature = inspect.signature(net.forward)

        def pre(module, args, kwargs):
            try:
                bound = signature.bind(*args, **kwargs)
                ray_pose = bool(bound.arguments.get("use_ray_pose", False))
            except TypeError:
                ray_pose = True  # unknown call: keep every head output
            self._ray_pose.append(ray_pose)

        def post(module, args, kwargs, output):
            if self._ray_pose:
                self._ray_pose.pop()

        self._hooks.append(net.register_forward_pre_hook(pre, with_kwargs=True))
        self._hooks.append(net.register_forward_hook(post, with_kwargs=True, always_call=True))

    # -- the backbone: DA3's loop, keeping each out layer once
    def _intermediate_layers(self, vit, x, n=1, export_feat_layers=(), **kwargs):
        mod = sys.modules[type(vit).__module__]
        threshold = mod.THRESH_FOR_REF_SELECTION
        B, S, _, H, W = x.shape
        x = vit.prepare_tokens_with_masks(x)
        total = len(vit.blocks)
        take = range(total - n, total) if isinstance(n, int) else n
        last_taken = max((i for i in range(total) if i in take), default=-1)
        pos, pos_nodiff = vit._prepare_rope(B, S, H, W, x.device)
        device = x.device
        offload = self.offload and device.type == "cuda"
        copy_stream = torch.cuda.Stream(device) if offload else None
        kept, aux, b_idx, local_x = [], [], None, None
        for i, blk in enumerate(vit.blocks):
            if i < vit.rope_start or vit.rope is None:
                g_pos, l_pos = None, None
            else:
                g_pos, l_pos = pos_nodiff, pos
            alt = vit.alt_start != -1
            if alt and i == vit.alt_start - 1 and x.shape[1] >= threshold and kwargs.get("cam_token") is None:
                strategy = kwargs.get("ref_view_strategy", "saddle_balanced")
                mod.logger.info(f"Selecting reference view using strategy: {strategy}")
                b_idx = mod.select_reference_view(x, strategy=strategy)
                x = mod.reorder_by_reference(x, b_idx)
                local_x = mod.reorder_by_reference(local_x, b_idx)
            if alt and i == vit.alt_start:
                if kwargs.get("cam_token") is not None:
                    mod.logger.info("Using camera conditions provided by the user")
                    cam_token = kwargs.get("cam_token")
                else:
                    ref_token = vit.camera_token[:, :1].expand(B, -1, -1)
                    src_token = vit.camera_token[:, 1:].expand(B, S - 1, -1)
                    cam_token = torch.cat([ref_token, src_token], dim=1)
                x[:, :, 0] = cam_token
            if alt and i >= vit.alt_start and i % 2 == 1:
                x = vit.process_attention(x, blk, "global", pos=g_pos, attn_mask=kwargs.get("attn_mask"))
            else:
                x = vit.process_attention(x, blk, "local", pos=l_pos)
                local_x = x
            if i in take:
                out_x = torch.cat([local_x, x], dim=-1) if vit.cat_token else x
                if x.shape[1] >= threshold and alt and b_idx is not None:
                    out_x = mod.restore_original_order(out_x, b_idx)
                kept.append(self._keep(vit, out_x, device, offload and i != last_taken, copy_stream))
                del out_x
            if i in export_feat_layers:
                aux.append(x)
        del x, local_x
        aux = [vit.norm(out)[..., 1 + vit.num_register_tokens :, :] for out in aux]
        return _KeptLayers(kept), aux

    @staticmethod
    def _keep(vit, out_x: torch.Tensor, device, offload: bool, copy_stream):
        if not offload:
            # The camera tokens stay a view of the kept tokens, exactly as DA3 returns them.
            return _KeptLayer(vit, out_x, device), out_x[:, :, 0]
        host = torch.empty(out_x.shape, dtype=out_x.dtype, pin_memory=True)
        copy_stream.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(copy_stream):
            host.copy_(out_x, non_blocking=True)
        out_x.record_stream(copy_stream)  # its memory is reused only after the copy
        # Only the last kept layer's camera tokens feed the camera decoder, and that layer is never offloaded.
        return _KeptLayer(vit, host, device, copy_stream), out_x[:, :, 0].clone()

    # -- the heads: DA3's own head over chunks of frames, outputs written in place
    def _depth_head(self, net, feats, H, W):
        original = type(net)._process_depth_head.__get__(net)
        if not isinstance(feats, _KeptLayers):
            return original(feats, H, W)
        B, S = feats.batch_frames
        inner = _head_chunk(net.head)
        if inner is None or inner >= S:
            # The head runs all frames as one batch: chunking would change its batches, so do not.
            return original(feats.materialise(), H, W)
        step = self.frames_per_chunk
        if step % inner:
            raise ValueError(
                f"frames_per_chunk must be a multiple of the head's own chunk of {inner} frames (so every "
                f"convolution sees the batches it sees without low_memory), got {step}"
            )
        drop = set()
        if getattr(net, "cam_dec", None) is not None and not (self._ray_pose and self._ray_pose[-1]):
            drop = {"ray", "ray_conf"}  # the camera-decoder path deletes them right after the head
        rows = B * S
        merged: dict[str, torch.Tensor] = {}
        kind = dict
        for r0 in range(0, rows, step):
            r1 = min(r0 + step, rows)
            chunk = [(layer.rows(r0, r1), cam) for layer, cam in feats]
            out = original(chunk, H, W)
            kind = type(out)
            for key, value in out.items():
                if key in drop:
                    continue
                if key not in merged:
                    merged[key] = torch.empty((rows, *value.shape[2:]), dtype=value.dtype, device=value.device)
                merged[key][r0:r1] = value[0]
            del chunk, out
            self.chunks_run += 1
        return kind({key: value.view(B, S, *value.shape[1:]) for key, value in merged.items()})

    def _gs_head(self, net, feats, *args, **kwargs):
        original = type(net)._process_gs_head.__get__(net)
        if isinstance(feats, _KeptLayers):
            feats = feats.materialise()
        return original(feats, *args, **kwargs)


def _da3_networks(model: nn.Module) -> list[nn.Module]:
    nets = []
    for module in iter_candidates(model):
        vit = getattr(getattr(module, "backbone", None), "pretrained", None)
        if (
            vit is not None
            and hasattr(vit, "_get_intermediate_layers_not_chunked")
            and hasattr(module, "head")
            and callable(getattr(type(module), "_process_depth_head", None))
            and module not in nets
        ):
            nets.append(module)
    return nets


def low_memory(model: nn.Module, *, frames_per_chunk: int = 32, offload: bool = False) -> LowMemoryHandle:
    """Run Depth-Anything-3 over long videos in less memory, with bit-identical outputs, until removed.

    >>> with sk.integrations.da3.low_memory(model, offload=True):   # composes with sk.accelerate
    ...     out = model(images)                                      # same tensors, lower peak memory

    The four layers the DPT head reads are kept once (DA3 keeps them twice: raw and normalised), normalised
    ``frames_per_chunk`` frames at a time as the head reads them; head outputs go into one preallocated map
    per key (DA3 concatenates chunk outputs, a second copy), and the ray maps the camera-decoder path deletes
    are dropped per chunk. ``offload=True`` also copies every kept layer but the last to pinned host memory as
    it is produced (on a side stream), which removes them from the memory peak of the last global blocks.
    Only the storage of intermediate tensors changes, never an arithmetic op or its batch.

    Parameters
    ----------
    model : nn.Module
        A DA3 network (``DepthAnything3Net``), the nested giant/metric one, or a wrapper holding one.
    frames_per_chunk : int
        Frames normalised and passed to the head at a time; a multiple of the head's own chunk (8).
    offload : bool
        Keep all but the last kept layer in pinned host memory (CUDA only; needs about
        ``3 x frames x tokens per frame x 2 x width x 4`` bytes of host RAM, e.g. 36 GB at 1,000 frames of
        504 x 378 for DA3-Giant). Ignored for tensors on the CPU.

    Returns
    -------
    LowMemoryHandle
        ``.remove()`` restores the network's own code; usable as a context manager. While active, calling
        the backbone alone returns an internal object in place of its features (the head stage reads it).

    Raises
    ------
    ValueError
        No DA3 network in ``model``; ``frames_per_chunk`` not a positive multiple of 8; the installed
        depth-anything-3 is not the implementation this mirrors (0.1.1).
    """
    if isinstance(frames_per_chunk, bool) or not isinstance(frames_per_chunk, int) or frames_per_chunk < 1:
        raise ValueError(f"frames_per_chunk must be a positive int, got {frames_per_chunk!r}")
    if not isinstance(offload, bool):
        raise TypeError(f"offload must be a bool, got {type(offload).__name__}")
    if not isinstance(model, nn.Module):
        raise TypeError(f"model must be a torch.nn.Module, got {type(model).__name__}")
    nets = _da3_networks(model)
    if not nets:
        raise ValueError(
            f"{type(model).__name__} holds no Depth-Anything-3 network (a module with .backbone.pretrained "
            f"(DA3's DinoVisionTransformer), .head and ._process_depth_head)"
        )
    for net in nets:
        _check_mirrored(net.backbone.pretrained)
        inner = _head_chunk(net.head)
        if inner is not None and frames_per_chunk % inner:
            raise ValueError(
                f"frames_per_chunk must be a multiple of the head's own chunk of {inner} frames (so every "
                f"convolution sees the batches it sees without low_memory), got {frames_per_chunk}"
            )
    return LowMemoryHandle(nets, frames_per_chunk, offload)
