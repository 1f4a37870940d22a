"""GPU parity + timing of the Triton frame-stride attention (the default kernel) against cuDNN and flash SDPA.

Usage (device machine): ``PYTHONPATH=$PWD PYTHONUNBUFFERED=1 python bench/gpu_attention.py --out $OUT``
(about 1-2 minutes on an H100; a budget guard stops starting new work after ``--budget-s`` seconds so that
the final table always prints). Check the script on a CPU first:
``TRITON_INTERPRET=1 python bench/gpu_attention.py --cpu-dry-run``.

1. Parity (NaN-poisoned outputs) at VGGT shapes: bf16, B=1, H=16, D=64, P=1374, S=200 (r_kv=5, Lq=N/2)
   and S=1000 (r_kv=25, Lq=N/4, packed qkv: in-kernel offsets past 2^31), against SDPA on the gathered
   K/V; NaN/Inf written into the first rows of a pruned frame (what the tail tile of the kept frame before
   it covers) must leave the output bit-identical; the LSE output against ``logsumexp`` on a query subset;
   small odd cases (B>1, ragged Lq, D=32/128, fp16/fp32, pointer path, r_kv > S, one frame).
2. Timing (median of CUDA-event timed runs, ``do_bench``), side by side in one process: S=200 r_q=2 r_kv=5;
   S=1000 r_q=4 r_kv=25; S=1000 r_q=4 r_kv=75 at D=64, and S=200 at H=8, D=128 (same C); ``--candidates``
   also times other tiles and schedules beside the table's choice. Ours reads the full K/V (packed qkv:
   VGGT's layout); cuDNN and flash read a pre-gathered copy. FLOPs = 4 * B * H * Lq * Lkv * D.
3. Cold start: after the first call at S=200 (which compiles), the first call at a new frame count (S=201,
   same P, D, dtype) must cost about one steady call: it compiles nothing.
4. On Hopper, the warp-specialized (Gluon) kernel and its schedule options are timed beside the default, each
   checked against SDPA first; the closing ``[decision]`` lines name the fastest schedule that matched per shape
   (against cuDNN and the Triton kernel) and, of those that matched on every D=64 shape, the fastest in all.
"""

from __future__ import annotations

import argparse
import json
import os
import time
import traceback

import torch
import torch.nn.functional as F

from spark3r_kernels.benchmark import hang_guard, sdpa_with
from spark3r_kernels.reference.attention import kept_frames
from spark3r_kernels.synthetic import video_like_qkv
from spark3r_kernels.triton import attention as tfa

H, D, P = 16, 64, 1374
ATOL = {torch.float32: 2e-5, torch.float16: 2e-3, torch.bfloat16: 1.6e-2}
CPU = False  # --cpu-dry-run
ROWS: list[dict] = []
CHECKS: list[tuple[str, bool, str]] = []
T_START = time.time()
BUDGET_S = 150.0
# Seconds a synchronize or a timing may wait for kernels already compiled and launched (milliseconds of work):
# past it the kernel is taken as hung, and the table and the decision are printed before the process ends.
HANG_S = 60.0
REPORT = None  # main's final report, for a hang
RUNNING: tuple[str, str] | None = None  # (shape, run) being timed, which a hang leaves untimed


SKIPPED: list[tuple[str, str]] = []  # (shape, run) not timed: past the budget, or raised while timed


def out_of_time(what: str) -> bool:
    late = time.time() - T_START > BUDGET_S
    if late:
        print(f"[time] skipped (past the {BUDGET_S:.0f}s budget): {what}")
    return late


def dev() -> str:
    return "cpu" if CPU else "cuda"


def lowp(dt: torch.dtype) -> torch.dtype:
    """On the CPU dry run bf16 becomes fp16: the interpreter's bf16 dot returns garbage."""
    return torch.float16 if CPU and dt == torch.bfloat16 else dt


