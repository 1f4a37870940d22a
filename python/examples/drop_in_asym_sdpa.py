"""``asym_sdpa`` as a drop-in for ``F.scaled_dot_product_attention`` in a global-attention layer.

    python python/examples/drop_in_asym_sdpa.py [--frames 120] [--device cuda]

On video-like tokens (VGGT's layout: 5 special tokens + a 37 x 37 patch grid at 518 px, here smaller),
compare the reduced attention with the exact one and time both.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F

import spark3r_kernels as sk
from spark3r_kernels.synthetic import video_like_qkv


def median_ms(fn, device: torch.device, reps: int = 5) -> float:
    fn()
    times = []
    for _ in range(reps):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=120)
    p.add_argument("--grid", type=int, default=12, help="patch grid side (VGGT at 518 px: 37)")
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = p.parse_args()
    device = torch.device(args.device)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    S, P = args.frames, 5 + args.grid**2
    q, k, v = video_like_qkv(1, args.heads, S, P, 64, device=device, dtype=dtype, packed=True)

    exact = F.scaled_dot_product_attention(q, k, v)
    # num_frames is the only new argument; r_q / r_kv default to the length rule (S=120: r_q=2, r_kv=3).
    reduced = sk.asym_sdpa(q, k, v, num_frames=S)
    # A global layer of a model preset: low-sensitivity layers use 3 * r_kv.
    layer0 = sk.asym_sdpa(q, k, v, num_frames=S, preset="vggt", layer=0)
    r_q, r_kv = sk.reduction_factors(S)

    def rel(x):
        return ((x.float() - exact.float()).norm() / exact.float().norm()).item()

    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"{name}: S={S} frames, P={P} tokens/frame, H={args.heads}, D=64, {dtype}")
    print(f"length rule r_q={r_q}, r_kv={r_kv}: relative error {rel(reduced):.3e}")
    print(f"vggt layer 0 (r_kv={sk.layer_r_kv('vggt', 0, r_kv)}): relative error {rel(layer0):.3e}")
    t_exact = median_ms(lambda: F.scaled_dot_product_attention(q, k, v), device)
    t_asym = median_ms(lambda: sk.asym_sdpa(q, k, v, num_frames=S), device)
    noisy = "" if device.type == "cuda" else "; CPU timings are noisy and say little about GPU speed"
    print(f"SDPA {t_exact:.2f} ms, asym_sdpa {t_asym:.2f} ms (median of 5{noisy})")


if __name__ == "__main__":
    main()
