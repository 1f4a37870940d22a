"""One-call GPU build + parity + timing of the C++/CUDA backend's kernels (csrc/: matching, merge / unmerge).

Usage (device machine): ``PYTHONPATH=$PWD PYTHONUNBUFFERED=1 python bench/gpu_cuda.py --out $OUT``
(about 2-3 minutes on an H100 including the one-time build; ``--quick`` skips the ceilings and the slow
reference timings at S=1000).

1. Build: ``spark3r_kernels.cuda.build()`` (timed; a no-op when this source version is cached).
2. Parity: ``python -m pytest tests/test_cuda_backend.py`` in a subprocess (log in ``$OUT/pytest_cuda.log``).
3. Timing (median of CUDA-event runs, ``triton.testing.do_bench``), H=16, D=64, P=1374, bf16, B=1, at
   S=200 r_q=2 and S=1000 r_q=4: matching (the default kernel, wgmma on compute capability 9.0 with an sm_90a
   build; the mma.sync fallback; Triton; the reference); merge / unmerge GB/s (bytes of tensors read +
   written, indices included). The backend's attention is the Triton kernel: bench/gpu_attention.py times it.
Writes ``$OUT/cuda_bench.json`` and prints a short table last.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import spark3r_kernels.cuda as cu  # noqa: E402
from spark3r_kernels import reference as ref  # noqa: E402
from spark3r_kernels.plan import merge_layout, plan_from_matches  # noqa: E402
from spark3r_kernels.synthetic import video_like_qkv  # noqa: E402

H, D, P = 16, 64, 1374
ROWS: list[dict] = []
QUICK = False  # --quick: skip the ceilings and the slow reference timings at S=1000


def bench_ms(fn, warmup: int = 100, rep: int = 500) -> float:
    import triton.testing

    return float(triton.testing.do_bench(fn, warmup=warmup, rep=rep, return_mode="median"))


def row(what: str, shape: str, ms: float, tflops: float | None = None, gbs: float | None = None, note: str = ""):
    r = {
        "what": what,
        "shape": shape,
        "ms": round(ms, 4),
        "TF/s": tflops and round(tflops, 1),
        "GB/s": gbs and round(gbs, 1),
        "note": note,
    }
    ROWS.append(r)
    print(json.dumps(r), flush=True)


def ceilings() -> None:
    n = 1 << 30
    a = torch.empty(n, dtype=torch.uint8, device="cuda")
    b = torch.empty_like(a)
    ms = bench_ms(lambda a=a, b=b: b.copy_(a), 20, 200)
    row("ceiling: D2D copy", "1 GiB", ms, gbs=2 * n / ms / 1e6)
    del a, b
    m = torch.randn(8192, 8192, device="cuda", dtype=torch.bfloat16)
    ms = bench_ms(lambda: m @ m, 20, 300)
    row("ceiling: bf16 matmul", "8192^3", ms, tflops=2 * 8192**3 / ms / 1e9)


def matching(S: int, r_q: int, q) -> object:
    layout = merge_layout(num_frames=S, tokens_per_frame=P, r_q=r_q, device="cuda")
    so, do = layout.src_offsets_host, layout.dst_offsets_host
    macs = sum((so[g + 1] - so[g]) * (do[g + 1] - do[g]) for g in range(layout.num_groups)) * H * D
    shape = f"S={S} r_q={r_q} n_src={layout.num_sources} n_dst={layout.num_destinations}"
    scores, best, finite = cu.cosine_matches(q, layout)
    torch.cuda.synchronize()
    ms = bench_ms(lambda: cu.cosine_matches(q, layout), 20, 300)
    row("match CUDA default", shape, ms, 2 * macs / ms / 1e9, note=f"finite tokens {finite.float().mean():.4%}")
    args = cu._match_args(q, layout)
    outs = (torch.empty_like(scores), torch.empty_like(best), torch.empty_like(finite))
    torch.ops.spark3r_cuda._cosine_matches_fallback(*args, *outs)
    agree = (outs[1] == best).float().mean().item()
    gap = (outs[0] - scores).abs().max().item()
    ms = bench_ms(lambda outs=outs: torch.ops.spark3r_cuda._cosine_matches_fallback(*args, *outs), 20, 300)
    row(
        "match CUDA fallback",
        shape,
        ms,
        2 * macs / ms / 1e9,
        note=f"argmax = default on {agree:.4%}, max|score diff| {gap:.1e}",
    )
    del outs
    note = ""
    if S <= 200:
        r_scores, r_best = ref.cosine_matches(q, layout)[:2]
        agree = (best == r_best).float().mean().item()
        note = f"argmax agrees with ref on {agree:.4%}, max|score diff| {(scores - r_scores).abs().max().item():.2e}"
        del r_scores, r_best
    if S <= 200 or not QUICK:
        ms = bench_ms(lambda: ref.cosine_matches(q, layout), 2, 50 if S <= 200 else 1)
        row("match reference (torch)", shape, ms, 2 * macs / ms / 1e9, note=note)
    try:
        from spark3r_kernels.triton import matching as tm

        t_best = tm.cosine_matches(q, layout)[1]
        agree = (t_best == best).float().mean().item()
        ms = bench_ms(lambda: tm.cosine_matches(q, layout), 20, 300)
        row("match Triton", shape, ms, 2 * macs / ms / 1e9, note=f"argmax agrees with CUDA on {agree:.4%}")
        del t_best
    except Exception as exc:  # report, do not abort the rest of the timing
        row("match Triton", shape, float("nan"), note=f"unavailable: {type(exc).__name__}: {exc}"[:200])
    return plan_from_matches(scores, best, finite, layout)


def merge_unmerge(S: int, r_q: int, q, plan) -> None:
    N, R = plan.num_tokens, plan.num_rows
    esz = q.element_size()
    shape = f"S={S} r_q={r_q} N={N} R={R}"
    _ = plan.members_by_row, plan.row_offsets  # CSR built once per plan (cached), outside the timing
    merge_bytes = (N + R) * H * D * esz + N * 8 + (R + 1) * 8
    got = cu.merge(q, plan)
    err = (got.float() - ref.merge(q, plan).float()).abs().max().item()
    ms = bench_ms(lambda: cu.merge(q, plan))
    row("merge CUDA", shape, ms, gbs=merge_bytes / ms / 1e6, note=f"max|diff| vs ref {err:.1e}")
    ms = bench_ms(lambda: ref.merge(q, plan), 5, 100)
    row("merge reference (torch)", shape, ms, gbs=merge_bytes / ms / 1e6)
    y = got
    unmerge_bytes = (N + R) * H * D * esz + N * 8
    same = torch.equal(cu.unmerge(y, plan), ref.unmerge(y, plan))
    ms = bench_ms(lambda: cu.unmerge(y, plan))
    row("unmerge CUDA", shape, ms, gbs=unmerge_bytes / ms / 1e6, note=f"equal to ref: {same}")
    ms = bench_ms(lambda: ref.unmerge(y, plan), 5, 100)
    row("unmerge reference (torch)", shape, ms, gbs=unmerge_bytes / ms / 1e6)
    try:
        import spark3r_kernels.triton as tmg  # its merge / unmerge functions (the submodule shares the name)

        tmg.merge(q, plan)
        ms = bench_ms(lambda: tmg.merge(q, plan))
        row("merge Triton", shape, ms, gbs=merge_bytes / ms / 1e6)
        tmg.unmerge(y, plan)
        ms = bench_ms(lambda: tmg.unmerge(y, plan))
        row("unmerge Triton", shape, ms, gbs=unmerge_bytes / ms / 1e6)
    except Exception as exc:
        row("merge/unmerge Triton", shape, float("nan"), note=f"unavailable: {type(exc).__name__}: {exc}"[:200])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.environ.get("OUT", "bench/out"))
    ap.add_argument("--skip-tests", action="store_true")
    ap.add_argument("--test-timeout", type=float, default=150.0)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    global QUICK
    QUICK = args.quick
    name = torch.cuda.get_device_name()
    print(f"device: {name}, torch {torch.__version__}, CUDA {torch.version.cuda}", flush=True)

    t0 = time.perf_counter()
    path = cu.build()
    row("build (JIT, or cached / AOT)", path, (time.perf_counter() - t0) * 1e3)

    summary = "skipped"
    if not args.skip_tests:
        t0 = time.perf_counter()
        try:
            res = subprocess.run(
                [sys.executable, "-m", "pytest", "-q", "-rs", str(ROOT / "tests" / "test_cuda_backend.py")],
                cwd=ROOT,
                env={**os.environ, "SPARK3R_SKIP_CSRC_COMPILE": "1"},  # CI compiles csrc/; GPU time is for GPU tests
                capture_output=True,
                text=True,
                timeout=args.test_timeout,
            )
        except subprocess.TimeoutExpired as exc:
            res = subprocess.CompletedProcess(exc.cmd, -1, str(exc.stdout or "") + "\nTIMEOUT", str(exc.stderr or ""))
        (out / "pytest_cuda.log").write_text(res.stdout + res.stderr)
        lines = [ln for ln in res.stdout.splitlines() if ln.strip()]
        summary = lines[-1] if lines else f"rc={res.returncode}"
        fails = [ln for ln in res.stdout.splitlines() if ln.startswith(("FAILED", "ERROR"))]
        print("\n".join(fails[:30]), flush=True)
        print(f"pytest ({time.perf_counter() - t0:.0f} s): {summary}", flush=True)

    if not QUICK:
        ceilings()
    for S, r_q in ((200, 2), (1000, 4)):
        q = video_like_qkv(1, H, S, P, D, dtype=torch.bfloat16, device="cuda", seed=S)[0]
        merge_unmerge(S, r_q, q, matching(S, r_q, q))
        del q
        torch.cuda.empty_cache()

    (out / "cuda_bench.json").write_text(json.dumps({"device": name, "pytest": summary, "rows": ROWS}, indent=1))
    print(f"\n=== {name} | pytest: {summary}")
    print(f"{'what':34} {'shape':44} {'ms':>9} {'TF/s':>7} {'GB/s':>7}")
    for r in ROWS:
        tf = "" if r["TF/s"] is None else f"{r['TF/s']:.0f}"
        gb = "" if r["GB/s"] is None else f"{r['GB/s']:.0f}"
        print(f"{r['what'][:34]:34} {r['shape'][:44]:44} {r['ms']:9.3f} {tf:>7} {gb:>7}")


if __name__ == "__main__":
    main()
