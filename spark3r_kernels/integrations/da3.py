"""Depth-Anything-3 adapter: ``backbone.pretrained.blocks[i].attn`` for ``i >= alt_start`` and odd ``i``.

DA3-Giant (40 blocks, ``alt_start = 13``) has 14 global layers; smaller configs have fewer (DA3-Small: 4),
so the ``"da3"`` preset fits Giant only and others need a ``Preset`` of their own. One special token per
frame (the camera token written over the class token), patch 14. With S >= 3 frames DA3 moves its chosen
reference view to frame 0 before the global layers, so frame 0 stays protected. The images are read from
the backbone's input (``(B, S, 3, H, W)``), whichever wrapper (API class, nested model) holds it.
"""

from __future__ import annotations

import contextlib
import sys
import time

import torch
import torch.utils.checkpoint
from torch import nn

from .base import ModelLayout, by_name_sdpa_sites, int_attr, iter_candidates
from .lean_mlp import lean_mlp_forward, lean_mlp_modules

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
        frame_blocks = [i for i in range(len(blocks)) if i not in global_blocks]
        return ModelLayout(
            family=NAME,
            num_layers=len(attention),
            attention=attention,
            input_module=backbone,
            patch_size=int_attr(vit, "patch_size", PATCH_SIZE),
            num_special=1 + int_attr(vit, "num_register_tokens", 0),
            protect_first_frame=True,
            sdpa_sites=by_name_sdpa_sites(attention.values()),
            # Global and frame attention: the fused, reduced global layer takes half the time of DA3's own
            # prologue and projections at 1,000 frames, and the frame layers from alt_start carry the same q/k
            # norm and RoPE, whose eager fp32 passes cost as much there (bench/RESULTS.md, whole model); the first
            # call costs no more than the steady one. CPU models keep their own forward (the kernel runs CUDA).
            fused_prologue="all",
            frame_attention={i: blocks[i].attn for i in frame_blocks},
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


class HostPool:
    """A grow-only pool of host memory blocks of one size (pinned for CUDA), reused across calls and frame counts.

    :func:`low_memory` with ``offload=True`` stores every offloaded layer in these blocks. Pages are pinned
    once: a later call at the same or a smaller frame count allocates nothing, a larger one only the blocks
    it lacks. Fixed-size blocks (a power of two, which is what torch's pinned allocator hands out anyway) waste
    under one block per layer, where one tensor per layer would be rounded up to the next power of two (a
    12 GB layer pins 16 GB). :meth:`grow_while_busy` pins blocks ahead while the GPU still has queued work, so
    that pinning is hidden behind it; what is pinned when a layer needs it at once counts as blocking.

    To pay the pinning once, ahead, for the longest video to come, :meth:`reserve_for` sizes the pool from the
    model's config (the bytes offload keeps for that many frames at one resolution). With ``background=True``
    it pins on a thread of its own while the caller goes on; a layer that needs blocks still being pinned takes
    them as they come (its wait counts as blocking).

    Attributes
    ----------
    block_bytes : int
    blocks : int
        Blocks owned (free and in use).
    blocking_s, hidden_s : float
        Seconds spent pinning on demand, and ahead of need while the GPU was busy (cumulative).
    reserve_s : float
        Seconds spent pinning by :meth:`reserve` / :meth:`reserve_for` (cumulative, background ones included).
    pinned_bytes : int
        Bytes allocated so far (cumulative; the pool never shrinks until :meth:`clear`).
    """

    def __init__(self, block_bytes: int = 128 << 20, *, pin: bool = True) -> None:
        if isinstance(block_bytes, bool) or not isinstance(block_bytes, int) or block_bytes < 1:
            raise ValueError(f"block_bytes must be a positive int, got {block_bytes!r}")
        import threading

        self.block_bytes = block_bytes
        self.pin = pin
        self._free: list[torch.Tensor] = []
        self._generation = 0  # blocks handed out before a clear() are not taken back
        self.blocks = 0
        self.blocking_s = 0.0
        self.hidden_s = 0.0
        self.reserve_s = 0.0
        self.pinned_bytes = 0
        # A background reservation and the caller share the free list and the counts: both change only under
        # this lock, while the pinning itself (the slow part) runs outside it.
        self._cond = threading.Condition()
        self._target = 0  # blocks a background reservation pins up to
        self._busy = False  # a background reservation is pinning
        self._thread = None
        self._error: BaseException | None = None

    def __repr__(self) -> str:
        return (
            f"HostPool({self.blocks} blocks of {self.block_bytes >> 20} MiB, {len(self._free)} free, "
            f"pinned {self.pinned_bytes / 2**30:.2f} GiB, {self.blocking_s:.2f} s blocking + "
            f"{self.hidden_s:.2f} s hidden + {self.reserve_s:.2f} s reserved{', pinning' if self._busy else ''})"
        )

    def _pin_one(self, generation: int) -> bool:
        """Allocate one block into the free list; False (block dropped) if the pool was cleared meanwhile."""
        block = torch.empty(self.block_bytes, dtype=torch.uint8, pin_memory=self.pin and torch.cuda.is_available())
        with self._cond:
            if generation != self._generation:
                return False
            self._free.append(block)
            self.blocks += 1
            self.pinned_bytes += self.block_bytes
            self._cond.notify_all()
        return True

    def blocks_for(self, nbytes: int) -> int:
        return -(-nbytes // self.block_bytes)

    def take(self, nbytes: int) -> list[torch.Tensor]:
        """Blocks holding ``nbytes`` (allocating, as blocking time, those the free list lacks)."""
        want = self.blocks_for(nbytes)
        t0 = time.perf_counter()
        paid = False
        with self._cond:
            while len(self._free) < want and self._busy:  # a background reservation hands blocks over as pinned
                paid = True
                self._cond.wait(0.5)
            generation, missing = self._generation, want - len(self._free)
        for _ in range(missing):
            paid = True
            self._pin_one(generation)
        with self._cond:
            taken, self._free = self._free[:want], self._free[want:]
        if paid:
            self.blocking_s += time.perf_counter() - t0
        return taken

    def reserve(self, nbytes: int, *, background: bool = False) -> None:
        """Pin blocks until the pool holds ``nbytes`` (e.g. at start-up, for the longest video to come; see
        :meth:`reserve_for`, which computes the bytes), so that no call pins any later."""
        self._reserve_blocks(self.blocks_for(nbytes), background)

    def _reserve_blocks(self, total: int, background: bool) -> None:
        import threading

        if not isinstance(background, bool):
            raise TypeError(f"background must be a bool, got {type(background).__name__}")
        with self._cond:
            if self.blocks >= total:
                return
            self._target = max(self._target, total)
            running = self._busy  # a running reservation reads the new target before it stops
            self._busy = self._busy or background
            generation = self._generation
        if background:
            if not running:
                self._thread = threading.Thread(
                    target=self._pin_up_to_target, args=(generation,), name="HostPool.reserve", daemon=True
                )
                self._thread.start()
            return
        if running:
            self.wait()  # it pins up to this target too
        t0 = time.perf_counter()
        while self.blocks < total and self._pin_one(generation):
            pass
        self.reserve_s += time.perf_counter() - t0

    def _pin_up_to_target(self, generation: int) -> None:
        t0 = time.perf_counter()
        try:
            while True:
                with self._cond:
                    # Deciding to stop and saying so happen under one lock: a target raised meanwhile is seen.
                    if generation != self._generation or self.blocks >= self._target:
                        self._stopped(t0)
                        return
                self._pin_one(generation)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller by wait()
            with self._cond:
                self._error = exc
                self._stopped(t0)

    def _stopped(self, t0: float) -> None:
        self.reserve_s += time.perf_counter() - t0
        self._busy = False
        self._cond.notify_all()

    @property
    def reserving(self) -> bool:
        """Whether a background reservation is still pinning."""
        return self._busy

    def wait(self) -> None:
        """Block until a background reservation is done; raise what made it fail, if anything did."""
        thread = self._thread
        if thread is not None:
            thread.join()
            self._thread = None
        error, self._error = self._error, None
        if error is not None:
            raise RuntimeError(f"the host pool's background reservation failed: {error}") from error

    @staticmethod
    def offloaded_layers(
        model: nn.Module, frames: int, size: tuple[int, int], *, dtype: torch.dtype | None = None
    ) -> list[list[int]]:
        """Bytes of each layer :func:`low_memory` with ``offload=True`` moves to host memory in one forward over
        ``frames`` frames of ``size``, one list per DA3 network in ``model`` (the networks run one after another,
        each giving its blocks back when its heads are done).

        Each DA3 network keeps the layers its backbone's ``out_layers`` name, ``(B, S, P, width)`` tokens with
        ``P = 1 + register tokens + (height / patch) x (width / patch)`` and ``width = 2 x embed_dim`` where the
        local and global tokens are concatenated (``cat_token``); all but the last are offloaded.

        Parameters
        ----------
        model : nn.Module
            What :func:`low_memory` is applied to.
        frames : int
            Frames of one forward, over the batch (``B x S``; a batch of 2 videos of 500 frames is 1,000).
        size : (int, int)
            The input images' ``(width, height)`` in pixels, multiples of the patch (DA3: 14; 504 x 378 is DA3's
            input size for 4:3 video). Only the product of the patch counts matters, so the order cannot be
            wrong.
        dtype : torch.dtype, optional
            The dtype of the backbone's tokens. Default: the promotion of its class token and position
            embedding dtypes, which is what the residual stream holds, under autocast too (fp32 weights keep
            fp32 tokens).

        Returns
        -------
        list of list of int
            ``[[bytes of each offloaded layer] for each DA3 network]``.
        """
        if not isinstance(model, nn.Module):
            raise TypeError(f"model must be a torch.nn.Module, got {type(model).__name__}")
        if isinstance(frames, bool) or not isinstance(frames, int):
            raise TypeError(f"frames must be an int (frames of one forward, over the batch), got {frames!r}")
        if frames < 1:
            raise ValueError(f"frames must be >= 1, got {frames}")
        if (
            not isinstance(size, (tuple, list))
            or len(size) != 2
            or not all(isinstance(s, int) and not isinstance(s, bool) for s in size)
        ):
            raise TypeError(f"size must be (width, height) in pixels, two ints, got {size!r}")
        if dtype is not None and not isinstance(dtype, torch.dtype):
            raise TypeError(f"dtype must be a torch.dtype or None, got {dtype!r}")
        nets = _da3_networks(model)
        if not nets:
            raise ValueError(f"{type(model).__name__} holds no Depth-Anything-3 network")
        out = []
        for net in nets:
            backbone, vit = net.backbone, net.backbone.pretrained
            patch = getattr(getattr(vit, "patch_embed", None), "patch_size", vit.patch_size)
            ph, pw = (patch, patch) if isinstance(patch, int) else tuple(patch)
            width_px, height_px = size
            if width_px < pw or height_px < ph or width_px % pw or height_px % ph:
                raise ValueError(f"size must be (width, height), positive multiples of the patch {pw}, got {size}")
            take = getattr(backbone, "out_layers", None)
            if take is None:
                raise ValueError(f"{type(backbone).__name__} has no out_layers: which layers it keeps is unknown")
            total = len(vit.blocks)
            take = range(total - take, total) if isinstance(take, int) else take
            kept = sum(1 for i in range(total) if i in take)
            tokens = 1 + vit.num_register_tokens + (height_px // ph) * (width_px // pw)
            width = vit.embed_dim * (2 if vit.cat_token else 1)
            kind = dtype or torch.promote_types(vit.cls_token.dtype, vit.pos_embed.dtype)
            out.append([frames * tokens * width * kind.itemsize] * max(kept - 1, 0))
        return out

    def blocks_needed(
        self, model: nn.Module, frames: int, size: tuple[int, int], *, dtype: torch.dtype | None = None
    ) -> int:
        """Blocks of this pool one forward over ``frames`` frames of ``size`` holds at once (see
        :meth:`offloaded_layers`): each layer takes whole blocks, and the largest network's layers count."""
        per_net = self.offloaded_layers(model, frames, size, dtype=dtype)
        return max(sum(self.blocks_for(b) for b in layers) for layers in per_net)

    def reserve_for(
        self,
        model: nn.Module,
        frames: int,
        size: tuple[int, int],
        *,
        dtype: torch.dtype | None = None,
        background: bool = False,
    ) -> int:
        """Pin now what offload needs at ``frames`` frames of ``size`` (width, height), so that no forward at
        that or any smaller frame count (same size or smaller) pins anything; returns the blocks reserved.

        >>> pool = HostPool()
        >>> pool.reserve_for(model, 1000, (504, 378))  # DA3-Giant: 3 layers of 11.1 GiB = 270 blocks, 33.8 GiB
        >>> with low_memory(model, offload=True, host_pool=pool): ...

        The pinning takes about as long as pinning that much memory on demand (CUDA's page-locking is the
        cost, reported in :attr:`reserve_s`), but once, ahead. ``background=True`` returns at once and pins on
        a thread (:meth:`wait` joins it); a forward that needs blocks before they are pinned takes them as
        they come. The memory stays pinned (unavailable to the rest of the system) until :meth:`clear`.
        """
        need = self.blocks_needed(model, frames, size, dtype=dtype)
        self._reserve_blocks(need, background)
        return need

    def give_back(self, blocks: list[torch.Tensor], generation: int) -> None:
        with self._cond:
            if generation == self._generation:
                self._free.extend(blocks)
                self._cond.notify_all()

    def grow_while_busy(self, total_blocks: int, device: torch.device) -> None:
        """Pin blocks until ``total_blocks`` are owned or the GPU has run all the work queued so far.

        The event marks the end of the queued work: pinning stops as soon as the GPU is idle, so it delays
        the GPU by one block's pinning at most, and never syncs. Nothing while a background reservation pins.
        """
        if self.blocks >= total_blocks or device.type != "cuda" or self._busy:
            return
        done = torch.cuda.Event()
        done.record(torch.cuda.current_stream(device))
        t0 = time.perf_counter()
        generation = self._generation
        while self.blocks < total_blocks and not done.query():
            if not self._pin_one(generation):
                break
        self.hidden_s += time.perf_counter() - t0

    def clear(self) -> None:
        """Drop the free blocks (blocks in use return to torch's pinned cache when their layer is freed); a
        background reservation stops after the block it is pinning."""
        with self._cond:
            self._free.clear()
            self.blocks = 0
            self._target = 0
            self._generation += 1
            self._cond.notify_all()
        thread = self._thread
        if thread is not None:
            thread.join()
            self._thread = None


def _release(pool: HostPool, blocks: list[torch.Tensor], generation: int, stream, device: torch.device) -> None:
    # The next write into these blocks is ordered after the current stream (the copy stream waits on it), so
    # the current stream waits for this layer's pending copy first: a block is never written twice at once.
    if stream is not None:
        torch.cuda.current_stream(device).wait_stream(stream)
    pool.give_back(blocks, generation)


class _KeptLayer:
    """One out-layer's tokens ``(B, S, P, D)`` as the backbone produced them, normalised on demand.

    ``tokens`` lives on the compute device, or, offloaded, as raw bytes in blocks of a :class:`HostPool`
    (``device`` is where the rows are normalised). Not a tensor on purpose: code that expects DA3's
    normalised features fails loudly.
    """

    def __init__(self, vit: nn.Module, tokens: torch.Tensor | None, device: torch.device, **offloaded) -> None:
        self.vit = vit
        self.tokens = tokens
        self.device = device
        self.blocks: list[torch.Tensor] = offloaded.get("blocks", [])
        self.copy_stream = offloaded.get("copy_stream")
        self.shape = tuple(tokens.shape) if tokens is not None else offloaded["shape"]
        self.dtype = tokens.dtype if tokens is not None else offloaded["dtype"]
        # DA3 normalises inside the backbone, under the caller's autocast; the heads run with autocast off.
        # Normalising later under the same autocast state keeps every dtype decision the same.
        kind = device.type
        self.autocast = (kind, torch.is_autocast_enabled(kind), torch.get_autocast_dtype(kind))

    @classmethod
    def offload(cls, vit, out_x: torch.Tensor, device, pool: HostPool, copy_stream) -> _KeptLayer:
        """Copy ``out_x`` byte for byte into pool blocks (on ``copy_stream`` when on CUDA)."""
        import weakref

        flat = out_x.contiguous().reshape(-1).view(torch.uint8)
        blocks = pool.take(flat.numel())
        layer = cls(vit, None, device, blocks=blocks, copy_stream=copy_stream, shape=out_x.shape, dtype=out_x.dtype)
        if copy_stream is not None:
            copy_stream.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(copy_stream) if copy_stream is not None else contextlib.nullcontext():
            for block, lo, hi in layer._pieces(0, flat.numel()):
                block[: hi - lo].copy_(flat[lo:hi], non_blocking=True)
        if copy_stream is not None:
            flat.record_stream(copy_stream)  # its memory is reused only after the copy
        weakref.finalize(layer, _release, pool, blocks, pool._generation, copy_stream, device)
        return layer

    def _pieces(self, lo: int, hi: int):
        """``(block view from its offset, start, end)`` covering the flat bytes ``lo:hi``."""
        size = self.blocks[0].numel() if self.blocks else 1
        while lo < hi:
            b, off = divmod(lo, size)
            end = min(hi, (b + 1) * size)
            yield self.blocks[b][off:], lo, end
            lo = end

    def _raw_rows(self, r0: int, r1: int) -> torch.Tensor:
        B, S, P, D = self.shape
        if self.tokens is not None:
            raw = self.tokens.reshape(B * S, P, D)[r0:r1]
            return raw if raw.device == self.device else raw.to(self.device, non_blocking=True)
        row_bytes = P * D * self.dtype.itemsize
        out = torch.empty((r1 - r0) * row_bytes, dtype=torch.uint8, device=self.device)
        if self.copy_stream is not None:
            torch.cuda.current_stream(self.device).wait_stream(self.copy_stream)
        base = r0 * row_bytes
        for block, lo, hi in self._pieces(base, r1 * row_bytes):
            out[lo - base : hi - base].copy_(block[: hi - lo], non_blocking=True)
        return out.view(self.dtype).view(r1 - r0, P, D)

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
        return self._normalise(self._raw_rows(r0, r1).unsqueeze(0))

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

    # Devices whose kept layers offload moves to host memory (the tests add "cpu" to run the same copies).
    offload_devices = ("cuda",)

    def __init__(
        self, nets: list[nn.Module], frames_per_chunk: int, offload: bool, host_pool: HostPool | None = None
    ) -> None:
        self.nets = nets
        self.frames_per_chunk = frames_per_chunk
        self.offload = offload
        self._own_pool = host_pool is None
        self.host_pool = HostPool() if host_pool is None else host_pool
        self.chunks_run = 0
        self._restore: list[tuple[object, str]] = []
        self._hooks: list = []
        self._ray_pose: list[bool] = []
        self.lean_mlps = 0  # token MLPs running without their activation's copy (see lean_mlp_forward)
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
        """Take the overrides off (idempotent): the networks run DA3's own code again, and a host pool the
        handle made itself lets go of its blocks."""
        while self._hooks:
            self._hooks.pop().remove()
        while self._restore:
            owner, name = self._restore.pop()
            owner.__dict__.pop(name, None)
        if self._own_pool:
            self.host_pool.clear()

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
        for module, kind in lean_mlp_modules(vit):
            self._set(module, "forward", functools.partial(lean_mlp_forward, module, kind))
            self.lean_mlps += 1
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
        offload = self.offload and device.type in self.offload_devices
        copy_stream = torch.cuda.Stream(device) if offload and device.type == "cuda" else None
        # Blocks the offloaded layers of this call need (all taken layers but the last), pinned ahead while
        # the GPU works through the blocks before them.
        offloaded = sum(1 for i in range(total) if i in take and i != last_taken) if offload else 0
        width = x.shape[-1] * (2 if vit.cat_token else 1)
        need = offloaded * self.host_pool.blocks_for(x[..., :1].numel() * width * x.element_size())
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
            if need:
                self.host_pool.grow_while_busy(need, device)
        del x, local_x
        aux = [vit.norm(out)[..., 1 + vit.num_register_tokens :, :] for out in aux]
        return _KeptLayers(kept), aux

    def _keep(self, vit, out_x: torch.Tensor, device, offload: bool, copy_stream):
        if not offload:
            # The camera tokens stay a view of the kept tokens, exactly as DA3 returns them.
            return _KeptLayer(vit, out_x, device), out_x[:, :, 0]
        if out_x.requires_grad:
            raise ValueError(
                "low_memory(offload=True) keeps the head's layers as bytes in host memory, through which no "
                "gradient flows: train with low_memory(model) (offload=False), or run the forward under "
                "torch.no_grad()"
            )
        layer = _KeptLayer.offload(vit, out_x, device, self.host_pool, copy_stream)
        # Only the last kept layer's camera tokens feed the camera decoder, and that layer is never offloaded.
        return layer, out_x[:, :, 0].clone()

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

        def head_rows(r0: int, r1: int):
            return original([(layer.rows(r0, r1), cam) for layer, cam in feats], H, W)

        # In training the head's activations of every chunk would stay for the backward, as many as without
        # chunks: each chunk is recomputed in the backward instead (its normalised rows included), so the head
        # holds one chunk's activations at a time. The forward's arithmetic is the same either way.
        recompute = torch.is_grad_enabled() and (
            any(p.requires_grad for p in net.head.parameters())
            or any(layer.tokens is not None and layer.tokens.requires_grad for layer, _ in feats)
        )
        merged: dict[str, torch.Tensor] = {}
        kind = dict
        for r0 in range(0, rows, step):
            r1 = min(r0 + step, rows)
            if recompute:
                out = torch.utils.checkpoint.checkpoint(head_rows, r0, r1, use_reentrant=False)
            else:
                out = head_rows(r0, r1)
            kind = type(out)
            for key, value in out.items():
                if key in drop:
                    continue
                if key not in merged:
                    merged[key] = torch.empty((rows, *value.shape[2:]), dtype=value.dtype, device=value.device)
                merged[key][r0:r1] = value[0]
            del out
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


def low_memory(
    model: nn.Module,
    *,
    frames_per_chunk: int = 32,
    offload: bool = False,
    host_pool: HostPool | None = None,
    reserve_frames: int | None = None,
    size: tuple[int, int] | None = None,
    reserve_in_background: bool = False,
) -> LowMemoryHandle:
    """Run Depth-Anything-3 over long videos in less memory, with bit-identical outputs, until removed.

    >>> with sk.integrations.da3.low_memory(model, offload=True):   # composes with sk.accelerate
    ...     out = model(images)                                      # same tensors, lower peak memory

    The four layers the DPT head reads are kept once (DA3 keeps them twice: raw and normalised), normalised
    ``frames_per_chunk`` frames at a time as the head reads them; head outputs go into one preallocated map
    per key (DA3 concatenates chunk outputs, a second copy), and the ray maps the camera-decoder path deletes
    are dropped per chunk. ``offload=True`` also copies every kept layer but the last to pinned host memory as
    it is produced (on a side stream), which removes them from the memory peak of the last global blocks.
    Without gradients, every block's MLP runs its activation in place (GELU on fc1's output; SwiGLU's silu on
    w12's first half, with w12's output freed before w3): one ``tokens x hidden`` buffer less at the MLP's peak,
    7.4 GiB for DA3-Giant at 1,000 frames of 504 x 378 (computed; ``handle.lean_mlps`` counts them).
    Only the storage of intermediate tensors changes, never an arithmetic op or its batch.

    The host memory comes from a grow-only :class:`HostPool` of pinned blocks: pages are pinned once, while
    the GPU runs the blocks before the first offloaded layer where it can, and reused by every later call
    (any frame count up to the largest seen allocates nothing). Pass one ``host_pool`` to several handles to
    keep it across them; a pool the handle made is released by :meth:`LowMemoryHandle.remove`.

    To pay that pinning once, ahead, for the longest video to come, pass ``reserve_frames`` and ``size``:

    >>> handle = low_memory(model, offload=True, reserve_frames=1000, size=(504, 378))  # pins ~33 GiB (Giant)
    >>> handle.host_pool.reserve_s                                   # what it took, once

    Then no forward of up to 1,000 frames at 504 x 378 pins anything. The GPU's caching allocator grows on the
    first forward at a longer length too (cudaMalloc of its new segments): one forward at the longest length,
    before the ones that count, grows it once, and it keeps its segments for every shorter forward.

    Parameters
    ----------
    model : nn.Module
        A DA3 network (``DepthAnything3Net``), the nested giant/metric one, or a wrapper holding one.
    frames_per_chunk : int
        Frames normalised and passed to the head at a time; a multiple of the head's own chunk (8).
    offload : bool
        Keep all but the last kept layer in pinned host memory (CUDA only; needs about
        ``3 x frames x tokens per frame x 2 x width x 4`` bytes of host RAM, e.g. 36 GB at 1,000 frames of
        504 x 378 for DA3-Giant; :meth:`HostPool.offloaded_layers` computes it). Ignored for tensors on the CPU.
    host_pool : HostPool, optional
        Where offloaded layers live (default: a pool of the handle's own).
    reserve_frames : int, optional
        With ``offload=True``: pin the pool now for forwards of up to this many frames (over the batch) of
        ``size`` (:meth:`HostPool.reserve_for`). Nothing is pinned for a model on the CPU (offload is off there).
    size : (int, int), optional
        The input ``(width, height)`` in pixels that ``reserve_frames`` is for; required with it.
    reserve_in_background : bool
        Pin the reservation on a background thread and return at once (a forward that needs blocks before
        they are pinned takes them as they come); ``handle.host_pool.wait()`` joins it.

    Returns
    -------
    LowMemoryHandle
        ``.remove()`` restores the network's own code; usable as a context manager. While active, calling
        the backbone alone returns an internal object in place of its features (the head stage reads it).

    Raises
    ------
    ValueError
        No DA3 network in ``model``; ``frames_per_chunk`` not a positive multiple of 8; the installed
        depth-anything-3 is not the implementation this mirrors (0.1.1); ``reserve_frames`` below 1, without
        ``offload=True`` or without ``size``; ``size`` not multiples of the patch.
    TypeError
        ``offload`` / ``reserve_in_background`` not a bool, ``host_pool`` not a :class:`HostPool`,
        ``reserve_frames`` not an int, ``size`` not two ints.
    """
    if isinstance(frames_per_chunk, bool) or not isinstance(frames_per_chunk, int) or frames_per_chunk < 1:
        raise ValueError(f"frames_per_chunk must be a positive int, got {frames_per_chunk!r}")
    if not isinstance(offload, bool):
        raise TypeError(f"offload must be a bool, got {type(offload).__name__}")
    if host_pool is not None and not isinstance(host_pool, HostPool):
        raise TypeError(f"host_pool must be an integrations.da3.HostPool, got {type(host_pool).__name__}")
    if not isinstance(reserve_in_background, bool):
        raise TypeError(f"reserve_in_background must be a bool, got {type(reserve_in_background).__name__}")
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
    if reserve_frames is not None:
        if not offload:
            raise ValueError("reserve_frames sizes the host memory of offload=True: pass offload=True with it")
        if size is None:
            raise ValueError("reserve_frames needs size=(width, height), the input size it reserves for")
        HostPool.offloaded_layers(model, reserve_frames, size)  # checks both before anything is installed
    elif size is not None:
        raise ValueError("size is the input size of reserve_frames: pass reserve_frames with it")
    handle = LowMemoryHandle(nets, frames_per_chunk, offload, host_pool)
    devices = {p.device.type for net in nets for p in net.parameters()}
    if reserve_frames is not None and devices & set(handle.offload_devices):
        try:
            handle.host_pool.reserve_for(model, reserve_frames, size, background=reserve_in_background)
        except Exception:
            handle.remove()
            raise
    return handle
