"""One-call GPU parity + timing of the Triton frame-stride attention against cuDNN and flash SDPA.

Usage (device machine): ``PYTHONPATH=$PWD PYTHONUNBUFFERED=1 python bench/gpu_attention.py --out $OUT``
Default (fits bench/gpu_all.sh's 100 s stage): the main parity cases, 7 variants at S=200, the fastest of
them at both S=1000 shapes, budget 85 s. ``--full``: every parity case and variant plus the autotuned entry
point at every shape (~200 s, budget 270 s). The budget guard stops starting new work so that the final
table always prints.
Check the script itself on a CPU first: ``TRITON_INTERPRET=1 python bench/gpu_attention.py --cpu-dry-run``.

1. Parity (NaN-poisoned ``out=``): bf16/fp16 at VGGT shapes (B=1, H=16, D=64, P=1374, S=200, r_kv=5, Lq=N/2),
   odd shapes (P not a multiple of the tile, Lq ragged, B>1, D=32/128, r_kv > S, fp32, packed qkv, pointer
   path), every timed variant, and a packed S=1000 case whose in-kernel offsets pass 2^31.
2. Timing (median of CUDA-event timed runs via do_bench), side by side in one process: S=200 r_q=2 r_kv=5;
   S=1000 r_q=4 r_kv=25; S=1000 r_q=4 r_kv=75. Lq = N / r_q queries; ours reads the full K/V, cuDNN and flash
   SDPA read a pre-gathered copy (the gather's own time is reported too). FLOPs = 4 * B * H * Lq * Lkv * D.
   Explicit kernel variants are timed at the first shape; the autotuned entry point at every shape.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch
import torch.nn.functional as F

from spark3r_kernels.reference.attention import kept_frames
from spark3r_kernels.synthetic import video_like_qkv
from spark3r_kernels.triton import attention as tfa

H, D, P = 16, 64, 1374
ATOL = {torch.float32: 2e-5, torch.float16: 2e-3, torch.bfloat16: 1.6e-2}
CPU = False  # --cpu-dry-run
ROWS: list[dict] = []
FAILS: list[str] = []
T_START = time.time()
BUDGET_S = 85.0  # --budget-s: stop starting new work after this many seconds, so the table always prints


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


def sync() -> None:
    if not CPU:
        torch.cuda.synchronize()


def ms_bench(fn, warmup: int = 100, rep: int = 400) -> float:
    if CPU:
        t = time.perf_counter()
        fn()
        return (time.perf_counter() - t) * 1e3
    import triton.testing

    return triton.testing.do_bench(fn, warmup=warmup, rep=rep, return_mode="median")


def sdpa_with(backend_name: str | None):
    """SDPA restricted to one backend (None: PyTorch's default choice)."""
    if backend_name is None or CPU:
        return lambda q, k, v, scale=None: F.scaled_dot_product_attention(q, k, v, scale=scale)
    from torch.nn.attention import SDPBackend, sdpa_kernel

    be = {"cudnn": SDPBackend.CUDNN_ATTENTION, "flash": SDPBackend.FLASH_ATTENTION}[backend_name]

    def run(q, k, v, scale=None):
        with sdpa_kernel(be):
            return F.scaled_dot_product_attention(q, k, v, scale=scale)

    return run


# ----------------------------------------------------------------------------- parity
# Large parity cases without --full run one fixed config (the autotuner would spend ~25 s per dtype).
BIG_PARITY_LAUNCH: dict = {}


def check(tag: str, q, k, v, S: int, r_kv: int, *, scale=None, hi64: bool = False, **launch) -> None:
    """Kernel into a NaN-poisoned out, vs fp32 (or fp64) SDPA on gathered K/V and SDPA in q's dtype."""
    s = q.shape[-1] ** -0.5 if scale is None else scale
    out = torch.full(q.shape, float("nan"), dtype=q.dtype, device=q.device)
    try:
        tfa.frame_stride_attention(q, k, v, num_frames=S, r_kv=r_kv, scale=s, out=out, **launch)
        sync()
    except Exception as e:  # a variant that does not compile is reported, not fatal
        FAILS.append(f"{tag}: {type(e).__name__}: {str(e)[:300]}")
        print(f"[parity] {tag}: ERROR {type(e).__name__}: {str(e)[:300]}")
        return
    kk, vv = kept_frames(k, S, r_kv), kept_frames(v, S, r_kv)
    hd = torch.float64 if hi64 else torch.float32
    hi = F.scaled_dot_product_attention(q.to(hd), kk.to(hd), vv.to(hd), scale=s)
    # fp32 inputs: the yardstick is the fp64 reference itself (ATOL alone).
    lo = hi.float() if q.dtype == torch.float32 else F.scaled_dot_product_attention(q, kk, vv, scale=s)
    finite = bool(torch.isfinite(out).all())
    err = (out.to(hd) - hi).abs().max().item()
    base = (lo.to(hd) - hi).abs().max().item()
    tol = 2 * base + ATOL[q.dtype]
    rel = ((out.to(hd) - hi).norm() / hi.norm()).item()
    ok = finite and err <= tol
    if not ok:
        FAILS.append(f"{tag}: finite={finite} err={err:.3e} tol={tol:.3e}")
    verdict = "ok  " if ok else "FAIL"
    print(f"[parity] {verdict} {tag}: max err {err:.3e} (ref in {str(q.dtype)[6:]}: {base:.3e}), rel {rel:.2e}")
    del out, hi, lo, kk, vv


def parity_small(full: bool = True) -> None:
    g = torch.Generator(device="cpu").manual_seed(0)
    cases = [
        # (B, Hh, S, Pp, Dd, r_kv, Lq, dtype, packed, launch)
        (2, 3, 7, 1000, 64, 3, 777, torch.bfloat16, True, {}),
        (2, 3, 7, 1000, 64, 3, 777, torch.bfloat16, True, {"use_tma": False}),
        (2, 3, 7, 1000, 64, 2, 777, torch.float16, False, {}),
        (1, 2, 5, 333, 128, 2, 500, torch.float16, False, {}),
        (1, 2, 5, 333, 128, 2, 500, torch.bfloat16, True, {}),
        (1, 2, 9, 200, 32, 1, 1000, torch.bfloat16, False, {}),
        (1, 1, 3, 129, 64, 9, 65, torch.float32, False, {}),
        (1, 2, 4, 256, 64, 3, 300, torch.float32, True, {}),
        (1, 2, 1, 1374, 64, 1, 1374, torch.bfloat16, False, {}),
    ]
    # Without --full: the cases that differ most (pointer path, fp16, D=128, D=32, fp32, one frame).
    for B, Hh, S, Pp, Dd, r, Lq, dt, packed, launch in cases if full else [cases[i] for i in (0, 1, 2, 3, 5, 6, 8)]:
        if CPU:
            S, Pp, Lq = min(S, 3), min(Pp, 40), min(Lq, 37)
        q, k, v = video_like_qkv(B, Hh, S, Pp, Dd, dtype=lowp(dt), device=dev(), packed=packed, seed=Dd + r)
        idx = torch.randperm(S * Pp, generator=g)[:Lq].sort().values.to(dev())
        qm = q[:, :, idx]  # any Lq: a sorted random subset of the tokens
        tag = f"B={B} H={Hh} S={S} P={Pp} D={Dd} r_kv={r} Lq={Lq} {str(dt)[6:]} packed={packed} {launch}"
        check(tag, qm, k, v, S, r, hi64=True, **launch)
        del q, k, v, qm


def parity_int64() -> None:
    """Packed S=1000 qkv: v's element offsets reach 3*H*N*D ~ 4.2e9; q is a strided view spanning all of N."""
    S = 3 if CPU else 1000
    Pp = 40 if CPU else P
    q, k, v = video_like_qkv(1, H, S, Pp, D, dtype=lowp(torch.bfloat16), device=dev(), packed=True, seed=5)
    step = 7 if CPU else 167
    qv = q[:, :, ::step]
    print(f"[parity] int64 case: max element offset of v = {v.storage_offset() + v.stride(2) * (v.shape[2] - 1):,}")
    check(f"packed S={S} r_kv=25 q[:, :, ::{step}] (offsets past 2^31)", qv, k, v, S, 25, **BIG_PARITY_LAUNCH)
    del q, k, v, qv
    if not CPU:
        torch.cuda.empty_cache()


# ----------------------------------------------------------------------------- timing
def _v(
    name: str,
    bm: int,
    bn: int,
    w: int,
    st: int,
    flat: int = 0,
    maxnreg: int | None = None,
    tma: bool = True,
    fast=False,
):
    cfg = {"BLOCK_M": bm, "BLOCK_N": bn, "num_warps": w, "num_stages": st, "FLAT": flat, "maxnreg": maxnreg}
    if fast:
        cfg["FAST_EXP"] = True
    return (name, cfg, tma)


# FLAT: 0 loop nest (frames, tiles), 1 one flat loop, 2 flat with the next QK issued early, 3 flat with the
# mask behind a branch. r128 = maxnreg 128
# (two 8-warp programs per SM). 256-row query tiles halve the K/V traffic from L2 per FLOP.
VARIANTS = [
    _v("nested tma 128x128 w8 s2", 128, 128, 8, 2),
    _v("nested tma 128x128 w8 s3", 128, 128, 8, 3),
    _v("flat tma 128x128 w8 s3", 128, 128, 8, 3, flat=1),
    _v("flat tma 128x128 w8 s2 r128", 128, 128, 8, 2, flat=1, maxnreg=128),
    _v("flat tma 128x128 w8 s3 r128", 128, 128, 8, 3, flat=1, maxnreg=128),
    _v("flat2 tma 128x128 w8 s2", 128, 128, 8, 2, flat=2),
    _v("flat3 tma 128x128 w8 s2 r128", 128, 128, 8, 2, flat=3, maxnreg=128),
    _v("flat3 tma 128x128 w8 s3", 128, 128, 8, 3, flat=3),
    _v("flat3 tma 256x128 w8 s2", 256, 128, 8, 2, flat=3),
    _v("flat tma 128x128 w8 s2 r128 ex2-half2", 128, 128, 8, 2, flat=1, maxnreg=128, fast=True),
    _v("nested tma 128x64 w4 s3", 128, 64, 4, 3),
    _v("flat tma 128x64 w4 s3", 128, 64, 4, 3, flat=1),
    _v("flat tma 64x128 w4 s2 r168", 64, 128, 4, 2, flat=1, maxnreg=168),
    _v("nested tma 256x64 w8 s3", 256, 64, 8, 3),
    _v("flat tma 256x64 w8 s2", 256, 64, 8, 2, flat=1),
    _v("flat tma 256x128 w8 s2", 256, 128, 8, 2, flat=1),
    _v("nested ptr 128x128 w8 s3", 128, 128, 8, 3, tma=False),
]

QUICK_VARIANTS = {
    "nested tma 128x128 w8 s2",
    "nested tma 128x128 w8 s3",
    "flat tma 128x128 w8 s2 r128",
    "flat3 tma 128x128 w8 s2 r128",
    "flat3 tma 256x128 w8 s2",
    "flat tma 256x64 w8 s2",
    "nested ptr 128x128 w8 s3",
}
SHAPES = [(200, 2, 5), (1000, 4, 25), (1000, 4, 75)]


def add_row(shape: str, impl: str, ms: float, flops: float, note: str = "") -> None:
    tf = flops / (ms * 1e-3) / 1e12
    ROWS.append({"shape": shape, "impl": impl, "ms": ms, "tflops": tf, "note": note})
    print(f"[time] {shape:28s} {impl:44s} {ms:9.3f} ms {tf:7.1f} TF/s {note}")


def time_shape(S: int, r_q: int, r_kv: int, variants: list, *, autotune: bool, dtype=torch.bfloat16) -> dict:
    """Baselines, then (optionally) the autotuned entry point, then each explicit variant; returns variant -> ms."""
    timed: dict[str, float] = {}
    Pp = 40 if CPU else P
    S_eff = 6 if CPU else S
    t0 = time.time()
    q, k, v = video_like_qkv(1, H, S_eff, Pp, D, dtype=lowp(dtype), device=dev(), packed=True, seed=S + r_kv)
    N = S_eff * Pp
    qm = q[:, :, ::r_q].contiguous()  # Lq = N / r_q realistic queries, contiguous as a merge writes them
    kc, vc = k.contiguous(), v.contiguous()
    Lq = qm.shape[2]
    n_kept = (S_eff + r_kv - 1) // r_kv
    Lkv = n_kept * Pp
    flops = 4.0 * H * Lq * Lkv * D
    shape = f"S={S_eff} r_q={r_q} r_kv={r_kv}"
    print(f"[time] {shape}: N={N} Lq={Lq} Lkv={Lkv} GFLOP={flops / 1e9:.0f} (data {time.time() - t0:.1f}s)")
    scale = D**-0.5
    out = torch.empty_like(qm)

    def ours(kk=kc, vv=vc, **launch):
        return lambda: tfa.frame_stride_attention(
            qm, kk, vv, num_frames=S_eff, r_kv=r_kv, scale=scale, out=out, **launch
        )

    # Baselines on pre-gathered K/V, and the gather they need.
    kg, vg = kept_frames(kc, S_eff, r_kv).contiguous(), kept_frames(vc, S_eff, r_kv).contiguous()
    ref_lo = None
    for name in ("cudnn", "flash"):
        fn = sdpa_with(name)
        try:
            y = fn(qm, kg, vg, scale)
            sync()
            if ref_lo is None:
                ref_lo = y
            add_row(shape, f"{name} SDPA (gathered K/V)", ms_bench(lambda fn=fn: fn(qm, kg, vg, scale)), flops)
        except Exception as e:
            print(f"[time] {shape} {name}: unavailable ({type(e).__name__}: {str(e)[:200]})")
    gather_ms = ms_bench(lambda: (kept_frames(kc, S_eff, r_kv).contiguous(), kept_frames(vc, S_eff, r_kv).contiguous()))
    ROWS.append({"shape": shape, "impl": "gather kept K/V (copy)", "ms": gather_ms, "tflops": 0.0, "note": ""})
    print(f"[time] {shape:28s} {'gather kept K/V (copy)':44s} {gather_ms:9.3f} ms")
    if ref_lo is None:
        ref_lo = F.scaled_dot_product_attention(qm, kg, vg, scale=scale)

    def verify(tag: str) -> bool:
        err = (out.float() - ref_lo.float()).abs().max().item()
        ok = bool(torch.isfinite(out).all()) and err < 2e-2
        if not ok:
            FAILS.append(f"{shape} {tag}: max |ours - SDPA bf16| = {err:.3e}")
        return ok

    if autotune and not out_of_time(f"{shape} autotuned"):
        # Autotuned public entry (what users get): the first call tunes, then time it.
        t1 = time.time()
        out.fill_(float("nan"))
        ours()()
        sync()
        tune_s = time.time() - t1
        ok = verify("autotuned")
        best_cfg = getattr(tfa._frame_stride_fwd_tuned, "best_config", None)
        add_row(shape, "ours autotuned (full K/V)", ms_bench(ours()), flops, f"tune {tune_s:.0f}s ok={ok} {best_cfg}")
        out.fill_(float("nan"))
        ours(kk=k, vv=v)()
        sync()
        ok = verify("autotuned packed")
        add_row(shape, "ours autotuned (packed qkv K/V)", ms_bench(ours(kk=k, vv=v)), flops, f"ok={ok}")

    for name, cfg, tma in variants:
        if CPU and cfg.get("FAST_EXP"):
            continue  # inline PTX: GPU only
        if out_of_time(f"{shape} {name}"):
            continue
        out.fill_(float("nan"))
        try:
            ours(_config=cfg, use_tma=tma)()
            sync()
        except Exception as e:
            FAILS.append(f"{shape} {name}: {type(e).__name__}: {str(e)[:200]}")
            print(f"[time] {shape} {name}: ERROR {type(e).__name__}: {str(e)[:200]}")
            continue
        ok = verify(name)
        ms = ms_bench(ours(_config=cfg, use_tma=tma))
        add_row(shape, name, ms, flops, f"ok={ok}")
        if ok:
            timed[name] = ms
    if variants and not out_of_time(f"{shape} packed-qkv K/V"):
        # The layout VGGT hands over (v a strided view of packed qkv), with the fastest variant.
        name, cfg, tma = min((v for v in variants if v[0] in timed), key=lambda v: timed[v[0]], default=variants[0])
        out.fill_(float("nan"))
        ours(kk=k, vv=v, _config=cfg, use_tma=tma)()
        sync()
        ok = verify(name + " packed")
        add_row(
            shape, name + " (packed qkv K/V)", ms_bench(ours(kk=k, vv=v, _config=cfg, use_tma=tma)), flops, f"ok={ok}"
        )
    if not CPU:
        torch.cuda.empty_cache()
    return timed


def main() -> None:
    global CPU
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.environ.get("OUT", "bench/out"))
    ap.add_argument("--cpu-dry-run", action="store_true")
    ap.add_argument("--skip-parity", action="store_true")
    ap.add_argument(
        "--full",
        action="store_true",
        help="every parity case and variant, the autotuned entry point at every shape (~200 s; default ~80 s)",
    )
    ap.add_argument("--budget-s", type=float, default=None, help="default: 270 with --full, else 85")
    args = ap.parse_args()
    CPU = args.cpu_dry_run
    globals()["BUDGET_S"] = args.budget_s if args.budget_s is not None else (270.0 if args.full else 85.0)
    os.makedirs(args.out, exist_ok=True)
    t0 = time.time()
    if not CPU:
        import triton

        name = torch.cuda.get_device_name()
        cap = torch.cuda.get_device_capability()
        print(f"device: {name}; torch {torch.__version__}; triton {triton.__version__}; capability {cap}")
    else:
        name = "cpu (dry run)"
    torch.manual_seed(0)
    if not args.full:
        BIG_PARITY_LAUNCH["_config"] = dict(tfa._HALF_DEFAULT)
    if not args.skip_parity:
        # VGGT parity: S=200, r_kv=5, Lq=N/2 (every other token), bf16 and fp16.
        Sv = 4 if CPU else 200
        Pv = 40 if CPU else P
        for dt in (torch.bfloat16, torch.float16):
            q, k, v = video_like_qkv(1, H, Sv, Pv, D, dtype=lowp(dt), device=dev(), packed=True, seed=1)
            check(f"VGGT S={Sv} r_kv=5 Lq=N/2 {str(dt)[6:]} packed", q[:, :, ::2], k, v, Sv, 5, **BIG_PARITY_LAUNCH)
            if args.full or dt == torch.bfloat16:
                qc, kc, vc = q[:, :, ::2].contiguous(), k.contiguous(), v.contiguous()
                check(f"VGGT S={Sv} r_kv=5 Lq=N/2 {str(dt)[6:]} contiguous", qc, kc, vc, Sv, 5, **BIG_PARITY_LAUNCH)
            del q, k, v
        parity_small(full=args.full)
        parity_int64()
        print(f"[parity] done in {time.time() - t0:.0f}s")
    # Explicit variants at S=200 first (they pick the variant timed at S=1000), then the 1,000-frame shapes.
    variants = VARIANTS if args.full else [v for v in VARIANTS if v[0] in QUICK_VARIANTS]
    timed = {}
    if not out_of_time("S=200 variants"):
        timed = time_shape(*SHAPES[0], variants, autotune=args.full)
    best = [v for v in variants if v[0] == min(timed, key=timed.get)] if timed else variants[:1]
    for S, r_q, r_kv in SHAPES[1:]:
        if not out_of_time(f"S={S} r_q={r_q} r_kv={r_kv}"):
            time_shape(S, r_q, r_kv, best, autotune=args.full)
    with open(os.path.join(args.out, "gpu_attention.json"), "w") as f:
        json.dump({"device": name, "rows": ROWS, "fails": FAILS}, f, indent=1)
    print(f"\n== {name} == total {time.time() - t0:.0f}s; failures: {len(FAILS)}")
    for fl in FAILS:
        print("FAIL", fl)
    print(f"{'shape':26s} {'impl':44s} {'ms':>9s} {'TF/s':>7s}")
    for r in ROWS:
        print(f"{r['shape']:26s} {r['impl']:44s} {r['ms']:9.3f} {r['tflops']:7.1f}")
    if FAILS:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
