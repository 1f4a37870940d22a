"""The benchmark table: each op of ours vs cuDNN/flash SDPA on the pre-gathered K/V and the plain PyTorch pipeline.

``python -m spark3r_kernels bench [--cases ...] [--backends triton cuda] [--out DIR]`` prints the table for
the current card, appends every number to ``DIR/results.csv`` (card, versions, date) and writes
``DIR/time_vs_frames.png`` (that plot needs matplotlib: without it the command says how to get it). On a CPU
it runs a small version of the same table (reference backend).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable

import torch
import torch.nn.functional as F

from . import api
from .backends import BACKENDS
from .benchmark import (
    ResultRow,
    append_csv,
    attention_flops,
    environment,
    matching_flops,
    matplotlib_available,
    measure_ceilings,
    peak_extra_gib,
    plot_time_vs_frames,
    plots_skipped,
    sdpa_with,
    time_ms,
)
from .reference import kept_frames
from .schedule import reduction_factors
from .synthetic import video_like_qkv

GPU_CASES = [(200, 2, 5), (1000, 4, 25), (1000, 4, 75)]
CPU_CASES = [(20, 2, 5), (40, 4, 8)]


def _available(fn: Callable[[], object]) -> bool:
    try:
        fn()
        return True
    except (RuntimeError, ValueError, ImportError, NotImplementedError) as exc:
        print(f"  (skipped: {type(exc).__name__}: {str(exc).splitlines()[0][:120]})")
        return False


def run_case(
    S: int,
    r_q: int,
    r_kv: int,
    *,
    heads: int,
    head_dim: int,
    grid: int,
    special: int,
    dtype: torch.dtype,
    device: torch.device,
    backends: list[str],
    dense: bool,
) -> list[ResultRow]:
    P = special + grid * grid
    q, k, v = video_like_qkv(1, heads, S, P, head_dim, device=device, dtype=dtype, seed=S)
    N = S * P
    rows: list[ResultRow] = []
    plan = api.plan_merge(q, num_frames=S, r_q=r_q, backend="torch")
    R = plan.num_rows
    Lkv = math.ceil(S / r_kv) * P
    fl_attn = attention_flops(1, heads, R, Lkv, head_dim)
    q_m = api.merge(q, plan, backend="torch")
    k_kept, v_kept = kept_frames(k, S, r_kv).contiguous(), kept_frames(v, S, r_kv).contiguous()
    elt = q.element_size()

    def add(op, impl, fn, flops=float("nan"), nbytes=float("nan"), note="", mem_base=None):
        if not _available(fn):
            return None
        ms = time_ms(fn, device=device)
        row = ResultRow(op, impl, S, r_q, r_kv, ms, flops / ms / 1e9, nbytes / ms / 1e6, note=note)
        if mem_base is not None:
            row.peak_extra_gib = peak_extra_gib(fn, device, keep_bytes=mem_base)
        rows.append(row)
        # One line as soon as a row is measured: a time-boxed run that is cut short still reports it.
        print(f"  {op:<11} {impl:<34} {ms:9.2f} ms", flush=True)
        return row

    # anchors: SDPA on the pre-gathered reduced problem
    if device.type == "cuda":
        for name in ("cudnn", "flash"):
            add(
                "attention",
                f"{name} SDPA (pre-gathered K/V)",
                lambda n=name: sdpa_with(n)(q_m, k_kept, v_kept),
                fl_attn,
            )
    if dense:
        add(
            "end-to-end",
            "dense SDPA",
            lambda: F.scaled_dot_product_attention(q, k, v),
            attention_flops(1, heads, N, N, head_dim),
        )
    out_bytes = 2 * R * heads * head_dim * elt  # merged q and merged output
    mem_base = out_bytes + q.numel() * elt  # plus the output itself: what may exist beyond q, k, v
    y = api.frame_stride_attention(q_m, k, v, num_frames=S, r_kv=r_kv, backend="torch")
    moved = (N + R) * heads * head_dim * elt  # merge/unmerge read one side and write the other
    if device.type == "cuda" and any(b != "torch" for b in backends):
        # One row: every fused backend runs attention with the Triton kernel ("cuda" included).
        add(
            "attention",
            "triton frame-stride (full K/V)",
            lambda: api.frame_stride_attention(q_m, k, v, num_frames=S, r_kv=r_kv, backend="triton"),
            fl_attn,
        )
    for b in dict.fromkeys(["torch", *backends]):
        if device.type == "cpu" and b != "torch":
            continue
        add(
            "match+plan",
            b,
            lambda b=b: api.plan_merge(q, num_frames=S, r_q=r_q, backend=b),
            matching_flops(plan.layout, 1, heads * head_dim) if plan.layout else float("nan"),
        )
        add("merge", b, lambda b=b: api.merge(q, plan, backend=b), nbytes=moved)
        add("unmerge", b, lambda b=b: api.unmerge(y, plan, backend=b), nbytes=moved)
        label = "plain PyTorch asym" if b == "torch" else f"ours ({b})"
        add(
            "end-to-end",
            label,
            lambda b=b: api.asym_sdpa(q, k, v, num_frames=S, r_q=r_q, r_kv=r_kv, backend=b),
            fl_attn,
            mem_base=mem_base,
            note=f"factor {plan.factor:.2f}",
        )
        if b == "triton" and device.type == "cuda":  # the 8-bit metric (an opt-in): quantize pass included
            add(
                "match+plan",
                "triton, 8-bit metric",
                lambda: api.plan_merge(
                    api.quantize_metric(q, backend="triton"), num_frames=S, r_q=r_q, backend="triton"
                ),
                matching_flops(plan.layout, 1, heads * head_dim) if plan.layout else float("nan"),
            )
            add(
                "end-to-end",
                "ours (triton, 8-bit metric)",
                lambda: api.asym_sdpa(
                    q,
                    k,
                    v,
                    num_frames=S,
                    r_q=r_q,
                    r_kv=r_kv,
                    metric=api.quantize_metric(q, backend="triton"),
                    backend="triton",
                ),
                fl_attn,
                mem_base=mem_base,
                note=f"factor {plan.factor:.2f}",
            )
    return rows


def _print_table(rows: list[ResultRow], ceilings) -> None:
    print(
        f"\n{'S':>5} {'r_q':>3} {'r_kv':>4}  {'op':<11} {'impl':<34} {'ms':>9} {'TF/s':>7} {'GB/s':>7} {'peak+GiB':>8}"
    )
    for r in rows:
        tf = "" if math.isnan(r.tflops) else f"{r.tflops:7.1f}"
        gb = "" if math.isnan(r.gbps) else f"{r.gbps:7.0f}"
        mem = "" if math.isnan(r.peak_extra_gib) else f"{r.peak_extra_gib:8.2f}"
        print(f"{r.frames:>5} {r.r_q:>3} {r.r_kv:>4}  {r.op:<11} {r.impl:<34} {r.ms:9.2f} {tf:>7} {gb:>7} {mem:>8}")
    print(f"ceilings: matmul {ceilings.matmul_tflops:.3g} TF/s, copy {ceilings.copy_gbps:.3g} GB/s (measured)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m spark3r_kernels bench", description=__doc__)
    p.add_argument("--device", default=None)
    p.add_argument(
        "--backends",
        nargs="+",
        choices=[b for b in BACKENDS if b != "auto"],
        default=None,
        help="default: triton on CUDA, torch on CPU",
    )
    p.add_argument("--cases", nargs="+", default=None, help="S:r_q:r_kv, e.g. 200:2:5 1000:4:25")
    p.add_argument(
        "--dense-frames",
        nargs="*",
        type=int,
        default=None,
        help="frame counts at which dense SDPA is also timed (default: 50 100 200 on CUDA)",
    )
    p.add_argument("--heads", type=int, default=16)
    p.add_argument("--head-dim", type=int, default=64)
    p.add_argument("--grid", type=int, default=None, help="patch grid side (default 37 on CUDA, 8 on CPU)")
    p.add_argument("--special", type=int, default=5)
    p.add_argument("--out", default="bench/out")
    args = p.parse_args(argv)
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    on_gpu = device.type == "cuda"
    dtype = torch.bfloat16 if on_gpu else torch.float32
    cases = (
        [tuple(int(x) for x in c.split(":")) for c in args.cases]
        if args.cases
        else (GPU_CASES if on_gpu else CPU_CASES)
    )
    backends = args.backends or (["triton"] if on_gpu else ["torch"])
    grid = args.grid or (37 if on_gpu else 8)
    heads = args.heads if on_gpu else min(args.heads, 4)
    dense_frames = set(args.dense_frames if args.dense_frames is not None else ([50, 100, 200] if on_gpu else [20]))
    env = environment(device)
    print(" | ".join(f"{k} {v}" for k, v in env.items()))
    ceilings = measure_ceilings(device)
    shape = dict(heads=heads, head_dim=args.head_dim, grid=grid, special=args.special, dtype=dtype, device=device)
    rows: list[ResultRow] = []
    for S, r_q, r_kv in cases:
        print(f"case S={S} r_q={r_q} r_kv={r_kv} ...", flush=True)
        rows += run_case(S, r_q, r_kv, **shape, backends=backends, dense=S in dense_frames)
        if on_gpu:
            torch.cuda.empty_cache()
    for S in sorted(dense_frames - {c[0] for c in cases}):
        r_q, r_kv = reduction_factors(S)
        rows += run_case(S, max(r_q, 2), max(r_kv, 2), **shape, backends=backends, dense=True)
    _print_table(rows, ceilings)
    append_csv(
        f"{args.out}/results.csv",
        rows,
        {
            **env,
            "matmul_ceiling_tflops": f"{ceilings.matmul_tflops:.0f}",
            "copy_ceiling_gbps": f"{ceilings.copy_gbps:.0f}",
        },
    )
    e2e = [r for r in rows if r.op == "end-to-end"]
    png = f"{args.out}/time_vs_frames.png"
    if matplotlib_available():
        plot_time_vs_frames(e2e, png, f"{env['card']}, {str(dtype)[6:]}, H={heads}")
        print(f"wrote {args.out}/results.csv and {png}")
    else:
        print(f"wrote {args.out}/results.csv")
        print(plots_skipped([png]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
