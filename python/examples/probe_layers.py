"""Find a model's KV-sensitive global layers (paper 4.4) and get a ready preset.

    python python/examples/probe_layers.py --out probe_da3            # DA3-Small, random weights, CPU-sized
    python python/examples/probe_layers.py --config da3-giant --frames 512 --size 280 --base 32 --probe 256

Each global layer is raised from ``--base`` to ``--probe`` with the others held at ``--base``; the
degradation ratio is the error of that run over the error of the all-base run. The paper's 32 -> 256 needs
more than 256 frames to change anything; small inputs need small factors. The error here is the relative
depth difference to the unaccelerated model on a synthetic video: with real weights, use your own data
and metric (e.g. depth error against ground truth).
"""

from __future__ import annotations

import argparse

import torch
from accelerate_model import load_model, video

import spark3r_kernels as sk
from spark3r_kernels.probe import probe_layer_sensitivity


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="da3-small")
    p.add_argument("--weights", default=None)
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--size", type=int, default=84)
    p.add_argument("--base", type=int, default=2, help="base r_kv (paper: 32)")
    p.add_argument("--probe", type=int, default=6, help="raised r_kv of the target layer (paper: 256)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--out", default="probe_out")
    args = p.parse_args()
    device = torch.device(args.device)
    model = load_model("da3", args.weights, args.config).to(device).eval()
    images = video(args.frames, args.size, args.size, device)

    def run(m):
        with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
            return m(images)["depth"].float()

    def error(out, ref):
        return ((out - ref).norm() / ref.norm()).item()

    result = probe_layer_sensitivity(
        model, run, error, adapter="da3", base_r_kv=args.base, probe_r_kv=args.probe, out=args.out
    )
    ratios = ", ".join(f"{k}: {v:.3f}" for k, v in result.ratios.items())
    print(f"base error {result.base_error:.3e}; degradation ratios {ratios}")
    print(f"high-sensitivity layers: {result.high}")
    print(f"ready preset: {result.preset_code()}")
    print(f"files: {', '.join(str(p) for p in result.paths.values())}")
    with sk.accelerate(model, preset=result.preset, adapter="da3") as handle:
        run(model)
    print(f"accelerated with it: asym calls per layer {dict(handle.stats.asym_calls)}")


if __name__ == "__main__":
    main()
