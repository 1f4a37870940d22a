"""Diagnose the wgmma attention variants (csrc/attention_wgmma.cuh) on a compute capability 9.0 GPU.

Each case isolates one operand path, so a wrong descriptor or fragment layout shows up as one failing line:

- ``uniform``: scale = 0, every probability equal: ``O`` is the mean of the kept V rows; exercises the V
  (MN-major, transposed) descriptor and the P -> A-fragment path, not the scores.
- ``onehot-v``: V[j] = e_(j mod D): ``O[i, c]`` is the probability mass on keys ``j = c (mod D)``; with
  random Q, K this checks the scores (K K-major descriptor, Q fragments) through a known V.
- ``random``: video-like Q, K, V; compared with the fp32 reference under the 2x rule.

For each failure it prints where the error sits (query-row blocks of 16, output column blocks of 8), which
points at the offending layout. Usage: ``python bench/gpu_wgmma_check.py`` (prints one line per case).
"""

from __future__ import annotations

import torch

import spark3r_kernels.cuda as cu
from spark3r_kernels import reference as ref
from spark3r_kernels.synthetic import video_like_qkv


def _report(name: str, got: torch.Tensor, want: torch.Tensor, tol: float) -> None:
    err = (got.float() - want.float()).abs()
    worst = err.max().item()
    ok = bool(torch.isfinite(got).all()) and worst <= tol
    line = f"{name:28s} max|err| {worst:.3e} (tol {tol:.1e}) {'OK' if ok else 'FAIL'}"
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


def main() -> None:
    torch.manual_seed(0)
    print(f"device: {torch.cuda.get_device_name()}, torch {torch.__version__}", flush=True)
    for variant in (9, 10, 11, 12, 13):
        for D in (64, 128):
            S, P, r_kv = 3, 128, 1  # whole K/V tiles: no masking in the first cases
            q, k, v = video_like_qkv(1, 2, S, P, D, dtype=torch.bfloat16, device="cuda", seed=D)
            q = q[:, :, :256].contiguous()
            tag = f"v{variant} D={D}"
            try:
                out = torch.full_like(q, float("nan"))
                cu.frame_stride_attention(q, k, v, num_frames=S, r_kv=r_kv, scale=0.0, out=out, variant=variant)
                _report(f"{tag} uniform", out, v.float().mean(dim=2, keepdim=True).expand_as(q), 2e-2)

                eye = torch.eye(D, device="cuda", dtype=torch.bfloat16)
                v1 = eye[torch.arange(S * P, device="cuda") % D].expand(1, 2, S * P, D).contiguous()
                out = torch.full_like(q, float("nan"))
                cu.frame_stride_attention(q, k, v1, num_frames=S, r_kv=r_kv, out=out, variant=variant)
                want = ref.frame_stride_attention(q.float(), k.float(), v1.float(), num_frames=S, r_kv=r_kv)
                _report(f"{tag} onehot-v", out, want, 2e-2)

                S2, P2 = 7, 137  # partial tiles, r_kv = 3
                q2, k2, v2 = video_like_qkv(2, 3, S2, P2, D, dtype=torch.bfloat16, device="cuda", seed=7)
                q2 = q2[:, :, 5:600]
                out = torch.full_like(q2, float("nan"))
                cu.frame_stride_attention(q2, k2, v2, num_frames=S2, r_kv=3, out=out, variant=variant)
                want = ref.frame_stride_attention(q2.float(), k2.float(), v2.float(), num_frames=S2, r_kv=3)
                _report(f"{tag} random", out, want, 3e-2)
            except RuntimeError as exc:
                print(f"{tag}: {str(exc).splitlines()[0][:200]}", flush=True)


if __name__ == "__main__":
    main()
