"""Diagnose the wgmma attention kernel (csrc/attention_wgmma.cuh) on a compute capability 9.0 GPU.

Each case isolates one operand path, so a wrong descriptor or fragment layout shows up as one failing line;
the mma.sync fallback runs the same cases as a control:

- ``uniform``: scale = 0, every probability equal: ``O`` is the mean of the kept V rows; exercises the V
  (MN-major, transposed) descriptor and the P -> A-fragment path, not the scores.
- ``onehot-v``: V[j] = e_(j mod D): ``O[i, c]`` is the probability mass on keys ``j = c (mod D)``; with
  random Q, K this checks the scores (K K-major descriptor, Q fragments) through a known V.
- ``random``: video-like Q, K, V with partial K/V tiles and r_kv = 3; compared with the fp32 reference.
- ``pruned NaN``: the ``random`` case with NaN / Inf in every pruned frame's K and V: the output must not change.

For each failure it prints where the error sits (query-row blocks of 16, output column blocks of 8), which
points at the offending layout. Usage: ``python bench/gpu_wgmma_check.py`` (one line per case, ~10 s).
"""

from __future__ import annotations

import torch

import spark3r_kernels.cuda as cu
from spark3r_kernels import reference as ref
from spark3r_kernels.synthetic import video_like_qkv

D = 64  # the head dim the wgmma kernel serves


def _report(name: str, got: torch.Tensor, want: torch.Tensor, tol: float) -> None:
    err = (got.float() - want.float()).abs()
    worst = err.max().item()
    ok = bool(torch.isfinite(got).all()) and worst <= tol
    line = f"{name:34s} max|err| {worst:.3e} (tol {tol:.1e}) {'OK' if ok else 'FAIL'}"
    if not ok:
        e = err[0, 0]
        rows = e.amax(dim=1)
        cols = e.amax(dim=0)
        bad_rows = (rows.view(-1, 16).amax(1) if rows.numel() % 16 == 0 else rows) > tol
        bad_cols = cols.view(-1, 8).amax(1) > tol
        line += f"; bad 16-row blocks {bad_rows.nonzero().flatten().tolist()[:12]}"
        line += f"; bad 8-col blocks {bad_cols.nonzero().flatten().tolist()}"
        line += f"; NaN {int(torch.isnan(got).sum())}"
    print(line, flush=True)


def _run(kernel: str, q, k, v, *, num_frames: int, r_kv: int, scale: float) -> torch.Tensor:
    out = torch.full_like(q, float("nan"))
    if kernel == "wgmma (default)":
        cu.frame_stride_attention(q, k, v, num_frames=num_frames, r_kv=r_kv, scale=scale, out=out)
    else:
        torch.ops.spark3r_cuda._frame_stride_attention_fallback(q, k, v, num_frames, r_kv, scale, out)
    return out


def main() -> None:
    torch.manual_seed(0)
    print(f"device: {torch.cuda.get_device_name()}, torch {torch.__version__}", flush=True)
    if torch.cuda.get_device_capability() != (9, 0):
        print("not compute capability 9.0: the default kernel is the mma.sync one; both lines test it", flush=True)
    cu.build()
    for kernel in ("wgmma (default)", "mma.sync (fallback)"):
        S, P = 3, 128  # whole K/V tiles: no masking in the first cases
        q, k, v = video_like_qkv(1, 2, S, P, D, dtype=torch.bfloat16, device="cuda", seed=D)
        q = q[:, :, :256].contiguous()
        out = _run(kernel, q, k, v, num_frames=S, r_kv=1, scale=0.0)
        _report(f"{kernel} uniform", out, v.float().mean(dim=2, keepdim=True).expand_as(q), 2e-2)

        eye = torch.eye(D, device="cuda", dtype=torch.bfloat16)
        v1 = eye[torch.arange(S * P, device="cuda") % D].expand(1, 2, S * P, D).contiguous()
        out = _run(kernel, q, k, v1, num_frames=S, r_kv=1, scale=D**-0.5)
        want = ref.frame_stride_attention(q.float(), k.float(), v1.float(), num_frames=S, r_kv=1)
        _report(f"{kernel} onehot-v", out, want, 2e-2)

        S2, P2 = 7, 137  # partial tiles, r_kv = 3
        q2, k2, v2 = video_like_qkv(2, 3, S2, P2, D, dtype=torch.bfloat16, device="cuda", seed=7)
        q2 = q2[:, :, 5:600].contiguous()
        clean = _run(kernel, q2, k2, v2, num_frames=S2, r_kv=3, scale=D**-0.5)
        want = ref.frame_stride_attention(q2.float(), k2.float(), v2.float(), num_frames=S2, r_kv=3)
        _report(f"{kernel} random", clean, want, 3e-2)

        k_bad, v_bad = k2.clone(), v2.clone()
        for f in range(S2):
            if f % 3:
                k_bad[:, :, f * P2 : (f + 1) * P2] = float("nan")
                v_bad[:, :, f * P2 : (f + 1) * P2] = float("inf") if f % 2 else float("nan")
        out = _run(kernel, q2, k_bad, v_bad, num_frames=S2, r_kv=3, scale=D**-0.5)
        _report(f"{kernel} pruned NaN (vs clean)", out, clean, 0.0)


if __name__ == "__main__":
    main()
