"""The 8-bit matching metric (docs/spec.md, section 1b): ``quantize_metric`` on both backends, the matching of an
8-bit metric (reference and Triton; CPU: TRITON_INTERPRET=1), its use through ``asym_sdpa``, ``plan_merge`` and
``accelerate(fp8_matching=True)``, what it does to the attention output, and the compiled sm_90 kernels."""

from __future__ import annotations

import math

import aot
import pytest
import torch
import torch.nn.functional as F
from helpers import assert_equal, assert_within_2x
from test_triton_matching import CASES, _check_optimal, _clear_winner_metric, _dev, _layout

import spark3r_kernels as sk
from spark3r_kernels import backends
from spark3r_kernels import reference as ref
from spark3r_kernels.plan import layout_on_device, plan_from_matches
from spark3r_kernels.synthetic import video_like_qkv, video_like_tokens

tmatch = pytest.importorskip("spark3r_kernels.triton.matching")
FP8 = torch.float8_e4m3fn
# Hopper's 8-bit MMAs add into the fp32 accumulator with about 14 mantissa bits kept (Triton's sm_90 default
# promotes none of them to a full fp32 add): over C = 160 channels that is up to about 1e-3 of a cosine.
HOPPER_FP8_TOL = 4e-3


def _bits(x: torch.Tensor) -> torch.Tensor:
    return x.view(torch.uint8)


