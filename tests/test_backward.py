"""Backward of the fused path vs autograd through the reference (CPU: Triton interpreter, float32/float16):
the Triton backward kernels themselves, then training through the public API with ``backend="triton"``.

Every gradient is checked by flash-attention's 2x rule: its error vs autograd through the reference in fp32
is at most twice the error of autograd through the reference run in the kernel's dtype, plus ATOL. Kernel
outputs are written into NaN-poisoned tensors; pruned frames' K/V rows hold NaN/Inf, so any of them reaching
a gradient fails the test, and their dK/dV rows must be exactly zero.
"""

from __future__ import annotations

import functools
import json

import aot
import pytest
import torch
from helpers import assert_equal, assert_within_2x, poison_like, poison_pruned

import spark3r_kernels as sk
from spark3r_kernels import reference as ref
from spark3r_kernels.plan import MergePlan, merge_layout, plan_from_matches
from spark3r_kernels.synthetic import video_like_qkv, video_like_tokens

ab = pytest.importorskip("spark3r_kernels.triton.attention_backward")
mb = pytest.importorskip("spark3r_kernels.triton.merge_unmerge")

# bfloat16 only on the GPU: the interpreter's bf16 tl.dot returns garbage (a known upstream bug).
DTYPES = [torch.float32, torch.float16] + ([torch.bfloat16] if torch.cuda.is_available() else [])
NS, HW = 5, (4, 4)  # P = 5 + 4*4 = 21: not a multiple of the 16-row interpreter tiles (every frame has a tail)
P = NS + HW[0] * HW[1]


def _qkv(B, H, S, D, dtype, device, *, packed=False, seed=0, P=P):
    return video_like_qkv(B, H, S, P, D, dtype=dtype, packed=packed, seed=seed, device=device)


