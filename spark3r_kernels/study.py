"""``python -m spark3r_kernels study``: the paper's motivating measurements at kernel level, on synthetic
video-like tokens (:mod:`spark3r_kernels.synthetic`).

1. Attention-output error vs reduction factor for Q-only (``r_q = f, r_kv = 1``), KV-only (``r_q = 1,
   r_kv = f``) and joint (``r_q = r_kv = f``) reduction, relative to exact attention (the paper's Figure 1).
2. Inter-frame distance ``|frame(source) - frame(destination)|`` of every merged pair when queries are
   matched globally (``group_size = num_frames``, the paper's Figure 3).

Writes ``error_vs_reduction.{csv,png}`` and ``merge_distance.{csv,png}`` under ``--out`` and prints a table.
The PNG files need matplotlib (``pip install "spark3r_kernels[plot]"``); without it only the CSV files are
written and the command says how to get the plots.
"""

from __future__ import annotations

import argparse
import csv
import math
from dataclasses import dataclass
from pathlib import Path

import torch

from .api import asym_sdpa, plan_merge
from .backends import BACKENDS
from .benchmark import agg_figure, matplotlib_available, plots_skipped
from .synthetic import video_like_qkv

__all__ = ["ReductionPoint", "error_vs_reduction", "main", "merge_distances"]

MODES = ("q_only", "kv_only", "joint")


@dataclass(frozen=True)
class ReductionPoint:
    """One measurement of :func:`error_vs_reduction`.

    ``factor`` is the requested one; ``q_factor`` / ``kv_factor`` are achieved (``N / R`` after merging,
    ``S / ceil(S / r_kv)`` after pruning); ``rel_error = |out - exact| / |exact|`` (Frobenius, fp64).
    """

    mode: str
    factor: int
    q_factor: float
    kv_factor: float
    rel_error: float


def _rel_error(out: torch.Tensor, ref: torch.Tensor) -> float:
    return ((out.double() - ref.double()).norm() / ref.double().norm().clamp_min(1e-30)).item()


def error_vs_reduction(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    num_frames: int,
    factors: list[int],
    num_special: int = 5,
    patch_hw: tuple[int, int] | None = None,
    group_size: int = 20,
    backend: str = "auto",
) -> list[ReductionPoint]:
    """Relative error of ``asym_sdpa`` vs exact attention for each mode and factor.

    q, k, v: (B, H, N, D) with ``N = num_frames * P``. Returns one point per (mode, factor), modes in
    :data:`MODES` order.
    """
    common = dict(num_frames=num_frames, num_special=num_special, patch_hw=patch_hw, group_size=group_size)
    exact = asym_sdpa(q, k, v, r_q=1, r_kv=1, backend=backend, **common)
    points = []
    for mode in MODES:
        for f in factors:
            r_q = 1 if mode == "kv_only" else f
            r_kv = 1 if mode == "q_only" else f
            out = asym_sdpa(q, k, v, r_q=r_q, r_kv=r_kv, backend=backend, **common)
            q_factor = plan_merge(q, r_q=r_q, backend=backend, **common).factor
            kv_factor = num_frames / math.ceil(num_frames / r_kv)
            points.append(ReductionPoint(mode, f, q_factor, kv_factor, _rel_error(out, exact)))
    return points


