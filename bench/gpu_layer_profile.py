"""Where one DA3-Giant global-attention layer spends its time at 1,000 frames: per stage, per kernel, vs anchors.

Usage (device machine, about 2-3 minutes on an H100; build the CUDA extension first or the cuda backend is
skipped): ``python -m spark3r_kernels build; PYTHONUNBUFFERED=1 python bench/gpu_layer_profile.py --out $OUT``.
On a CPU: ``python bench/gpu_layer_profile.py --smoke --out /tmp/lp`` (tiny shapes, Triton interpreter).

1. ``asym`` rows: the dispatcher's path on one layer's q, k, v (B=1, H=24, D=64, S frames of
   P = special + 27 x 36 patches at 504 x 378, as the DA3 adapter reports them), for the preset's two kinds of
   layer (``da3``: layer 0 has r_kv = 3 x base, layer 3 the base; r_q from the length rule), per backend:
   q and k arrive in float32 (DA3's q/k norm and RoPE run in fp32 under autocast) and v as a strided bf16 view
   of the packed qkv, exactly what the patched SDPA receives. Stages, each timed alone with CUDA events
   (median of ``--reps``): ``cast`` (the autocast rule), ``problem`` (validation, host only), ``matching``
   (cosine_matches), ``select`` (plan_from_matches, with its one host sync), ``merge``, ``attention``,
   ``unmerge``, and ``run_asym`` end to end (GPU time and host wall time: a gap between them is host time).
2. ``anchor`` rows: cuDNN and flash SDPA on the pre-gathered reduced problem (the merged queries x the kept
   frames' keys/values, contiguous), the same FLOPs as our ``attention`` stage.
3. ``kernels``: torch.profiler's top GPU kernels of one ``run_asym`` per backend and layer kind.
4. ``block`` rows: the same layers hooked inside the real DA3-Giant (random weights, bf16 autocast) at S
   frames: one global block dense once (layer 3) and accelerated, with CUDA events around the block, its
   attention module, the core (qkv output to proj input: q/k norm, RoPE, SDPA, transpose) and the dispatcher's
   ``compute`` (asym_sdpa itself), plus the top kernels of one accelerated block.

Prints a compact table and writes ``layer_profile.csv`` and ``layer_profile.txt`` (the report) under ``--out``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import os
import statistics
import sys
import time
from functools import partial
from pathlib import Path

import torch

# DA3-Giant's global attention when its config cannot be read: 24 heads of 64, patch 14, one special token.
GIANT_HEADS, GIANT_HEAD_DIM, GIANT_SPECIAL, PATCH = 24, 64, 1, 14
# The spans timed inside the real block, outermost first.
STAGES = (
    "block",
    "attention module",
    "core (qkv out -> proj in)",
    "dispatch (cast + asym_sdpa)",
    "asym_sdpa (dispatcher compute)",
)
FIELDS = ("section", "backend", "layer", "r_q", "r_kv", "stage", "ms", "host_ms", "tflops", "note")


class Report:
    """Rows for the CSV and lines for the text report (printed as they come)."""

    def __init__(self) -> None:
        self.rows: list[dict] = []
        self.lines: list[str] = []

    def say(self, text: str = "") -> None:
        print(text, flush=True)
        self.lines.append(text)

    def row(self, section: str, stage: str, ms: float | None, **kw) -> None:
        r = dict.fromkeys(FIELDS, "")
        r.update(section=section, stage=stage, ms=ms, **kw)
        self.rows.append(r)
        tf = f"{r['tflops']:8.1f}" if isinstance(r["tflops"], float) else " " * 8
        host = f"{r['host_ms']:9.2f}" if isinstance(r["host_ms"], float) else " " * 9
        ms_s = f"{ms:9.2f}" if ms is not None else "        -"
        self.say(
            f"{section:<7} {r['backend']:<7} {r['layer']!s:>5} {r['r_q']!s:>3} {r['r_kv']!s:>4} {stage:<30} "
            f"{ms_s} {host} {tf}  {r['note']}"
        )

    def header(self) -> None:
        self.say(f"{'section':<7} {'backend':<7} {'layer':>5} {'r_q':>3} {'r_kv':>4} {'stage':<30} "
                 f"{'GPU ms':>9} {'host ms':>9} {'TFLOP/s':>8}")  # fmt: skip

    def write(self, out: Path) -> None:
        out.mkdir(parents=True, exist_ok=True)
        with (out / "layer_profile.csv").open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=FIELDS)
            writer.writeheader()
            for r in self.rows:
                writer.writerow({k: f"{v:.4g}" if isinstance(v, float) else v for k, v in r.items()})
        (out / "layer_profile.txt").write_text("\n".join(self.lines) + "\n")


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device: torch.device, reps: int) -> tuple[float, float, object]:
    """``(median GPU ms, median host ms, last result)`` of ``fn()`` after one warm-up call. GPU time comes
    from CUDA events around each call; host time is the wall time of the call without a sync (CPU: both are
    the wall time)."""
    out = fn()
    gpu, host = [], []
    for _ in range(reps):
        del out
        sync(device)
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
        t0 = time.perf_counter()
        out = fn()
        host.append(1e3 * (time.perf_counter() - t0))
        if device.type == "cuda":
            end.record()
            end.synchronize()
            gpu.append(start.elapsed_time(end))
        else:
            gpu.append(host[-1])
    return statistics.median(gpu), statistics.median(host), out


def top_kernels(fn, device: torch.device, rep: Report, label: str, count: int) -> None:
    """torch.profiler's top kernels of one call of ``fn`` by device (CUDA) or self CPU time."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    fn()  # warm
    sync(device)
    with profile(activities=activities) as prof:
        fn()
        sync(device)
    events = prof.key_averages()

    def device_us(e) -> float:
        return float(getattr(e, "self_device_time_total", getattr(e, "self_cuda_time_total", 0.0)) or 0.0)

    if device.type == "cuda":
        kernels = [e for e in events if device_us(e) > 0]
        kernels.sort(key=device_us, reverse=True)
        total = sum(device_us(e) for e in kernels)
        rep.say(f"-- top kernels, {label}: {total / 1e3:.2f} ms of GPU time in {len(kernels)} kernels/ops")
        for e in kernels[:count]:
            us = device_us(e)
            rep.say(f"   {us / 1e3:9.2f} ms {100 * us / total:5.1f}%  x{e.count:<4} {e.key[:90]}")
    else:
        ops = sorted(events, key=lambda e: e.self_cpu_time_total, reverse=True)
        rep.say(f"-- top ops (CPU), {label}")
        for e in ops[:count]:
            rep.say(f"   {e.self_cpu_time_total / 1e3:9.2f} ms  x{e.count:<4} {e.key[:90]}")


