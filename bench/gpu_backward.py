"""GPU parity and timing of training through asym_sdpa (the public path: fused forward and backward kernels).

    python bench/gpu_backward.py               # S=200 and S=1000: parity, timing, memory (< 3 min on one H100)
    python bench/gpu_backward.py --quick       # S=200 only
    python bench/gpu_backward.py --sweep       # also time every backward tile candidate at S=200 (bf16)
    python bench/gpu_backward.py --no-tune     # default tiles only (no autotuning on a fresh machine)

Shapes: H=16, D=64, P=1374 (5 special + 37x37 patches), B=1; S=200 with r_q=2, r_kv=5 and S=1000 with
r_q=4, r_kv=25. q, k, v are views of one packed (B, N, 3, H, D) buffer, as VGGT's qkv linear makes them.
Everything runs through ``sk.asym_sdpa(..., backend="auto")`` and autograd, as a model's training step does;
the backends ``"auto"`` picked are printed first.

1. Parity (bf16 and fp16): output and gradients with respect to q, k, v vs autograd through the reference ops
   (SDPA on the gathered kept frames) with the same plan, by flash-attention's 2x rule (error vs the fp32
   reference at most twice the reference's own error in the low dtype, plus ATOL); the pruned frames' K/V
   rows hold NaN, so their dK/dV rows must be exactly zero. The fp32 reference at S=1000 runs on
   --parity-heads heads (default 4) to bound its time.
2. Timing (bf16, CUDA events, median of --reps), against cuDNN SDPA on the pre-gathered reduced problem
   (merged q, gathered kept K/V, contiguous):
   - attention backward alone: the ``spark3r::frame_stride_attention_backward`` operator autograd calls, with the
     forward's saved tensors (target <= 1.1x cuDNN's backward);
   - asym_sdpa backward alone (unmerge, attention, merge backward and the packed qkv gradient);
   - asym_sdpa forward + backward (matching, merge, attention, unmerge and their backward; target <= 1.3x
     cuDNN's forward + backward).
3. Memory beyond the saved tensors: peak allocated during the backward minus what was allocated before it
   minus the gradients it returns, as a fraction of q's size (B*H*N*D elements); target <= 0.10.
Prints a short table per section; every section runs even if an earlier one fails.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import time
import traceback

import torch
import torch.nn.functional as F

import spark3r_kernels as sk
from spark3r_kernels import ops
from spark3r_kernels import reference as ref
from spark3r_kernels.benchmark import hang_guard, median_ms
from spark3r_kernels.problem import asym_problem
from spark3r_kernels.synthetic import video_like_qkv

H, D, P, B, NUM_SPECIAL = 16, 64, 1374, 1, 5
CASES = {"S=200": (200, 2, 5), "S=1000": (1000, 4, 25)}
DEVICE = "cuda"
BACKEND = "auto"
TIMING_DTYPE = torch.bfloat16
PARITY_DTYPES = (torch.bfloat16, torch.float16)
ATOL = {torch.float16: 2e-3, torch.bfloat16: 1.6e-2}
# Seconds one timed measurement (its warm-up call's compiles included) or one parity case may take before its
# kernels are taken as hung: the rows so far are printed and the process ends (benchmark.hang_guard).
HANG_S = 90.0
SECTION: tuple[str, tuple, list] | None = None  # (title, header, rows) of the section being measured


def _guard(what: str):
    def on_hang() -> None:
        if SECTION is not None:
            _print(f"{SECTION[0]} (cut short: {what} hung)", SECTION[1], SECTION[2])

    return contextlib.nullcontext() if DEVICE != "cuda" else hang_guard(HANG_S, what, on_hang)


def _sync() -> None:
    if DEVICE == "cuda":
        torch.cuda.synchronize()


def _empty_cache() -> None:
    if DEVICE == "cuda":
        torch.cuda.empty_cache()


def _time(fn, reps: int) -> float:
    """Median milliseconds of ``fn()`` over ``reps`` runs after one warm-up run (wall clock on --cpu-smoke)."""
    with _guard("a timed measurement"):
        return median_ms(fn, reps=reps, device=DEVICE)


def _packed_leaf(S: int, heads: int, dtype: torch.dtype, seed: int, r_kv: int | None = None) -> torch.Tensor:
    """A (B, N, 3, H, D) leaf; with ``r_kv``, the pruned frames' K/V rows are NaN (they must never matter)."""
    q, _, _ = video_like_qkv(B, heads, S, P, D, dtype=dtype, packed=True, seed=seed, device=DEVICE)
    assert q.storage_offset() == 0 and q.stride(2) == 3 * heads * D  # q is the packed buffer's first slice
    base = q.as_strided((B, S * P, 3, heads, D), (S * P * 3 * heads * D, 3 * heads * D, heads * D, D, 1))
    leaf = base.detach().clone()
    if r_kv is not None:
        frames = leaf.unflatten(1, (S, P))
        for f in range(S):
            if f % r_kv:
                frames[:, f, :, 1:] = float("nan")
    return leaf.requires_grad_()


