"""One-call GPU parity + timing of the Triton grouped matching and of plan / merge / unmerge, against the PyTorch
reference.

Usage (device machine): ``PYTHONPATH=$PWD PYTHONUNBUFFERED=1 python bench/gpu_matching.py --out $OUT``
(about 1-2 minutes on an H100; ``--quick``: S=200 only; ``--ref``: also time the reference pipeline; ``--cuda``:
also the C++/CUDA backend's matching (its default kernel and the mma.sync fallback for builds without sm_90a),
merge and unmerge, building the extension first). Check the script on a CPU first:
``TRITON_INTERPRET=1 python bench/gpu_matching.py --cpu-dry-run``.

VGGT shapes: B=1, H=16, D=64, P=1374 (5 special + 37x37), bf16; S=1000 r_q=4 and S=200 r_q=2.
Prints the parity checks (optimality within tolerance under the reference similarities, plan agreement,
merge/unmerge exactness, NaN rows never chosen / never choosing / flagged), the parity of the launch choices
the default makes per shape (chunks, destination ranges, TMA or pointer loads: each meant to equal the default
bit for bit), then per case the matching (ms, TF/s, % of a measured 8192^3 bf16 matmul of the same run, peak
extra memory incl. outputs as % of q), the packing pass alone, plan / merge / unmerge, and the whole
match+plan+merge; ends with a short table and writes every row as JSON under --out. Each case's summary also
gives the rate at which the matching's tiles read from L2 against a measured L2 read ceiling (a 16 MiB buffer
read past L1 in the tiles' shape), the bound on its TF/s at 85 FLOP per byte brought on chip.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time
import traceback

import torch
import triton
import triton.language as tl
import triton.testing

from spark3r_kernels import reference as ref
from spark3r_kernels.benchmark import hang_guard, median_ms, peak_extra_gib
from spark3r_kernels.plan import MergePlan, merge_layout, plan_from_matches
from spark3r_kernels.synthetic import video_like_qkv, video_like_tokens
from spark3r_kernels.triton import matching as tmatch
from spark3r_kernels.triton import merge_unmerge as tmerge

B, H, D, P, NS, HW = 1, 16, 64, 1374, 5, (37, 37)
C = H * D
GIB = 1024**3
DEV = "cuda"
DTYPE = torch.bfloat16
CPU_DRY_RUN = False  # --cpu-dry-run: tiny shapes under TRITON_INTERPRET, to check this script before a GPU call
LOG: list = []  # every row of the run, written as JSON under OUT_DIR after each case (and when a kernel hangs)
OUT_DIR = "bench/out"
# Seconds a block that runs the warp-specialized kernel may take (its compile included: ~4 s at C = 1024; the
# S = 1000 parity ~10 s): past it the kernel is taken as hung, the rows so far are written, and the process ends.
HANG_S = 90.0


def write_log() -> None:
    with open(os.path.join(OUT_DIR, "gpu_matching.json"), "w") as f:
        json.dump(LOG, f, indent=1)


def guard(what: str):
    """A hang guard for a block that runs a Gluon kernel (none on the CPU dry run: nothing there can hang)."""

    def on_hang() -> None:
        LOG.append({"case": what, "hung": True, "ok": False})
        write_log()
        print(f"parity ok: False ({what} hung); the rows so far: {OUT_DIR}/gpu_matching.json", flush=True)

    return contextlib.nullcontext() if CPU_DRY_RUN else hang_guard(HANG_S, what, on_hang)


def ref_matches(metric, layout):
    return ref.cosine_matches(metric, layout)[:2]


def ms_bench(fn, reps: int | None = None) -> float:
    """Median ms: do_bench for fast ops; a fixed count of CUDA-event-timed calls for slow ones."""
    if CPU_DRY_RUN:
        t = time.perf_counter()
        fn()
        return (time.perf_counter() - t) * 1e3
    if reps is None:
        return triton.testing.do_bench(fn, warmup=25, rep=200, return_mode="median")
    return median_ms(fn, reps=reps, device="cuda")


# The matching's tiles (128 sources x 256 destinations, 64 channels per step, in the Triton and the Gluon kernel)
# bring 48 KiB on chip per 2 * 128 * 256 * 64 FLOP: at that ratio the L2's read rate bounds the matching's TF/s.
MATCH_FLOP_PER_L2_BYTE = 2 * 128 * 256 * 64 / ((128 + 256) * 64 * 2)


@triton.jit
def _l2_read_kernel(X, Out, NUM_TILES, ITERS: tl.constexpr, BLOCK: tl.constexpr, WIDTH: tl.constexpr):
    """Each program sums ``ITERS`` consecutive (BLOCK, WIDTH) tiles of X (wrapping around), read past L1."""
    pid = tl.program_id(0)
    offs = tl.arange(0, BLOCK)[:, None] * WIDTH + tl.arange(0, WIDTH)[None, :]
    acc = tl.zeros([BLOCK, WIDTH], dtype=tl.float32)
    for i in range(ITERS):
        tile = (pid * ITERS + i) % NUM_TILES
        acc += tl.load(X + tile.to(tl.int64) * (BLOCK * WIDTH) + offs, cache_modifier=".cg").to(tl.float32)
    tl.store(Out + pid, tl.sum(acc))


def l2_read(x: torch.Tensor, programs: int, iters: int = 64, block: int = 128) -> tuple[torch.Tensor, int]:
    """Launch :func:`_l2_read_kernel` over ``x`` (rows of 64 16-bit channels, a multiple of ``block`` rows):
    the per-program sums and the bytes read."""
    width = x.shape[-1]
    num_tiles = x.numel() // (block * width)
    out = torch.empty(programs, device=x.device, dtype=torch.float32)
    _l2_read_kernel[(programs,)](x, out, num_tiles, ITERS=iters, BLOCK=block, WIDTH=width, num_warps=4, num_stages=4)
    return out, programs * iters * block * width * x.element_size()


def check_l2_read() -> None:
    """The read kernel sums what it should (so the bandwidth it reports is of real reads)."""
    x = torch.randn(4 * 16, 64, device=DEV, dtype=DTYPE)
    out, _ = l2_read(x, programs=3, iters=5, block=16)
    tiles = x.float().view(4, 16, 64).sum(dim=(1, 2))
    want = torch.stack([tiles[[(p * 5 + i) % 4 for i in range(5)]].sum() for p in range(3)])
    torch.testing.assert_close(out, want, rtol=1e-4, atol=1e-3)


def ceilings() -> dict:
    check_l2_read()
    if CPU_DRY_RUN:
        return {"matmul_tflops": 1.0, "copy_gbs": 1.0, "l2_read_gbs": 1.0}
    a = torch.randn(8192, 8192, device=DEV, dtype=DTYPE)
    b = torch.randn(8192, 8192, device=DEV, dtype=DTYPE)
    t_mm = ms_bench(lambda: a @ b)
    src = torch.randn(GIB // 2, device=DEV, dtype=torch.float32)  # 2 GiB
    dst = torch.empty_like(src)
    t_cp = ms_bench(lambda: dst.copy_(src))
    src = dst = None  # 4 GiB freed before the L2 buffer
    # 16 MiB stays in the L2 (50 MiB on the H100 and the H200) across calls; 8 programs per SM keep loads in flight.
    rows = torch.randn(128 * 1024, 64, device=DEV, dtype=DTYPE)
    programs = 8 * torch.cuda.get_device_properties(DEV).multi_processor_count
    _, l2_bytes = l2_read(rows, programs)
    t_l2 = ms_bench(lambda: l2_read(rows, programs))
    _empty_cache()
    return {
        "matmul_tflops": 2 * 8192**3 / t_mm * 1e-9,
        "copy_gbs": 2 * 2 * GIB / t_cp * 1e-6,
        "l2_read_gbs": l2_bytes / t_l2 * 1e-6,
    }


def _empty_cache() -> None:
    if not CPU_DRY_RUN:
        torch.cuda.empty_cache()


def make_q(S: int) -> torch.Tensor:
    """(1, H, N, D) bf16 contiguous video-like queries, built in chunks of frames to bound memory."""
    gen = torch.Generator(device=DEV).manual_seed(1)
    w = torch.randn(C, C, generator=gen, device=DEV) / math.sqrt(C)
    q = torch.empty(B, H, S * P, D, device=DEV, dtype=DTYPE)
    x = video_like_tokens(B, S, P, C, device=DEV, dtype=DTYPE)
    step = min(50, S) * P
    for n0 in range(0, S * P, step):
        y = (x[:, n0 : n0 + step].float() @ w).to(DTYPE)
        q[:, :, n0 : n0 + step] = y.view(B, -1, H, D).permute(0, 2, 1, 3)
    del x
    _empty_cache()
    return q


def parity(q: torch.Tensor, layout, name: str, log: list, match_fn, ref_out=None) -> dict:
    """Optimality-within-tolerance of our matches under the reference similarities, plan agreement, merge."""
    tol = 1e-4
    n_src = layout.num_sources
    poison_s = torch.full((B, n_src), float("nan"), device=DEV)
    poison_b = torch.full((B, n_src), -7, dtype=torch.int64, device=DEV)
    poison_f = torch.zeros(B, q.shape[2], dtype=torch.bool, device=DEV)
    s, bd, fin = match_fn(q, layout, out=(poison_s, poison_b, poison_f))
    rs, rb = ref_out if ref_out is not None else ref_matches(q, layout)
    assert torch.isfinite(s).all() and (bd >= 0).all() and fin.all(), "unwritten or missing matches"
    metric = ref.metric_from_q(q)
    so = layout.src_offsets_host
    sim_ours = torch.empty(B, n_src, device=DEV)
    for g in range(layout.num_groups):
        a, e = so[g], so[g + 1]
        xs = metric[:, layout.src_index[a:e]].float()
        xd = torch.gather(metric, 1, bd[:, a:e, None].expand(-1, -1, C)).float()
        xs = xs / xs.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        xd = xd / xd.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        sim_ours[:, a:e] = (xs * xd).sum(-1)
    del metric
    gap_best = (rs - sim_ours).max().item()  # > 0 where our choice is worse than the reference best
    score_err = (s - sim_ours).abs().max().item()
    same_dst = (bd == rb).float().mean().item()
    plan = plan_from_matches(s, bd, fin, layout)
    rplan = plan_from_matches(rs, rb, fin, layout)
    same_row = (plan.token_to_row == rplan.token_to_row).float().mean().item()
    # merged set vs cut, under the reference similarity of our choices: a merged source shares its
    # destination's row; a kept source has a row of its own.
    t2r = plan.token_to_row
    is_src_merged = t2r[:, layout.src_index] == torch.gather(t2r, 1, bd)
    grp = layout.src_group.expand(B, -1)
    g_min = torch.full((B, layout.num_groups), float("inf"), device=DEV).scatter_reduce(
        1, grp, torch.where(is_src_merged, sim_ours, float("inf")), "amin"
    )
    g_max = torch.full((B, layout.num_groups), float("-inf"), device=DEV).scatter_reduce(
        1, grp, torch.where(is_src_merged, float("-inf"), sim_ours), "amax"
    )
    cut_gap = (g_max - g_min).max().item()
    # merge / unmerge against the reference on our plan, poisoned outputs
    R = plan.num_rows
    out_m = torch.full((B, H, R, D), float("nan"), device=DEV, dtype=q.dtype)
    ym = tmerge.merge(q, plan, out=out_m)
    yr = ref.merge(q, plan)
    merge_err = (ym.float() - yr.float()).abs().max().item()
    merge_ulp = ((ym.float() - yr.float()).abs() / yr.float().abs().clamp_min(1e-3)).max().item()
    out_u = torch.full_like(q, float("nan"))
    yu = tmerge.unmerge(ym, plan, out=out_u)
    unmerge_exact = bool(torch.equal(yu, ref.unmerge(ym, plan)))
    res = {
        "case": name,
        "same_dst_frac": same_dst,
        "max(ref_best - ref_sim(our choice))": gap_best,
        "max|our score - ref_sim(our choice)|": score_err,
        "max_score_diff_vs_ref": (s - rs).abs().max().item(),
        "same_token_to_row_frac": same_row,
        "max(unmerged - merged) per group": cut_gap,
        "merge_max_abs_err": merge_err,
        "merge_max_rel_err": merge_ulp,
        "unmerge_exact": unmerge_exact,
        "max_members_per_row": int(plan.row_counts.max().item()),
        "mean_members_per_dst_row": float(plan.row_counts[plan.row_counts > 1].float().mean().item()),
        "ok": gap_best <= tol and score_err <= tol and cut_gap <= 2 * tol and unmerge_exact and merge_ulp < 1e-2,
    }
    log.append(res)
    print(json.dumps(res), flush=True)
    return res


def packed_parity(S: int, r_q: int, log: list, match_fn, label: str = "") -> bool:
    q, k, v = video_like_qkv(B, H, S, P, D, device=DEV, dtype=DTYPE, packed=True)
    del k, v
    layout = merge_layout(num_frames=S, tokens_per_frame=P, patch_hw=HW, num_special=NS, r_q=r_q, device=DEV)
    s1, b1, _ = match_fn(q, layout)
    s2, b2, _ = match_fn(q.contiguous(), layout)
    res = {"case": f"packed qkv S={S}{label}", "same_as_contiguous": bool(torch.equal(b1, b2) and torch.equal(s1, s2))}
    m3 = ref.metric_from_q(q)
    s3, b3, _ = match_fn(m3, layout)
    res["bnc_metric_same_dst_frac"] = (b3 == b1).float().mean().item()
    res["bnc_metric_max_score_diff"] = (s3 - s1).abs().max().item()
    # Non-finite rows: a NaN destination is never chosen, a NaN / Inf source gets (-inf, -1), flags match.
    so, do = layout.src_offsets_host, layout.dst_offsets_host
    g = min(1, layout.num_groups - 1)
    bad_dst = layout.dst_index[do[g] : do[g] + 5]
    bad_src = layout.src_index[so[g] : so[g] + 3]
    q[0, H - 1, bad_dst, 7] = float("nan")
    q[0, 0, bad_src, 0] = float("inf")
    s4, b4, f4 = match_fn(q, layout)
    expect_f = torch.ones_like(f4)
    expect_f[0, bad_dst] = False
    expect_f[0, bad_src] = False
    nonfinite_ok = (
        torch.equal(f4, expect_f)
        and not torch.isin(b4, bad_dst).any()
        and bool((b4[0, so[g] : so[g] + 3] == -1).all())
        and bool(torch.isneginf(s4[0, so[g] : so[g] + 3]).all())
        and bool(torch.isfinite(s4[0, so[g] + 3 : so[g + 1]]).all())
    )
    res["non_finite_rows_ok"] = bool(nonfinite_ok)
    res["ok"] = res["same_as_contiguous"] and res["bnc_metric_same_dst_frac"] > 0.999 and nonfinite_ok
    log.append(res)
    print(json.dumps(res), flush=True)
    del q, m3
    _empty_cache()
    return res["ok"]


def match(metric, layout, out=None):
    return tmatch.cosine_matches(metric, layout, out=out)


def ws_runs(metric: torch.Tensor) -> bool:
    """Whether the warp-specialized (Gluon) match kernel can run this metric here (Hopper, 16-bit, 64-ch slices)."""
    return tmatch._warp_specialized_unsupported(metric, None, None) is None


def match_ws(metric, layout, out=None):
    return tmatch._matches(metric, layout, out=out, kernel="warp_specialized")


def variants(metric: torch.Tensor) -> list:
    """(name, match function): launch choices the default makes for some shapes, forced on these: one group per
    chunk with 4 destination ranges per group (4 programs per source tile, their atomic key combine), every group
    in one chunk, pointer loads instead of TMA; and the warp-specialized kernel where it runs (the same MMAs in the
    same order, the same epilogue rounding). Each must equal the Triton default bit for bit."""

    def with_(**kw):
        return lambda metric, layout, out=None: tmatch._matches(metric, layout, out=out, **kw)

    choices = [
        ("one group per chunk, 4 ranges/group", with_(budget=0.0, parts=4)),
        ("every group in one chunk", with_(budget=1.0)),
        ("pointer loads", with_(use_tma=False, kernel="triton")),
    ]
    if ws_runs(metric):
        choices += [
            ("warp-specialized kernel", with_(kernel="warp_specialized")),
            ("warp-specialized, one chunk per group, 4 ranges", with_(kernel="warp_specialized", budget=0.0, parts=4)),
        ]  # fmt: skip
    return choices


def launch_parity(q, layout, name: str, log: list) -> bool:
    """Each launch choice against the default: the same products in the same order, so equal bit for bit."""
    base = tmatch._matches(q, layout, kernel="triton")
    ok = True
    for vname, fn in variants(q):
        with guard(f"{name} {vname}"):
            try:
                got = fn(q, layout)
            except Exception:
                traceback.print_exc()
                ok = False
                continue
            res = {
                "case": name,
                "variant": vname,
                "same_dst_frac_vs_default": (got[1] == base[1]).float().mean().item(),
                "max_score_diff_vs_default": (got[0] - base[0]).abs().max().item(),
                "bitwise_equal": all(bool(torch.equal(a, b)) for a, b in zip(got, base, strict=True)),
            }
        # Same tiles, identical products: anything but bitwise equality is a bug (a near-tie cannot explain it).
        res["ok"] = res["bitwise_equal"]
        ok &= res["ok"]
        log.append(res)
        print(json.dumps(res), flush=True)
        del got
    del base
    _empty_cache()
    return ok


def timing(
    q: torch.Tensor, layout, S: int, r_q: int, ceil: dict, log: list, slow_reps: int, with_ref: bool, with_cuda: bool
) -> None:
    N = S * P
    so, do = layout.src_offsets_host, layout.dst_offsets_host
    flops = 2 * B * C * sum((so[g + 1] - so[g]) * (do[g + 1] - do[g]) for g in range(layout.num_groups))
    q_bytes = q.numel() * q.element_size()
    R = layout.num_rows
    rows = []

    def row(name, ms, tflops=None, gbs=None, mem=None, key=False):
        r = {"case": f"S={S} r_q={r_q}", "op": name, "ms": ms, "key": key}
        if tflops is not None:
            r["TF/s"] = tflops
            r["% matmul"] = 100 * tflops / ceil["matmul_tflops"]
        if gbs is not None:
            r["GB/s"] = gbs
            r["% copy"] = 100 * gbs / ceil["copy_gbs"]
        if mem is not None:
            r["extra GiB"] = mem
            r["% of q"] = 100 * mem * GIB / q_bytes
        rows.append(r)
        log.append(r)
        print(json.dumps(r), flush=True)

    def pipeline_row(name, match_fn, merge_fn, reps_):
        """The whole match + plan + merge: time and peak extra memory beyond the merged rows it returns."""

        def pipeline():
            s_, b_, f_ = match_fn(q, layout)
            return merge_fn(q, plan_from_matches(s_, b_, f_, layout))

        t_total = ms_bench(pipeline, reps_)
        mem = peak_extra_gib(pipeline, DEV, keep_bytes=B * H * R * D * 2)
        row(name, t_total, mem=mem, key=True)
        _empty_cache()

    # --- reference ("plain PyTorch pipeline"), only with --ref: seconds at S=1000
    if with_ref:
        t_rm = ms_bench(lambda: ref.cosine_matches(q, layout), slow_reps)
        row("ref match", t_rm, tflops=flops / t_rm * 1e-9, key=True)
        pipeline_row("ref match+plan+merge", ref.cosine_matches, ref.merge, slow_reps)

    # --- matching, then the packing pass alone
    reps = slow_reps if S >= 1000 else None
    match(q, layout)  # compile, build the cached tables
    t_match = ms_bench(lambda: match(q, layout), reps)
    mem = peak_extra_gib(lambda: match(q, layout), DEV)
    row("match", t_match, flops / t_match * 1e-9, mem=mem, key=True)
    _empty_cache()
    if ws_runs(q):
        # Each variant on its own: one that raises loses its row, not the rest of the case.
        try:
            with guard(f"S={S} r_q={r_q} timing the warp-specialized kernel"):
                match_ws(q, layout)
                t_ws = ms_bench(lambda: match_ws(q, layout), reps)
                mem_ws = peak_extra_gib(lambda: match_ws(q, layout), DEV)
            row("match, warp-specialized kernel", t_ws, flops / t_ws * 1e-9, mem=mem_ws, key=True)
        except Exception:
            traceback.print_exc()
        # How far the second consumer starts behind the first (its lead covers the other's epilogue)
        default_cfg = tmatch._ws.match_ws_config
        for stagger in (1, 3):
            tmatch._ws.match_ws_config = lambda s=stagger: {**default_cfg(), "STAGGER": s}
            try:
                with guard(f"S={S} r_q={r_q} timing the warp-specialized kernel, STAGGER={stagger}"):
                    t_s = ms_bench(lambda: match_ws(q, layout), reps)
                row(f"  warp-specialized, consumers {stagger} K steps apart", t_s, flops / t_s * 1e-9)
            except Exception:
                traceback.print_exc()
            finally:
                tmatch._ws.match_ws_config = default_cfg
        _empty_cache()
    t_8bit = fp8_timing(q, layout, reps, flops, row)
    out = tmatch._out_tensors(q, layout, None)
    launches = [x for x in tmatch._packed_launches(q, layout, out) if x[0] is tmatch._prep_kernel]

    def prep_only():
        for kernel, grid, args, kwargs in launches:
            kernel[grid](*args, **kwargs)

    prep_only()
    t_prep = ms_bench(prep_only)
    pk_bytes = B * layout.num_destinations * C * q.element_size()
    row(f"  of which prep ({len(launches)} chunks)", t_prep, gbs=(q_bytes + pk_bytes) / t_prep * 1e-6, key=True)
    cache = tmatch._PACK_CACHE.get(layout, {})
    cached = sum(t.numel() * t.element_size() for t in cache.values() if isinstance(t, torch.Tensor))
    print(f"  tables cached per layout {cached / 2**20:.1f} MiB ({100 * cached / q_bytes:.2f}% of q)")
    _empty_cache()

    # --- plan, merge, unmerge
    s, bd, fin = match(q, layout)
    t_p = ms_bench(lambda: plan_from_matches(s, bd, fin, layout))
    row("plan_from_matches", t_p, key=True)
    plan = plan_from_matches(s, bd, fin, layout)

    def csr_build():
        p_ = MergePlan(plan.token_to_row, R, layout)
        return p_.row_offsets, p_.members_by_row

    t_csr = ms_bench(csr_build)
    row("CSR (row_offsets + members_by_row)", t_csr)
    merge_bytes = q_bytes + B * H * R * D * 2 + B * N * 8 + B * (R + 1) * 8
    unmerge_bytes = q_bytes + B * H * R * D * 2 + B * N * 8
    t_mf = ms_bench(lambda: tmerge.merge(q, MergePlan(plan.token_to_row, R, layout)))
    row("merge incl. CSR build", t_mf, gbs=merge_bytes / t_mf * 1e-6, key=True)
    y = tmerge.merge(q, plan)
    t_u = ms_bench(lambda: tmerge.unmerge(y, plan))
    floor_ms = unmerge_bytes / (ceil["copy_gbs"] * 1e6)
    row(f"unmerge ({t_u / floor_ms:.2f}x floor)", t_u, gbs=unmerge_bytes / t_u * 1e-6, key=True)

    pipeline_row("match+plan+merge", match, tmerge.merge, reps)
    if with_cuda:
        import spark3r_kernels.cuda as cu

        c_scores, c_best, _ = cu.cosine_matches(q, layout)
        agree = f"argmax = Triton's on {(c_best == bd).float().mean().item():.4%}"
        t_c = ms_bench(lambda: cu.cosine_matches(q, layout), reps)
        row(f"cuda match ({agree})", t_c, flops / t_c * 1e-9, key=True)
        args, outs = cu._match_args(q, layout), tuple(torch.empty_like(t) for t in (c_scores, c_best, fin))
        fallback = torch.ops.spark3r_cuda._cosine_matches_fallback
        t_f = ms_bench(lambda: fallback(*args, *outs), reps)
        same_best = torch.equal(outs[1], c_best)
        row(f"cuda match, mma.sync fallback (argmax = default: {same_best})", t_f, flops / t_f * 1e-9)
        same = torch.equal(cu.unmerge(cu.merge(q, plan), plan), tmerge.unmerge(tmerge.merge(q, plan), plan))
        t_cm = ms_bench(lambda: cu.merge(q, plan))
        row("cuda merge", t_cm, gbs=merge_bytes / t_cm * 1e-6, key=True)
        t_cu = ms_bench(lambda: cu.unmerge(y, plan))
        row(f"cuda unmerge (merge+unmerge = Triton's: {same})", t_cu, gbs=unmerge_bytes / t_cu * 1e-6, key=True)
        del c_scores, c_best, outs
        _empty_cache()
    print(
        f"SUMMARY S={S}: matching {t_match:.2f} ms = {flops / t_match * 1e-9:.0f} TF/s = "
        f"{flops / t_match * 1e-9 / ceil['matmul_tflops']:.2f}x the matmul ceiling "
        f"(target 0.8x = {flops / (0.8 * ceil['matmul_tflops'] * 1e9):.1f} ms); its tiles read "
        f"{flops / t_match * 1e-6 / MATCH_FLOP_PER_L2_BYTE:.0f} GB/s from L2 = "
        f"{flops / t_match * 1e-4 / MATCH_FLOP_PER_L2_BYTE / ceil['l2_read_gbs']:.0f}% of the L2 read ceiling "
        f"(which caps them at {ceil['l2_read_gbs'] * MATCH_FLOP_PER_L2_BYTE * 1e-3:.0f} TF/s)",
        flush=True,
    )
    if t_8bit is not None:
        t_q8, t_m8 = t_8bit
        print(
            f"SUMMARY S={S} 8-bit metric: quantize {t_q8:.2f} ms + matching {t_m8:.2f} ms = {t_q8 + t_m8:.2f} ms "
            f"({t_match / (t_q8 + t_m8):.2f}x faster than matching q; the matching alone "
            f"{flops / t_m8 * 1e-9 / ceil['matmul_tflops']:.2f}x the bf16 matmul ceiling)",
            flush=True,
        )


def fp8_timing(q: torch.Tensor, layout, reps, flops: float, row) -> tuple[float, float] | None:
    """The 8-bit metric (``quantize_metric``, an opt-in): the quantizing pass, the matching on it (the default, whose
    MMAs add at the tensor cores' reduced precision, and the variant that adds each K step in full fp32 at 128 x
    128 tiles), and how their choices compare with the matching of q: the share of sources with the same
    destination and, on the largest group, the worst gap between the best cosine of q and the cosine of the 8-bit
    choice (rounding the metric alone gives about 1e-3). ``(quantize ms, match ms)``, or None where it failed."""
    try:
        m8 = tmatch.quantize_metric(q)
        t_q8 = ms_bench(lambda: tmatch.quantize_metric(q), reps)
        q_bytes, m8_bytes = q.numel() * q.element_size(), m8.numel()
        row("quantize_metric (8-bit metric, 1 pass)", t_q8, gbs=(q_bytes + m8_bytes) / t_q8 * 1e-6, key=True)
        _, b16, _ = match(q, layout)
        so, do = layout.src_offsets_host, layout.dst_offsets_host
        g = max(range(layout.num_groups), key=lambda i: (so[i + 1] - so[i]) * (do[i + 1] - do[i]))
        src, dst = layout.src_index[so[g] : so[g + 1]], layout.dst_index[do[g] : do[g + 1]]
        unit = ref.metric_from_q(q)[0, torch.cat([src, dst])].float()
        unit = unit / unit.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        sim = unit[: len(src)] @ unit[len(src) :].T
        best_sim = sim.max(dim=1).values
        times = {}
        for label, cfg in (
            ("match, 8-bit metric", None),
            ("  8-bit, fp32-promoted sums, 128x128", tmatch.FP8_PROMOTED_CONFIG),
        ):
            try:  # each variant on its own: the promoted one failing keeps the default's numbers
                _, b8, _ = tmatch._matches(m8, layout, config=cfg)  # also the compile, before the timing
                t = times[label] = ms_bench(lambda cfg=cfg: tmatch._matches(m8, layout, config=cfg), reps)
                row(label, t, flops / t * 1e-9, key=cfg is None)
                same = (b8 == b16).float().mean().item()
                chosen = sim.gather(1, torch.searchsorted(dst, b8[0, so[g] : so[g + 1]].clamp_min(0))[:, None])[:, 0]
                gap = (best_sim - chosen).max().item()
                print(f"  {label.strip()}: same destination as q's matching on {same:.3%} of sources; worst cosine "
                      f"gap to q's best (group {g}, {len(src)} sources) {gap:.1e}", flush=True)  # fmt: skip
            except Exception:
                traceback.print_exc()
        m8 = b8 = b16 = unit = sim = None  # freed before the next measurement
        _empty_cache()
        if "match, 8-bit metric" not in times:
            return None
        return t_q8, times["match, 8-bit metric"]
    except Exception:
        traceback.print_exc()
        return None


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.environ.get("OUT", "bench/out"))
    ap.add_argument("--quick", action="store_true", help="S=200 only")
    ap.add_argument("--cases", default=None, help="frame counts and r_q to run, e.g. 1000:4,200:2 (default: both)")
    ap.add_argument("--ref", action="store_true", help="also time the reference pipeline (slow)")
    ap.add_argument("--cuda", action="store_true", help="also the CUDA backend's kernels (builds the extension)")
    ap.add_argument("--cpu-dry-run", action="store_true", help="tiny shapes on CPU (TRITON_INTERPRET=1)")
    args = ap.parse_args()
    if args.cuda and args.cpu_dry_run:
        ap.error("--cuda runs the CUDA backend: it needs a GPU, not --cpu-dry-run")
    if not args.cpu_dry_run and not torch.cuda.is_available():
        raise SystemExit("needs a CUDA GPU (or --cpu-dry-run on a CPU)")
    if args.cuda:
        import spark3r_kernels.cuda as cu

        t_build = time.time()
        print(f"CUDA extension: {cu.build()} ({time.time() - t_build:.1f} s)", flush=True)
    global CPU_DRY_RUN, DEV, DTYPE, B, H, D, P, NS, HW, C, LOG, OUT_DIR
    if args.cpu_dry_run:
        # float16: the interpreter's bf16 tl.dot returns garbage
        CPU_DRY_RUN, DEV, DTYPE = True, "cpu", torch.float16
        B, H, D, P, NS, HW = 1, 2, 16, 5 + 6 * 6, 5, (6, 6)
        C = H * D
    OUT_DIR = args.out
    os.makedirs(OUT_DIR, exist_ok=True)
    name = "cpu dry run" if CPU_DRY_RUN else torch.cuda.get_device_name()
    print(f"device: {name}; torch {torch.__version__}; triton {triton.__version__}", flush=True)
    log = LOG
    log.append({"device": name})
    t0 = time.time()
    ceil = ceilings()
    log.append(ceil)
    print(json.dumps(ceil), flush=True)
    all_ok = True
    # S=1000 first: its targets matter most if the time limit cuts the run short
    cases = [(200, 2)] if args.quick else [(1000, 4), (200, 2)]
    if args.cases:
        cases = [tuple(int(v) for v in c.split(":")) for c in args.cases.split(",")]
    if CPU_DRY_RUN:
        cases = [(25, 4), (6, 2)]
    for S, r_q in cases:
        q = make_q(S)
        layout = merge_layout(num_frames=S, tokens_per_frame=P, patch_hw=HW, num_special=NS, r_q=r_q, device=DEV)
        print(
            f"--- S={S} r_q={r_q}: N={S * P}, n_src={layout.num_sources}, n_dst={layout.num_destinations}, "
            f"R={layout.num_rows} (factor {layout.factor:.2f}), "
            f"q {q.numel() * 2 / GIB:.2f} GiB  [{time.time() - t0:.0f}s]",
            flush=True,
        )
        # each stage guarded: a failure is reported and the run goes on to the next measurement
        try:
            ref_out = ref_matches(q, layout)
            all_ok &= parity(q, layout, f"S={S} r_q={r_q}", log, match, ref_out)["ok"]
            if ws_runs(q):
                with guard(f"S={S} r_q={r_q} parity of the warp-specialized kernel"):
                    all_ok &= parity(q, layout, f"S={S} r_q={r_q} warp-specialized", log, match_ws, ref_out)["ok"]
            del ref_out
            _empty_cache()
        except Exception:
            traceback.print_exc()
            all_ok = False
        try:
            all_ok &= launch_parity(q, layout, f"S={S} r_q={r_q}", log)
        except Exception:
            traceback.print_exc()
            all_ok = False
        if cases[0][0] == S:
            try:
                all_ok &= packed_parity(S, r_q, log, match)
                if ws_runs(torch.empty(1, 1, 1, D, dtype=DTYPE, device=DEV)):
                    with guard(f"S={S} r_q={r_q} packed-qkv parity of the warp-specialized kernel"):
                        all_ok &= packed_parity(S, r_q, log, match_ws, " warp-specialized")
            except Exception:
                traceback.print_exc()
                all_ok = False
        try:
            reps = 5 if S >= 1000 else 7
            timing(q, layout, S, r_q, ceil, log, slow_reps=reps, with_ref=args.ref, with_cuda=args.cuda)
        except Exception:
            traceback.print_exc()
            all_ok = False
        print(f"  [{time.time() - t0:.0f}s]", flush=True)
        del q
        _empty_cache()
        write_log()
    print(f"\n=== {name} === ({time.time() - t0:.0f}s) parity ok: {all_ok}; all rows: {args.out}/gpu_matching.json")
    for r in log:
        if "non_finite_rows_ok" in r:
            same = 100 * r["bnc_metric_same_dst_frac"]
            print(f"parity {r['case']}: same as contiguous {r['same_as_contiguous']}, (B, N, C) metric same dst "
                  f"{same:.3f}%, non-finite rows ok {r['non_finite_rows_ok']}")  # fmt: skip
        if "same_dst_frac" in r:
            print(
                f"parity {r['case']}: same dst {100 * r['same_dst_frac']:.3f}%, worst gap to ref best "
                f"{r['max(ref_best - ref_sim(our choice))']:.1e}, "
                f"score err {r['max|our score - ref_sim(our choice)|']:.1e}"
                f", cut gap {r['max(unmerged - merged) per group']:.1e}, merge rel err {r['merge_max_rel_err']:.1e}, "
                f"unmerge exact {r['unmerge_exact']}, max members/row {r['max_members_per_row']}"
            )
        if "bitwise_equal" in r:
            print(
                f"launch {r['case']} {r['variant']}: ok {r['ok']}, bitwise equal to the default {r['bitwise_equal']} "
                f"(same dst {100 * r['same_dst_frac_vs_default']:.4f}%, "
                f"max score diff {r['max_score_diff_vs_default']:.1e})"
            )
    print(f"{'case':<13} {'op':<48} {'ms':>8} {'TF/s':>6} {'%mm':>4} {'GB/s':>6} {'GiB+':>5} {'%q':>5}")
    for S_, _ in sorted(cases):
        for r in log:
            if r.get("key") and r["case"].startswith(f"S={S_} "):
                print(
                    f"{r['case']:<13} {r['op'][:48]:<48} {r['ms']:>8.2f} {r.get('TF/s', float('nan')):>6.0f} "
                    f"{r.get('% matmul', float('nan')):>4.0f} {r.get('GB/s', float('nan')):>6.0f} "
                    f"{r.get('extra GiB', float('nan')):>5.2f} {r.get('% of q', float('nan')):>5.2f}"
                )
    print(
        f"ceilings ({name}): matmul {ceil['matmul_tflops']:.0f} TF/s, copy {ceil['copy_gbs']:.0f} GB/s, "
        f"L2 read {ceil['l2_read_gbs']:.0f} GB/s (16 MiB, 128x64 tiles)"
    )
    sys.exit(0 if all_ok else 1)


if __name__ == "__main__":
    main()