def on_hang(what: str):
    def report_hang() -> None:
        record(what, False, f"hung: the GPU work had not finished after {HANG_S:.0f} s")
        if RUNNING is not None:
            SKIPPED.append(RUNNING)
        if REPORT is not None:
            REPORT()

    return report_hang


def sync(what: str = "a kernel") -> None:
    if not CPU:
        with hang_guard(HANG_S, what, on_hang(what)):
            torch.cuda.synchronize()


def ms_bench(fn, what: str = "a timing") -> float:
    """Median ms of ``fn`` (called once before, so nothing compiles here)."""
    if CPU:
        t = time.perf_counter()
        fn()
        return (time.perf_counter() - t) * 1e3
    import triton.testing

    with hang_guard(HANG_S, what, on_hang(what)):
        return triton.testing.do_bench(fn, warmup=100, rep=600, return_mode="median")


def record(name: str, ok: bool, detail: str) -> None:
    CHECKS.append((name, ok, detail))
    print(f"[parity] {'ok  ' if ok else 'FAIL'} {name}: {detail}")


# ----------------------------------------------------------------------------- parity
def check(tag: str, q, k, v, S: int, r_kv: int, *, hi64: bool = False, **launch) -> torch.Tensor | None:
    """Kernel into a NaN-poisoned out, vs SDPA on the gathered K/V in fp32 (or fp64) and in q's dtype (2x rule)."""
    s = q.shape[-1] ** -0.5
    out = torch.full(q.shape, float("nan"), dtype=q.dtype, device=q.device)
    try:
        tfa.frame_stride_attention(q, k, v, num_frames=S, r_kv=r_kv, scale=s, out=out, **launch)
        sync(tag)
    except Exception as e:  # reported, not fatal: the rest of the run still produces its table
        record(tag, False, f"{type(e).__name__}: {str(e)[:300]}")
        return None
    kk, vv = kept_frames(k, S, r_kv), kept_frames(v, S, r_kv)
    hd = torch.float64 if hi64 else torch.float32
    hi = F.scaled_dot_product_attention(q.to(hd), kk.to(hd), vv.to(hd), scale=s)
    lo = hi.float() if q.dtype == torch.float32 else F.scaled_dot_product_attention(q, kk, vv, scale=s)
    finite = bool(torch.isfinite(out).all())
    err = (out.to(hd) - hi).abs().max().item()
    base = (lo.to(hd) - hi).abs().max().item()
    tol = 2 * base + ATOL[q.dtype]
    record(tag, finite and err <= tol, f"max err {err:.3e} <= 2 x {base:.3e} + atol (finite={finite})")
    del hi, lo, kk, vv
    return out


def check_pruned_frame_poison(tag: str, q, k, v, S: int, r_kv: int, clean: torch.Tensor) -> None:
    """NaN / Inf in rows of pruned frames, where the kept frame's tail tile reaches: the output keeps its bits."""
    Pp = k.shape[2] // S
    n_tail = (-Pp) % 128 or 16  # rows the 128-row tail tile of frame 0 covers in frame 1
    saved_k, saved_v = k[:, :, Pp : Pp + n_tail].clone(), v[:, :, Pp : Pp + n_tail].clone()
    last = (S - 1) // r_kv * r_kv + 1  # the frame after the last kept one (if it exists)
    for value in (float("nan"), float("inf")):
        k[:, :, Pp : Pp + n_tail] = value
        v[:, :, Pp + 1 : Pp + n_tail : 2] = value
        if last < S:
            k[:, :, last * Pp : last * Pp + n_tail] = value
        out = torch.full_like(clean, float("nan"))
        tfa.frame_stride_attention(q, k, v, num_frames=S, r_kv=r_kv, scale=q.shape[-1] ** -0.5, out=out)
        sync(f"{tag} {value} in pruned frames")
        same = bool(torch.equal(out, clean))
        record(f"{tag} {value} in pruned frames", same, "output bit-identical to the clean run" if same else "differs")
    k[:, :, Pp : Pp + n_tail], v[:, :, Pp : Pp + n_tail] = saved_k, saved_v