def _pruned_rows(N: int, num_frames: int, r_kv: int) -> torch.Tensor:
    P_ = N // num_frames
    return (torch.arange(N) // P_) % r_kv != 0


def _reference_grads(q, k, v, dout, *, num_frames, r_kv, scale, dtype):
    """Autograd through the reference in ``dtype`` (kept frames gathered first: pruned rows are NaN)."""
    leaves = [t.detach().to(dtype).requires_grad_() for t in (q, k, v)]
    out = ref.frame_stride_attention(*leaves, num_frames=num_frames, r_kv=r_kv, scale=scale)
    out.backward(dout.to(dtype))
    return out.detach(), [t.grad for t in leaves]


def _lse(q, k, *, num_frames, r_kv, scale):
    kk = ref.kept_frames(k.float(), num_frames, r_kv)
    return torch.logsumexp(scale * q.float() @ kk.transpose(-1, -2), dim=-1)


def _check_attention_backward(q, k, v, *, num_frames, r_kv, scale=None, seed=0, what="", config=None, kernel="auto"):
    """Kernel gradients (poisoned outputs, NaN in pruned frames) vs the reference by the 2x rule; ``config``:
    a tile override of the kernels (see ``backward_tiles``); ``kernel``: the dK/dV side's kernel."""
    D = q.shape[-1]
    scale = D**-0.5 if scale is None else scale
    gen = torch.Generator(device=q.device).manual_seed(seed)
    dout = torch.randn(q.shape, generator=gen, device=q.device).to(q.dtype)
    kw = dict(num_frames=num_frames, r_kv=r_kv, scale=scale)
    _, grads_hi = _reference_grads(q, k, v, dout, dtype=torch.float32, **kw)
    out_lo, grads_lo = _reference_grads(q, k, v, dout, dtype=q.dtype, **kw)
    kp, vp = poison_pruned(k, num_frames, r_kv), poison_pruned(v, num_frames, r_kv)
    dq, dk, dv = (poison_like(torch.empty(t.shape, dtype=q.dtype, device=q.device)) for t in (q, k, v))
    got = ab.frame_stride_attention_backward(
        q, kp, vp, out_lo, dout, _lse(q, k, **kw), **kw, dq=dq, dk=dk, dv=dv, _config=config, kernel=kernel
    )
    assert got[0] is dq and got[1] is dk and got[2] is dv
    pruned = _pruned_rows(k.shape[2], num_frames, r_kv).to(q.device)
    for name, g in (("dK", dk), ("dV", dv)):
        assert_equal(g[:, :, pruned], torch.zeros_like(g[:, :, pruned]), f"{what}: {name} of the pruned frames")
    for name, g, hi, lo in zip("qkv", got, grads_hi, grads_lo, strict=True):
        assert_within_2x(g, hi, lo, f"{what} d{name}")


# ----------------------------------------------------------------------------- attention backward
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("r_kv", [1, 2, 3])
def test_attention_backward_every_r_kv(device, dtype, r_kv):
    # S = 5 with r_kv = 2 or 3: the last kept frame is followed by fewer than r_kv - 1 pruned frames (or none);
    # Lq = 37 is not a multiple of the query tile; P = 21 leaves a tail tile in every frame.
    B, H, S, D = 2, 2, 5, 32
    q, k, v = _qkv(B, H, S, D, dtype, device, seed=r_kv)
    _check_attention_backward(q[:, :, 4:41], k, v, num_frames=S, r_kv=r_kv, what=f"r_kv={r_kv}")


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize(
    "options", [{"DP_FIRST": True}, {"TMA_Q": True}, {"DP_FIRST": True, "TMA_Q": True}, {"maxnreg": 168}]
)
def test_attention_backward_dkdv_schedules(device, dtype, options):
    # dO V^T issued before the exponentials, q/dO tiles through tensor descriptors (rows past Lq zero-filled), a
    # register cap (a launch option, not a constexpr): the same gradients, with frame tails, a ragged last query
    # tile and packed K/V views.
    B, H, S, D = 2, 1, 5, 32
    q, k, v = _qkv(B, H, S, D, dtype, device, packed=True, seed=21)
    tiles = ab.backward_tiles(D, dtype)
    config = {**tiles, "dkdv": {**tiles["dkdv"], **options}}
    _check_attention_backward(q[:, :, 2:39], k, v, num_frames=S, r_kv=2, what=str(options), config=config)


@pytest.mark.parametrize("dtype", DTYPES)
def test_attention_backward_packed_qkv_views(device, dtype):
    # VGGT layout: q, k, v are views of one (B, N, 3, H, D) buffer (token stride 3*H*D); q also subsampled.
    B, H, S, D = 2, 2, 4, 32
    q, k, v = _qkv(B, H, S, D, dtype, device, packed=True, seed=5)
    assert v.stride(2) == 3 * H * D and not v.is_contiguous()
    _check_attention_backward(q[:, :, ::3], k, v, num_frames=S, r_kv=3, what="packed")


# B = 1: (H, S, P, D, dtype, seed, the first Lq query rows (None: all), r_kv, scale (None: D ** -0.5))
SHAPES = {
    "last_frame_kept_no_pruned_after": (1, 7, P, 32, torch.float32, 6, 23, 3, None),  # kept frames 0, 3, 6
    "P16_tile_multiple_no_tail": (2, 4, 16, 32, torch.float16, 7, None, 2, None),
    "P9_shorter_than_a_tile": (2, 4, 9, 32, torch.float16, 7, None, 2, None),
    "single_frame": (1, 1, P, 32, torch.float32, 8, None, 1, None),
    "r_kv_past_the_end_frame0_only": (1, 3, P, 32, torch.float32, 8, 30, 5, None),
    "D64": (1, 3, P, 64, torch.float32, 64, 20, 2, None),
    "D128": (1, 3, P, 128, torch.float32, 128, 20, 2, None),
    "scale0.3": (2, 4, P, 32, torch.float32, 9, 30, 2, 0.3),
    "scale-0.2": (2, 4, P, 32, torch.float32, 9, 30, 2, -0.2),
}


@pytest.mark.parametrize("what, shape", SHAPES.items(), ids=list(SHAPES))
def test_attention_backward_shapes(device, what, shape):
    H, S, P_, D, dtype, seed, rows, r_kv, scale = shape
    q, k, v = _qkv(1, H, S, D, dtype, device, seed=seed, P=P_)
    _check_attention_backward(q[:, :, :rows], k, v, num_frames=S, r_kv=r_kv, scale=scale, what=what)


@pytest.mark.parametrize("Lq", [1, 16, 37, 129])  # under one tile, a tile multiple, a tail, past STATS_ALIGN
def test_row_statistics_fill_the_padded_rows_with_zeros(device, Lq):
    # The backward reads them without masks: every padded row must hold 0 (a NaN there would reach dK/dV).
    B, H, D = 2, 3, 32
    gen = torch.Generator(device=device).manual_seed(Lq)
    out, dout = (torch.randn(B, H, Lq, D, generator=gen, device=device) for _ in range(2))
    lse = torch.randn(B, H, Lq, generator=gen, device=device) * 4
    pad = -(-Lq // ab.STATS_ALIGN) * ab.STATS_ALIGN
    delta, lse2 = (poison_like(torch.empty(B * H, pad, device=device)) for _ in range(2))
    got = ab._row_statistics(out, dout, lse, ab.backward_tiles(D, torch.float32)["pre"], delta=delta, lse2=lse2)
    assert got[0] is delta and got[1] is lse2
    torch.testing.assert_close(delta[:, :Lq], (out * dout).sum(-1).reshape(B * H, Lq), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(lse2[:, :Lq], lse.reshape(B * H, Lq) * 1.4426950408889634, rtol=1e-6, atol=0.0)
    assert (delta[:, Lq:] == 0).all() and (lse2[:, Lq:] == 0).all()


def test_attention_backward_every_score_very_negative(device):
    # Every score of every row is about -96, so exp(-lse) overflows fp32: a column past a frame's end (its K row
    # loaded as zeros, score 0) would carry an infinite probability unless it is selected out.
    gen = torch.Generator(device=device).manual_seed(15)
    S, D = 3, 32
    k = 1 + 0.1 * torch.rand(1, 1, S * P, D, generator=gen, device=device)
    v = torch.randn(1, 1, S * P, D, generator=gen, device=device)
    q = 3 + 0.1 * torch.rand(1, 1, 20, D, generator=gen, device=device)
    kw = dict(num_frames=S, r_kv=2, scale=-1.0)
    lse = _lse(q, k, **kw)
    assert lse.max() < -89
    dout = torch.randn(q.shape, generator=gen, device=device)
    out, expected = _reference_grads(q, k, v, dout, dtype=torch.float32, **kw)
    got = ab.frame_stride_attention_backward(q, k, v, out, dout, lse, **kw)
    for name, g, e in zip(("dq", "dk", "dv"), got, expected, strict=True):
        # |scores| ~ 100 costs fp32 ~1e-5 in exp2's argument, and dQ cancels (near-equal keys): a yardstick
        # relative to the largest element, not ATOL. An unselected column would give inf or NaN.
        assert torch.isfinite(g).all(), name
        torch.testing.assert_close(g, e, rtol=0, atol=1e-3 * e.abs().max().item(), msg=name)


def test_attention_backward_is_deterministic_and_skips_unneeded_kernels(device):
    q, k, v = _qkv(1, 2, 5, 32, torch.float32, device, seed=10)
    q = q[:, :, :40]
    kw = dict(num_frames=5, r_kv=2, scale=32**-0.5)
    out = ref.frame_stride_attention(q, k, v, **kw)
    dout = torch.randn_like(out)
    lse = _lse(q, k, **kw)
    a = ab.frame_stride_attention_backward(q, k, v, out, dout, lse, **kw)
    b = ab.frame_stride_attention_backward(q, k, v, out, dout, lse, **kw)
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    dq, dk, dv = ab.frame_stride_attention_backward(q, k, v, out, dout, lse, **kw, compute_dkdv=False)
    assert dk is None and dv is None and torch.equal(dq, a[0])
    dq, dk, dv = ab.frame_stride_attention_backward(q, k, v, out, dout, lse, **kw, compute_dq=False)
    assert dq is None and torch.equal(dk, a[1]) and torch.equal(dv, a[2])


def test_attention_backward_no_queries_gives_zero_kv_grads(device):
    q, k, v = _qkv(1, 1, 2, 32, torch.float32, device)
    q0 = q[:, :, :0]
    dq, dk, dv = ab.frame_stride_attention_backward(
        q0, k, v, q0, q0, torch.empty(1, 1, 0), num_frames=2, r_kv=1, scale=0.1, dk=poison_like(k), dv=poison_like(v)
    )
    assert dq.shape == q0.shape and (dk == 0).all() and (dv == 0).all()


def test_attention_backward_bad_outputs_name_the_argument(device):
    # Everything else is validated by the public API; the backend checks only the outputs it is handed.
    q, k, v = _qkv(1, 1, 2, 32, torch.float32, device)
    lse = torch.zeros(1, 1, q.shape[2])
    with pytest.raises(ValueError, match=r"dk must be"):
        ab.frame_stride_attention_backward(q, k, v, q, q, lse, num_frames=2, r_kv=1, scale=0.1, dk=k.half())
    with pytest.raises(ValueError, match=r"dv must be .* dk's strides"):
        dv = torch.empty(k.shape[::-1]).transpose(0, 3)
        ab.frame_stride_attention_backward(q, k, v, q, q, lse, num_frames=2, r_kv=1, scale=0.1, dv=dv)


def test_attention_backward_mixed_dtypes_are_refused(device):
    # Every operand in q's dtype: the kernels stage all of them in q's (a wider dO would overrun its buffers).
    q, k, v = _qkv(1, 1, 2, 32, torch.float16, device)
    lse = torch.zeros(1, 1, q.shape[2])
    kw = dict(num_frames=2, r_kv=1, scale=0.1)
    with pytest.raises(ValueError, match=r"dout must have q's dtype torch.float16, got torch.float32"):
        ab.frame_stride_attention_backward(q, k, v, q, q.float(), lse, **kw)
    with pytest.raises(ValueError, match=r"k must have q's dtype"):
        ab.frame_stride_attention_backward(q, k.float(), v, q, q, lse, **kw)


def test_warp_specialized_backward_refuses_no_query_rows():
    ws = ab._ws
    if not ws.GLUON_AVAILABLE:
        pytest.skip("this Triton has no Gluon")
    q = torch.empty(1, 1, 0, 64, dtype=torch.bfloat16)
    k = torch.empty(1, 1, 42, 64, dtype=torch.bfloat16)
    stats = torch.zeros(1, 128)
    kw = dict(num_frames=2, r_kv=1, scale=0.1, scale_log2e=0.14)
    with pytest.raises(ValueError, match=r"at least one query row"):
        ws.dkdv_ws(q, k, k, q, stats, stats, k, k, **kw)
    with pytest.raises(ValueError, match=r"at least one query row"):
        ws.dq_ws(q, k, k, q, stats, stats, q, **kw)


# ----------------------------------------------------------------------------- merge / unmerge backward
def _plan(B: int, S: int, *, G: int = 2, r_q: int = 2, seed: int = 0) -> MergePlan:
    layout = merge_layout(num_frames=S, tokens_per_frame=P, patch_hw=HW, num_special=NS, r_q=r_q, group_size=G)
    metric = video_like_tokens(B, S, P, 24, seed=seed)
    plan = plan_from_matches(*ref.cosine_matches(metric, layout), layout)
    assert plan.num_rows < plan.num_tokens
    return plan


def _plan_with_empty_rows() -> MergePlan:
    """Batch element 1 has fewer rows than ``num_rows`` (its trailing rows are empty): docs/spec.md, 3b."""
    base = _plan(2, 3, G=3)
    t2r = base.token_to_row.clone()
    t2r[1] = torch.clamp(t2r[1], max=base.num_rows - 4)  # rows R-3 .. R-1 of element 1 get no member
    return MergePlan(t2r, base.num_rows, base.layout)


def _tokens(plan: MergePlan, form: str, dtype: torch.dtype, device) -> torch.Tensor:
    B, N = plan.batch_size, plan.num_tokens
    if form == "packed":
        q, _, _ = video_like_qkv(B, 2, N // P, P, 16, dtype=dtype, packed=True, seed=3, device=device)
        return q
    if form == "bnc":  # non-contiguous channel view, wider than one 128-channel chunk
        return video_like_tokens(B, N // P, P, 160, dtype=dtype, seed=3, device=device)[..., 7:150]
    raise ValueError(form)


def _rows_like(plan: MergePlan, x: torch.Tensor, seed: int) -> torch.Tensor:
    shape = list(x.shape)
    shape[2 if x.dim() == 4 else 1] = plan.num_rows
    gen = torch.Generator(device=x.device).manual_seed(seed)
    return torch.randn(shape, generator=gen, device=x.device).to(x.dtype)


def _vjp(fn, x: torch.Tensor, g: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    leaf = x.detach().to(dtype).requires_grad_()
    fn(leaf).backward(g.to(dtype))
    return leaf.grad


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("form", ["packed", "bnc"])
@pytest.mark.parametrize("op", ["merge", "unmerge"])
def test_merge_and_unmerge_backward_vs_reference(device, dtype, form, op):
    """The backward kernel (into a poisoned output), then training through the public API (backend="triton")."""
    plan = _plan(2, 5, r_q=2 if op == "merge" else 4).to(device)  # groups of 2 frames, short last group (frame 4)
    tokens = _tokens(plan, form, dtype, device)
    rows = _rows_like(plan, tokens, seed=1)
    # merge maps tokens to rows (its gradient is row-shaped), unmerge rows to tokens
    x, g = (tokens, rows) if op == "merge" else (rows, tokens)
    reference, public, kernel = getattr(ref, op), getattr(sk, op), getattr(mb, op + "_backward")
    hi = _vjp(lambda t: reference(t, plan), x, g, torch.float32)
    lo = _vjp(lambda t: reference(t, plan), x, g, dtype)
    out = poison_like(torch.empty(hi.shape, dtype=dtype, device=device))
    assert kernel(g, plan, out=out) is out
    assert_within_2x(out, hi, lo, f"{op} backward")
    assert torch.equal(kernel(g, plan), out)  # fixed order (CSR for the segment sum): bitwise reproducible
    assert_within_2x(_vjp(lambda t: public(t, plan, backend="triton"), x, g, dtype), hi, lo, f"{op} through the API")


def test_unmerge_backward_empty_rows_are_zero_and_merge_backward_skips_them(device):
    plan = _plan_with_empty_rows().to(device)
    assert (plan.row_counts[1, -3:] == 0).all()
    g = _tokens(plan, "packed", torch.float32, device)
    grad_y = mb.unmerge_backward(g, plan, out=poison_like(_rows_like(plan, g, 0)))
    assert (grad_y[1, :, -3:] == 0).all()
    expected = _vjp(lambda t: ref.unmerge(t, plan), _rows_like(plan, g, 0), g, torch.float32)
    torch.testing.assert_close(grad_y, expected, atol=1e-5, rtol=1e-5)
    gy = _rows_like(plan, g, 4)
    gx = mb.merge_backward(gy, plan, out=poison_like(g.contiguous()))
    t2r = plan.token_to_row
    counts = plan.row_counts.gather(1, t2r).to(torch.float32)
    expected = torch.gather(gy, 2, t2r[:, None, :, None].expand_as(g)) / counts[:, None, :, None]
    torch.testing.assert_close(gx, expected, atol=1e-6, rtol=1e-6)


# ----------------------------------------------------------------------------- the public API, fused backend
# Training through sk.asym_sdpa / merge / unmerge / frame_stride_attention with backend="triton": the operators'
# training forward (the attention saves its LSE) and the fused backward kernels registered for the backend.
KW = {"patch_hw": HW, "num_special": NS, "group_size": 2}  # S = 5 in groups of 2: a short last group


def _asym_reference(q, k, v, plan, *, num_frames, r_kv, scale):
    y = ref.frame_stride_attention(ref.merge(q, plan), k, v, num_frames=num_frames, r_kv=r_kv, scale=scale)
    return ref.unmerge(y, plan)


def _packed_with_poison(q, k, v, num_frames: int, r_kv: int):
    """One (B, N, 3, H, D) leaf holding q, k, v whose pruned frames' K/V rows are NaN/Inf, and its q, k, v views
    (token stride 3*H*D, as VGGT's qkv linear makes them)."""
    qkv = torch.stack([q, k, v]).permute(1, 3, 0, 2, 4).contiguous()
    frames = qkv.unflatten(1, (num_frames, -1))
    for f in range(num_frames):
        if f % r_kv:
            frames[:, f, :, 1:] = float("nan") if f % 2 else float("inf")
    qkv.requires_grad_()
    return qkv, qkv.permute(2, 0, 3, 1, 4).unbind(0)


def _check_public(fused, reference, q, k, v, *, num_frames, r_kv, seed):
    """``fused(q, k, v)`` on views of one poisoned packed leaf vs ``reference`` autograd on clean leaves (fp32 and
    the kernel's dtype) by the 2x rule: output and full-size dq, dk, dv; pruned frames' dK/dV exactly zero."""
    leaves_hi = [t.detach().float().requires_grad_() for t in (q, k, v)]
    out_hi = reference(*leaves_hi)
    gen = torch.Generator(device=q.device).manual_seed(seed)
    dout = torch.randn(out_hi.shape, generator=gen, device=q.device).to(q.dtype)
    out_hi.backward(dout.float())
    leaves_lo = [t.detach().clone().requires_grad_() for t in (q, k, v)]
    out_lo = reference(*leaves_lo)
    out_lo.backward(dout)
    qkv, views = _packed_with_poison(q, k, v, num_frames, r_kv)
    out = fused(*views)
    assert_within_2x(out.detach(), out_hi.detach(), out_lo.detach(), "output")
    out.backward(dout)
    grads = qkv.grad.permute(2, 0, 3, 1, 4).unbind(0)
    pruned = _pruned_rows(k.shape[2], num_frames, r_kv).to(q.device)
    for name, g in (("dK", grads[1]), ("dV", grads[2])):
        assert_equal(g[:, :, pruned], torch.zeros_like(g[:, :, pruned]), f"{name} of the pruned frames")
    for name, got, hi, lo in zip("qkv", grads, leaves_hi, leaves_lo, strict=True):
        assert_within_2x(got, hi.grad, lo.grad, f"d{name}")


def _check_asym_public(backend: str, dtype, device, *, D: int, r_kv: int, seed: int) -> None:
    """Training through ``sk.asym_sdpa`` on ``backend``: B = 2, packed qkv, P = 21 (a tail tile in every frame)."""
    B, H, S = 2, 2, 5
    q, k, v = _qkv(B, H, S, D, dtype, device, packed=True, seed=seed)
    plan = sk.plan_merge(q, num_frames=S, r_q=2, backend=backend, **KW)  # what asym_sdpa plans inside
    assert plan.num_rows < plan.num_tokens
    fused = lambda a, b, c: sk.asym_sdpa(a, b, c, num_frames=S, r_q=2, r_kv=r_kv, backend=backend, **KW)
    reference = lambda a, b, c: _asym_reference(a, b, c, plan, num_frames=S, r_kv=r_kv, scale=D**-0.5)
    _check_public(fused, reference, q, k, v, num_frames=S, r_kv=r_kv, seed=seed)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("r_kv", [1, 2, 3])
def test_asym_sdpa_gradients_backend_triton(device, dtype, r_kv):
    # S = 5 with r_kv = 2 or 3: the last kept frame is followed by fewer pruned frames than the others (or none).
    _check_asym_public("triton", dtype, device, D=32, r_kv=r_kv, seed=12 + r_kv)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_asym_sdpa_gradients_backend_cuda(dtype):
    """csrc has no backward: with grad, backend="cuda" runs its matching, merge and unmerge kernels and its
    attention, the Triton kernels (the forward that returns the LSE, the backward)."""
    from spark3r_kernels.cuda import _build

    if not _build.loadable():
        pytest.skip("the CUDA extension is neither built nor buildable here")
    _check_asym_public("cuda", dtype, "cuda", D=64, r_kv=2, seed=30)


@pytest.mark.parametrize("dtype", DTYPES)
def test_frame_stride_attention_gradients_backend_triton(device, dtype):
    # Lq = 37 rows of a strided q view (not a multiple of the query tile); the other rows of q get no gradient.
    B, H, S, D = 2, 2, 5, 32
    q, k, v = _qkv(B, H, S, D, dtype, device, packed=True, seed=20)
    fused = lambda a, b, c: sk.frame_stride_attention(a[:, :, 4:41], b, c, num_frames=S, r_kv=3, backend="triton")
    reference = lambda a, b, c: ref.frame_stride_attention(a[:, :, 4:41], b, c, num_frames=S, r_kv=3, scale=D**-0.5)
    _check_public(fused, reference, q, k, v, num_frames=S, r_kv=3, seed=21)


def test_merge_and_unmerge_gradients_with_empty_rows_backend_triton(device):
    plan = _plan_with_empty_rows().to(device)
    x = _tokens(plan, "packed", torch.float32, device)
    g = _rows_like(plan, x, seed=5)
    got = _vjp(lambda t: sk.merge(t, plan, backend="triton"), x, g, torch.float32)
    torch.testing.assert_close(got, _vjp(lambda t: ref.merge(t, plan), x, g, torch.float32), atol=1e-6, rtol=1e-6)
    y = _rows_like(plan, x, seed=6)
    got = _vjp(lambda t: sk.unmerge(t, plan, backend="triton"), y, x, torch.float32)
    assert (got[1, :, -3:] == 0).all()
    torch.testing.assert_close(got, _vjp(lambda t: ref.unmerge(t, plan), y, x, torch.float32), atol=1e-5, rtol=1e-5)


def test_partial_requires_grad_and_reproducible_gradients_backend_triton(device):
    # Only v requires grad: the training forward still runs (its LSE serves the backward), dv is right, and
    # the fused kernels (no atomics) give the same bits on every run.
    B, H, S, D = 1, 2, 4, 32
    q, k, v = _qkv(B, H, S, D, torch.float32, device, seed=14)
    runs = []
    for _ in range(2):
        vg = v.clone().requires_grad_()
        sk.frame_stride_attention(q, k, vg, num_frames=S, r_kv=2, backend="triton").square().sum().backward()
        runs.append(vg.grad)
    assert torch.equal(runs[0], runs[1])
    vr = v.clone().requires_grad_()
    ref.frame_stride_attention(q, k, vr, num_frames=S, r_kv=2, scale=D**-0.5).square().sum().backward()
    torch.testing.assert_close(runs[0], vr.grad, atol=1e-5, rtol=1e-5)
    # r_q = 1: no merge, the attention alone (identity plan) trains through the fused kernels too
    qg = q.clone().requires_grad_()
    sk.asym_sdpa(qg, k, v, num_frames=S, r_q=1, r_kv=2, backend="triton").sum().backward()
    qr = q.clone().requires_grad_()
    ref.frame_stride_attention(qr, k, v, num_frames=S, r_kv=2, scale=D**-0.5).sum().backward()
    torch.testing.assert_close(qg.grad, qr.grad, atol=1e-5, rtol=1e-5)


# ----------------------------------------------------------------------------- gradcheck of the reference
def test_gradcheck_float64_through_the_public_api():
    """float64 runs the reference ("auto" picks it): gradcheck of every differentiable operator. asym_sdpa gets a
    fixed metric, so that gradcheck's perturbations of q cannot change the plan (a constant of the step)."""
    torch.manual_seed(0)
    S, D = 2, 3
    plan = _plan(1, S, G=2)
    N, R = plan.num_tokens, plan.num_rows
    q, k, v = (torch.randn(1, 1, N, D, dtype=torch.float64, requires_grad=True) for _ in range(3))
    y = torch.randn(1, 1, R, D, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: sk.merge(t, plan), (q,))
    assert torch.autograd.gradcheck(lambda t: sk.unmerge(t, plan), (y,))
    assert torch.autograd.gradcheck(
        lambda a, b, c: sk.frame_stride_attention(a[:, :, :13], b, c, num_frames=S, r_kv=2, scale=0.4), (q, k, v)
    )
    metric = video_like_tokens(1, S, P, 24, seed=0)  # the metric _plan matched
    kw = {**KW, "r_q": 2, "r_kv": 2, "scale": 0.5, "metric": metric}
    out = sk.asym_sdpa(q, k, v, num_frames=S, **kw)
    want = _asym_reference(q, k, v, plan, num_frames=S, r_kv=2, scale=0.5)
    assert out.dtype == torch.float64 and torch.allclose(out, want)  # the same plan as ``plan``
    assert torch.autograd.gradcheck(lambda a, b, c: sk.asym_sdpa(a, b, c, num_frames=S, **kw), (q, k, v))


# ----------------------------------------------------------------------------- compiled path (no GPU needed)
_COMPILE_SCRIPT = r"""
import json, sys
import torch
from aot import compile_sm90, report
from spark3r_kernels.triton import attention_backward as A

D = int(sys.argv[1])
tiles = A.backward_tiles(D, torch.bfloat16, interpreter=False)
ptrs = ["Q", "K", "V", "DOut", "LSE2", "Delta", "DQ", "DK", "DV"]
strides = ["stride_" + n for n in ("qb", "qh", "qm", "kb", "kh", "kn", "vb", "vh", "vn", "dob", "doh", "dom", "dqb",
                                   "dqh", "dqm", "dkb", "dkh", "dkn")]
sig = {p: ("*fp32" if p in ("LSE2", "Delta") else "*bf16") for p in ptrs}
sig.update({n: "i64" if n.endswith("b") else "i32" for n in strides})
sig.update(H="i32", LQ="i32", STATS_STRIDE="i32", NUM_FRAMES="i32", R_KV="i32", SCALE="fp32", SCALE_LOG2E="fp32")
reports = {}
for kind in ("dkdv", "dq"):
    cfg = tiles[kind]
    const = dict(P=1374, HEAD_DIM=D, BLOCK_M=cfg["BLOCK_M"], BLOCK_N=cfg["BLOCK_N"], DOT_PRECISION="tf32",
                 DKDV=kind == "dkdv")
    k = compile_sm90(A._bwd, {**sig, **{c: "constexpr" for c in const}}, const, ptrs + strides + ["STATS_STRIDE"],
                     num_warps=cfg["num_warps"], num_stages=cfg["num_stages"])
    reports[kind] = {**report(k), "tile": cfg}
print(json.dumps(reports))
"""


_COMPILE_HEAD_DIMS = [64, 128]


@functools.cache
def _compile_reports() -> list:
    """Both head dims compiled in one subprocess (one interpreter start and compiler set-up for both)."""
    return aot.run_each(_COMPILE_SCRIPT, [[str(D)] for D in _COMPILE_HEAD_DIMS])


@pytest.mark.xdist_group("aot_backward")  # one worker compiles both head dims, once
@pytest.mark.parametrize("D", _COMPILE_HEAD_DIMS)
def test_default_half_tiles_compile_for_sm90_on_tensor_cores_without_spills(D):
    """bf16, P = 1374 (VGGT): both sides of the backward kernel use wgmma and spill no registers (compiled ahead
    of time; no GPU needed)."""
    reports = aot.unpack(_compile_reports()[_COMPILE_HEAD_DIMS.index(D)])
    for kind, r in reports.items():
        assert r["ops"].get("HGMMA", 0) > 0 and r["stack"] == 0 and r["smem"] <= 227 * 1024, (kind, r)
    if D <= 64:  # the dQ tile is chosen to fit 128 registers: two 8-warp programs per SM
        assert reports["dq"]["regs"] <= 128 and 2 * reports["dq"]["smem"] <= 227 * 1024, reports["dq"]
    # Issue slots: each side's query-by-key loop spends at most 12 instructions per score a thread holds at
    # D = 64 (16 at D = 128, whose tiles carry twice the loads per row); the exponential, scale, subtraction and
    # the roundings of P and dS take 5-6. The dK/dV side loads full query tiles without row masks and its row
    # statistics from padded rows, unmasked: with masks it took 16 and 21.
    for kind, r in reports.items():
        t = r["tile"]
        scores_per_thread = t["BLOCK_M"] * t["BLOCK_N"] / (32 * t["num_warps"])
        assert r["loops"] and r["loops"][0] <= (12 if D <= 64 else 16) * scores_per_thread, (kind, t, r["loops"])


# ----------------------------------------------------------------------------- warp-specialized dK/dV (Gluon)
def _on_hopper_with_gluon() -> bool:
    from spark3r_kernels.triton import attention_backward_ws

    return (
        torch.cuda.is_available()
        and torch.cuda.get_device_capability() == (9, 0)
        and attention_backward_ws.GLUON_AVAILABLE
    )


def test_backward_kernel_argument_and_variable_are_checked(device, monkeypatch):
    q, k, v = _qkv(1, 1, 2, 32, torch.float32, device)
    kw = dict(num_frames=2, r_kv=1, scale=0.1)
    lse = _lse(q, k, **kw)
    with pytest.raises(ValueError, match="kernel must be one of"):
        ab.frame_stride_attention_backward(q, k, v, q, q, lse, **kw, kernel="gluon")
    monkeypatch.setenv(ab.KERNEL_VARIABLE, "fast")
    with pytest.raises(ValueError, match=ab.KERNEL_VARIABLE):
        ab.frame_stride_attention_backward(q, k, v, q, q, lse, **kw)
    monkeypatch.setenv(ab.KERNEL_VARIABLE, "triton")
    want = ab.frame_stride_attention_backward(q, k, v, q, q, lse, **kw, kernel="triton")
    got = ab.frame_stride_attention_backward(q, k, v, q, q, lse, **kw)
    assert all(torch.equal(a, b) for a, b in zip(got, want, strict=True))
    # The variable's "warp_specialized" is a preference (D = 32 in float32: the Triton kernel runs) ...
    monkeypatch.setenv(ab.KERNEL_VARIABLE, "warp_specialized")
    got = ab.frame_stride_attention_backward(q, k, v, q, q, lse, **kw)
    assert all(torch.equal(a, b) for a, b in zip(got, want, strict=True))
    # ... an explicit kernel= is not: it says why it cannot run
    with pytest.raises(ValueError, match="kernel='warp_specialized' cannot run these inputs: it"):
        ab.frame_stride_attention_backward(q, k, v, q, q, lse, **kw, kernel="warp_specialized")


_WS_BWD_SCRIPT = r"""
import json, sys
from aot import barrier_protocol, report, wgmma_loops, setmaxnreg as aot_setmaxnreg
import triton
from triton.backends.compiler import GPUTarget
from triton.experimental.gluon._runtime import GluonASTSource
from spark3r_kernels.triton import attention_backward_ws as W

results = []
for which, dt in json.loads(sys.argv[1]):
    cfg = W.dkdv_ws_config() if which == "dkdv" else W.dq_ws_config()
    fn = W._dkdv_ws_kernel if which == "dkdv" else W._dq_ws_kernel
    sig = {n: "i32" for n in fn.arg_names}
    sig.update({n: "*" + dt for n in ("Q", "K", "V", "DOut", "DK", "DV", "DQ") if n in fn.arg_names},
               LSE2="*fp32", Delta="*fp32", SCALE="fp32", SCALE_LOG2E="fp32")
    sig.update({n: "i64" for n in fn.arg_names if n.startswith("stride_") and n.endswith("b")})
    const = dict(P=1374, HEAD_DIM=64, BLOCK_M=cfg["BLOCK_M"], BLOCK_N=cfg["BLOCK_N"], STAGES=cfg["STAGES"])
    sig.update({c: "constexpr" for c in const})
    aligned = [n for n in fn.arg_names if n in ("Q", "K", "V", "DOut", "DK", "DV", "DQ", "LSE2", "Delta")
               or (n.startswith("stride_") and not n.endswith("b"))] + ["STATS_STRIDE"]
    attrs = {(fn.arg_names.index(n),): [["tt.divisibility", 16]] for n in aligned}
    src = GluonASTSource(fn=fn, signature=sig, attrs=attrs,
                         constexprs={(fn.arg_names.index(c),): v for c, v in const.items()})
    k = triton.compile(src, target=GPUTarget("cuda", 90, 32),
                       options=dict(num_warps=cfg["num_warps"], maxnreg=cfg["maxnreg"]))
    rep = report(k)
    loops, setmaxnreg = wgmma_loops(k, by_opcode=True), aot_setmaxnreg(k)
    results.append({"kernel": which, "dtype": dt, **rep, "tile_loops": loops, "setmaxnreg": setmaxnreg,
                    "BLOCK_N": cfg["BLOCK_N"], "STAGES": cfg["STAGES"], "barriers": barrier_protocol(k)})
print(json.dumps(results))
"""


@pytest.mark.xdist_group("aot_backward_ws")
def test_warp_specialized_backward_compiles_for_sm90():
    """The Gluon dK/dV and dQ kernels compiled for sm_90 (bf16, fp16; P = 1374, D = 64): no spills; TMA loads and
    stores; each barrier's arrival count met by one thread of each arriving warp or warpgroup; the producer warp's
    registers go to the consumers; never a wait per wgmma. dK/dV, per consumer and query tile: the scores and dP GEMMs
    then one wait, the dV and dK GEMMs then one wait; one exp2 per score, P and dS packed to 16 bits once each, the row
    statistics read from shared memory, no local-memory traffic, no accumulator zeroing. dQ, per key tile of a frame's
    full tiles: the same, with dQ's GEMM, no select (the frame-tail mask is a step of its own) and the row statistics in
    registers."""
    cases = [[which, dt] for which in ("dkdv", "dq") for dt in ("bf16", "fp16")]
    for r in aot.run(_WS_BWD_SCRIPT, json.dumps(cases)):
        what = f"{r['kernel']} {r['dtype']}"
        assert r["stack"] == 0 and r["local"] == 0, f"{what} spills: {r}"
        ops = r["ops"]
        assert r["smem"] <= 227 * 1024 and ops.get("UTMALDG", 0) > 0 and ops.get("UTMASTG", 0) > 0, (what, r)
        assert ["DEALLOC", "0x18"] in r["setmaxnreg"] and ["TRY_ALLOC", "0xf0"] in r["setmaxnreg"], r["setmaxnreg"]
        assert "HwHw" not in r["wgmma"] and r["wgmma"].count("H" * 8 + "w") >= 4, (what, r["wgmma"])
        # The ready ring and the K/V (dK/dV) or q/dO (dQ) barrier wait for the producer's TMA (one thread of its
        # warp), the empty ring for one thread per consumer warpgroup, the go barrier for the first consumer's
        # first tile (an arrival the compiler drops where that tile cannot come: "never").
        barriers = r["barriers"]
        assert barriers["init"] == {"1": r["STAGES"] + 2, "2": r["STAGES"]}, (what, barriers)
        assert (
            {"arrive: one per warpgroup", "expect_tx: one per warp"}
            <= set(barriers["arrive"])
            <= {"arrive: one per warpgroup", "arrive: never", "expect_tx: one per warp"}
        ), (what, barriers)
        block_n = 64 if r["kernel"] == "dkdv" else r["BLOCK_N"]  # the scores tile's width: queries or keys
        scores = 64 * block_n // 128  # a 64-row tile over a warpgroup's 128 threads
        # dK/dV: one loop per consumer; dQ: the full-tile loop nested in the frames' loop, per consumer
        inner = [loop for loop in r["tile_loops"] if loop["MUFU"] == scores]
        assert len(inner) == 2, (what, r["tile_loops"])
        for loop in inner:
            assert loop["HGMMA"] == 16 and loop["F2FP"] == scores // 2 * (2 if r["kernel"] == "dkdv" else 1), loop
            assert not any(op in loop for op in ("LDL", "STL", "STS", "FSEL")), (what, loop)
            assert loop.get("MOV", 0) + loop.get("IMAD", 0) < 8, (what, loop)
            if r["kernel"] == "dkdv":
                assert loop["LDS"] == 2 * 64 // 8, loop  # lse2 and delta of the thread's 16 columns, in pairs
            else:
                assert "LDS" not in loop, loop
            # instructions per score a thread holds: dK/dV's four GEMMs per score tile take 241 for 32 scores
            assert sum(loop.values()) <= (8 if r["kernel"] == "dkdv" else 6) * scores, (what, sum(loop.values()))


needs_hopper_gluon = pytest.mark.skipif(
    not _on_hopper_with_gluon(), reason="the warp-specialized dK/dV kernel runs on Hopper GPUs"
)

# (B, H, S, P, rows, r_kv, scale): P = 1374 (VGGT: every frame's last 128-row block is partial), P = 21 (one
# block, the second warpgroup's rows all past the frame), P = 100; ragged Lq; r_kv = 1 and past the end.
WS_SHAPES = {
    "vggt_P1374": (1, 2, 5, 1374, 700, 2, None),
    "P21_b2_tail_queries": (2, 3, 7, 21, 37, 3, None),
    "P100_every_frame_kept": (1, 2, 3, 100, 129, 1, None),
    "r_kv_past_the_end": (1, 2, 3, 100, 64, 5, None),
    "negative_scale": (2, 2, 4, 77, 200, 2, -0.2),
}


@needs_hopper_gluon
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("what, shape", WS_SHAPES.items(), ids=list(WS_SHAPES))
def test_warp_specialized_backward_matches_the_reference(what, shape, dtype):
    B, H, S, P_, rows, r_kv, scale = shape
    q, k, v = _qkv(B, H, S, 64, dtype, "cuda", seed=S + P_, P=P_)
    _check_attention_backward(
        q[:, :, :rows], k, v, num_frames=S, r_kv=r_kv, scale=scale, what=what, kernel="warp_specialized"
    )


@needs_hopper_gluon
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_warp_specialized_backward_packed_qkv_deterministic_and_close_to_triton(dtype):
    B, H, S = 1, 4, 6
    q, k, v = video_like_qkv(B, H, S, 1374, 64, dtype=dtype, packed=True, seed=3, device="cuda")
    q = q[:, :, ::5]
    kw = dict(num_frames=S, r_kv=2, scale=0.125)
    out = ref.frame_stride_attention(q, k, v, **kw)
    dout = torch.randn_like(out)
    lse = _lse(q, k, **kw)
    a = ab.frame_stride_attention_backward(q, k, v, out, dout, lse, **kw, kernel="warp_specialized")
    b = ab.frame_stride_attention_backward(q, k, v, out, dout, lse, **kw, kernel="warp_specialized")
    t = ab.frame_stride_attention_backward(q, k, v, out, dout, lse, **kw, kernel="triton")
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True)), "not deterministic"
    for x, y, name in zip(a, t, ("dq", "dk", "dv"), strict=True):
        torch.testing.assert_close(x.float(), y.float(), rtol=2e-2, atol=2e-2 * y.abs().max().item(), msg=name)


@needs_hopper_gluon
def test_warp_specialized_backward_every_score_very_negative():
    """exp2(-lse2) overflows for the zero K rows past a frame's end: in dK/dV they reach only their own rows,
    which are never stored; in dQ their columns are selected to P = 0 (inf * 0 would be NaN)."""
    gen = torch.Generator(device="cuda").manual_seed(15)
    S, D, P_ = 3, 64, 100
    k = (1 + 0.1 * torch.rand(1, 1, S * P_, D, generator=gen, device="cuda")).half()
    v = torch.randn(1, 1, S * P_, D, generator=gen, device="cuda").half()
    q = (3 + 0.1 * torch.rand(1, 1, 70, D, generator=gen, device="cuda")).half()
    kw = dict(num_frames=S, r_kv=2, scale=-0.5)
    lse = _lse(q, k, **kw)
    assert lse.max() < -89
    dout = torch.randn(q.shape, generator=gen, device="cuda").half()
    out, expected = _reference_grads(q, k, v, dout, dtype=torch.float32, **kw)
    got = ab.frame_stride_attention_backward(q, k, v, out.half(), dout, lse, **kw, kernel="warp_specialized")
    for name, g, e in zip(("dq", "dk", "dv"), got, expected, strict=True):
        assert torch.isfinite(g).all(), name
        torch.testing.assert_close(g.float(), e, rtol=0, atol=2e-2 * e.abs().max().item(), msg=name)