def assert_same_e4m3(got: torch.Tensor, want: torch.Tensor) -> None:
    """The kernel's e4m3 values against the reference's: the same NaNs and, elsewhere, the same code, or the
    adjacent one for at most 1 value in 10,000. A row's fp32 norm may differ in its last bit between the two (another
    summation order), which moves a value across a rounding boundary about once in 2^20 values; the interpreter
    sums as the reference does (exact there, in practice)."""
    g, w = got.cpu().view(torch.uint8).int(), want.view(torch.uint8).int()
    nan_g, nan_w = (g & 0x7F) == 0x7F, (w & 0x7F) == 0x7F
    assert_equal(nan_g, nan_w, "NaN positions")
    live = ~nan_w

    # Sign-magnitude codes, one step apart when adjacent (zero's two signs are one value).
    def signed(c):
        return torch.where(c >= 128, -(c - 128), c)

    step = (signed(g) - signed(w)).abs()[live]
    assert step.max().item() <= 1 if step.numel() else True, f"a value is more than one e4m3 step off: {step.max()}"
    assert (step == 1).sum().item() <= max(1, step.numel() // 10000), f"{(step == 1).sum().item()} values one step off"


def _with_bad_rows(x: torch.Tensor) -> torch.Tensor:
    """``x`` (B, N, C) with a NaN row, a row holding one Inf, a zero row and a one-hot row (its largest value)."""
    x = x.clone()
    x[0, 1] = float("nan")
    x[-1, 2, x.shape[-1] // 2] = float("inf")
    x[0, 3] = 0
    x[-1, 4] = 0
    x[-1, 4, 0] = -5
    return x


# ----------------------------------------------------------------------------- the quantizer
def test_reference_quantizer_scales_rows_to_sqrt_c_within_e4m3_rounding():
    C = 200
    x = _with_bad_rows(torch.randn(2, 37, C) * torch.logspace(-3, 3, 37)[:, None])
    y = ref.quantize_metric(x)
    assert y.dtype == FP8 and y.shape == x.shape and y.is_contiguous()
    yf = y.float()
    finite = torch.isfinite(x).all(-1)
    assert torch.isnan(yf[~finite]).all() and not torch.isnan(yf[finite]).any()
    assert (yf[0, 3] == 0).all()
    one_hot = torch.tensor(-math.sqrt(C)).to(FP8).float()  # +-sqrt(C) rounded: within e4m3's +-448
    assert yf[-1, 4, 0] == one_hot and (yf[-1, 4, 1:] == 0).all()
    live = finite.clone()
    live[0, 3] = False
    norms = yf[live].norm(dim=-1)
    assert ((norms - math.sqrt(C)).abs() <= math.sqrt(C) * 2**-4).all(), norms
    # every value is the e4m3 rounding of the scaled row
    unit = x[live] / x[live].norm(dim=-1, keepdim=True) * math.sqrt(C)
    assert_equal(_bits(y[live]), _bits(unit.to(FP8)))


def test_reference_quantizer_takes_q_with_heads_concatenated():
    q = torch.randn(2, 3, 11, 16, dtype=torch.float16)
    assert_equal(_bits(ref.quantize_metric(q)), _bits(ref.quantize_metric(ref.metric_from_q(q))))


def test_rounding_to_e4m3_matches_the_cast_on_every_value_midpoint_and_neighbour(device):
    """The kernel's own rounding (the interpreter's cast drops carries) against torch's cast, ties to even."""
    triton = pytest.importorskip("triton")
    tl = pytest.importorskip("triton.language")

    @triton.jit
    def round_kernel(x_ptr, y_ptr, n, BLOCK: tl.constexpr):
        offs = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
        x = tl.load(x_ptr + offs, mask=offs < n)
        tl.store(y_ptr + offs, tmatch._round_to_e4m3(x), mask=offs < n)

    values = torch.arange(256, dtype=torch.uint8).view(FP8).float()
    values = values[torch.isfinite(values)].unique()
    mids = (values[1:] + values[:-1]) / 2
    up, down = torch.tensor(1e9), torch.tensor(-1e9)
    gen = torch.Generator().manual_seed(0)
    x = torch.cat([values, mids, mids.nextafter(up), mids.nextafter(down), torch.randn(20000, generator=gen) * 4])
    x = torch.cat([x, torch.randn(5000, generator=gen) * 0.01, torch.tensor([-0.0, -1e-6, 1e-6])]).clamp(-448, 448)
    y = torch.full_like(x, float("nan")).to(device)
    round_kernel[(triton.cdiv(x.numel(), 1024),)](x.to(device), y, x.numel(), BLOCK=1024)
    assert_equal(y.cpu().view(torch.int32), x.to(FP8).float().view(torch.int32), "rounded values (fp32 bits)")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
@pytest.mark.parametrize("shape", [(2, 131, 200), (1, 70, 17), (2, 40, 1), (1, 33, 256)], ids=str)
def test_triton_quantizer_gives_the_reference_bits(shape, dtype, device):
    """Odd channel counts (a masked last slice), token tails, B > 1, NaN / Inf / zero / one-hot rows; every value
    compared bit for bit (a value the kernel left unwritten would not match)."""
    gen = torch.Generator().manual_seed(shape[1])
    x = torch.randn(*shape, generator=gen)
    if shape[-1] > 1:
        x = _with_bad_rows(x)
    x = x.to(dtype)
    got = tmatch.quantize_metric(_dev(x, device)).cpu()
    assert got.dtype == FP8 and got.shape == shape
    assert_same_e4m3(got, ref.quantize_metric(x))


def test_triton_quantizer_reads_strided_q_and_packed_qkv(device):
    q, _, _ = video_like_qkv(2, 4, 3, 13, 32, packed=True, dtype=torch.float16)  # views of one (B, N, 3, H, D)
    assert not q.is_contiguous()
    for x in (q, q.transpose(1, 2).contiguous().transpose(1, 2)):
        got = tmatch.quantize_metric(_dev(x, device)).cpu()
        assert got.shape == (2, 39, 128)
        assert_same_e4m3(got, ref.quantize_metric(x))


def test_public_quantizer_validates_and_picks_a_backend():
    q = torch.randn(1, 2, 12, 8)
    assert_equal(_bits(sk.quantize_metric(q)), _bits(ref.quantize_metric(q)))
    assert sk.quantize_metric(torch.randn(0, 5, 8)).shape == (0, 5, 8)
    with pytest.raises(TypeError, match="metric_or_q.dtype must be float32, float16, bfloat16 or float64"):
        sk.quantize_metric(sk.quantize_metric(q))
    with pytest.raises(ValueError, match="metric_or_q must be"):
        sk.quantize_metric(torch.randn(5, 8))
    with pytest.raises(ValueError, match="C = 0 channels"):
        sk.quantize_metric(torch.randn(1, 5, 0))
    with pytest.raises(ValueError, match="unknown backend='fast'"):
        sk.quantize_metric(q, backend="fast")


def test_quantizer_traces_under_compile_without_graph_break():
    q = torch.randn(1, 2, 12, 8)
    compiled = torch.compile(lambda x: sk.quantize_metric(x), fullgraph=True, backend="eager")
    assert_equal(_bits(compiled(q)), _bits(ref.quantize_metric(q)))


# ----------------------------------------------------------------------------- matching an 8-bit metric
def test_cuda_backend_refuses_an_8bit_metric_and_names_the_alternatives():
    why = backends._dtype_unsupported("cuda", "plan", FP8)
    assert "8-bit metric" in why and "backend='triton'" in why
    assert backends._dtype_unsupported("triton", "plan", FP8) is None
    assert backends._dtype_unsupported("triton", "attention", FP8) is not None


@pytest.mark.parametrize("case", CASES[:5], ids=[c[0] for c in CASES[:5]])
def test_clear_winners_survive_quantization_exactly(case, device):
    """On inputs with clear winners the 8-bit metric gives the plan of the unquantized one, on both backends."""
    layout = _layout(case)
    metric = _clear_winner_metric(layout, case[-1], 96, seed=len(case[0]))
    m8 = ref.quantize_metric(metric)
    rs, rb, rf = ref.cosine_matches(metric, layout)
    lay = layout_on_device(layout.key, device)
    for scores, best, finite in (ref.cosine_matches(m8, layout), tmatch.cosine_matches(_dev(m8, device), lay)):
        scores, best, finite = scores.cpu(), best.cpu(), finite.cpu()
        assert_equal(best, rb, "chosen destinations")
        assert torch.equal(finite, rf)
        plan, rplan = plan_from_matches(scores, best, finite, layout), plan_from_matches(rs, rb, rf, layout)
        assert_equal(plan.token_to_row, rplan.token_to_row, "token_to_row")


@pytest.mark.parametrize("case", [CASES[0], CASES[3], CASES[4]], ids=[CASES[i][0] for i in (0, 3, 4)])
def test_triton_matches_an_8bit_metric_as_the_reference(case, device):
    """Video-like tokens (near-ties): each Triton choice optimal within tolerance under the 8-bit metric's own
    similarities (its products are exact in fp32; the interpreter only sums them in another order, a GPU's 8-bit
    MMAs also add with fewer bits). With a NaN source and an
    Inf destination: the same finite flags, and those tokens never merge."""
    layout = _layout(case)
    lay = layout_on_device(layout.key, device)
    x = video_like_tokens(case[-1], case[1], layout.tokens_per_frame, 160, seed=3)
    m8 = ref.quantize_metric(x)
    scores, best, finite = (t.cpu() for t in tmatch.cosine_matches(_dev(m8, device), lay))
    assert finite.all()
    _check_optimal(m8.float(), layout, scores, best, tol=HOPPER_FP8_TOL if device.type == "cuda" else 1e-5)
    x[0, layout.src_index[0]] = float("nan")
    x[0, layout.dst_index[-1]] = float("inf")
    m8 = ref.quantize_metric(x)
    scores, best, finite = (t.cpu() for t in tmatch.cosine_matches(_dev(m8, device), lay))
    rs, _, rf = ref.cosine_matches(m8, layout)
    assert_equal(finite, rf, "finite flags")
    assert not finite[0, layout.src_index[0]] and not finite[0, layout.dst_index[-1]]
    assert_equal(torch.isneginf(scores), torch.isneginf(rs), "sources with no destination")
    assert scores[0, 0] == float("-inf") and best[0, 0] == -1
    assert not (best[0] == layout.dst_index[-1]).any()


def test_the_8bit_plan_is_near_optimal_under_the_exact_similarities():
    """What quantization costs the matching itself: every 8-bit choice is within 1e-2 of the best cosine of the
    unquantized metric (its rounding is about 1e-3), and most choices are the same."""
    layout = _layout(("vggt_like", 6, (8, 10), 5, 4, 3, True, 1))
    x = video_like_tokens(1, 6, layout.tokens_per_frame, 256, seed=5)
    s8, b8, _ = ref.cosine_matches(ref.quantize_metric(x), layout)
    _, b, _ = ref.cosine_matches(x, layout)
    _check_optimal(x, layout, s8, b8, tol=1e-2)
    assert (b8 == b).float().mean() > 0.9


def test_the_8bit_metric_leaves_the_attention_error_where_the_reduction_puts_it():
    """asym_sdpa's error to dense SDPA with the 8-bit metric stays within 2% of its error with q's own plan
    (video-like tokens; the reduction's own error is what sets it)."""
    S, hw, ns = 8, (8, 8), 5
    q, k, v = video_like_qkv(1, 4, S, ns + hw[0] * hw[1], 32, seed=2)
    dense = F.scaled_dot_product_attention(q, k, v)
    opts = dict(num_frames=S, r_q=4, r_kv=2, patch_hw=hw, num_special=ns, group_size=4, backend="torch")
    err_q = (sk.asym_sdpa(q, k, v, **opts) - dense).norm() / dense.norm()
    err_8 = (sk.asym_sdpa(q, k, v, metric=sk.quantize_metric(q), **opts) - dense).norm() / dense.norm()
    assert err_q > 0.01  # the reduction does change the output: the comparison means something
    assert err_8 <= 1.02 * err_q, (float(err_8), float(err_q))


def test_asym_sdpa_and_plan_merge_take_the_8bit_metric_on_both_backends(device):
    """q built with clear winners (so both backends' plans are exact), B = 2, heads as a strided view: the plan of
    the 8-bit metric is the same on both backends, and asym_sdpa with it is the reduced attention of that plan
    (the Triton output within the 2x rule of the reference's)."""
    case = ("two_groups_b2", 6, (6, 6), 5, 2, 3, True, 2)
    layout = _layout(case)
    S, hw = case[1], case[2]
    H, D = 4, 32
    q = _clear_winner_metric(layout, 2, H * D, seed=8).view(2, -1, H, D).transpose(1, 2)
    gen = torch.Generator().manual_seed(9)
    k, v = (torch.randn(q.shape, generator=gen) for _ in range(2))
    m8 = sk.quantize_metric(q)
    opts = dict(num_frames=S, r_q=2, patch_hw=hw, group_size=3)
    plan = sk.plan_merge(m8, backend="torch", **opts)
    assert plan.num_rows < q.shape[2]
    expected = sk.asym_sdpa(q, k, v, r_kv=2, metric=m8, backend="torch", **opts)
    manual = sk.unmerge(sk.frame_stride_attention(sk.merge(q, plan), k, v, num_frames=S, r_kv=2), plan)
    torch.testing.assert_close(expected, manual, atol=0, rtol=0)
    m8_dev = sk.quantize_metric(q.to(device).half(), backend="triton")
    assert_equal(sk.plan_merge(m8_dev, backend="triton", **opts).token_to_row, plan.token_to_row, "token_to_row")
    lo = sk.asym_sdpa(q.half(), k.half(), v.half(), r_kv=2, metric=m8, backend="torch", **opts)
    got = sk.asym_sdpa(*(t.to(device).half() for t in (q, k, v)), r_kv=2, metric=m8_dev, backend="triton", **opts)
    assert_within_2x(got, expected, lo, "asym_sdpa with the 8-bit metric")
    with pytest.raises(TypeError, match="8-bit metric of quantize_metric"):
        sk.asym_sdpa(q, k, v, r_kv=2, metric=m8.view(torch.uint8), **opts)


# ----------------------------------------------------------------------------- accelerate(fp8_matching=True)
def test_accelerate_option_is_validated():
    from spark3r_kernels.integrations.dispatcher import make_settings

    with pytest.raises(TypeError, match="fp8_matching must be a bool"):
        make_settings("vggt", {"fp8_matching": "yes"}, True)
    with pytest.raises(ValueError, match="fp8_matching runs the Triton"):
        make_settings("vggt", {"fp8_matching": True, "backend": "cuda"}, True)
    assert make_settings("vggt", {"fp8_matching": True}, True).fp8_matching
    assert not make_settings("vggt", {}, True).fp8_matching


def test_accelerated_model_plans_every_reduced_layer_on_the_8bit_metric(monkeypatch):
    """A VGGT-shaped model under ``accelerate(fp8_matching=True)``: every reduced layer's plan comes from the 8-bit
    metric of its q (one quantization per layer call, with plan reuse too), and the forward runs."""
    from test_integrations import VGGTLike, _video

    from spark3r_kernels import api

    metrics = []
    real_plan = api.plan_merge
    monkeypatch.setattr(api, "plan_merge", lambda m, **kw: metrics.append(m.dtype) or real_plan(m, **kw))
    torch.manual_seed(0)
    model = VGGTLike(depth=4).eval()
    preset = sk.Preset(4, high=(), skip=())
    images = _video(1, 4, 28, 28)
    for reuse, plans in ((1, 4), (2, 2)):
        metrics.clear()
        opts = dict(preset=preset, adapter="vggt", r_q=2, r_kv=2, fp8_matching=True, reuse_plan=reuse)
        with sk.accelerate(model, **opts) as handle, torch.no_grad():
            out = model(images)
        assert handle.stats.total_asym == 4 and torch.isfinite(out).all()
        assert metrics == [FP8] * plans
    with sk.accelerate(model, preset=preset, adapter="vggt", r_q=2, r_kv=2) as handle, torch.no_grad():
        metrics.clear()
        model(images)
    assert metrics == []  # without the option the plan is built from q inside asym_sdpa


# ----------------------------------------------------------------------------- the compiled Hopper path
_COMPILE = r"""
import json, sys
from aot import compile_sm90, report
from spark3r_kernels.triton import matching as M

which = sys.argv[1]
if which in ("match", "promoted"):
    cfg = M.packed_match_config(M.torch.float8_e4m3fn, 90) if which == "match" else M.FP8_PROMOTED_CONFIG
    sig = dict(x_ptr="*fp8e4nv", inv_ptr="*fp32", pk_ptr="*fp8e4nv", pk_inv_ptr="*fp32", src_idx_ptr="*i64",
               unit_ptr="*i64", key_ptr="*i64", N="i32", n_src="i32", rows="i32", dst_row0="i32", H="constexpr",
               D="i32", C="i32", stride_b="i64", stride_h="i32", stride_n="i32", stride_d="constexpr")
    const = dict(H=8, stride_d=1, BLOCK_M=cfg["block_m"], BLOCK_N=cfg["block_n"], BLOCK_D=128, PRECISION="tf32",
                 EVEN_D=True, USE_TMA=True, IMPRECISE_ACC=cfg.get("imprecise_acc"))
    warps, stages, kernel = cfg["num_warps"], cfg["num_stages"], M._match_packed_kernel
else:
    sig = dict(x_ptr="*bf16", out_ptr="*u8", N="i32", H="constexpr", D="i32", C="i32", stride_b="i64",
               stride_h="i32", stride_n="i32", stride_d="constexpr")
    const = dict(H=16, stride_d=1, SQRT_C=32.0, BLOCK_T=128, BLOCK_D=64, EVEN_D=True)
    warps, stages, kernel = 4, 1, M._quantize_kernel
sig.update({k: "constexpr" for k in const if k not in sig})
aligned = [n for n in sig if n.endswith("_ptr")] + ["stride_b", "stride_h", "stride_n", "D", "C"]
k = compile_sm90(kernel, sig, const, aligned, num_warps=warps, num_stages=stages)
print(json.dumps({**report(k), "wait1": "wgmma.wait_group.sync.aligned 1" in k.asm["ptx"]}))
"""


def test_8bit_match_kernel_compiles_for_sm90_to_fp8_tensor_core_mmas():
    """128-channel K steps of e4m3 run as QGMMA (Hopper's 8-bit wgmma), one MMA group in flight across
    iterations, destinations by TMA; no spills."""
    rep = aot.run(_COMPILE, "match")
    ops = rep["ops"]
    assert rep["stack"] == 0 and rep["local"] == 0, rep
    assert ops.get("QGMMA", 0) > 0 and ops.get("HGMMA", 0) == 0, rep
    assert rep["wait1"] and ops.get("UTMALDG", 0) > 0, rep


def test_fp32_promoted_8bit_match_kernel_compiles_for_sm90_without_spills():
    """The variant that adds each K step's MMA result in full fp32 (FADDs beside the QGMMAs) fits its 128 x 128
    tile's two accumulators in the registers."""
    rep = aot.run(_COMPILE, "promoted")
    ops = rep["ops"]
    assert rep["stack"] == 0 and rep["local"] == 0, rep
    assert ops.get("QGMMA", 0) > 0 and ops.get("FADD", 0) > 0 and rep["wait1"], rep


def test_fp32_promoted_variant_makes_the_default_choices_on_clear_winners(device):
    layout = _layout(CASES[0])
    m8 = ref.quantize_metric(_clear_winner_metric(layout, CASES[0][-1], 256, seed=12))
    lay = layout_on_device(layout.key, device)
    small = {} if device.type == "cuda" else {"block_m": 32, "block_n": 32, "num_stages": 1}
    got = tmatch._matches(_dev(m8, device), lay, config={**tmatch.FP8_PROMOTED_CONFIG, **small})
    assert_equal(got[1].cpu(), ref.cosine_matches(m8, layout)[1], "chosen destinations")


def test_quantize_kernel_compiles_for_sm90_without_spills():
    rep = aot.run(_COMPILE, "quantize")
    assert rep["stack"] == 0 and rep["local"] == 0, rep