# ----------------------------------------------------------------------------- the problem
def da3_layout(smoke: bool) -> tuple[int, int, int, str]:
    """``(heads, head_dim, num_special, source)`` of DA3-Giant's global attention (its config: ViT-g, 1536
    channels in 24 heads, no register tokens, so the camera token is the one special token per frame; the
    real-block section prints the adapter's own P beside it)."""
    if smoke:
        return 2, 32, 1, "smoke shapes"
    return GIANT_HEADS, GIANT_HEAD_DIM, GIANT_SPECIAL, "DA3-Giant's config"


def layer_kinds(frames: int, smoke: bool) -> list[tuple[int, int, int]]:
    """``(layer, r_q, r_kv)`` for a low-sensitivity (0) and a high-sensitivity (3) layer of the ``da3`` preset."""
    from spark3r_kernels.schedule import resolve_factors

    if smoke:
        return [(0, 2, 3), (3, 2, 2)]
    return [(layer, *resolve_factors(frames, None, None, preset="da3", layer=layer)[:2]) for layer in (0, 3)]


def op_section(args, rep: Report, device, backends_: list[str]) -> None:
    from spark3r_kernels import api, backends, ops
    from spark3r_kernels.benchmark import sdpa_with
    from spark3r_kernels.plan import layout_on_device, plan_from_matches
    from spark3r_kernels.problem import asym_problem, autocast_qkv
    from spark3r_kernels.reference.attention import kept_frames
    from spark3r_kernels.synthetic import video_like_qkv

    H, D, special, source = da3_layout(args.smoke)
    grid = (args.height // PATCH, args.width // PATCH)
    P = special + grid[0] * grid[1]
    S = args.frames
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float16  # the interpreter has no bf16 dot
    rep.say(f"layer problem: B=1, H={H}, D={D}, S={S}, P={P} ({special} special + {grid[0]}x{grid[1]} patches; "
            f"{source}), N={S * P}, {dtype}")  # fmt: skip
    q, k, v = video_like_qkv(1, H, S, P, D, device=device, dtype=dtype, packed=True)
    q32, k32 = q.float(), k.float()  # DA3's q/k norm and RoPE output fp32 under autocast; v stays a bf16 view
    del q, k
    autocast = torch.autocast(device.type, dtype=dtype)
    for layer, r_q, r_kv in layer_kinds(S, args.smoke):
        attention_ms: dict = {}  # kernel -> (GPU ms, host ms): "cuda" runs the Triton attention, timed once
        opts = dict(num_frames=S, patch_hw=grid, num_special=special, r_q=r_q, r_kv=r_kv, protect_first_frame=True)
        with autocast:
            cast_ms, cast_host, (q, k, vv) = timed(partial(autocast_qkv, q32, k32, v), device, args.reps)
        kw = dict(layer=layer, r_q=r_q, r_kv=r_kv)
        rep.row("asym", "cast (autocast rule)", cast_ms, backend="-", host_ms=cast_host, **kw,
                note=f"q, k fp32 -> {dtype}; v {'as is' if vv is v else 'cast'}")  # fmt: skip
        for b in backends_:
            bkw = dict(kw, backend=b)
            t0 = time.perf_counter()
            p, q, k, vv, _ = asym_problem(q, k, vv, backend=b, **opts)
            rep.row("asym", "problem (validation)", None, host_ms=1e3 * (time.perf_counter() - t0), **bkw)
            layout = layout_on_device(p.layout, device)
            matches = backends.function(p.backends["plan"], "cosine_matches")
            m_ms, m_host, found = timed(partial(matches, q, layout), device, args.reps)
            rep.row("asym", "matching", m_ms, host_ms=m_host, **bkw)
            s_ms, s_host, plan = timed(partial(plan_from_matches, *found, layout), device, args.reps)
            rep.row("asym", "select (plan_from_matches)", s_ms, host_ms=s_host, **bkw, note="one host sync (R)")
            t2r, counts = plan.token_to_row, plan.row_counts
            g_ms, g_host, qm = timed(partial(ops.merge, q, t2r, counts, p.backends["merge"]), device, args.reps)
            rep.row("asym", "merge", g_ms, host_ms=g_host, **bkw, note=f"R={qm.shape[2]} rows")
            keys = len(range(0, S, r_kv)) * P
            flops = 4 * H * qm.shape[2] * keys * D
            att = p.backends["attention"]
            run = partial(ops.attention, qm, k, vv, S, r_kv, p.scale, att)
            kernel = backends.function(att, "frame_stride_attention")
            if kernel in attention_ms:  # an earlier backend's kernel: its time, not a second measurement
                (a_ms, a_host), y, again = attention_ms[kernel], run(), ", timed above (same kernel)"
            else:
                a_ms, a_host, y = timed(run, device, args.reps)
                attention_ms[kernel], again = (a_ms, a_host), ""
            rep.row("asym", "attention", a_ms, host_ms=a_host, tflops=flops / a_ms / 1e9, **bkw,
                    note=f"{qm.shape[2]} x {keys} keys{again}")  # fmt: skip
            u_ms, u_host, _ = timed(partial(ops.unmerge, y, t2r, p.backends["unmerge"]), device, args.reps)
            rep.row("asym", "unmerge", u_ms, host_ms=u_host, **bkw)
            r_ms, r_host, _ = timed(partial(api.run_asym, p, q, k, vv), device, args.reps)
            parts = m_ms + s_ms + g_ms + a_ms + u_ms
            rep.row("asym", "run_asym (end to end)", r_ms, host_ms=r_host, **bkw,
                    note=f"stages sum {parts:.2f} ms; plan = matching + select")  # fmt: skip
            top_kernels(partial(api.run_asym, p, q, k, vv), device, rep, f"run_asym {b}, layer {layer}", args.top)
        # The anchors: the same reduced problem, pre-gathered and contiguous (what cuDNN/flash need).
        qm_c = qm.contiguous()
        kk, vk = kept_frames(k, S, r_kv).contiguous(), kept_frames(vv, S, r_kv).contiguous()
        anchors = {"cuDNN SDPA": "cudnn", "flash SDPA": "flash"} if device.type == "cuda" else {"math SDPA": "math"}
        for name, kind in anchors.items():
            try:
                ms, host, _ = timed(partial(sdpa_with(kind), qm_c, kk, vk), device, args.reps)
                rep.row("anchor", f"{name} (gathered)", ms, host_ms=host, tflops=flops / ms / 1e9, **kw)
            except RuntimeError as exc:
                rep.row("anchor", f"{name} (gathered)", None, **kw, note=f"not run: {str(exc).splitlines()[0][:60]}")
        del qm, qm_c, kk, vk, y, plan, found


# ----------------------------------------------------------------------------- the real block
def block_section(args, rep: Report, device, backends_: list[str]) -> None:
    import spark3r_kernels as sk
    from spark3r_kernels.benchmark import Spans
    from spark3r_kernels.integrations import find_layout
    from spark3r_kernels.model_bench import build_model, scaled_da3_preset

    name = "da3-small" if args.smoke else "da3-giant"
    t0 = time.perf_counter()
    model = build_model(name, device)
    layout = find_layout(model, "da3")
    vit = model.backbone.pretrained
    global_blocks = [i for i in range(len(vit.blocks)) if i >= vit.alt_start and i % 2 == 1]
    preset = scaled_da3_preset(layout.num_layers)
    S, Hi, Wi = args.frames, args.height, args.width
    P = layout.tokens_per_frame((Hi, Wi))
    heads = layout.attention[0].num_heads
    rep.say(
        f"\nreal block: {name} built in {time.perf_counter() - t0:.1f} s; S={S}, P={P} ({layout.num_special} special, "
        f"as the adapter reports), H={heads}, D={vit.embed_dim // heads}, preset {preset.name}"
    )
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    gen = torch.Generator(device=device).manual_seed(0)
    x = torch.randn(1, S, P, vit.embed_dim, generator=gen, device=device)
    _, pos = vit._prepare_rope(1, S, Hi, Wi, device)  # global blocks use the frame-agnostic positions
    images = torch.empty(1, S, 3, Hi, Wi, device="meta")  # what the adapter reads B, S, (H, W) from
    spans = Spans(device)
    seen: list[str] = []  # what the dispatcher received
    hooks = []
    for attn in layout.attention.values():
        hooks += [
            attn.register_forward_pre_hook(lambda *a: spans.start("attention module")),
            attn.register_forward_hook(lambda *a: spans.stop("attention module")),
            attn.qkv.register_forward_hook(lambda *a: spans.start("core (qkv out -> proj in)")),
            attn.proj.register_forward_pre_hook(lambda *a: spans.stop("core (qkv out -> proj in)")),
        ]

    def run_block(i: int):
        spans.start("block")
        with torch.no_grad(), torch.autocast(device.type, dtype=dtype, enabled=dtype != torch.float32):
            out = model.backbone(images, x, pos, vit.blocks[i])
        spans.stop("block")
        return out

    # The backbone's forward runs one global block: the adapter's input hook still sees the images' shape.
    model.backbone.forward = lambda images, x, pos, blk: vit.process_attention(x, blk, "global", pos=pos)
    overrides = dict(r_q=2, r_kv=2) if args.smoke else {}
    try:
        kinds = layer_kinds(S, args.smoke)
        if args.dense_block:
            layer = kinds[-1][0]
            spans.clear()
            _, _, out = timed(partial(run_block, global_blocks[layer]), device, 1)
            del out
            for stage in STAGES[:3]:
                rep.row("block", f"dense: {stage}", (spans.ms(stage) or 0.0) / 2, backend="sdpa", layer=layer,
                        note="mean of 2 calls")  # fmt: skip
        for b in backends_:
            with sk.accelerate(model, preset=preset, adapter="da3", backend=b, **overrides) as handle:

                def spanned(ctx, q, k, v, compute=handle.compute, **kw):
                    spans.start("asym_sdpa (dispatcher compute)")
                    out = compute(ctx, q, k, v, **kw)
                    spans.stop("asym_sdpa (dispatcher compute)")
                    return out

                def dispatched(original, ctx, args_, kwargs, dispatch=handle.dispatch):
                    q, k, v = args_[:3]
                    seen.append(f"q {q.dtype} {tuple(q.stride())}, k {k.dtype}, v {v.dtype} {tuple(v.stride())}")
                    spans.start("dispatch (cast + asym_sdpa)")
                    out = dispatch(original, ctx, args_, kwargs)
                    spans.stop("dispatch (cast + asym_sdpa)")
                    return out

                handle.compute, handle.dispatch = spanned, dispatched
                for layer, r_q, r_kv in kinds:
                    spans.clear()
                    _, host, out = timed(partial(run_block, global_blocks[layer]), device, args.reps)
                    del out
                    calls = args.reps + 1
                    for stage in STAGES:
                        ms = spans.ms(stage)
                        rep.row("block", stage, None if ms is None else ms / calls, backend=b, layer=layer,
                                r_q=r_q, r_kv=r_kv, host_ms=host if stage == "block" else "")  # fmt: skip
                    rep.say(f"   dispatcher got: {seen[-1] if seen else 'no call'}")
                    top_kernels(partial(run_block, global_blocks[layer]), device, rep,
                                f"accelerated block {b}, layer {layer}", args.top)  # fmt: skip
                rep.say(f"   {handle.stats.total_asym} asym calls, fallbacks {dict(handle.stats.fallbacks)}")
    finally:
        del model.backbone.forward
        for h in hooks:
            h.remove()


# ----------------------------------------------------------------------------- main
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="bench/out/layer_profile", help="directory for the CSV and the report")
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--size", default="504x378", help="WIDTHxHEIGHT of the frames (multiples of 14)")
    p.add_argument("--backends", nargs="+", default=None, help="default: triton, and cuda when its extension loads")
    p.add_argument("--reps", type=int, default=5, help="timed calls per stage (median)")
    p.add_argument("--top", type=int, default=10, help="kernels listed per profile")
    p.add_argument("--no-ops", dest="ops", action="store_false", help="skip the op-level stages and anchors")
    p.add_argument("--no-block", dest="block", action="store_false", help="skip the real-model block")
    p.add_argument("--no-dense-block", dest="dense_block", action="store_false", help="skip the dense block")
    p.add_argument("--smoke", action="store_true", help="tiny shapes on the CPU (Triton interpreter)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    device = torch.device("cuda" if torch.cuda.is_available() and not args.smoke else "cpu")
    if device.type == "cpu":
        os.environ.setdefault("TRITON_INTERPRET", "1")  # before the kernels are first imported
    if args.smoke:
        args.frames, args.size, args.reps, args.top = min(args.frames, 6), "56x42", 1, 5
    args.width, args.height = (int(v) for v in args.size.lower().split("x"))
    from spark3r_kernels.benchmark import device_name

    rep = Report()
    started = time.perf_counter()
    backends_ = args.backends
    if backends_ is None:
        from spark3r_kernels.cuda import _build

        backends_ = ["triton"] + (["cuda"] if device.type == "cuda" and _build.loadable() else [])
        if device.type == "cpu":
            backends_ = ["torch", "triton"]
    rep.say(f"gpu_layer_profile on {device_name(device)}, torch {torch.__version__}, backends {backends_}")
    if "cuda" in backends_:
        from spark3r_kernels import cuda

        t0 = time.perf_counter()
        cuda.load(device)
        rep.say(f"cuda extension loaded in {time.perf_counter() - t0:.1f} s")
    rep.header()
    status = 0
    try:
        if args.ops:
            op_section(args, rep, device, backends_)
        sync(device)
        if device.type == "cuda":
            torch.cuda.empty_cache()
        if args.block:
            try:
                block_section(args, rep, device, backends_)
            except ImportError as exc:  # ModelUnavailableError: depth-anything-3 is not installed
                rep.say(f"real block skipped: {exc}")
            except RuntimeError as exc:
                if type(exc).__name__ != "ModelUnavailableError":
                    raise
                rep.say(f"real block skipped: {exc}")
    finally:
        rep.say(f"done in {time.perf_counter() - started:.1f} s")
        rep.write(Path(args.out))
        print(f"wrote {Path(args.out) / 'layer_profile.csv'} and layer_profile.txt")
    return status


if __name__ == "__main__":
    with contextlib.suppress(BrokenPipeError):
        sys.exit(main())
