"""Fine-tune Depth-Anything-3 with Spark3R's reduction switched on: a few optimizer steps on synthetic frames.

    python python/examples/finetune_da3.py                     # offline, CPU: DA3-Small, random weights
    python python/examples/finetune_da3.py --device cuda --dtype bf16                  # fused kernels both ways
    python python/examples/finetune_da3.py --device cuda --dtype bf16 --config da3-giant --frames 200 --size 518 \
        --checkpoint --train-from-block 30 --low-memory --steps 3  # DA3-Giant: top 10 blocks + heads trainable
    python python/examples/finetune_da3.py --device cuda --dtype bf16 --config da3-giant --frames 200 --size 518 \
        --checkpoint --train-from-block 30 --low-memory --steps 3 --off   # the same without the reduction

The model code is not edited: ``sk.accelerate`` hooks its global-attention layers, and every forward in
``model.train()`` runs their attention through ``asym_sdpa`` (queries merged inside groups of frames, keys and
values of every ``r_kv``-th frame only). The backward goes through the same reduced attention: the merge plan
is a constant of the step (built without gradients: the matching is an argmax), gradients flow through the
member means, the attention over the kept frames and the copy back, and reach every parameter. With
``backend="auto"`` a GPU runs the fused kernels forward and backward (Triton; CUDA forwards where faster); a CPU
runs the differentiable reference. ``handle.stats`` shows where the calls went: ``fallbacks`` counts calls
that ran the original SDPA (masks, dropout) and, under "requires grad: reference asym path", training calls
that ran the reference (every call on a CPU).

``--checkpoint`` wraps every ViT block in ``torch.utils.checkpoint``: a block's activations are recomputed in
the backward, which the switch follows (the recomputation reuses the layer's context and merge plan of the
forward). ``--train-from-block K`` freezes the patch embedding and the first K blocks: autograd then keeps
nothing for them. Together they bound the activation memory of a long sequence (a 200-frame DA3-Giant step
stores the residual stream of every trainable block: 1.7 GB each in fp32). ``--low-memory`` runs the step under
``sk.integrations.da3.low_memory(model)``: the layers the head reads are kept once, and the head runs over
chunks of ``--frames-per-chunk`` frames (32), each recomputed in the backward, so its activations are one
chunk's, not every frame's (the same gradients). The head's activations at full resolution dominate the peak
of such a step (DA3-Giant, 200 frames at 518x518: 118 GiB on an H200 with chunks of 32 frames): its DualDPT head
saves about 1.5 GiB per frame at 518x518 in bf16, so chunks of 8 (a multiple of the head's own chunk, 8) hold
about 36 GiB less.

The loss is the L1 distance of the predicted depth to a synthetic target (a smooth ramp): with random weights
it only shows that training runs and the loss goes down, not that the model learns anything useful.
"""

from __future__ import annotations

import argparse
import time
import warnings

import torch
import torch.utils.checkpoint

import spark3r_kernels as sk
from spark3r_kernels.integrations import find_layout

PATCH = 14


