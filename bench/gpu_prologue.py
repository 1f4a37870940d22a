"""The fused q/k prologue (LayerNorm over the head dim + 2-D RoPE + cast) on a GPU: parity and time.

    python bench/gpu_prologue.py            # DA3-Giant global layer at 1,000 frames (< 1 min on one H100/H200)
    python bench/gpu_prologue.py --smoke    # tiny shapes on the CPU under the Triton interpreter (CI check)

Shapes: DA3-Giant's global attention at 504 x 378 (patch grid 36 x 27, one camera token: P = 973), S frames
(default 1,000: N = 973,000 tokens), H = 24 heads of D = 64, C = 1536; qkv is a contiguous (B, N, 3C) bf16
tensor (the qkv Linear's output layout under bf16 autocast), q/k/v its (B, N, 3, H, D) view; positions as DA3
builds them (global layers: patches at (1, 1), the camera token at (0, 0); local layers: grid + 1).

1. parity: the fused kernel vs the PyTorch reference (fp32 math, chunked over tokens) at the full shape for
   both kinds of positions and at small shapes (odd N, B = 2, D = 32/64/128), by flash-attention's 2x rule:
   the kernel's max error vs the fp32 result <= 2 x the error of the reference's own cast + ATOL. Also the
   reference vs DA3's eager modules on one chunk (informative: both are fp32 math).
2. prologue timing (CUDA events, median of --reps): DA3's eager prologue under bf16 autocast (q_norm, k_norm,
   rope on q and k, fp32 out), the same plus the cast to bf16 that the accelerated dispatcher then makes (what
   an accelerated layer pays today), the fused kernel (default tiles, then a small tile sweep), and the
   memory-bound floor: a plain copy of the strided bf16 q/k views into contiguous bf16 tensors, which moves
   the same bytes as the kernel (read q, k; write q, k). GB/s = those bytes / time. ``--no-sweep`` skips the
   four other tile configs.
3. module timing: one DA3 ``Attention`` built with DA3-Giant's global-layer arguments (random weights,
   ``qk_norm=True``, DA3's RotaryPositionEmbedding2D), in a minimal DA3-shaped tree so that
   ``sk.accelerate`` hooks it, fed fp32 x (norm1's output under autocast) under bf16 autocast at S frames, as a
   high-sensitivity layer (``--low``: a low-sensitivity one, 3 x r_kv): accelerated with DA3's own prologue,
   with the fused prologue projecting everything (``reduced_projections = False``), and with the fused
   prologue's reduced layer (K/V projected for the kept frames only, ``proj`` on the merged rows: the default);
   module time, the handle's call counts (fused / reduced), the relative differences of the outputs and the
   time saved; then the projection GEMMs alone, full and reduced.

Exits non-zero when a parity check fails.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

if "--smoke" in sys.argv:  # Triton reads this when a kernel module is imported
    os.environ.setdefault("TRITON_INTERPRET", "1")

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch import nn  # noqa: E402

import spark3r_kernels as sk  # noqa: E402
from spark3r_kernels import reference  # noqa: E402
from spark3r_kernels.benchmark import median_ms  # noqa: E402
from spark3r_kernels.integrations import AccelerationSettings, prologue  # noqa: E402
from spark3r_kernels.schedule import resolve_factors  # noqa: E402
from spark3r_kernels.synthetic import rope_positions  # noqa: E402

ATOL = {torch.float32: 2e-5, torch.float16: 2e-3, torch.bfloat16: 1.6e-2}
FAILED: list[str] = []


# ----------------------------------------------------------------------------- inputs
def positions(B: int, S: int, hw: tuple[int, int], special: int, *, nodiff: bool, device) -> torch.Tensor:
    """DA3's ``pos`` (B, S * P, 2) int64: special tokens (0, 0); patches (y + 1, x + 1), or (1, 1) for global layers."""
    return rope_positions(B, S, hw, special, same_position=nodiff, device=device)


