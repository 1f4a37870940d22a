"""GPU parity and timing of the fused backward of asym_sdpa (Triton), at VGGT shapes.

    python bench/gpu_backward.py               # both shapes, parity + timing + memory (< 3 min on one H100)
    python bench/gpu_backward.py --quick       # S=200 only
    python bench/gpu_backward.py --sweep       # also time every backward tile candidate at S=200 (bf16)
    python bench/gpu_backward.py --no-tune     # default tiles only (no autotuning on a fresh machine)

Shapes: H=16, D=64, P=1374 (5 special + 37x37 patches), B=1; S=200 with r_q=2, r_kv=5 and S=1000 with
r_q=4, r_kv=25. q, k, v are views of one packed (B, N, 3, H, D) buffer, as VGGT's qkv linear makes them.

1. Parity (bf16 and fp16): gradients of unmerge(attention(merge(q))) with respect to q, k, v through the fused
   path vs autograd through the reference with the same plan, by flash-attention's 2x rule (error vs the fp32
   reference at most twice the reference's own error in the low dtype, plus ATOL); dK/dV rows of pruned frames
   exactly zero. The fp32 reference at S=1000 runs on --parity-heads heads (default 4) to bound its time.
2. Timing (bf16, CUDA events, median of --reps): frame-stride attention backward vs cuDNN SDPA backward on the
   pre-gathered reduced problem (merged q, gathered kept K/V), and the whole asym_sdpa forward+backward
   (matching, merge, attention, unmerge and their backward) vs cuDNN forward+backward of the reduced problem.
3. Memory beyond the saved tensors: peak allocated during the backward minus what was allocated before it
   minus the gradients it returns, as a fraction of q's size (B*H*N*D elements).
Prints a short table per section; every section runs even if an earlier one fails.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
import traceback

import torch
import torch.nn.functional as F

import spark3r_kernels as sk
from spark3r_kernels import reference as ref
from spark3r_kernels.autograd_fused import _attention_forward, _forward_returns_lse, asym_sdpa_fused_train
from spark3r_kernels.synthetic import video_like_qkv
from spark3r_kernels.triton import attention_backward as ab

H, D, P, B = 16, 64, 1374, 1
CASES = {"S=200": (200, 2, 5), "S=1000": (1000, 4, 25)}
DEVICE = "cuda"
TIMING_DTYPE = torch.bfloat16
PARITY_DTYPES = (torch.bfloat16, torch.float16)
ATOL = {torch.float16: 2e-3, torch.bfloat16: 1.6e-2}


def _empty_cache() -> None:
    if DEVICE == "cuda":
        torch.cuda.empty_cache()


def _sync() -> None:
    if DEVICE == "cuda":
        torch.cuda.synchronize()


def _cuda_time(fn, reps: int) -> float:
    """Median milliseconds of ``fn()`` over ``reps`` runs after one warm-up run."""
    fn()
    _sync()
    if DEVICE != "cuda":  # --cpu-smoke: wall clock
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
        return statistics.median(times)
    times = []
    for _ in range(reps):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        torch.cuda.synchronize()
        times.append(start.elapsed_time(end))
    return statistics.median(times)


def _packed_leaf(S: int, heads: int, dtype: torch.dtype, seed: int = 0):
    """A (B, N, 3, H, D) leaf and its q, k, v views (token stride 3*H*D)."""
    q, _, _ = video_like_qkv(B, heads, S, P, D, dtype=dtype, packed=True, seed=seed, device=DEVICE)
    # q is the first slice of the packed buffer (storage offset 0): view the whole buffer through it.
    assert q.storage_offset() == 0 and q.stride(2) == 3 * heads * D
    base = q.as_strided((B, S * P, 3, heads, D), (S * P * 3 * heads * D, 3 * heads * D, heads * D, D, 1))
    leaf = base.detach().clone().requires_grad_()
    views = leaf.permute(2, 0, 3, 1, 4).unbind(0)
    return leaf, views


def _reference(q, k, v, plan, S, r_kv, scale):
    y = ref.frame_stride_attention(ref.merge(q, plan), k, v, num_frames=S, r_kv=r_kv, scale=scale)
    return ref.unmerge(y, plan)


def _plan(q: torch.Tensor, S: int, r_q: int):
    with torch.no_grad():
        return sk.plan_merge(q.detach(), num_frames=S, r_q=r_q, backend="triton")


def _pruned(S: int, r_kv: int) -> torch.Tensor:
    return ((torch.arange(S * P, device=DEVICE) // P) % r_kv) != 0


# ----------------------------------------------------------------------------- 1. parity
def parity(name: str, dtype: torch.dtype, heads: int) -> list[tuple]:
    S, r_q, r_kv = CASES[name]
    scale = D**-0.5
    leaf, (q, k, v) = _packed_leaf(S, heads, dtype, seed=1)
    plan = _plan(q, S, r_q)
    gen = torch.Generator(device=DEVICE).manual_seed(2)
    dout = torch.randn(q.shape, generator=gen, device=DEVICE).to(dtype)
    out = asym_sdpa_fused_train(q, k, v, plan, num_frames=S, r_kv=r_kv, scale=scale)
    out.backward(dout)
    got = leaf.grad.permute(2, 0, 3, 1, 4).unbind(0)
    pruned = _pruned(S, r_kv)
    zero_ok = bool((got[1][:, :, pruned] == 0).all() and (got[2][:, :, pruned] == 0).all())
    rows = []
    outs = {}
    for cast in (torch.float32, dtype):
        leaves = [t.detach().to(cast).requires_grad_() for t in (q, k, v)]
        o = _reference(*leaves, plan, S, r_kv, scale)
        o.backward(dout.to(cast))
        outs[cast] = (o.detach(), [t.grad for t in leaves])
        del leaves, o
    (o_hi, g_hi), (o_lo, g_lo) = outs[torch.float32], outs[dtype]
    for label, x, hi, lo in [("out", out.detach(), o_hi, o_lo)] + list(
        zip(("dq", "dk", "dv"), got, g_hi, g_lo, strict=True)
    ):
        err = (x.float() - hi).abs().max().item()
        base = (lo.float() - hi).abs().max().item()
        tol = 2 * base + ATOL[dtype]
        finite = bool(torch.isfinite(x).all())
        rows.append((name, str(dtype).removeprefix("torch."), heads, label, err, tol, finite and err <= tol))
    rows.append((name, str(dtype).removeprefix("torch."), heads, "pruned dK/dV == 0", 0.0, 0.0, zero_ok))
    return rows


# ----------------------------------------------------------------------------- 2./3. timing and memory
def timing(name: str, reps: int) -> list[tuple]:
    S, r_q, r_kv = CASES[name]
    dtype, scale = TIMING_DTYPE, D**-0.5
    leaf, (q, k, v) = _packed_leaf(S, H, dtype, seed=3)
    plan = _plan(q, S, r_q)
    q_m = sk.merge(q.detach(), plan, backend="triton")
    kd, vd = k.detach(), v.detach()
    out, lse = _attention_forward(q_m, kd, vd, S, r_kv, scale)
    Lq, Lkv = q_m.shape[2], math.ceil(S / r_kv) * P
    gen = torch.Generator(device=DEVICE).manual_seed(4)
    dout_m = torch.randn(q_m.shape, generator=gen, device=DEVICE).to(dtype)
    dout = torch.randn(q.shape, generator=gen, device=DEVICE).to(dtype)
    flops_bwd = 2.5 * 4 * B * H * Lq * Lkv * D  # 5 matmuls of 2*Lq*Lkv*D FLOPs (FlashAttention's count)
    flops_fwd = 4 * B * H * Lq * Lkv * D
    rows = []

    def ours_bwd():
        return ab.frame_stride_attention_backward(q_m, kd, vd, out, dout_m, lse, num_frames=S, r_kv=r_kv, scale=scale)

    t0 = time.perf_counter()
    ours_bwd()  # first call: autotuning of the backward kernels above 2^30 scores
    _sync()
    first = time.perf_counter() - t0
    t_ours = _cuda_time(ours_bwd, reps)
    rows.append(
        (name, "attention bwd: Triton frame-stride", t_ours, flops_bwd / t_ours / 1e9, f"first call {first:.1f} s")
    )

    # cuDNN on the pre-gathered reduced problem (merged q, gathered kept K/V, all contiguous).
    qg = q_m.detach().contiguous().requires_grad_()
    kg = ref.kept_frames(kd, S, r_kv).contiguous().requires_grad_()
    vg = ref.kept_frames(vd, S, r_kv).contiguous().requires_grad_()
    try:
        from torch.nn.attention import SDPBackend, sdpa_kernel

        with sdpa_kernel(SDPBackend.CUDNN_ATTENTION):
            og = F.scaled_dot_product_attention(qg, kg, vg, scale=scale)
            t_cudnn = _cuda_time(lambda: torch.autograd.grad(og, (qg, kg, vg), dout_m, retain_graph=True), reps)

            def cudnn_fwd_bwd():
                o = F.scaled_dot_product_attention(qg, kg, vg, scale=scale)
                torch.autograd.grad(o, (qg, kg, vg), dout_m)

            t_cudnn_fb = _cuda_time(cudnn_fwd_bwd, reps)
            t_cudnn_f = _cuda_time(lambda: F.scaled_dot_product_attention(qg, kg, vg, scale=scale), reps)
        rows.append((name, "attention bwd: cuDNN (gathered)", t_cudnn, flops_bwd / t_cudnn / 1e9, ""))
        rows.append((name, "  ratio Triton / cuDNN (target <= 1.1)", t_ours / t_cudnn, None, ""))
    except Exception as exc:  # cuDNN attention missing in this build or for this shape
        t_cudnn = t_cudnn_fb = t_cudnn_f = None
        rows.append((name, "attention bwd: cuDNN (gathered)", None, None, f"unavailable: {exc!s:.80}"))

    t_fwd = _cuda_time(lambda: _attention_forward(q_m, kd, vd, S, r_kv, scale), reps)
    lse_note = "fwd returns lse" if _forward_returns_lse() else "fwd + separate LSE kernel"
    rows.append((name, "attention fwd: Triton (+lse)", t_fwd, flops_fwd / t_fwd / 1e9, lse_note))
    if t_cudnn_f is not None:
        rows.append((name, "attention fwd: cuDNN (gathered)", t_cudnn_f, flops_fwd / t_cudnn_f / 1e9, ""))

    def asym_fwd_bwd():
        leaf.grad = None
        qv, kv_, vv = leaf.permute(2, 0, 3, 1, 4).unbind(0)
        p = _plan(qv, S, r_q)
        o = asym_sdpa_fused_train(qv, kv_, vv, p, num_frames=S, r_kv=r_kv, scale=scale)
        o.backward(dout)

    t_asym = _cuda_time(asym_fwd_bwd, reps)
    rows.append((name, "asym_sdpa fwd+bwd (fused, with matching)", t_asym, None, ""))
    if t_cudnn_fb is not None:
        rows.append((name, "cuDNN fwd+bwd (gathered)", t_cudnn_fb, None, ""))
        rows.append((name, "  ratio asym / cuDNN (target <= 1.3)", t_asym / t_cudnn_fb, None, ""))

    # Memory beyond the saved tensors, as a fraction of q (B*H*N*D elements of q's dtype).
    q_bytes = q.numel() * q.element_size()
    (dq, dk, dv), extra = _beyond(ours_bwd)
    if extra is not None:
        extra -= _nbytes(dq, dk, dv)
        rows.append((name, "attention bwd workspace / q (target <= 0.10)", extra / q_bytes, None, "delta"))
    del dq, dk, dv
    if t_cudnn is not None:
        with sdpa_kernel(SDPBackend.CUDNN_ATTENTION):
            g, extra = _beyond(lambda: torch.autograd.grad(og, (qg, kg, vg), dout_m, retain_graph=True))
        if extra is not None:
            rows.append((name, "cuDNN bwd workspace / q", (extra - _nbytes(*g)) / q_bytes, None, ""))
        del g

    # Separate leaves (views of the packed buffer): autograd then hands each kernel's gradient to its leaf
    # as is, so the peak shows the backward's own intermediates only.
    leaves = [t.detach().requires_grad_() for t in leaf.permute(2, 0, 3, 1, 4).unbind(0)]
    o = asym_sdpa_fused_train(*leaves, plan, num_frames=S, r_kv=r_kv, scale=scale)
    _, extra = _beyond(lambda: o.backward(dout))
    if extra is not None:
        extra -= _nbytes(*(t.grad for t in leaves))
        rows.append((name, "asym bwd beyond saved / q", extra / q_bytes, None, "dO, dQ of merged rows, delta"))
    return rows


def _nbytes(*tensors: torch.Tensor) -> int:
    return sum(t.numel() * t.element_size() for t in tensors)


def _beyond(fn):
    """(fn(), peak bytes allocated while it ran minus bytes allocated before it) (None off CUDA)."""
    if DEVICE != "cuda":
        return fn(), None
    torch.cuda.synchronize()
    before = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    result = fn()
    torch.cuda.synchronize()
    return result, torch.cuda.max_memory_allocated() - before


def sweep(reps: int) -> list[tuple]:
    """Every fp16/bf16 tile candidate of both backward kernels at S=200 (bf16)."""
    S, r_q, r_kv = CASES["S=200"]
    scale = D**-0.5
    _, (q, k, v) = _packed_leaf(S, H, TIMING_DTYPE, seed=5)
    plan = _plan(q, S, r_q)
    q_m = sk.merge(q.detach(), plan, backend="triton")
    kd, vd = k.detach(), v.detach()
    out, lse = _attention_forward(q_m, kd, vd, S, r_kv, scale)
    dout = torch.randn_like(out)
    cands = ab.backward_candidates(D)
    defaults = ab.backward_tiles(D, torch.bfloat16, interpreter=False)
    rows = []
    for kind in ("dkdv", "dq"):
        for cfg in cands[kind]:
            tiles = dict(defaults, **{kind: cfg})
            kw = {"compute_dq": kind == "dq", "compute_dkdv": kind == "dkdv", "_config": tiles}
            t = _cuda_time(
                lambda kw=kw: ab.frame_stride_attention_backward(
                    q_m, kd, vd, out, dout, lse, num_frames=S, r_kv=r_kv, scale=scale, **kw
                ),
                reps,
            )
            rows.append(("S=200", f"{kind} {cfg}", t, None, ""))
    return rows


def _print(title: str, header: tuple, rows: list[tuple]) -> None:
    print(f"\n== {title}")
    print(" | ".join(header))
    for r in rows:
        cells = []
        for x in r:
            if isinstance(x, float):
                cells.append(f"{x:.4g}")
            elif x is None:
                cells.append("-")
            else:
                cells.append(str(x))
        print(" | ".join(cells))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="S=200 only")
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--parity-heads", type=int, default=4, help="heads of the S=1000 parity run")
    parser.add_argument("--sweep", action="store_true", help="time every backward tile candidate at S=200")
    parser.add_argument("--no-tune", action="store_true", help="default tiles, no autotuning (forward and backward)")
    parser.add_argument("--cpu-smoke", action="store_true", help=argparse.SUPPRESS)  # script check, interpreter
    args = parser.parse_args()
    global DEVICE, H, P, TIMING_DTYPE, PARITY_DTYPES
    if args.cpu_smoke:
        TIMING_DTYPE, PARITY_DTYPES = torch.float16, (torch.float16,)
        # Tiny shapes under TRITON_INTERPRET=1 on the CPU: checks the script's logic only (no cuDNN, no memory).
        DEVICE, H, P = "cpu", 2, 5 + 4 * 4
        CASES.update({"S=200": (6, 2, 2), "S=1000": (7, 4, 3)})
    elif not torch.cuda.is_available():
        raise SystemExit("needs a CUDA GPU")
    if args.no_tune:
        os.environ["SPARK3R_TRITON_AUTOTUNE"] = "0"
    print(
        f"device: {torch.cuda.get_device_name() if DEVICE == 'cuda' else 'cpu'} | torch {torch.__version__} | "
        f"lse from the forward: {_forward_returns_lse()}"
    )
    names = ["S=200"] if args.quick else ["S=200", "S=1000"]
    t_start = time.perf_counter()

    rows = []
    for name in names:
        for dtype in PARITY_DTYPES:
            heads = H if name == "S=200" else args.parity_heads
            try:
                rows += parity(name, dtype, heads)
            except Exception:
                traceback.print_exc()
                rows.append((name, str(dtype), heads, "FAILED (see traceback)", None, None, False))
            _empty_cache()
    _print("parity vs reference autograd (2x rule)", ("case", "dtype", "heads", "tensor", "max err", "tol", "ok"), rows)
    print(f"parity: {'ALL PASS' if all(r[-1] for r in rows) else 'FAILURES'} ({time.perf_counter() - t_start:.0f} s)")

    rows = []
    for name in names:
        try:
            rows += timing(name, args.reps)
        except Exception:
            traceback.print_exc()
            rows.append((name, "FAILED (see traceback)", None, None, ""))
        _empty_cache()
    _print(
        f"timing {str(TIMING_DTYPE).removeprefix('torch.')}, H={H}, D={D}, P={P} (ms; TF/s)",
        ("case", "what", "ms or ratio", "TF/s", "note"),
        rows,
    )

    if args.sweep:
        try:
            _print("backward tile sweep (bf16, S=200)", ("case", "kernel tiles", "ms", "-", ""), sweep(args.reps))
        except Exception:
            traceback.print_exc()
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