def build_da3(config: str) -> torch.nn.Module:
    """DA3 network of ``config`` ("da3-small", "da3-giant", ...) with random weights, built offline."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from depth_anything_3.cfg import create_object, load_config
        from depth_anything_3.registry import MODEL_REGISTRY

        cfg = load_config(MODEL_REGISTRY[config])
    for key in ("gs_head", "gs_adapter"):  # the Giant's 3DGS branch imports evo; not needed here
        cfg.pop(key, None)
    torch.manual_seed(0)
    return create_object(cfg)


def synthetic_batch(frames: int, hw: tuple[int, int], device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Smoothly changing frames (neighbouring views are redundant, as in video) and a ramp depth target."""
    gen = torch.Generator().manual_seed(1)
    H, W = hw
    base = torch.rand(1, 1, 3, H, W, generator=gen)
    shift = torch.linspace(0, 0.3, frames).view(1, frames, 1, 1, 1)
    images = (base + shift * torch.linspace(0, 1, W)).clamp(0, 1)
    ramp = torch.linspace(1.0, 3.0, H).view(1, 1, H, 1) + 0.5 * torch.linspace(0, 1, W).view(1, 1, 1, W)
    target = ramp.expand(1, frames, H, W) * (1 + 0.1 * torch.arange(frames).view(1, frames, 1, 1))
    return images.to(device), target.to(device)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="da3-small", help="DA3 config name (da3-small, da3-giant, ...)")
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--size", type=int, nargs="+", default=[56, 70], help="H W (multiples of 14) or one side")
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--r-q", type=int, default=2)
    parser.add_argument("--r-kv", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="fp32", choices=["fp32", "bf16", "fp16"], help="autocast dtype")
    parser.add_argument("--off", action="store_true", help="train without the reduction (baseline)")
    parser.add_argument("--backend", default="auto", choices=["auto", "torch", "triton", "cuda"])
    parser.add_argument("--checkpoint", action="store_true", help="activation checkpointing of every ViT block")
    parser.add_argument("--train-from-block", type=int, default=0, help="freeze the first K backbone blocks")
    parser.add_argument(
        "--low-memory", action="store_true", help="da3.low_memory: the layers the head reads kept once, head by chunks"
    )
    parser.add_argument(
        "--frames-per-chunk", type=int, default=32, help="with --low-memory: frames per head chunk (a multiple of 8)"
    )
    args = parser.parse_args()

    hw = (args.size[0], args.size[-1])
    if hw[0] % PATCH or hw[1] % PATCH:
        parser.error(f"--size must be multiples of {PATCH}, got {hw}")
    device = torch.device(args.device)
    model = build_da3(args.config).to(device)
    model.train()
    layout = find_layout(model, "da3")
    # The "da3" preset schedules DA3-Giant's 14 global layers; other sizes get a schedule of their own
    # (here: every global layer low-sensitivity, so the layer rule multiplies r_kv by 3 on all of them).
    preset = "da3" if layout.num_layers == 14 else sk.Preset(layout.num_layers, high=())
    images, target = synthetic_batch(args.frames, hw, device)
    if args.train_from_block:
        vit = model.backbone.pretrained
        frozen = [vit.patch_embed, *vit.blocks[: args.train_from_block]]
        for p in (p for mod in frozen for p in mod.parameters()):
            p.requires_grad_(False)
        for name in ("cls_token", "pos_embed", "register_tokens", "mask_token"):
            if isinstance(getattr(vit, name, None), torch.nn.Parameter):
                getattr(vit, name).requires_grad_(False)
    if args.checkpoint:
        for block in model.backbone.pretrained.blocks:

            def forward(*a, _orig=block.forward, **kw):
                return torch.utils.checkpoint.checkpoint(_orig, *a, use_reentrant=False, **kw)

            block.forward = forward
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=args.lr)
    amp_dtype = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[args.dtype]
    scaler = torch.amp.GradScaler(device.type, enabled=amp_dtype is torch.float16)

    handle = low = None
    if args.low_memory:
        low = sk.integrations.da3.low_memory(model, frames_per_chunk=args.frames_per_chunk)
    if not args.off:
        handle = sk.accelerate(model, preset=preset, adapter="da3", r_q=args.r_q, r_kv=args.r_kv, backend=args.backend)
        print(handle)
    losses = []
    try:
        for step in range(args.steps):
            start = time.perf_counter()
            optimizer.zero_grad(set_to_none=True)
            with torch.autocast(device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None):
                depth = model(images)["depth"]
            loss = (depth.float() - target).abs().mean()
            scaler.scale(loss).backward()
            if step == 0:
                missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
                # A depth loss does not reach the camera encoder/decoder or the auxiliary head: those stay None
                # with or without the switch (tests/test_train_da3.py checks that the two sets are equal).
                print(f"trainable parameters without a gradient: {len(missing)} of {len(params)}")
            scaler.step(optimizer)
            scaler.update()
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            losses.append(loss.item())
            print(f"step {step}: loss {losses[-1]:.4f}  ({time.perf_counter() - start:.2f} s)")
    finally:
        if handle is not None:
            stats = handle.stats
            print(
                f"asym calls per layer {dict(stats.asym_calls)}, skipped {dict(stats.skipped_calls)}, "
                f"recomputed {stats.recomputed}, fallbacks {dict(stats.fallbacks) or 'none'}"
            )
            handle.remove()
        if low is not None:
            low.remove()
    print(f"loss {losses[0]:.4f} -> {losses[-1]:.4f}: {'decreasing' if losses[-1] < losses[0] else 'NOT decreasing'}")
    if device.type == "cuda":
        print(f"peak GPU memory {torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB")
    else:
        print(
            "On a GPU: python python/examples/finetune_da3.py --device cuda --dtype bf16 --config da3-giant "
            "--frames 200 --size 518 --checkpoint --train-from-block 30 --low-memory (add --off for the baseline "
            "without reduction)"
        )


if __name__ == "__main__":
    main()