def da3_attention(C: int, H: int, device, seed: int = 0) -> nn.Module:
    """DA3's own Attention with a DA3-Giant global block's arguments; LayerNorm weights away from (1, 0)."""
    from depth_anything_3.model.dinov2.layers.attention import Attention
    from depth_anything_3.model.dinov2.layers.rope import RotaryPositionEmbedding2D

    torch.manual_seed(seed)
    m = Attention(C, num_heads=H, qkv_bias=True, proj_bias=True, qk_norm=True, rope=RotaryPositionEmbedding2D(100.0))
    with torch.no_grad():
        for norm in (m.q_norm, m.k_norm):
            norm.weight.uniform_(0.5, 1.5)
            norm.bias.normal_(0, 0.3)
    return m.to(device).eval()


def norm_kwargs(m: nn.Module, pos: torch.Tensor | None) -> dict:
    return dict(
        q_weight=m.q_norm.weight,
        q_bias=m.q_norm.bias,
        q_eps=m.q_norm.eps,
        k_weight=m.k_norm.weight,
        k_bias=m.k_norm.bias,
        k_eps=m.k_norm.eps,
        pos=pos,
        rope_base=m.rope.base_frequency if pos is not None else None,
    )


# ----------------------------------------------------------------------------- parity
def check_parity(label: str, qkv: torch.Tensor, kw: dict, out_dtype: torch.dtype, chunk: int) -> tuple:
    """Fused vs reference by the 2x rule, the reference run on ``chunk`` tokens at a time; returns (q, k)."""
    from spark3r_kernels.triton.norm_rope import qk_prologue

    q, k = qk_prologue(qkv, **kw, out_dtype=out_dtype)
    N = qkv.shape[1]
    err = base = 0.0
    finite = bool(torch.isfinite(q).all() and torch.isfinite(k).all())
    for n0 in range(0, N, chunk):
        n1 = min(N, n0 + chunk)
        sub = dict(kw, pos=None if kw["pos"] is None else kw["pos"][:, n0:n1])
        hi = reference.qk_prologue(qkv[:, n0:n1], **sub, out_dtype=torch.float32)
        lo = reference.qk_prologue(qkv[:, n0:n1], **sub, out_dtype=out_dtype)
        for got, h, lo_ in zip((q, k), hi, lo, strict=True):
            g = got[:, :, n0:n1].float()
            err = max(err, (g - h).abs().max().item())
            base = max(base, (lo_.float() - h).abs().max().item())
        del hi, lo
    bound = 2 * base + ATOL[out_dtype]
    ok = finite and err <= bound
    if not ok:
        FAILED.append(label)
    shape = "x".join(map(str, qkv.shape))
    print(
        f"parity  {label:<34} {shape:<22} {str(out_dtype)[6:]:<9} {err:10.3e} {bound:10.3e}  {'ok' if ok else 'FAIL'}"
    )
    return q, k


def eager_vs_reference(m: nn.Module, qkv: torch.Tensor, pos: torch.Tensor, device, chunk: int) -> None:
    """DA3's eager q/k (bf16 autocast: fp32 LayerNorm + RoPE) vs the reference on the first ``chunk`` tokens."""
    sub, p = qkv[:, :chunk], pos[:, :chunk]
    with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
        v = sub.permute(2, 0, 3, 1, 4)
        q, k = m.rope(m.q_norm(v[0]), p), m.rope(m.k_norm(v[1]), p)
    q_r, k_r = reference.qk_prologue(sub, **norm_kwargs(m, p), out_dtype=torch.float32)
    diff = max((q.float() - q_r).abs().max().item(), (k.float() - k_r).abs().max().item())
    print(f"parity  {'DA3 eager vs reference (info)':<34} {chunk} tokens{'':<12} {str(q.dtype)[6:]:<9} {diff:10.3e}")


# ----------------------------------------------------------------------------- timing
def timed(label: str, fn, device, reps: int, nbytes: float | None = None) -> float:
    ms = median_ms(fn, reps=reps, device=device)
    rate = f" {nbytes / ms / 1e6:9.1f} GB/s" if nbytes else ""
    print(f"time    {label:<58} {ms:10.3f} ms{rate}")
    return ms


class _Blocks(nn.Module):
    """The DA3 adapter's shape: ``backbone.pretrained.blocks[i].attn``, ``alt_start = 0`` (block 1 is global)."""

    def __init__(self, attn: nn.Module) -> None:
        super().__init__()
        first = nn.Module()
        first.attn = nn.Identity()
        second = nn.Module()
        second.attn = attn
        self.blocks = nn.ModuleList([first, second])
        self.alt_start = 0
        self.patch_size = 14
        self.num_register_tokens = 0


