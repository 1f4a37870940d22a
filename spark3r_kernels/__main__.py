"""Command line: ``python -m spark3r_kernels <command> [options]`` (also the ``spark3r`` script).

Commands (``<command> --help`` for each one's options):

  demo         dense SDPA vs asym_sdpa on synthetic VGGT-shaped tokens: speedup and output error (default)
  bench        kernel benchmark: ours vs cuDNN/flash SDPA per frame count; CSV and a time-vs-frames plot
  study        error vs reduction factor (Q-only, KV-only, joint) and merge distances; CSV and plots
  bench-model  a whole model (Depth-Anything-3, VGGT, pi3, VGGT-Omega; random weights) dense vs accelerated
               per frame count: time, global attention share, first call, peak memory; CSV and a plot
  build        compile the CUDA extension now (otherwise the first cuda-backend call compiles it)
  info         what would run here and why: versions, device, backend='auto' per op, each fused op's
               kernel (Triton or warp-specialized Gluon), the CUDA extension's state (--json for bug reports)
  help         this list (``help <command>``: that command's options)
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time

import torch
import torch.nn.functional as F

from . import asym_sdpa, reduction_factors
from .backends import BACKENDS
from .benchmark import device_name, environment, time_ms
from .synthetic import video_like_qkv

_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


def _demo_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m spark3r_kernels demo",
        description="Dense SDPA vs Spark3R asym_sdpa on synthetic video-like tokens (VGGT-shaped).",
    )
    p.add_argument("--frames", type=int, default=None, help="S (default: 120 on CPU, 500 on CUDA)")
    p.add_argument("--grid", type=int, default=None, help="patch grid side h = w (default: 8 on CPU, 37 on CUDA)")
    p.add_argument("--special", type=int, default=5, help="special tokens per frame (VGGT: 5)")
    p.add_argument("--heads", type=int, default=None, help="default: 4 on CPU, 16 (VGGT) on CUDA")
    p.add_argument("--head-dim", type=int, default=64)
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda if available)")
    p.add_argument("--backend", default="auto", choices=BACKENDS)
    p.add_argument("--dtype", default=None, choices=sorted(_DTYPES), help="default: float32 on CPU, bfloat16 on CUDA")
    p.add_argument("--repeats", type=int, default=3, help="timed repetitions on CPU (median)")
    return p


def demo(argv: list[str]) -> int:
    args = _demo_parser().parse_args(argv)
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda" and not torch.cuda.is_available():
        print("error: --device cuda but no CUDA device is available", file=sys.stderr)
        return 2
    on_gpu = device.type == "cuda"
    S = args.frames or (500 if on_gpu else 120)
    grid = args.grid or (37 if on_gpu else 8)
    heads = args.heads or (16 if on_gpu else 4)
    dtype = _DTYPES[args.dtype or ("bfloat16" if on_gpu else "float32")]
    P = args.special + grid * grid
    q, k, v = video_like_qkv(1, heads, S, P, args.head_dim, device=device, dtype=dtype)
    r_q, r_kv = reduction_factors(S)
    if r_q == 1 and r_kv == 1:
        r_q, r_kv = 2, 4  # short inputs: the schedule reduces nothing, show the paper's long-video factors
        note = f"(S={S} <= 100: the schedule reduces nothing; showing r_q=2, r_kv=4)"
    else:
        note = "(factors from the paper's length schedule, Eqs. 4-5)"
    env = environment(device)
    print(f"spark3r_kernels demo on {device_name(device)} | torch {env['torch']} | {dtype}".replace("torch.", ""))
    print(f"B=1 H={heads} D={args.head_dim} S={S} P={P} ({args.special} special + {grid}x{grid}), N={S * P}")
    print(f"reduction r_q={r_q}, r_kv={r_kv} {note}; backend={args.backend}")

    with torch.no_grad():
        dense = F.scaled_dot_product_attention(q, k, v)
        t_dense = time_ms(lambda: F.scaled_dot_product_attention(q, k, v), device=device, warmup=1, rep=args.repeats)
        modes = [("Q-only", r_q, 1), ("KV-only", 1, r_kv), ("Q+KV", r_q, r_kv)]
        print(f"\n{'mode':<10}{'r_q':>5}{'r_kv':>6}{'ms':>11}{'speedup':>10}{'rel. error':>13}")
        print(f"{'dense':<10}{1:>5}{1:>6}{t_dense:>11.2f}{1.0:>9.2f}x{0.0:>13.2e}")
        for name, rq, rkv in modes:

            def run(rq=rq, rkv=rkv):
                return asym_sdpa(q, k, v, num_frames=S, r_q=rq, r_kv=rkv, backend=args.backend)

            out = run()
            err = ((out.float() - dense.float()).norm() / dense.float().norm()).item()
            t = time_ms(run, device=device, warmup=1, rep=args.repeats)
            print(f"{name:<10}{rq:>5}{rkv:>6}{t:>11.2f}{t_dense / t:>9.2f}x{err:>13.2e}")
    print("\nrel. error = ||asym - dense|| / ||dense|| of the attention output (before any model layer).")
    return 0


def build(argv: list[str]) -> int:
    """``build``: compile (or load) the CUDA extension ahead of time and say where it is cached."""
    p = argparse.ArgumentParser(
        prog="python -m spark3r_kernels build",
        description=(
            "Compile the CUDA extension (csrc/) for this machine's GPU now, into its on-disk cache, so that "
            "the first accelerated forward does not wait for it (one build per source version and GPU arch; "
            "about half a minute on 16 cores). Needs an NVIDIA GPU, nvcc matching torch.version.cuda, and "
            "ninja. The Triton kernels need no build step: they compile on first use and are cached by Triton."
        ),
    )
    p.add_argument("--device", default=None, help="CUDA device to build for, e.g. cuda:1 (default: current)")
    p.add_argument("--verbose", action="store_true", help="print the compiler's output")
    args = p.parse_args(argv)
    from . import cuda

    if not torch.cuda.is_available():
        print(
            "nothing to build: torch.cuda.is_available() is False here (CPU-only torch or no GPU). The CUDA "
            "extension is built for a GPU's architecture on a machine with one; backend='torch' and "
            "'triton' need no build.",
            file=sys.stderr,
        )
        return 1
    device = torch.device(args.device) if args.device else torch.device("cuda", torch.cuda.current_device())
    print(f"building the spark3r_kernels CUDA extension for {torch.cuda.get_device_name(device)} ...", flush=True)
    t0 = time.perf_counter()
    try:
        where = cuda.build(device, verbose=args.verbose)
    except cuda.BuildError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"ready in {time.perf_counter() - t0:.1f} s: {where}")
    return 0


def _main_of(module: str):
    """The ``main(argv)`` of submodule ``module``, imported when the command runs (they import more)."""
    return lambda argv: importlib.import_module(f".{module}", __package__).main(argv)


COMMANDS = {
    "demo": lambda argv: demo(argv),  # looked up per call (tests replace it)
    "bench": _main_of("bench_suite"),
    "study": _main_of("study"),
    "bench-model": _main_of("model_bench"),
    "build": lambda argv: build(argv),
    "info": _main_of("info"),
}
_HELP = ("help", "-h", "--help")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in _HELP:
        if argv[0] == "help" and len(argv) > 1 and argv[1] in COMMANDS:
            argv = [argv[1], "--help"]
        else:
            print(__doc__)
            return 0
    command = argv.pop(0) if argv and not argv[0].startswith("-") else "demo"
    if command in COMMANDS:
        try:
            return COMMANDS[command](argv)
        except SystemExit as exc:  # argparse's --help and usage errors
            return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    allowed = ", ".join(f"{c} (default)" if c == "demo" else c for c in COMMANDS)
    print(f"unknown command {command!r}; allowed: {allowed}, help", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