def _views(leaf: torch.Tensor):
    return leaf.permute(2, 0, 3, 1, 4).unbind(0)


def _asym(q, k, v, S, r_q, r_kv):
    return sk.asym_sdpa(q, k, v, num_frames=S, r_q=r_q, r_kv=r_kv, num_special=NUM_SPECIAL, backend=BACKEND)


def _plan(q: torch.Tensor, S: int, r_q: int):
    return sk.plan_merge(q.detach(), num_frames=S, r_q=r_q, num_special=NUM_SPECIAL, backend=BACKEND)


def _reference(q, k, v, plan, S, r_kv):
    y = ref.frame_stride_attention(ref.merge(q, plan), k, v, num_frames=S, r_kv=r_kv, scale=D**-0.5)
    return ref.unmerge(y, plan)


def _pruned(S: int, r_kv: int) -> torch.Tensor:
    return ((torch.arange(S * P, device=DEVICE) // P) % r_kv) != 0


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


# ----------------------------------------------------------------------------- 0. what "auto" picks
def _ws_runs() -> bool:
    """Whether the warp-specialized (Gluon) backward kernels run this script's problems here (Hopper, D = 64)."""
    from spark3r_kernels.triton import attention_backward as ab

    if DEVICE != "cuda":
        return False
    x = torch.empty(1, 1, 64, D, dtype=TIMING_DTYPE, device=DEVICE)
    return ab._warp_specialized_unsupported(x, x, x, x, x, x, config=None) is None


def _backward_kernel(kernel: str | None):
    """SPARK3R_BACKWARD_KERNEL set to ``kernel`` inside (None: left as it is)."""
    from spark3r_kernels.model_bench import kernel_choice
    from spark3r_kernels.triton import attention_backward as ab

    return kernel_choice(kernel or "env", variables=(ab.KERNEL_VARIABLE,))


def chosen_backends(name: str) -> str:
    S, r_q, r_kv = CASES[name]
    leaf = _packed_leaf(S, H, TIMING_DTYPE, seed=0)
    q, k, v = _views(leaf)
    p = asym_problem(q, k, v, num_frames=S, r_q=r_q, r_kv=r_kv, num_special=NUM_SPECIAL, backend=BACKEND)[0]
    return f"{name}: backend={BACKEND!r} with grad -> {p.backends}"


# ----------------------------------------------------------------------------- 1. parity
def parity(name: str, dtype: torch.dtype, heads: int) -> list[tuple]:
    S, r_q, r_kv = CASES[name]
    clean = _packed_leaf(S, heads, dtype, seed=1)
    leaf = _packed_leaf(S, heads, dtype, seed=1, r_kv=r_kv)
    q, k, v = _views(leaf)
    plan = _plan(q, S, r_q)  # what asym_sdpa plans inside (q holds no NaN)
    gen = torch.Generator(device=DEVICE).manual_seed(2)
    dout = torch.randn(q.shape, generator=gen, device=DEVICE).to(dtype)
    out = _asym(q, k, v, S, r_q, r_kv)
    out.backward(dout)
    got = _views(leaf.grad)
    pruned = _pruned(S, r_kv)
    zero_ok = bool((got[1][:, :, pruned] == 0).all() and (got[2][:, :, pruned] == 0).all())
    outs = {}
    for cast in (torch.float32, dtype):
        leaves = [t.detach().to(cast).requires_grad_() for t in _views(clean)]
        o = _reference(*leaves, plan, S, r_kv)
        o.backward(dout.to(cast))
        outs[cast] = (o.detach(), [t.grad for t in leaves])
        del leaves, o
    (o_hi, g_hi), (o_lo, g_lo) = outs[torch.float32], outs[dtype]
    rows = []
    label = str(dtype).removeprefix("torch.")
    for what, x, hi, lo in [("out", out.detach(), o_hi, o_lo), *zip(("dq", "dk", "dv"), got, g_hi, g_lo, strict=True)]:
        err = (x.float() - hi).abs().max().item()
        base = (lo.float() - hi).abs().max().item()
        tol = 2 * base + ATOL[dtype]
        rows.append((name, label, heads, what, err, tol, bool(torch.isfinite(x).all()) and err <= tol))
    rows.append((name, label, heads, "pruned dK/dV == 0", 0.0, 0.0, zero_ok))
    return rows


# ----------------------------------------------------------------------------- 2./3. timing and memory
def timing(name: str, reps: int, rows: list[tuple] | None = None) -> list[tuple]:
    """The timing rows of case ``name``, appended to ``rows`` as they are measured (a new list when None)."""
    S, r_q, r_kv = CASES[name]
    dtype, scale = TIMING_DTYPE, D**-0.5
    leaf = _packed_leaf(S, H, dtype, seed=3)
    q, k, v = _views(leaf)
    plan = _plan(q, S, r_q)
    Lq, Lkv = plan.num_rows, math.ceil(S / r_kv) * P
    flops_fwd = 4 * B * H * Lq * Lkv * D
    flops_bwd = 2.5 * flops_fwd  # 5 matmuls of 2*Lq*Lkv*D FLOPs (FlashAttention's count)
    gen = torch.Generator(device=DEVICE).manual_seed(4)
    dout = torch.randn(q.shape, generator=gen, device=DEVICE).to(dtype)
    dout_m = torch.randn((B, H, Lq, D), generator=gen, device=DEVICE).to(dtype)
    rows = [] if rows is None else rows

    # The attention backward operator on the forward's saved tensors (merged q, full k/v, out, lse).
    attn = asym_problem(q, k, v, num_frames=S, r_q=r_q, r_kv=r_kv, num_special=NUM_SPECIAL, backend=BACKEND)[0]
    be = attn.backends["attention"]
    with torch.no_grad():
        q_m = sk.merge(q, plan, backend=BACKEND)
        out_m, lse = ops.frame_stride_attention_lse(q_m, k, v, S, r_kv, scale, be)

    def attn_bwd():
        return ops.frame_stride_attention_backward(dout_m, q_m, k.detach(), v.detach(), out_m, lse, S, r_kv, scale, be)

    t0 = time.perf_counter()
    attn_bwd()  # first call: autotuning of the backward kernels above 2^30 scores
    _sync()
    first = time.perf_counter() - t0
    t_attn = _time(attn_bwd, reps)
    rows.append((name, f"attention bwd: {be} (operator)", t_attn, flops_bwd / t_attn / 1e9, f"first {first:.1f} s"))

    # cuDNN on the pre-gathered reduced problem.
    qg = q_m.detach().contiguous().requires_grad_()
    kg = ref.kept_frames(k.detach(), S, r_kv).contiguous().requires_grad_()
    vg = ref.kept_frames(v.detach(), S, r_kv).contiguous().requires_grad_()
    t_cudnn = t_cudnn_f = t_cudnn_fb = None
    try:
        from torch.nn.attention import SDPBackend, sdpa_kernel

        with sdpa_kernel(SDPBackend.CUDNN_ATTENTION):
            og = F.scaled_dot_product_attention(qg, kg, vg, scale=scale)
            t_cudnn = _time(lambda: torch.autograd.grad(og, (qg, kg, vg), dout_m, retain_graph=True), reps)
            t_cudnn_f = _time(lambda: F.scaled_dot_product_attention(qg, kg, vg, scale=scale), reps)

            def cudnn_fwd_bwd():
                torch.autograd.grad(F.scaled_dot_product_attention(qg, kg, vg, scale=scale), (qg, kg, vg), dout_m)

            t_cudnn_fb = _time(cudnn_fwd_bwd, reps)
        rows.append((name, "attention bwd: cuDNN (gathered)", t_cudnn, flops_bwd / t_cudnn / 1e9, ""))
        rows.append((name, "  ratio ours / cuDNN bwd (target <= 1.1)", t_attn / t_cudnn, None, ""))
    except Exception as exc:  # cuDNN attention missing in this build or for this shape
        rows.append((name, "cuDNN attention", None, None, f"unavailable: {exc!s:.80}"))

    if _ws_runs():
        # Each pass alone on both kernels (dK/dV: 4 of the backward's 7 GEMMs, dQ: 3), then the operator with
        # the Gluon kernels; the gradients' largest relative difference to the Triton kernels' beside them.
        from spark3r_kernels.triton import attention_backward as ab

        def one_pass(kernel: str, side: str):
            return lambda: ab.frame_stride_attention_backward(
                q_m, k.detach(), v.detach(), out_m, dout_m, lse, num_frames=S, r_kv=r_kv, scale=scale,
                compute_dq=side == "dq", compute_dkdv=side == "dkdv", kernel=kernel,
            )  # fmt: skip

        for side, share in (("dkdv", 4 / 7), ("dq", 3 / 7)):
            with _guard(f"{name} {side} pass, both kernels"):
                got, want = one_pass("warp_specialized", side)(), one_pass("triton", side)()
                diff = max(
                    ((a.float() - b.float()).abs().max() / b.float().abs().max().clamp_min(1e-30)).item()
                    for a, b in zip(got, want, strict=True)
                    if a is not None
                )
            del got, want
            flops = share * 1.4 * flops_bwd  # two passes: 7 GEMMs where FlashAttention's count has 5
            for kernel in ("triton", "warp_specialized"):
                t = _time(one_pass(kernel, side), reps)
                note = f"rel diff to Triton {diff:.1e}" if kernel != "triton" else ""
                rows.append((name, f"{side} pass: {kernel}", t, flops / t / 1e9, note))
        with _backward_kernel("warp_specialized"):
            t_ws = _time(attn_bwd, reps)
        rows.append((name, "attention bwd: warp-specialized (Gluon)", t_ws, flops_bwd / t_ws / 1e9, ""))
        if t_cudnn is not None:
            rows.append((name, "  ratio warp-specialized / cuDNN bwd (target <= 1.1)", t_ws / t_cudnn, None, ""))

    # The public path: asym_sdpa forward (with matching) and backward through autograd.
    def asym_fwd():
        return _asym(*_views(leaf), S, r_q, r_kv)

    def time_asym_bwd() -> float:
        out = asym_fwd()  # its graph lives only while the backward is timed
        return _time(lambda: torch.autograd.grad(out, leaf, dout, retain_graph=True), reps)

    t_asym_bwd = time_asym_bwd()
    rows.append((name, "asym_sdpa bwd (unmerge+attention+merge)", t_asym_bwd, flops_bwd / t_asym_bwd / 1e9, ""))
    if t_cudnn is not None:
        rows.append((name, "  ratio asym bwd / cuDNN bwd", t_asym_bwd / t_cudnn, None, ""))
    t_asym_f = _time(asym_fwd, reps)
    rows.append(
        (name, "asym_sdpa fwd (training: saves the LSE)", t_asym_f, flops_fwd / t_asym_f / 1e9, "matching incl.")
    )
    if t_cudnn_f is not None:
        rows.append((name, "attention fwd: cuDNN (gathered)", t_cudnn_f, flops_fwd / t_cudnn_f / 1e9, ""))

    def asym_fwd_bwd():
        torch.autograd.grad(asym_fwd(), leaf, dout)

    t_asym = _time(asym_fwd_bwd, reps)
    rows.append((name, "asym_sdpa fwd+bwd", t_asym, None, "matching incl."))
    if t_cudnn_fb is not None:
        rows.append((name, "cuDNN fwd+bwd (gathered)", t_cudnn_fb, None, ""))
        rows.append((name, "  ratio asym / cuDNN fwd+bwd (target <= 1.3)", t_asym / t_cudnn_fb, None, ""))

    # Memory beyond the saved tensors, as a fraction of q (B*H*N*D elements of q's dtype). Separate leaves
    # (views of the packed buffer): autograd then hands each gradient to its leaf as is, so the peak shows
    # the backward's own intermediates only.
    q_bytes = q.numel() * q.element_size()
    (dq, dk, dv), extra = _beyond(attn_bwd)
    if extra is not None:
        extra -= _nbytes(dq, dk, dv)
        rows.append((name, "attention bwd workspace / q (target <= 0.10)", extra / q_bytes, None, "delta"))
    del dq, dk, dv
    leaves = [t.detach().requires_grad_() for t in _views(leaf)]
    o = _asym(*leaves, S, r_q, r_kv)
    _, extra = _beyond(lambda: o.backward(dout))
    if extra is not None:
        extra -= _nbytes(*(t.grad for t in leaves))
        rows.append((name, "asym bwd beyond saved / q", extra / q_bytes, None, "dY, dQ of merged rows, delta"))
    return rows


def sweep(reps: int, schedules: bool = True) -> list[tuple]:
    """Every fp16/bf16 tile candidate of both backward kernels at S=200 (bf16); with ``schedules`` each dK/dV
    tile also with DP_FIRST, TMA_Q and both."""
    from spark3r_kernels.triton import attention_backward as ab

    S, r_q, r_kv = CASES["S=200"]
    scale = D**-0.5
    q, k, v = (t.detach() for t in _views(_packed_leaf(S, H, TIMING_DTYPE, seed=5)))
    q_m = sk.merge(q, _plan(q, S, r_q), backend=BACKEND)
    out, lse = ops.frame_stride_attention_lse(q_m, k, v, S, r_kv, scale, "triton")
    dout = torch.randn_like(out)
    defaults = ab.backward_tiles(D, torch.bfloat16, interpreter=False)
    rows = []
    by_kind = ab.backward_candidates(D)
    # dK/dV schedules at every tile: dO V^T issued before the exponentials (its wgmma under them), q/dO through
    # tensor descriptors, both
    base = list(by_kind["dkdv"])
    for options in ({"DP_FIRST": True}, {"TMA_Q": True}, {"DP_FIRST": True, "TMA_Q": True}) if schedules else ():
        by_kind["dkdv"] += [dict(c, **options) for c in base]

    def run(kind: str, cfg: dict):
        kw = {"compute_dq": kind == "dq", "compute_dkdv": kind == "dkdv", "_config": dict(defaults, **{kind: cfg})}
        return lambda: ab.frame_stride_attention_backward(
            q_m, k, v, out, dout, lse, num_frames=S, r_kv=r_kv, scale=scale, **kw
        )

    # Every candidate computes the same gradients up to summation order: each is checked against the default
    # tiles' (relative max difference; bf16 rounding of a differently ordered fp32 sum stays near 1e-2).
    expected = {kind: [g.clone() for g in run(kind, defaults[kind])() if g is not None] for kind in by_kind}
    for kind, candidates in by_kind.items():
        for cfg in candidates:
            got = [g for g in run(kind, cfg)() if g is not None]
            diff = max(
                ((a.float() - b.float()).abs().max() / b.float().abs().max().clamp_min(1e-30)).item()
                for a, b in zip(got, expected[kind], strict=True)
            )
            note = f"rel diff to default {diff:.1e}" + ("" if diff < 5e-2 else " MISMATCH")
            rows.append(("S=200", f"{kind} {cfg}", _time(run(kind, cfg), reps), None, note))
    return rows


def _print(title: str, header: tuple, rows: list[tuple]) -> None:
    print(f"\n== {title}")
    print(" | ".join(header))
    for r in rows:
        print(" | ".join(f"{x:.4g}" if isinstance(x, float) else "-" if x is None else str(x) for x in r))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="S=200 only")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--parity-heads", type=int, default=4, help="heads of the S=1000 parity run")
    parser.add_argument("--sweep", action="store_true", help="time every backward tile candidate at S=200")
    parser.add_argument(
        "--sweep-schedules",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="with --sweep, also each dK/dV tile with DP_FIRST, TMA_Q and both",
    )
    parser.add_argument("--no-tune", action="store_true", help="default tiles, no autotuning (forward and backward)")
    parser.add_argument("--cpu-smoke", action="store_true", help=argparse.SUPPRESS)  # script check, interpreter
    args = parser.parse_args()
    global DEVICE, BACKEND, H, P, TIMING_DTYPE, PARITY_DTYPES
    if args.cpu_smoke:
        # Tiny shapes under TRITON_INTERPRET=1 on the CPU: checks the script's logic only (no cuDNN, no memory).
        DEVICE, BACKEND, H, P = "cpu", "triton", 2, NUM_SPECIAL + 4 * 4
        TIMING_DTYPE, PARITY_DTYPES = torch.float16, (torch.float16,)
        CASES.update({"S=200": (6, 2, 2), "S=1000": (7, 4, 3)})
    elif not torch.cuda.is_available():
        raise SystemExit("needs a CUDA GPU")
    if args.no_tune:
        os.environ["SPARK3R_TRITON_AUTOTUNE"] = "0"
    device_name = torch.cuda.get_device_name() if DEVICE == "cuda" else "cpu"
    print(f"device: {device_name} | torch {torch.__version__} | spark3r_kernels {sk.__file__}")
    names = ["S=200"] if args.quick else ["S=200", "S=1000"]
    t_start = time.perf_counter()
    for name in names:
        print(chosen_backends(name))

    global SECTION
    rows = []
    parity_header = ("case", "dtype", "heads", "tensor", "max err", "tol", "ok")
    SECTION = ("parity vs reference autograd (2x rule)", parity_header, rows)
    for name in names:
        for dtype in PARITY_DTYPES:
            heads = H if name == "S=200" else args.parity_heads
            for ws in (False, True) if _ws_runs() else (False,):
                label = f"{name} warp-specialized" if ws else name
                try:
                    with _backward_kernel("warp_specialized" if ws else None), _guard(f"parity {label} {dtype}"):
                        rows += [(label, *r[1:]) for r in parity(name, dtype, heads)]
                except Exception:
                    traceback.print_exc()
                    rows.append((label, str(dtype), heads, "FAILED (see traceback)", None, None, False))
                _empty_cache()
    _print(SECTION[0], parity_header, rows)
    print(f"parity: {'ALL PASS' if all(r[-1] for r in rows) else 'FAILURES'} ({time.perf_counter() - t_start:.0f} s)")

    rows = []
    title = f"timing {str(TIMING_DTYPE).removeprefix('torch.')}, H={H}, D={D}, P={P} (ms or ratio; TF/s)"
    SECTION = (title, ("case", "what", "ms", "TF/s", "note"), rows)
    for name in names:
        try:
            timing(name, args.reps, rows)
        except Exception:
            traceback.print_exc()
            rows.append((name, "FAILED (see traceback)", None, None, ""))
        _empty_cache()
    _print(*SECTION)
    SECTION = None

    if args.sweep:
        try:
            rows = sweep(args.reps, args.sweep_schedules)
            _print("backward tile sweep (bf16, S=200)", ("case", "kernel tiles", "ms", "-", ""), rows)
        except Exception:
            traceback.print_exc()
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