def check_lse(tag: str, q, k, v, S: int, r_kv: int) -> None:
    s = q.shape[-1] ** -0.5
    out, lse = tfa.frame_stride_attention(q, k, v, num_frames=S, r_kv=r_kv, scale=s, return_lse=True)
    sync(f"{tag} LSE")
    rows = torch.arange(0, q.shape[2], max(1, q.shape[2] // 512), device=q.device)
    kk = kept_frames(k, S, r_kv).float()
    expected = torch.logsumexp(s * q[:, :, rows].float() @ kk.transpose(-1, -2), dim=-1)
    err = (lse[:, :, rows] - expected).abs().max().item()
    plain = torch.empty_like(out)
    tfa.frame_stride_attention(q, k, v, num_frames=S, r_kv=r_kv, scale=s, out=plain)
    same = bool(torch.equal(plain, out))
    record(
        f"{tag} LSE", err < 2e-3 and same, f"max |lse - logsumexp| {err:.2e} on {rows.numel()} rows; out same={same}"
    )


def parity_vggt() -> None:
    for S, r_kv, step in ((200, 5, 2), (1000, 25, 4)):
        if out_of_time(f"VGGT parity S={S}"):
            return
        Sv, Pv = (min(S // 50, 6), 40) if CPU else (S, P)
        q, k, v = video_like_qkv(1, H, Sv, Pv, D, dtype=lowp(torch.bfloat16), device=dev(), packed=True, seed=S)
        qm = q[:, :, ::step]
        if S == 1000:
            print(f"[parity] packed S={Sv}: largest element offset of v = {v.stride(2) * (v.shape[2] - 1):,}")
        # fp32 yardstick: an fp64 SDPA would run PyTorch's math path and materialize Lq x Lkv scores per head
        out = check(f"VGGT bf16 S={Sv} r_kv={r_kv} Lq=N/{step} packed", qm, k, v, Sv, r_kv)
        if out is not None:
            check_pruned_frame_poison(f"VGGT bf16 S={Sv}", qm, k, v, Sv, r_kv, out)
        check_lse(f"VGGT bf16 S={Sv}", qm, k, v, Sv, r_kv)
        if not CPU and tfa._warp_specialized_unsupported(qm, True, None) is None:
            ws = {"kernel": "warp_specialized"}
            check(f"VGGT bf16 S={Sv} r_kv={r_kv} Lq=N/{step} packed, warp-specialized", qm, k, v, Sv, r_kv, **ws)
        q = k = v = qm = out = None
        if not CPU:
            torch.cuda.empty_cache()


def parity_small() -> None:
    g = torch.Generator(device="cpu").manual_seed(0)
    cases = [
        # (B, Hh, S, Pp, Dd, r_kv, Lq, dtype, packed, launch)
        (2, 3, 7, 1000, 64, 3, 777, torch.bfloat16, True, {}),
        (2, 3, 7, 1000, 64, 3, 777, torch.bfloat16, True, {"use_tma": False}),
        (2, 3, 7, 1000, 64, 2, 777, torch.float16, False, {}),
        (1, 2, 5, 333, 128, 2, 500, torch.bfloat16, True, {}),
        (1, 2, 5, 333, 128, 2, 500, torch.float16, False, {"use_tma": False}),
        (1, 2, 9, 200, 32, 1, 1000, torch.bfloat16, False, {}),
        (1, 1, 3, 129, 64, 9, 65, torch.float32, False, {}),
        (1, 2, 4, 256, 128, 3, 300, torch.float32, True, {}),
        (1, 2, 1, 1374, 64, 1, 1374, torch.bfloat16, False, {}),
    ]
    for B, Hh, S, Pp, Dd, r, Lq, dt, packed, launch in cases:
        if out_of_time("small parity cases"):
            return
        if CPU:
            S, Pp, Lq = min(S, 3), min(Pp, 40), min(Lq, 37)
        q, k, v = video_like_qkv(B, Hh, S, Pp, Dd, dtype=lowp(dt), device=dev(), packed=packed, seed=Dd + r)
        idx = torch.randperm(S * Pp, generator=g)[:Lq].sort().values.to(dev())
        tag = f"B={B} H={Hh} S={S} P={Pp} D={Dd} r_kv={r} Lq={Lq} {str(dt)[6:]} packed={packed} {launch}"
        check(tag, q[:, :, idx], k, v, S, r, hi64=True, **launch)


# ----------------------------------------------------------------------------- timing
def add_row(shape: str, impl: str, ms: float, flops: float, note: str = "", **extra) -> None:
    tf = flops / (ms * 1e-3) / 1e12
    ROWS.append({"shape": shape, "impl": impl, "ms": ms, "tflops": tf, "note": note, **extra})
    print(f"[time] {shape:30s} {impl:40s} {ms:9.3f} ms {tf:7.1f} TF/s {note}")


def time_shape(S: int, r_q: int, r_kv: int, *, heads: int = H, head_dim: int = D, candidates=()) -> None:
    global RUNNING
    Pp, S_eff = (40, 6) if CPU else (P, S)
    dt = lowp(torch.bfloat16)
    q, k, v = video_like_qkv(1, heads, S_eff, Pp, head_dim, dtype=dt, device=dev(), packed=True, seed=S + r_kv)
    qm = q[:, :, ::r_q].contiguous()  # Lq = N / r_q queries, contiguous as merge writes them
    Lq, n_kept = qm.shape[2], (S_eff + r_kv - 1) // r_kv
    flops = 4.0 * heads * Lq * n_kept * Pp * head_dim
    shape = f"S={S_eff} r_q={r_q} r_kv={r_kv} D={head_dim}"
    scale = head_dim**-0.5
    out = torch.empty_like(qm)
    kg, vg = kept_frames(k, S_eff, r_kv).contiguous(), kept_frames(v, S_eff, r_kv).contiguous()
    ref = None
    for name in ("cudnn", "flash"):
        fn = F.scaled_dot_product_attention if CPU else sdpa_with(name)
        try:
            y = fn(qm, kg, vg, scale=scale)
            sync(f"{shape} {name}")
            ref = y if ref is None else ref
            row = f"{name} SDPA (gathered K/V)"
            add_row(shape, row, ms_bench(lambda fn=fn: fn(qm, kg, vg, scale=scale), f"{shape} {row}"), flops)
        except Exception as e:
            print(f"[time] {shape} {name}: unavailable ({type(e).__name__}: {str(e)[:200]})")
    ref = F.scaled_dot_product_attention(qm, kg, vg, scale=scale) if ref is None else ref

    def ours(ws_config=None, **launch):
        if ws_config is not None:  # a schedule variant of the warp-specialized kernel, launched directly
            c = tfa._log2_scale(scale)
            return lambda: tfa._ws.frame_stride_attention_ws(
                qm, k, v, out, None, num_frames=S_eff, r_kv=r_kv, qk_scale_log2=c, config=ws_config
            )
        return lambda: tfa.frame_stride_attention(qm, k, v, num_frames=S_eff, r_kv=r_kv, scale=scale, out=out, **launch)

    use_tma = tfa._tma_available(qm.device) and tfa._tma_ok(qm, k, v, out)
    cfg = tfa._default_config(qm, use_tma)
    label = f"{cfg['BLOCK_M']}x{cfg['BLOCK_N']} w{cfg['num_warps']} s{cfg['num_stages']} r{cfg['maxnreg']}"
    if not CPU and tfa._runs_warp_specialized("auto", qm, use_tma, None):
        label = "warp-specialized (Gluon)"
    runs = [(f"ours default {label}", {})]
    if "Gluon" in label:  # the Triton kernel stays the yardstick of the warp-specialized one
        runs.append(("ours Triton kernel", {"kernel": "triton"}))
    schedule = {}  # run name -> the warp-specialized kernel's (UNROLL, FMA_EVERY)
    if not CPU and tfa._warp_specialized_unsupported(qm, True, None) is None:
        current = tfa._ws.ws_config(head_dim)
        runs.append(("ours warp-specialized (Gluon)", {"kernel": "warp_specialized"}))
        schedule["ours warp-specialized (Gluon)"] = (current["UNROLL"], current["FMA_EVERY"])
        # Schedule variants: steps per loop iteration (2 leaves no register moves at the back edge) and one exp2
        # in FMA_EVERY on the FMA pipe instead of the MUFU unit (0: none).
        for unroll, fma_every in ((1, 0), (2, 0), (2, 8), (2, 16)):
            variant = {**tfa._ws.ws_config(head_dim), "UNROLL": unroll, "FMA_EVERY": fma_every}
            if variant != tfa._ws.ws_config(head_dim):
                on_fma = f"1/{fma_every}" if fma_every else "none"
                runs.append((f"ours ws unroll {unroll}, exp2 on FMA {on_fma}", {"ws_config": variant}))
                schedule[runs[-1][0]] = (unroll, fma_every)
    all_runs = runs + list(candidates)
    for i, (name, launch) in enumerate(all_runs):
        if out_of_time(f"{shape} {name}"):
            SKIPPED.extend((shape, n) for n, _ in all_runs[i:])
            break
        # A variant that faults (an illegal address) poisons the context: what was timed is still reported.
        RUNNING = (shape, name)
        try:
            out.fill_(float("nan"))
            ours(**launch)()
            sync(f"{shape} {name}")
            err = (out.float() - ref.float()).abs().max().item()
            ok = bool(torch.isfinite(out).all()) and err < 2e-2
            if not ok:
                record(f"{shape} {name} vs SDPA", False, f"max |ours - SDPA bf16| = {err:.3e}")
            ws = {"ws_schedule": schedule[name]} if name in schedule else {}
            ms = ms_bench(ours(**launch), f"{shape} {name}")
            add_row(shape, name, ms, flops, f"|ours - SDPA| {err:.1e}", ok=ok, **ws)
        except Exception as e:
            SKIPPED.append((shape, name))
            record(f"{shape} {name}", False, f"{type(e).__name__}: {str(e)[:200]}")
        finally:
            RUNNING = None


def decision(rows: list[dict], skipped: list[tuple[str, str]] = ()) -> list[str]:
    """Per shape: the fastest warp-specialized schedule that matched SDPA, against cuDNN and the Triton kernel;
    then, of the schedules that matched on every timed D = 64 shape, the fastest in all, and whether it beat the
    Triton kernel on each of them (what decides the Gluon forward's default and its ``ws_config``). ``skipped``:
    the (shape, run) pairs not timed (out of time, or raised); a D = 64 shape missing any run is left out of
    the choice across shapes, and a shape none of whose schedules was timed says so."""
    if not any("ws_schedule" in r for r in rows):
        return ["[decision] the warp-specialized kernel ran on no shape here"]
    lines, d64 = [], {}  # d64: shape -> ({schedule: ms}, the Triton kernel's ms or None)
    incomplete = {shape for shape, _ in skipped}
    # The timed shapes (those with an SDPA anchor): one where every schedule raised has no schedule row at all.
    for shape in dict.fromkeys(r["shape"] for r in rows if r["impl"].startswith(("cudnn", "flash"))):
        these = [r for r in rows if r["shape"] == shape]
        if not any("ws_schedule" in r for r in these) and shape in incomplete:
            lines.append(f"[decision] {shape}: no warp-specialized schedule was timed (budget or errors)")
            continue
        if shape in incomplete:
            lines.append(
                f"[decision] {shape}: not every run was timed ({', '.join(n for sh, n in skipped if sh == shape)})"
            )
        cudnn = next((r["ms"] for r in these if r["impl"].startswith("cudnn")), None)
        triton_ms = next((r["ms"] for r in these if r["impl"] == "ours Triton kernel"
                          or (r["impl"].startswith("ours default") and "Gluon" not in r["impl"])), None)  # fmt: skip
        ws = {tuple(r["ws_schedule"]): r for r in these if "ws_schedule" in r and r["ok"]}
        if shape.endswith("D=64") and shape not in incomplete:  # a schedule that failed on one shape is out
            d64[shape] = ({key: r["ms"] for key, r in ws.items()}, triton_ms)
        if not ws:
            lines.append(f"[decision] {shape}: no warp-specialized schedule matched SDPA")
            continue
        (unroll, fma_every), best = min(ws.items(), key=lambda kv: kv[1]["ms"])
        vs = [f"{cudnn / best['ms']:.2f}x cuDNN's throughput"] if cudnn else []
        vs += [f"{triton_ms / best['ms']:.2f}x the Triton kernel's"] if triton_ms else []
        lines.append(
            f"[decision] {shape}: fastest passing schedule UNROLL={unroll} FMA_EVERY={fma_every}: {best['ms']:.2f} ms, "
            f"{best['tflops']:.0f} TF/s = {', '.join(vs)} (targets: 1.15x cuDNN at D=64, 1.0x at D=128)"
        )
    common = set.intersection(*(set(times) for times, _ in d64.values())) if d64 else set()
    if d64 and not common:
        lines.append(f"[decision] D=64, {len(d64)} shapes: no schedule matched SDPA on all of them")
    if common:
        (unroll, fma_every) = key = min(common, key=lambda k: sum(times[k] for times, _ in d64.values()))
        beats = all(t is not None and times[key] < t for times, t in d64.values())
        lines.append(
            f"[decision] D=64, {len(d64)} shapes: UNROLL={unroll} FMA_EVERY={fma_every} is fastest in all "
            f"({sum(times[key] for times, _ in d64.values()):.1f} ms); faster than the Triton kernel on each: {beats}"
        )
    return lines


def cold_start() -> None:
    """Wall time of the first call at a new S (warm process, same P/D/dtype) vs the steady call."""
    if out_of_time("cold start"):
        return
    Pp = 40 if CPU else P
    scale = D**-0.5
    for S in (200, 201):
        S_eff = S - 194 if CPU else S
        q, k, v = video_like_qkv(1, H, S_eff, Pp, D, dtype=lowp(torch.bfloat16), device=dev(), packed=True, seed=S)
        qm = q[:, :, ::2].contiguous()

        def call(qm=qm, k=k, v=v, S_eff=S_eff):
            return tfa.frame_stride_attention(qm, k, v, num_frames=S_eff, r_kv=5, scale=scale)

        sync()
        t = time.perf_counter()
        call()
        sync()
        first = (time.perf_counter() - t) * 1e3
        steady = ms_bench(call)
        what = "first call of the process (compiles)" if S == 200 else "first call at a new frame count"
        print(f"[cold] S={S_eff}: {what}: {first:.1f} ms, steady {steady:.2f} ms ({first / steady:.2f}x)")
        ROWS.append({"shape": f"S={S_eff} r_kv=5", "impl": f"cold: {what}", "ms": first, "tflops": 0.0, "note": ""})
        if S == 201 and not CPU:
            record("cold start", first <= 1.1 * steady + 2.0, f"first {first:.1f} ms vs steady {steady:.2f} ms")


def main() -> None:
    global CPU, BUDGET_S, REPORT
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.environ.get("OUT", "bench/out"))
    ap.add_argument("--cpu-dry-run", action="store_true")
    ap.add_argument("--skip-parity", action="store_true")
    ap.add_argument("--budget-s", type=float, default=150.0)
    ap.add_argument("--candidates", action="store_true", help="also time the tile/schedule candidates (D=64 and D=128)")
    ap.add_argument(
        "--gluon",
        action="store_true",
        help="the warp-specialized kernel's run: skip the cold start and the small parity cases (Triton kernel only)",
    )
    args = ap.parse_args()
    CPU, BUDGET_S = args.cpu_dry_run, args.budget_s
    if not CPU and not torch.cuda.is_available():
        raise SystemExit("needs a CUDA GPU (or --cpu-dry-run on a CPU)")
    os.makedirs(args.out, exist_ok=True)
    if CPU:
        name = "cpu (dry run)"
    else:
        import triton

        name = torch.cuda.get_device_name()
        print(f"device: {name}; torch {torch.__version__}; triton {triton.__version__}; "
              f"capability {torch.cuda.get_device_capability()}")  # fmt: skip
    torch.manual_seed(0)
    REPORT = lambda: report(args, name)  # noqa: E731
    try:
        run_all(args)
    except BaseException:
        traceback.print_exc()
        raise
    finally:  # a faulting kernel or a kill by the time box (SIGINT) still leaves the table and the decision
        report(args, name)


def run_all(args) -> None:
    if not args.gluon:
        cold_start()  # first: it needs a process that has not compiled the kernel yet
    if not args.skip_parity:
        parity_vggt()
        if not args.gluon:
            parity_small()
        print(f"[parity] done at {time.time() - T_START:.0f}s")

    # Candidates beside the default: q left in shared memory for the scores' dot (no elementwise op on it), which
    # frees the registers ptxas needs to pipeline the wgmma k-steps instead of waiting after each one.
    def smem_q(*tile, **kw):
        return {"config": tfa._cfg(*tile, q_in_registers=False, **kw)}

    d64 = [
        ("q smem 128x128 w8 s2 r128", smem_q(128, 128, 8, 2, maxnreg=128)),
        ("q smem 64x128 w4 s2", smem_q(64, 128, 4, 2)),
        ("q smem 128x64 w8 s2", smem_q(128, 64, 8, 2)),
        ("q smem 64x64 w4 s2", smem_q(64, 64, 4, 2)),
        ("q smem 128x128 w8 s1 r128", smem_q(128, 128, 8, 1, maxnreg=128)),
    ]
    for S, r_q, r_kv in ((200, 2, 5), (1000, 4, 25), (1000, 4, 75)):
        if not out_of_time(f"S={S} r_kv={r_kv}"):
            time_shape(S, r_q, r_kv, candidates=d64 if args.candidates else ())
    d128 = [
        ("q smem 128x64 w8 s2", smem_q(128, 64, 8, 2)),
        ("q smem 64x64 w4 s2", smem_q(64, 64, 4, 2)),
        ("q smem 128x32 w8 s2", smem_q(128, 32, 8, 2)),
        ("q smem 128x64 w8 s1 r128", smem_q(128, 64, 8, 1, maxnreg=128)),
    ]
    if not out_of_time("D=128"):
        time_shape(200, 2, 5, heads=8, head_dim=128, candidates=d128 if args.candidates else [])


def report(args, name: str) -> None:
    with open(os.path.join(args.out, "gpu_attention.json"), "w") as f:
        json.dump({"device": name, "rows": ROWS, "checks": CHECKS}, f, indent=1)
    fails = [c for c in CHECKS if not c[1]]
    print(f"\n== {name} == total {time.time() - T_START:.0f}s; checks {len(CHECKS) - len(fails)}/{len(CHECKS)} ok")
    for tag, _, detail in fails:
        print(f"FAIL {tag}: {detail}")
    print(f"{'shape':30s} {'impl':40s} {'ms':>9s} {'TF/s':>7s}")
    for r in ROWS:
        print(f"{r['shape']:30s} {r['impl']:40s} {r['ms']:9.3f} {r['tflops']:7.1f}")
    print("\n".join(decision(ROWS, SKIPPED)))
    if fails:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