class _Backbone(nn.Module):
    def __init__(self, attn: nn.Module) -> None:
        super().__init__()
        self.pretrained = _Blocks(attn)

    def forward(self, images: torch.Tensor, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        return self.pretrained.blocks[1].attn(x, pos=pos)  # images: read for (B, S, H, W) by the handle


class _Tree(nn.Module):
    def __init__(self, attn: nn.Module) -> None:
        super().__init__()
        self.backbone = _Backbone(attn)


def module_section(args, device, S: int, hw, C: int, H: int) -> None:
    P = 1 + hw[0] * hw[1]
    N = S * P
    attn = da3_attention(C, H, device, seed=1)
    tree = _Tree(attn)
    images = torch.empty(1, S, 3, hw[0] * 14, hw[1] * 14, device="meta")  # only its shape is read
    pos = positions(1, S, hw, 1, nodiff=True, device=device)
    x = torch.randn(1, N, C, device=device)  # norm1's output: fp32 under autocast
    # One layer of the preset: high-sensitivity (the base r_kv) unless --low (3 x r_kv)
    preset = sk.Preset(1, high=() if args.low else (0,))
    r_q, r_kv, _ = resolve_factors(S, args.r_q, args.r_kv, preset=preset, layer=0)
    reduced_layer = r_q > 1 or r_kv > 1
    autocast = dict(device_type=device.type, dtype=torch.bfloat16, enabled=device.type == "cuda")
    outs, times = {}, {}
    # Where accelerate() fuses by default, the first run switches it off.
    off = {"fused_prologue": False} if "fused_prologue" in AccelerationSettings.__dataclass_fields__ else {}
    modes = (("DA3 prologue", None), ("fused prologue, full projections", False))
    modes += (("fused prologue, reduced projections", True),)
    for label, reduced in modes:
        with sk.accelerate(tree, preset=preset, adapter="da3", r_q=args.r_q, r_kv=args.r_kv, **off) as handle:
            fp = None if reduced is None else prologue.install(handle, True)
            if fp is not None:
                fp.reduced_projections = reduced

            def run():
                with torch.no_grad(), torch.autocast(**autocast):
                    return tree.backbone(images, x, pos)

            times[label] = timed(f"module: {label} (r_q={r_q}, r_kv={r_kv})", run, device, args.module_reps)
            outs[label] = run()  # bf16 under autocast: 3 GB at 1,000 frames, not 6
            calls = handle.stats.total_asym
            extra = ""
            if fp is not None:
                st = fp.stats
                extra = f", fused {st.total_fused}, reduced {sum(st.reduced.values())}, fallbacks {dict(st.fallbacks)}"
                if st.total_fused != calls or st.fallbacks:
                    FAILED.append(f"module ({label}): not every call fused")
                if sum(st.reduced.values()) != (calls if reduced and reduced_layer else 0):
                    FAILED.append(f"module ({label}): reduced calls")
            print(f"        asym calls {calls}{extra}")
        if device.type == "cuda":
            torch.cuda.empty_cache()
    base, full, red = (label for label, _ in modes)
    diff = {
        pair: ((outs[pair[0]].float() - outs[pair[1]].float()).norm() / outs[pair[1]].float().norm()).item()
        for pair in ((full, base), (red, full), (red, base))
    }
    outs.clear()
    print(f"module  output rel. difference fused vs DA3 prologue: {diff[full, base]:.3e}; "
          f"time {times[base] / times[full]:.2f}x")  # fmt: skip
    print(
        f"module  output rel. difference reduced vs full projections: {diff[red, full]:.3e}; vs DA3 prologue "
        f"{diff[red, base]:.3e}; time {times[full]:.1f} -> {times[red]:.1f} ms "
        f"({times[full] - times[red]:+.1f} ms saved)"
    )
    if not diff[full, base] < 5e-2 or not diff[red, base] < 5e-2:
        FAILED.append("module output")
    if not diff[red, full] < 2e-2:  # the same function: bf16 GEMMs of other shapes round differently
        FAILED.append("module output: reduced vs full projections")
    projection_gemms(args, device, attn, x, S, P, r_kv, r_q, autocast)


def projection_gemms(args, device, attn: nn.Module, x: torch.Tensor, S: int, P: int, r_kv: int, r_q: int, autocast):
    """The projections alone (bf16 autocast): the full qkv and proj GEMMs, and the reduced ones (q for every token,
    K/V for the kept frames, proj for N / r_q rows, the merged row count the plan aims at)."""
    C = x.shape[-1]
    w, b = attn.qkv.weight, attn.qkv.bias
    kept = -(-S // r_kv) * P
    rows = -(-x.shape[1] // r_q)
    y_full = torch.randn(1, x.shape[1], C, device=device, dtype=torch.bfloat16 if device.type == "cuda" else x.dtype)
    y_rows = y_full[:, :rows]

    def full():
        with torch.no_grad(), torch.autocast(**autocast):
            return attn.qkv(x), attn.proj(y_full)

    def reduced():
        with torch.no_grad(), torch.autocast(**autocast):
            x_kept = x.unflatten(1, (S, P))[:, ::r_kv].flatten(1, 2)  # the copy the reduced forward makes
            return F.linear(x, w[:C], b[:C]), F.linear(x_kept, w[C:], b[C:]), attn.proj(y_rows)

    t_full = timed("GEMMs: full qkv + proj (N rows)", full, device, args.reps)
    t_red = timed(f"GEMMs: q (N rows) + k/v ({kept} rows, copy incl.) + proj ({rows} rows)", reduced, device, args.reps)
    print(f"gemms   projections {t_full:.1f} -> {t_red:.1f} ms ({t_full - t_red:+.1f} ms saved)")


def full_shape_section(args, device, S: int, hw, H: int, D: int, gen, big_chunk: int) -> None:
    """Parity at the full shape (both kinds of positions) and the prologue timings; frees its tensors on return."""
    C, P = H * D, 1 + hw[0] * hw[1]
    N = S * P
    m = da3_attention(C, H, device)
    qkv_flat = torch.randn(1, N, 3 * C, device=device, generator=gen, dtype=torch.bfloat16)
    qkv = qkv_flat.unflatten(-1, (3, H, D))
    pos_global = positions(1, S, hw, 1, nodiff=True, device=device)
    pos_local = positions(1, S, hw, 1, nodiff=False, device=device)
    for label, pos in (("global positions (patches at 1, 1)", pos_global), ("local positions (grid + 1)", pos_local)):
        q, k = check_parity(label, qkv, norm_kwargs(m, pos), torch.bfloat16, big_chunk)
        del q, k
    eager_vs_reference(m, qkv, pos_local, device, min(N, 1 << 16))

    from spark3r_kernels.triton.norm_rope import default_config, qk_prologue

    nbytes = 2 * 2 * N * C * qkv.element_size()  # read q, k; write q, k
    views = qkv.permute(2, 0, 3, 1, 4)
    autocast = dict(device_type=device.type, dtype=torch.bfloat16, enabled=device.type == "cuda")
    kw = norm_kwargs(m, pos_global)

    def eager():
        with torch.no_grad(), torch.autocast(**autocast):
            q, k = m.q_norm(views[0]), m.k_norm(views[1])
            return m.rope(q, pos_global), m.rope(k, pos_global)

    def eager_cast():
        q, k = eager()
        return q.to(torch.bfloat16), k.to(torch.bfloat16)

    def floor():
        return views[0].contiguous(), views[1].contiguous()

    print()
    t_eager = timed("DA3 eager prologue, bf16 autocast (q_norm, k_norm, rope x2)", eager, device, args.reps)
    timed("DA3 eager prologue + cast to bf16 (what asym_sdpa receives)", eager_cast, device, args.reps)
    cfg = default_config(D)
    t_fused = timed(
        f"fused prologue kernel (BLOCK_N={cfg['BLOCK_N']}, warps={cfg['num_warps']})",
        lambda: qk_prologue(qkv, **kw, out_dtype=torch.bfloat16),
        device,
        args.reps,
        nbytes,
    )
    t_floor = timed("floor: copy of the strided bf16 q/k views (same bytes)", floor, device, args.reps, nbytes)
    if device.type == "cuda" and not args.no_sweep:
        # Tiles around the default 64/4 (registers a thread on sm_90 at D = 64: 64/4 and 32/2: 154, 32/4 and 64/8:
        # 91, 128/8: 128)
        for block_n, warps in ((32, 4), (64, 8), (128, 8), (32, 2)):
            c = {"BLOCK_N": block_n, "num_warps": warps}
            timed(f"  fused, BLOCK_N={block_n}, warps={warps}", lambda c=c: qk_prologue(
                qkv, **kw, out_dtype=torch.bfloat16, config=c), device, args.reps, nbytes)  # fmt: skip
    print(
        f"prologue: fused {t_eager / t_fused:.1f}x faster than DA3's eager; {t_floor / t_fused:.2f} of the copy floor"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="tiny shapes on the CPU (Triton interpreter)")
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--reps", type=int, default=10, help="timed calls per prologue measurement (median)")
    ap.add_argument("--module-reps", type=int, default=3, help="timed calls per module measurement (median)")
    ap.add_argument("--r-q", type=int, default=None, help="query factor (default: the length rule)")
    ap.add_argument("--r-kv", type=int, default=None, help="key/value factor (default: the length rule)")
    ap.add_argument("--low", action="store_true", help="time a low-sensitivity layer (3 x r_kv) in the module timing")
    ap.add_argument("--no-module", action="store_true", help="skip the module timing")
    ap.add_argument("--no-sweep", action="store_true", help="time the kernel's default tiles only")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    if args.smoke:
        device = torch.device("cpu")
        S, hw, H, D = 3, (2, 3), 2, 64
        args.reps = args.module_reps = 1
        # a reduced layer even at 3 frames (the length rule gives factors of 1 there)
        args.r_q = 2 if args.r_q is None else args.r_q
        args.r_kv = 2 if args.r_kv is None else args.r_kv
        big_chunk = 1 << 30
    else:
        if not torch.cuda.is_available():
            print("needs a CUDA GPU (or --smoke on a CPU)")
            return 2
        device = torch.device("cuda")
        S, hw, H, D = args.frames, (27, 36), 24, 64
        big_chunk = 1 << 17
    C, P = H * D, 1 + hw[0] * hw[1]
    N = S * P
    name = torch.cuda.get_device_name() if device.type == "cuda" else "CPU (Triton interpreter)"
    import triton

    print(f"device {name}; torch {torch.__version__}, triton {triton.__version__}")
    print(f"shape: S={S} frames x P={P} tokens = N={N}, H={H}, D={D}, C={C}; qkv bf16 (1, N, 3C)")
    gen = torch.Generator(device=device).manual_seed(0)
    print(f"{'':8}{'check':<34} {'qkv shape':<22} {'out':<9} {'max err':>10} {'2x bound':>10}")

    # -- parity at small shapes (odd N, B = 2, three head dims, fp32/bf16 outputs, local positions)
    m_small = {d: da3_attention(4 * d, 4, device, seed=d) for d in (32, 64, 128)}
    for d, m in m_small.items():
        B, Ss, hws = 2, 3, (3, 5)
        Ns = Ss * (1 + hws[0] * hws[1])
        qkv = torch.randn(B, Ns, 3 * 4 * d, device=device, generator=gen).to(torch.bfloat16).unflatten(-1, (3, 4, d))
        pos = positions(B, Ss, hws, 1, nodiff=False, device=device)
        for out_dtype in (torch.bfloat16, torch.float32):
            check_parity(f"small D={d}", qkv, norm_kwargs(m, pos), out_dtype, 1 << 30)

    full_shape_section(args, device, S, hw, H, D, gen, big_chunk)
    if device.type == "cuda":
        torch.cuda.empty_cache()

    if not args.no_module:
        print()
        module_section(args, device, S, hw, C, H)
        if device.type == "cuda":
            print(f"peak memory {torch.cuda.max_memory_allocated() / 2**30:.1f} GiB")
    print("\nparity:", "FAIL " + ", ".join(FAILED) if FAILED else "all ok")
    return 1 if FAILED else 0


if __name__ == "__main__":
    t0 = time.perf_counter()
    rc = main()
    print(f"({time.perf_counter() - t0:.1f} s)")
    sys.exit(rc)
