"""Frame-parallel asym_sdpa over NCCL: equality with the single-GPU op, then time per global layer on 1/2/4 GPUs.

Usage (a multi-GPU device machine): ``PYTHONPATH=$PWD PYTHONUNBUFFERED=1 python bench/gpu_distributed.py --out $OUT``
(one process per GPU, started here with torch.multiprocessing, once per world size; no torchrun needed).
Check the script itself on a CPU first (gloo, 2 processes, tiny shapes):
``PYTHONPATH=$PWD python bench/gpu_distributed.py --cpu-dry-run``.

1. Equality (NCCL): VGGT-shaped bf16 (B=1, H=16, D=64, P=1374), S=160, r_q=2, r_kv=4, G=20, chunks aligned to
   20 frames, even and uneven: ``sk.distributed.asym_sdpa`` on each rank vs ``sk.asym_sdpa`` of the whole
   video on that rank's GPU, restricted to the rank's frames (same backend), and vs the fp32 torch reference.
2. Timing per global layer, S=1000 and S=2000 (defaults of ``reduction_factors``: r_q=4, r_kv=25 / 50), packed
   qkv views like VGGT's. Chunks: whole 20-frame groups, as even as possible. Each timed step is preceded by a
   device sync and a barrier (ranks start together) and timed with CUDA events; the median per rank, then the
   max over ranks, is reported. Columns: ``total`` = the distributed op with precomputed ``chunks`` (no
   metadata sync); ``gather`` = ``gather_kept_kv`` alone (the all-gather of kept K/V, packing included);
   ``local`` = plan + merge + attention + unmerge on the already gathered K/V. The baseline is the single-GPU
   ``sk.asym_sdpa`` on all S frames (world size 1). Scaling efficiency = T_single / (W * T_total).
   (triton.testing.do_bench is not used: its rep count is chosen per rank, and a collective that one rank
   runs more often than another hangs.)
3. Training (``--train-frames``, default S=1000; ``--no-backward`` skips it): gradient equality at the check
   shape (dq, dk, dv of ``(out * w).sum()`` on each rank vs the single-GPU op's, restricted to the rank's
   frames, and both vs an fp32 yardstick: the same plan, torch merge/unmerge and SDPA's own backward on the
   kept frames; errors relative to the gradient's largest entry, passing by the forward's rule
   |dist-single| <= max(2 |single-fp32|, 1e-2)), and a timing row of
   forward+backward per global layer (``train`` = the distributed op with ``chunks``, ``single`` = ``sk.asym_sdpa``
   on all S frames at W=1; ``torch.autograd.grad`` w.r.t. packed q, k, v views).
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import socket
import statistics
import sys
import time

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

import spark3r_kernels as sk
from spark3r_kernels.backends import BACKENDS
from spark3r_kernels.reference import kept_frames
from spark3r_kernels.synthetic import video_like_qkv

# NVLink multicast stays off on the lent machines (KINDS.md); set before NCCL starts in the children.
os.environ.setdefault("NCCL_NVLS_ENABLE", "0")
os.environ.setdefault("TORCH_SYMM_MEM_DISABLE_MULTICAST", "1")
os.environ.setdefault("NVSHMEM_DISABLE_NVLS", "1")

G = 20


def aligned_chunks(S: int, world: int, group: int = G) -> list[tuple[int, int]]:
    """``world`` contiguous chunks of whole ``group``-frame groups, as even as possible: [(offset, count)]."""
    n_groups = math.ceil(S / group)
    base, extra = divmod(n_groups, world)
    out, g = [], 0
    for r in range(world):
        ng = base + (r < extra)
        f0, f1 = g * group, min((g + ng) * group, S)
        out.append((f0, f1 - f0))
        g += ng
    return out


def local_qkv(S, offset, n, P, H, D, device, dtype, seed=0, drift=0.05, block=50):
    """Packed (B=1) qkv views of frames [offset, offset+n) of a drifting scene, built block by block so that
    no fp32 copy of the whole chunk exists (S=2000 on one GPU)."""
    C = H * D
    gen = torch.Generator(device=device).manual_seed(seed)
    a = torch.randn(P, C, generator=gen, device=device)
    b = torch.randn(P, C, generator=gen, device=device)
    w = (torch.randn(C, 3 * C, generator=gen, device=device) / C**0.5).to(dtype)
    qkv = torch.empty(n * P, 3 * C, dtype=dtype, device=device)
    for f0 in range(0, n, block):
        f1 = min(f0 + block, n)
        t = ((offset + torch.arange(f0, f1, device=device, dtype=torch.float32)) * drift).view(-1, 1, 1)
        x = a * torch.cos(t) + b * torch.sin(t)
        x = x + 0.1 * torch.randn(x.shape, generator=gen, device=device)
        qkv[f0 * P : f1 * P] = x.reshape(-1, C).to(dtype) @ w
    q, k, v = qkv.view(1, n * P, 3, H, D).permute(2, 0, 3, 1, 4).unbind(0)
    return q, k, v


def timed(fn, device, iters: int, warmup: int, barrier: bool) -> float:
    """Median ms of ``fn`` over ``iters`` runs, each started after a sync (and barrier when distributed)."""
    times = []
    for i in range(warmup + iters):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        if barrier:
            dist.barrier()
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            torch.cuda.synchronize(device)
            ms = start.elapsed_time(end)
        else:
            t0 = time.perf_counter()
            fn()
            ms = (time.perf_counter() - t0) * 1e3
        if i >= warmup:
            times.append(ms)
    return statistics.median(times)


def max_over_ranks(x: float, device) -> float:
    t = torch.tensor([x], dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return t.item()


# ----------------------------------------------------------------------------- one process per GPU
def equality(rank, world, device, cfg, log):
    H, D, P, dtype = cfg["H"], cfg["D"], cfg["P"], cfg["dtype"]
    S = cfg["check_frames"]
    opts = dict(r_q=2, r_kv=4, group_size=G, num_special=cfg["special"])
    q, k, v = video_like_qkv(1, H, S, P, D, device=device, dtype=dtype, packed=True, seed=3)
    with torch.no_grad():
        single = sk.asym_sdpa(q, k, v, num_frames=S, backend=cfg["backend"], **opts)
        ref32 = sk.asym_sdpa(q.float(), k.float(), v.float(), num_frames=S, backend="torch", **opts)
    n_groups = S // G
    layouts = {"even": aligned_chunks(S, world), "uneven": None}
    if world > 1:  # one group on rank 0, the rest spread over the others: kept counts differ
        rest = aligned_chunks(S - G, world - 1)
        layouts["uneven"] = [(0, G)] + [(o + G, n) for o, n in rest]
    rows = []
    for name, chunks in layouts.items():
        if chunks is None or n_groups < world:
            continue
        off, n = chunks[rank]
        sl = slice(off * P, (off + n) * P)
        with torch.no_grad():
            out = sk.distributed.asym_sdpa(
                q[:, :, sl], k[:, :, sl], v[:, :, sl], num_frames=n, frame_offset=off, backend=cfg["backend"], **opts
            )
        err_single = (out.float() - single[:, :, sl].float()).abs().max().item()
        err_single_ref = (single[:, :, sl].float() - ref32[:, :, sl]).abs().max().item()
        err_ref = (out.float() - ref32[:, :, sl]).abs().max().item()
        row = dict(
            layout=name,
            chunks=chunks,
            err_vs_single=max_over_ranks(err_single, device),
            err_vs_fp32=max_over_ranks(err_ref, device),
            single_err_vs_fp32=max_over_ranks(err_single_ref, device),
            finite=bool(max_over_ranks(float(not torch.isfinite(out).all()), device) == 0),
        )
        rows.append(row)
        log(
            f"[eq W={world}] {name} {chunks}: max|dist-single| {row['err_vs_single']:.3e}, "
            f"max|dist-fp32| {row['err_vs_fp32']:.3e} (single-fp32 {row['single_err_vs_fp32']:.3e})"
        )
    del q, k, v, single, ref32
    if cfg["backward"]:
        rows += grad_equality(rank, world, device, cfg, layouts, log)
    return rows


def _grads_of(fn, leaves, weight):
    """``d (fn(*leaves) * weight).sum() / d leaves`` (no accumulation into ``.grad``)."""
    out = fn(*leaves)
    return torch.autograd.grad(out, leaves, weight.to(out.dtype))


def grad_equality(rank, world, device, cfg, layouts, log) -> list[dict]:
    """dq, dk, dv of the distributed op on each rank vs the single-GPU op's on the rank's frames (same backend)
    and vs an fp32 yardstick (same plan; torch merge/unmerge and SDPA's own backward on the kept frames)."""
    H, D, P, dtype, special = cfg["H"], cfg["D"], cfg["P"], cfg["dtype"], cfg["special"]
    S, backend = cfg["check_frames"], cfg["backend"]
    opts = dict(r_q=2, r_kv=4, group_size=G, num_special=special)
    q, k, v = (t.detach().requires_grad_() for t in video_like_qkv(1, H, S, P, D, device=device, dtype=dtype, seed=3))
    weight = torch.randn(q.shape, generator=torch.Generator(device=device).manual_seed(4), device=device)
    single = _grads_of(lambda *t: sk.asym_sdpa(*t, num_frames=S, backend=backend, **opts), (q, k, v), weight)
    plan = sk.plan_merge(q.detach(), num_frames=S, r_q=2, group_size=G, num_special=special, backend=backend)

    def fp32(q32, k32, v32):
        kept = [kept_frames(t, S, 4) for t in (k32, v32)]
        y = torch.nn.functional.scaled_dot_product_attention(sk.merge(q32, plan, backend="torch"), *kept)
        return sk.unmerge(y, plan, backend="torch")

    ref = _grads_of(fp32, tuple(t.detach().float().requires_grad_() for t in (q, k, v)), weight)
    rows = []
    for name, chunks in layouts.items():
        if chunks is None or world > S // G:
            continue
        off, n = chunks[rank]
        sl = slice(off * P, (off + n) * P)
        mine = tuple(t.detach()[:, :, sl].clone().requires_grad_() for t in (q, k, v))

        def dist_op(*t, n=n, off=off):
            return sk.distributed.asym_sdpa(*t, num_frames=n, frame_offset=off, backend=backend, **opts)

        got = _grads_of(dist_op, mine, weight[:, :, sl])
        row = dict(layout=f"{name} grad", chunks=chunks, finite=True, err_vs_single=0.0, err_vs_fp32=0.0)
        row["single_err_vs_fp32"] = 0.0
        for g, s1, r32 in zip(got, single, ref, strict=True):
            scale = r32.abs().max().item()  # the same on every rank (the whole video's gradient)
            s1, r32 = s1[:, :, sl].float(), r32[:, :, sl]
            row["err_vs_single"] = max(row["err_vs_single"], (g.float() - s1).abs().max().item() / scale)
            row["err_vs_fp32"] = max(row["err_vs_fp32"], (g.float() - r32).abs().max().item() / scale)
            row["single_err_vs_fp32"] = max(row["single_err_vs_fp32"], (s1 - r32).abs().max().item() / scale)
            row["finite"] &= bool(torch.isfinite(g).all())
        for key in ("err_vs_single", "err_vs_fp32", "single_err_vs_fp32"):
            row[key] = max_over_ranks(row[key], device)
        row["finite"] = bool(max_over_ranks(float(not row["finite"]), device) == 0)
        rows.append(row)
        log(
            f"[grad W={world}] {name} {chunks}: max|dist-single|/scale {row['err_vs_single']:.3e}, "
            f"max|dist-fp32|/scale {row['err_vs_fp32']:.3e} (single-fp32 {row['single_err_vs_fp32']:.3e})"
        )
    return rows


def bare_all_gather(numel: int, world: int, dtype, device, cfg) -> tuple[float, int]:
    """Median ms of one all-gather of ``numel`` elements per rank, and the gathered bytes."""
    send = torch.empty(numel, dtype=dtype, device=device)
    recv = torch.empty(world * numel, dtype=dtype, device=device)
    fn = getattr(dist, "all_gather_single", None) or dist.all_gather_into_tensor
    ms = timed(lambda: fn(recv, send), device, cfg["iters"], cfg["warmup"], True)
    return ms, recv.numel() * recv.element_size()


def time_frames(S, rank, world, device, cfg, log) -> dict:
    """One row: the distributed layer, its all-gather and its local part at S frames (and the baseline at W=1)."""
    H, D, P, dtype, backend, special = cfg["H"], cfg["D"], cfg["P"], cfg["dtype"], cfg["backend"], cfg["special"]
    iters, warmup = cfg["iters"], cfg["warmup"]
    r_q, r_kv = sk.reduction_factors(S)
    chunks_list = aligned_chunks(S, world)
    off, n = chunks_list[rank]
    q, k, v = local_qkv(S, off, n, P, H, D, device, dtype, seed=rank)
    row = dict(S=S, world=world, r_q=r_q, r_kv=r_kv, chunks=chunks_list)
    chunks = sk.distributed.frame_chunks(n, off)

    def single():
        return sk.asym_sdpa(q, k, v, num_frames=S, num_special=special, backend=backend)

    def total():
        return sk.distributed.asym_sdpa(
            q, k, v, num_frames=n, frame_offset=off, chunks=chunks, num_special=special, backend=backend
        )

    def gather():
        return sk.distributed.gather_kept_kv(k, v, chunks=chunks, r_kv=r_kv)

    with torch.no_grad():
        if world == 1:
            row["single_ms"] = timed(single, device, iters, warmup, False)
        row["total_ms"] = max_over_ranks(timed(total, device, iters, warmup, True), device)
        row["gather_ms"] = max_over_ranks(timed(gather, device, iters, warmup, True), device)
        # The collective alone (same bytes per rank, no packing of kept frames, no compaction).
        ms, nbytes = bare_all_gather(max(chunks.kept_counts(r_kv)) * P * 2 * H * D, world, dtype, device, cfg)
        row["nccl_ms"] = max_over_ranks(ms, device)
        row["busbw_GBs"] = nbytes * (world - 1) / world / row["nccl_ms"] / 1e6
        k_kept, v_kept = gather()
        n_kept = k_kept.shape[2] // P

        def local():
            plan = sk.plan_merge(q, num_frames=n, r_q=r_q, num_special=special, frame_offset=off, backend=backend)
            y = sk.frame_stride_attention(
                sk.merge(q, plan, backend=backend), k_kept, v_kept, num_frames=n_kept, r_kv=1, backend=backend
            )
            return sk.unmerge(y, plan, backend=backend)

        row["local_ms"] = max_over_ranks(timed(local, device, iters, warmup, True), device)
    row["gathered_MB"] = k_kept.numel() * k_kept.element_size() * 2 / 1e6
    if cfg["backward"] and S in cfg["train_frames"]:
        # forward + backward: gradients w.r.t. the packed q, k, v views (leaves sharing the packed buffer)
        leaves = tuple(t.detach().requires_grad_() for t in (q, k, v))
        grad_out = torch.randn(q.shape, generator=torch.Generator(device=device).manual_seed(rank), device=device)
        grad_out = grad_out.to(dtype)

        def train(op):
            return lambda: torch.autograd.grad(op(*leaves), leaves, grad_out)

        def dist_op(*t):
            return sk.distributed.asym_sdpa(
                *t, num_frames=n, frame_offset=off, chunks=chunks, num_special=special, backend=backend
            )

        if world == 1:

            def single_op(*t):
                return sk.asym_sdpa(*t, num_frames=S, num_special=special, backend=backend)

            row["single_train_ms"] = timed(train(single_op), device, iters, warmup, False)
        row["train_ms"] = max_over_ranks(timed(train(dist_op), device, iters, warmup, True), device)
    peak = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else 0.0
    row["peak_GiB"] = max_over_ranks(peak, device)
    extra = f", single {row['single_ms']:.2f} ms" if world == 1 else ""
    if "train_ms" in row:
        extra += f", forward+backward {row['train_ms']:.2f} ms"
        extra += f" (single {row['single_train_ms']:.2f} ms)" if world == 1 else ""
    log(
        f"[time W={world}] S={S}: total {row['total_ms']:.2f} ms, gather {row['gather_ms']:.2f} ms, "
        f"local {row['local_ms']:.2f} ms{extra}"
    )
    return row


def timing(rank, world, device, cfg, log) -> list[dict]:
    rows = []
    for S in cfg["frames"]:
        if device.type == "cuda":
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats(device)
        rows.append(time_frames(S, rank, world, device, cfg, log))
    return rows


def worker(rank, world, port, cfg, out_path):
    cpu = cfg["cpu"]
    if cpu:
        torch.set_num_threads(1)
        device = torch.device("cpu")
    else:
        torch.cuda.set_device(rank)
        device = torch.device("cuda", rank)
    dist.init_process_group(
        "gloo" if cpu else "nccl",
        init_method=f"tcp://127.0.0.1:{port}",
        rank=rank,
        world_size=world,
        timeout=datetime.timedelta(seconds=cfg["timeout_s"]),
        **({} if cpu else {"device_id": device}),
    )

    def log(msg):
        if rank == 0:
            print(msg, flush=True)

    result = {"world": world, "device": "cpu" if cpu else torch.cuda.get_device_name(device)}
    try:
        if world > 1 or cfg["check_single"]:
            result["equality"] = equality(rank, world, device, cfg, log)
        if not cfg["check_only"]:
            result["timing"] = timing(rank, world, device, cfg, log)
    finally:
        if rank == 0:
            with open(out_path, "w") as f:
                json.dump(result, f, indent=1)
        dist.destroy_process_group()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=os.environ.get("OUT", "."))
    ap.add_argument("--worlds", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--frames", type=int, nargs="+", default=[1000, 2000])
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--backend", default="auto", choices=BACKENDS)
    ap.add_argument("--check-only", action="store_true")
    ap.add_argument("--train-frames", type=int, nargs="*", default=[1000], help="S of the forward+backward rows")
    ap.add_argument("--no-backward", action="store_true", help="skip the gradient check and training rows")
    ap.add_argument("--cpu-dry-run", action="store_true", help="gloo, 2 CPU processes, tiny shapes")
    args = ap.parse_args()

    cpu = args.cpu_dry_run
    cfg = dict(
        cpu=cpu,
        H=16,
        D=64,
        P=5 + 37 * 37,
        special=5,
        dtype=torch.bfloat16,
        backend=args.backend,
        frames=args.frames,
        iters=args.iters,
        warmup=args.warmup,
        check_frames=160,
        check_only=args.check_only,
        check_single=False,
        timeout_s=600,
        backward=not args.no_backward,
        train_frames=args.train_frames,
    )
    worlds = args.worlds
    if cpu:
        cfg.update(
            H=2, D=8, P=1 + 4 * 4, special=1, dtype=torch.float32, frames=[120, 240], iters=2, warmup=1, check_frames=80
        )
        cfg["train_frames"] = [120]
        cfg["backend"] = "torch" if args.backend == "auto" else args.backend
        worlds = [w for w in worlds if w <= 2]
    else:
        n_gpu = torch.cuda.device_count()
        worlds = [w for w in worlds if w <= n_gpu]
        print(f"{n_gpu} x {torch.cuda.get_device_name(0)}; world sizes {worlds}", flush=True)
    results = []
    for world in worlds:
        path = os.path.join(args.out, f"distributed_W{world}.json")
        t0 = time.time()
        mp.start_processes(worker, args=(world, free_port(), cfg, path), nprocs=world, join=True, start_method="spawn")
        with open(path) as f:
            results.append(json.load(f))
        print(f"world {world} done in {time.time() - t0:.0f} s", flush=True)

    # ---- summary table (last, as the device tool shows the tail)
    bad = []
    print("\nequality (max abs error over ranks; dist = sk.distributed.asym_sdpa, single = sk.asym_sdpa)")
    for res in results:
        for row in res.get("equality", []):
            ok = row["finite"] and row["err_vs_single"] <= max(2 * row["single_err_vs_fp32"], 1e-2)
            bad += [] if ok else [f"W={res['world']} {row['layout']}"]
            print(
                f"  {res['device']} W={res['world']} {row['layout']:7s} |dist-single| {row['err_vs_single']:.2e}  "
                f"|dist-fp32| {row['err_vs_fp32']:.2e}  |single-fp32| {row['single_err_vs_fp32']:.2e}  "
                f"{'ok' if ok else 'FAIL'}"
            )
    timing = [(res, row) for res in results for row in res.get("timing", [])]

    def against(key: str, single_key: str):
        """(res, row, the W=1 baseline's ms, speedup) of every timing row holding ``key``."""
        single = {row["S"]: row[single_key] for _, row in timing if single_key in row}
        for res, row in timing:
            if key in row:
                base = single.get(row["S"])
                yield res, row, base, base / row[key] if base else float("nan")

    print("\ntime per global layer (ms, median per rank, max over ranks)")
    print(
        f"  {'card':22s} {'S':>5s} {'W':>2s} {'total':>9s} {'gather':>8s} {'local':>9s} {'single':>9s} "
        f"{'speedup':>8s} {'effic.':>7s} {'KV MB':>7s} {'nccl':>7s} {'GB/s':>6s} {'GiB':>5s}"
    )
    for res, row, base, sp in against("total_ms", "single_ms"):
        print(
            f"  {res['device'][:22]:22s} {row['S']:5d} {row['world']:2d} {row['total_ms']:9.2f} "
            f"{row['gather_ms']:8.2f} {row['local_ms']:9.2f} {base or float('nan'):9.2f} {sp:8.2f} "
            f"{sp / row['world']:7.2f} {row['gathered_MB']:7.1f} {row['nccl_ms']:7.2f} {row['busbw_GBs']:6.0f} "
            f"{row['peak_GiB']:5.1f}"
        )
    print("  (gather = sk.distributed.gather_kept_kv: packing + all-gather + compaction; nccl = the bare collective)")
    if any("single_train_ms" in row for _, row in timing):
        print("\nforward+backward per global layer (ms, median per rank, max over ranks; grads of packed q, k, v)")
        print(f"  {'card':22s} {'S':>5s} {'W':>2s} {'train':>9s} {'single':>9s} {'speedup':>8s} {'effic.':>7s}")
        for res, row, base, sp in against("train_ms", "single_train_ms"):
            print(
                f"  {res['device'][:22]:22s} {row['S']:5d} {row['world']:2d} {row['train_ms']:9.2f} "
                f"{base or float('nan'):9.2f} {sp:8.2f} {sp / row['world']:7.2f}"
            )
    for _, row, base, sp in against("total_ms", "single_ms"):
        if base and row["world"] > 1 and row["S"] == max(cfg["frames"]):
            eff, verdict = sp / row["world"], "met" if sp / row["world"] >= 0.85 else "NOT met"
            print(f"  target >= 0.85x linear at S={row['S']}, W={row['world']}: {eff:.2f} ({verdict})")
    if bad:
        print("EQUALITY FAILED:", ", ".join(bad))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
