"""Accelerate a feed-forward 3D reconstruction model end to end, and time it with and without Spark3R.

    python python/examples/accelerate_model.py --model da3                      # offline: DA3-Small, random weights
    python python/examples/accelerate_model.py --model da3 --config da3-giant --frames 200 --size 518 --device cuda
    python python/examples/accelerate_model.py --model vggt --weights facebook/VGGT-1B --frames 300 --device cuda
    python python/examples/accelerate_model.py --model pi3 --weights yyfz233/Pi3 --device cuda
    python python/examples/accelerate_model.py --model vggt_omega --weights /path/to/vggt_omega.pt --device cuda

Depth-Anything-3 installs from PyPI (``bash .ci/install_models.sh``) and builds offline from its configs
(``--weights`` for DA3 also needs ``huggingface_hub`` and ``safetensors``);
VGGT, pi3 and VGGT-Omega install from their repositories (``pip install -e .`` in a clone). Without
``--weights`` the network has random weights: fine for timing, meaningless for accuracy. VGGT-Omega with
random weights outputs NaN until its ViT initialisation is applied (load a checkpoint).

The model code is not edited: ``sk.accelerate`` hooks its global-attention modules and switches SDPA.
Defaults run in seconds on a CPU: 16 frames at 8 x 8 patches, and since the paper's length rule reduces
nothing below 101 frames, r_q = 2 and r_kv = 4 unless given. CPU timings are noisy; the whole-model
benchmark on a GPU is ``python -m spark3r_kernels bench-model``.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import torch

import spark3r_kernels as sk
from spark3r_kernels.backends import BACKENDS
from spark3r_kernels.model_bench import preset_for

PATCH = {"da3": 14, "vggt": 14, "pi3": 14, "vggt_omega": 16}
MAIN_OUTPUT = {"da3": "depth", "vggt": "depth", "pi3": "points", "vggt_omega": "depth"}


def load_model(family: str, weights: str | None, config: str) -> torch.nn.Module:
    """The network of ``family``: from ``weights`` when given, else randomly initialised."""
    try:
        if family == "da3":
            if weights:
                from depth_anything_3.api import DepthAnything3

                return DepthAnything3.from_pretrained(weights).model
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                from depth_anything_3.cfg import create_object, load_config
                from depth_anything_3.registry import MODEL_REGISTRY

                cfg = load_config(MODEL_REGISTRY[config])
            for key in ("gs_head", "gs_adapter"):  # the Giant's 3DGS branch imports evo; not needed here
                cfg.pop(key, None)
            return create_object(cfg)
        if family == "vggt":
            from vggt.models.vggt import VGGT

            return VGGT.from_pretrained(weights) if weights else VGGT()
        if family == "pi3":
            from pi3.models.pi3 import Pi3

            return Pi3.from_pretrained(weights) if weights else Pi3()
        if family == "vggt_omega":
            from vggt_omega.models.vggt_omega import VGGTOmega

            if not weights:
                print("note: VGGT-Omega with random weights outputs NaN until its ViT init is applied")
            return VGGTOmega.from_checkpoint(weights) if weights else VGGTOmega()
    except ImportError as e:
        raise SystemExit(f"cannot import the {family} package ({e}); install it (see this file's docstring)") from e
    raise SystemExit(f"unknown --model {family!r}")


def video(frames: int, height: int, width: int, device: torch.device) -> torch.Tensor:
    """(1, S, 3, H, W) in [0, 1]: a slowly panning synthetic scene (neighbouring frames are redundant)."""
    gen = torch.Generator().manual_seed(0)
    scene = torch.rand(1, 3, height, width * 2, generator=gen)
    scene = torch.nn.functional.avg_pool2d(scene, 5, 1, 2) * 0.7 + 0.3 * torch.rand(scene.shape, generator=gen)
    shifts = torch.linspace(0, width, frames).long()
    return torch.stack([scene[:, :, :, s : s + width] for s in shifts], dim=1).to(device)


def main_output(family: str, out) -> torch.Tensor:
    return out[MAIN_OUTPUT[family]].float()


def timed(fn, device: torch.device, warmup: int, reps: int) -> tuple[object, float]:
    """Median milliseconds of ``fn()`` after warm-up (CUDA events on the GPU); returns (last output, ms)."""
    for _ in range(warmup):
        out = fn()
    times = []
    for _ in range(reps):
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            out = fn()
            end.record()
            torch.cuda.synchronize()
            times.append(start.elapsed_time(end))
        else:
            t0 = time.perf_counter()
            out = fn()
            times.append(1e3 * (time.perf_counter() - t0))
    return out, statistics.median(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", choices=sorted(PATCH), default="da3")
    p.add_argument("--weights", default=None, help="checkpoint path or hub id (default: random weights)")
    p.add_argument("--config", default="da3-small", help="DA3 config name (da3-small, da3-large, da3-giant, ...)")
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--size", type=int, default=None, help="image width and height (default: 8 patches)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--bf16", action="store_true", help="run under bf16 autocast (CUDA)")
    p.add_argument("--r-q", type=int, default=None, help="base query factor (default: the length rule, else 2)")
    p.add_argument("--r-kv", type=int, default=None, help="base KV factor (default: the length rule, else 4)")
    p.add_argument("--backend", default="auto", choices=BACKENDS)
    p.add_argument("--reuse-plan", type=int, default=1, help="share one merge plan across this many layers")
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--reps", type=int, default=3)
    args = p.parse_args()

    device = torch.device(args.device)
    size = args.size or 8 * PATCH[args.model]
    size -= size % PATCH[args.model]
    model = load_model(args.model, args.weights, args.config).to(device).eval()
    images = video(args.frames, size, size, device)

    # Another size of the family has no published schedule: a stand-in (python/examples/probe_layers.py finds one).
    preset, note = preset_for(args.model, sk.integrations.find_layout(model, args.model))
    if note:
        print(f"{args.model}: {note}")
    r_q, r_kv = args.r_q, args.r_kv
    if r_q is None and r_kv is None and sk.reduction_factors(args.frames) == (1, 1):
        r_q, r_kv = 2, 4
        print(f"S={args.frames} <= 100: the length rule reduces nothing; using r_q=2, r_kv=4 (pass --r-q/--r-kv)")

    def run():
        with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.bf16):
            return model(images)

    base_out, base_ms = timed(run, device, args.warmup, args.reps)
    overrides = dict(r_q=r_q, r_kv=r_kv, backend=args.backend, reuse_plan=args.reuse_plan)
    with sk.accelerate(model, preset=preset, adapter=args.model, **overrides) as handle:
        fast_out, fast_ms = timed(run, device, args.warmup, args.reps)
        calls = dict(handle.stats.asym_calls)
        fallbacks = dict(handle.stats.fallbacks)
    ref, got = main_output(args.model, base_out), main_output(args.model, fast_out)
    rel = ((got - ref).norm() / ref.norm().clamp_min(1e-30)).item()

    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    auto_rq, auto_rkv = sk.reduction_factors(args.frames)
    print(f"{args.model} on {name}: {args.frames} frames of {size}x{size}, bf16={args.bf16}, backend={args.backend}")
    print(f"base factors r_q={r_q or auto_rq}, r_kv={r_kv or auto_rkv}; asym calls per layer: {calls}")
    if fallbacks:
        print(f"fallbacks to the original SDPA: {fallbacks}")
    print(f"{'':12} {'ms (median)':>12}")
    print(f"{'original':12} {base_ms:12.1f}")
    print(f"{'spark3r':12} {fast_ms:12.1f}   speed-up {base_ms / fast_ms:.2f}x")
    print(f"relative difference of {MAIN_OUTPUT[args.model]}: {rel:.3e}")
    if device.type == "cpu":
        print("CPU timings are noisy (shared cores, tiny shapes): a smoke test, not a benchmark.")
        if fast_ms > base_ms:
            print("At this size the reduction's bookkeeping costs more than the attention it saves; the speed-up")
            print("grows with the frame count on a GPU: python -m spark3r_kernels bench-model")


if __name__ == "__main__":
    main()