def merge_distances(
    q: torch.Tensor,
    *,
    num_frames: int,
    r_q: int,
    num_special: int = 5,
    patch_hw: tuple[int, int] | None = None,
    group_size: int | None = None,
    backend: str = "auto",
) -> torch.Tensor:
    """Inter-frame distance of every merged (source, destination) pair of batch element 0.

    ``group_size=None`` matches globally (all frames in one group), as standard token merging does.
    Returns a 1-D int64 tensor, one entry per merged source.
    """
    N = q.shape[2]
    P = N // num_frames
    plan = plan_merge(
        q,
        num_frames=num_frames,
        r_q=r_q,
        num_special=num_special,
        patch_hw=patch_hw,
        group_size=num_frames if group_size is None else group_size,
        backend=backend,
    )
    if plan.is_identity:
        return torch.empty(0, dtype=torch.int64)
    layout = plan.layout
    t2r = plan.token_to_row[0]
    # Destinations never merge, so each owns its row: that row's representative. A source whose row has no
    # destination kept its own row (it did not merge).
    rep = torch.full((plan.num_rows,), -1, dtype=torch.int64, device=t2r.device)
    rep[t2r[layout.dst_index]] = layout.dst_index
    src = layout.src_index
    dst = rep[t2r[src]]
    merged = dst >= 0
    return ((src[merged] // P) - (dst[merged] // P)).abs().cpu()


def _plot_errors(points: list[ReductionPoint], path: Path) -> None:
    fig = agg_figure((5.5, 3.6))
    ax = fig.add_subplot(1, 1, 1)
    labels = {"q_only": "Q only (r_q = f)", "kv_only": "KV only (r_kv = f)", "joint": "joint (r_q = r_kv = f)"}
    for mode, marker in zip(MODES, "osD", strict=True):
        pts = [p for p in points if p.mode == mode and p.factor > 1]
        ax.plot([p.factor for p in pts], [max(p.rel_error, 1e-12) for p in pts], marker=marker, label=labels[mode])
    ax.set_xscale("log", base=2)
    factors = sorted({p.factor for p in points if p.factor > 1})
    ax.set_xticks(factors, [str(f) for f in factors])
    ax.minorticks_off()
    ax.set_yscale("log")
    ax.set_xlabel("reduction factor f (requested)")
    ax.set_ylabel("relative error of attention output")
    ax.set_title("Q vs KV reduction on video-like tokens")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _plot_distances(counts: list[int], path: Path, num_frames: int, r_q: int) -> None:
    total = max(sum(counts), 1)
    fig = agg_figure((5.5, 3.4))
    ax = fig.add_subplot(1, 1, 1)
    ax.bar(range(len(counts)), [c / total for c in counts], color="tab:blue")
    ax.set_xlabel("inter-frame distance of merged pair")
    ax.set_ylabel("fraction of merges")
    ax.set_title(f"global query merging (r_q = {r_q}, {num_frames} frames in one group)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _int_list(text: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from e
    if not values or any(x < 1 for x in values):
        raise argparse.ArgumentTypeError(f"expected integers >= 1, got {text!r}")
    return values


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m spark3r_kernels study",
        description="Kernel-level study on video-like tokens: attention error vs Q / KV / joint reduction, and "
        "inter-frame distances of global query merges. Writes CSV and PNG files.",
    )
    p.add_argument("--out", type=Path, default=Path("spark3r_study"), help="output folder (created)")
    p.add_argument("--frames", type=int, default=40, help="number of frames S (default 40)")
    p.add_argument("--grid", type=int, default=16, help="patch grid side h = w (default 16)")
    p.add_argument("--special", type=int, default=5, help="special tokens per frame (default 5)")
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--head-dim", type=int, default=32)
    p.add_argument("--factors", type=_int_list, default=[1, 2, 4, 8, 16], help="reduction factors, e.g. 1,2,4,8")
    p.add_argument("--group-size", type=int, default=20, help="matching group of the error study (default 20)")
    p.add_argument("--merge-r-q", type=int, default=2, help="r_q of the merge-distance study (default 2)")
    p.add_argument("--drift", type=float, default=0.05, help="scene change per frame of the synthetic video")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    p.add_argument("--dtype", choices=("float32", "float16", "bfloat16"), default="float32")
    p.add_argument("--backend", default="auto", choices=BACKENDS)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the study; returns the process exit code (0 on success)."""
    args = _parser().parse_args(argv)
    for name in ("frames", "grid", "heads", "head_dim", "group_size", "merge_r_q"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name.replace('_', '-')} must be >= 1")
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    dtype = getattr(torch, args.dtype)
    S, P = args.frames, args.special + args.grid * args.grid
    q, k, v = video_like_qkv(
        1, args.heads, S, P, args.head_dim, drift=args.drift, seed=args.seed, device=device, dtype=dtype
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    common = dict(num_special=args.special, patch_hw=(args.grid, args.grid))

    with torch.no_grad():
        points = error_vs_reduction(
            q, k, v, num_frames=S, factors=args.factors, group_size=args.group_size, backend=args.backend, **common
        )
        dist = merge_distances(q, num_frames=S, r_q=args.merge_r_q, backend=args.backend, **common)

    with (out / "error_vs_reduction.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["mode", "factor", "achieved_q_factor", "achieved_kv_factor", "rel_error"])
        for p in points:
            w.writerow([p.mode, p.factor, f"{p.q_factor:.4f}", f"{p.kv_factor:.4f}", f"{p.rel_error:.6g}"])
    counts = torch.bincount(dist, minlength=S).tolist() if dist.numel() else [0] * S
    total = max(sum(counts), 1)
    with (out / "merge_distance.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["distance", "merges", "fraction"])
        for d, c in enumerate(counts):
            w.writerow([d, c, f"{c / total:.6g}"])
    pngs = [out / "error_vs_reduction.png", out / "merge_distance.png"]
    plotted = matplotlib_available()
    if plotted:
        _plot_errors(points, pngs[0])
        _plot_distances(counts, pngs[1], S, args.merge_r_q)

    print(f"study: S={S} frames, P={P} tokens/frame, H={args.heads}, D={args.head_dim}, {args.dtype}, {device}")
    if plotted:
        print(f"files in {out}/: error_vs_reduction.csv/.png, merge_distance.csv/.png")
    else:
        print(f"files in {out}/: error_vs_reduction.csv, merge_distance.csv")
        print(plots_skipped(pngs))
    print(f"global merges (r_q={args.merge_r_q}): {int(dist.numel())} pairs; ", end="")
    if dist.numel():
        near = (dist <= 3).float().mean().item()
        far = (dist > 20).float().mean().item()
        print(f"median distance {int(dist.median())}, <=3 frames {near:.1%}, >20 frames {far:.1%}")
    else:
        print("none")
    print(f"{'factor':>6} | {'Q only':>10} | {'KV only':>10} | {'joint':>10}")
    for f in args.factors:
        row = {p.mode: p.rel_error for p in points if p.factor == f}
        print(f"{f:>6} | {row['q_only']:>10.3e} | {row['kv_only']:>10.3e} | {row['joint']:>10.3e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
