"""The warp-specialized (Gluon) match kernel: its selection on any machine, its compiled schedule ahead of time
for sm_90 (no GPU needed), and on a Hopper GPU its choices against the reference and the Triton kernel's.

Gluon has no CPU interpreter, so parity runs only where a Hopper GPU is present (the GPU suite); on the CPU the
compiled kernel is inspected instead: registers, spills, the pipelining of its MMAs, its loads."""

from __future__ import annotations

import json

import aot
import pytest
import torch
from helpers import assert_equal
from test_triton_matching import (
    CASES,
    _check_optimal,
    _clear_winner_metric,
    _layout,
    _masked_reference,
    _to_q,
    ref_matches,
)

from spark3r_kernels.plan import layout_on_device, plan_from_matches
from spark3r_kernels.synthetic import video_like_qkv

tmatch = pytest.importorskip("spark3r_kernels.triton.matching")
from spark3r_kernels.triton import matching_ws  # noqa: E402


def _on_hopper() -> bool:
    return torch.cuda.is_available() and torch.cuda.get_device_capability() == (9, 0) and matching_ws.GLUON_AVAILABLE


needs_hopper = pytest.mark.skipif(not _on_hopper(), reason="the warp-specialized match kernel runs on Hopper GPUs")


# ----------------------------------------------------------------------------- selection (any machine)
def test_kernel_argument_is_checked():
    layout = _layout(CASES[0])
    x = torch.randn(2, layout.num_tokens, 64)
    with pytest.raises(ValueError, match="kernel must be one of"):
        tmatch.cosine_matches(x, layout, kernel="gluon")


@pytest.mark.skipif(_on_hopper(), reason="on Hopper the kernel runs")
def test_warp_specialized_says_why_it_cannot_run():
    layout = _layout(CASES[0])
    with pytest.raises(ValueError, match="kernel='warp_specialized' cannot run these inputs"):
        tmatch.cosine_matches(torch.randn(2, layout.num_tokens, 64), layout, kernel="warp_specialized")


def test_environment_variable_replaces_auto(monkeypatch):
    layout = _layout(CASES[0])
    x = torch.randn(2, layout.num_tokens, 64)
    monkeypatch.setenv(tmatch.KERNEL_VARIABLE, "bogus")
    with pytest.raises(ValueError, match=tmatch.KERNEL_VARIABLE):
        tmatch.cosine_matches(x, layout)
    # An explicit kernel is not replaced.
    s, b, _ = tmatch.cosine_matches(x, layout, kernel="triton")
    monkeypatch.setenv(tmatch.KERNEL_VARIABLE, "triton")
    s2, b2, _ = tmatch.cosine_matches(x, layout)
    assert torch.equal(b, b2) and torch.equal(s, s2)
    # The variable's "warp_specialized" is a preference: a metric the Gluon kernel cannot run (here fp32 on the
    # CPU) runs the Triton kernel.
    monkeypatch.setenv(tmatch.KERNEL_VARIABLE, "warp_specialized")
    s3, b3, _ = tmatch.cosine_matches(x, layout)
    assert torch.equal(b, b3) and torch.equal(s, s3)


@pytest.mark.parametrize(
    ("make", "reason"),
    [
        (lambda n: torch.randn(1, n, 64), "CUDA device"),
        (lambda n: torch.randn(1, n, 96, dtype=torch.float16), "CUDA device"),
    ],
)
def test_unsupported_reasons_name_the_limit(make, reason):
    layout = _layout(CASES[0])
    why = tmatch._warp_specialized_unsupported(make(layout.num_tokens), None, None)
    assert why is not None and reason in why


def test_unsupported_reasons_on_a_device_that_would_run(monkeypatch):
    """The shape/dtype/stride checks, on CPU tensors made to pass the device checks."""
    from spark3r_kernels.triton import attention as tattention

    monkeypatch.setattr(tattention, "_arch", lambda device: 90)
    monkeypatch.setattr(tattention._interpreter, "interpreting", lambda: False)
    monkeypatch.setattr(torch.Tensor, "is_cuda", property(lambda self: True))
    if not matching_ws.GLUON_AVAILABLE:
        pytest.skip("this Triton has no Gluon")
    n = 40
    ok = torch.randn(1, 4, n, 64, dtype=torch.bfloat16)
    assert tmatch._warp_specialized_unsupported(ok, None, None) is None
    assert tmatch._warp_specialized_unsupported(torch.randn(1, n, 128, dtype=torch.float16), None, None) is None
    cases = {
        "float16/bfloat16": ok.float(),
        "runs float16/bfloat16": ok.to(torch.float8_e4m3fn),  # the 8-bit metric runs the Triton kernel
        "64-channel slices": torch.randn(1, 2, n, 32, dtype=torch.bfloat16),
        "multiple of 64": torch.randn(1, n, 96, dtype=torch.bfloat16),
        "16-byte vectors": torch.randn(1, n, 130, dtype=torch.bfloat16)[..., :128],
        "tiles of the Triton kernel": ok,
        "TMA": ok,
    }
    # (H - 1) * stride_h past 2**31: a (1, 24, N, 64) q of 1.5M tokens, as strides only (nothing allocated).
    shape, strides = (1, 24, 1_500_000, 64), (0, 1_500_000 * 64, 64, 1)
    cases["32-bit"] = torch.empty_strided(shape, strides, device="meta", dtype=torch.bfloat16)
    for reason, x in cases.items():
        config = {"block_m": 64, "block_n": 64} if reason.startswith("tiles") else None
        use_tma = False if reason == "TMA" else None
        why = tmatch._warp_specialized_unsupported(x, config, use_tma)
        assert why is not None and reason in why, (reason, why)


def test_launcher_signals_the_second_consumer_at_a_step_that_exists(monkeypatch):
    """The leading consumer starts the other at its K step STAGGER - 1 of the first tile: with fewer slices than
    STAGGER (C = 64: one step per tile) that step must still exist, or the second consumer waits forever."""
    if not matching_ws.GLUON_AVAILABLE:
        pytest.skip("this Triton has no Gluon")
    launched = []

    class _Kernel:
        def __getitem__(self, grid):
            return lambda *args, **kw: launched.append(kw)

    monkeypatch.setattr(matching_ws, "_match_ws_kernel", _Kernel())
    x = torch.empty(1, 8, 64)
    units = torch.zeros(1, 4, dtype=torch.int64)
    for slices in (1, 2, 16):
        matching_ws.launch_match_ws(
            x, torch.empty(1, 8), torch.empty(1, 4, 64 * slices), torch.empty(1, 4), torch.empty(4, dtype=torch.int64),
            units, torch.empty(1, 4, dtype=torch.int64), dst_row0=0, strides=(512, 64, 64), num_slices=slices,
        )  # fmt: skip
        kw = launched[-1]
        assert kw["H"] == slices and 1 <= kw["STAGGER"] <= slices, kw


# ----------------------------------------------------------------------------- compiled for sm_90 (no GPU)
_WS_SCRIPT = r"""
import json, sys
from aot import barrier_protocol, report, wgmma_loops, setmaxnreg as aot_setmaxnreg
import triton
from triton.backends.compiler import GPUTarget
from triton.experimental.gluon._runtime import GluonASTSource
from spark3r_kernels.triton import matching_ws as W

results = []
for case in json.loads(sys.argv[1]):
    cfg = W.match_ws_config()
    fn = W._match_ws_kernel
    ptrs = {"x_ptr": "*" + case["dtype"], "pk_ptr": "*" + case["dtype"], "inv_ptr": "*fp32", "pk_inv_ptr": "*fp32",
            "src_idx_ptr": "*i64", "unit_ptr": "*i64", "key_ptr": "*i64"}
    sig = {n: ptrs.get(n, "i32") for n in fn.arg_names}
    sig["stride_b"] = "i64"
    const = {k: cfg[k] for k in ("BLOCK_M", "BLOCK_N", "STAGES", "STAGGER", "CONSUMER_REGS", "PRODUCER_REGS")}
    const["H"] = case["H"]
    const["STAGGER"] = min(cfg["STAGGER"], case["H"])  # as the launcher passes it
    sig.update({k: "constexpr" for k in const})
    # The launcher runs it only on 16-byte aligned bases; strides that are multiples of 8 but not of 16 get no
    # divisibility attribute at launch, and the kernel's own hints must still give 16-byte cp.async.
    aligned = list(ptrs) + (["stride_b", "stride_h", "stride_n"] if case["aligned"] else [])
    attrs = {(fn.arg_names.index(n),): [["tt.divisibility", 16]] for n in aligned}
    src = GluonASTSource(fn=fn, signature=sig, attrs=attrs,
                         constexprs={(fn.arg_names.index(k),): v for k, v in const.items()})
    k = triton.compile(src, target=GPUTarget("cuda", 90, 32),
                       options=dict(num_warps=cfg["num_warps"], maxnreg=cfg["maxnreg"]))
    rep = report(k)
    loops, setmaxnreg = wgmma_loops(k), aot_setmaxnreg(k)
    results.append({**case, **rep, "tile_loops": loops, "setmaxnreg": setmaxnreg, "ptx_noinc":
                    "cp.async.mbarrier.arrive.noinc" in k.asm["ptx"], "BLOCK_N": cfg["BLOCK_N"],
                    "barriers": barrier_protocol(k)})
print(json.dumps(results))
"""


def test_warp_specialized_match_kernel_compiles_for_sm90():
    """The Gluon kernel compiled for sm_90 (VGGT's C = 1024: 16 slices; DA3-Giant's 1536: 24; strides known only
    to be multiples of 8): no spills; each barrier's arrival count met by the threads that arrive on it; the
    producer gathers the sources by cp.async (its arrivals counted by the ready barriers) and loads the
    destinations by TMA; registers moved from the producer to the consumers; no wgmma serialized; in each
    consumer's loop over destination tiles, the K steps of a tile keep one MMA group in flight (one wait per step)
    and the epilogue costs one max and one compare per similarity, without local-memory traffic."""
    cases = [{"dtype": dt, "H": h, "aligned": al} for dt, h, al in
             (("bf16", 16, True), ("fp16", 16, True), ("bf16", 24, True), ("bf16", 16, False),
              ("bf16", 1, True))]  # fmt: skip
    cfg = matching_ws.match_ws_config()
    for r in aot.run(_WS_SCRIPT, json.dumps(cases)):
        assert r["stack"] == 0 and r["local"] == 0, f"spills: {r}"
        assert r["smem"] <= 227 * 1024, r["smem"]
        ops = r["ops"]
        assert ops.get("UTMALDG", 0) > 0 and ops.get("LDGSTS", 0) > 0 and r["ptx_noinc"], ops
        # The ready ring: each of the producer warpgroup's 128 threads arrives when its cp.async gathers land, one
        # of them also expects the TMA's bytes (129); the empty ring: one thread per consumer warpgroup (2).
        barriers = r["barriers"]
        assert barriers["init"] == {"129": cfg["STAGES"], "2": cfg["STAGES"], "1": 1}, barriers
        arrivals = {"arrive: one per warpgroup", "expect_tx: one per warpgroup", "cp.async: all"}
        assert set(barriers["arrive"]) == arrivals, barriers
        regs = {int(v, 16) for kind, v in r["setmaxnreg"] if kind == "TRY_ALLOC"}
        assert cfg["CONSUMER_REGS"] in regs, r["setmaxnreg"]
        assert ["DEALLOC", hex(cfg["PRODUCER_REGS"])] in r["setmaxnreg"], r["setmaxnreg"]
        # One step: the 4 HGMMA of a 64-channel slice, then a wait: never one wait per HGMMA.
        assert "HwHw" not in r["wgmma"] and "HHHHw" in r["wgmma"], r["wgmma"]
        # The loops over tiles (tile 0 is peeled): one per consumer warpgroup.
        assert len(r["tile_loops"]) == 2, [sorted(loop) for loop in r["tile_loops"]]
        per_thread = 64 * r["BLOCK_N"] // 128  # similarities per thread: 64 rows x BLOCK_N over 128 threads
        for ops_by_name in r["tile_loops"]:
            loop: dict = {}  # by opcode, modifiers dropped (HGMMA.64x256x16.F32.BF16 -> HGMMA)
            for name, n in ops_by_name.items():
                loop[name.split(".")[0]] = loop.get(name.split(".")[0], 0) + n
            assert loop["HGMMA"] == 4 * r["H"], loop
            assert ops_by_name["WARPGROUP.DEPBAR.LE"] == r["H"], ops_by_name
            assert not any(op.startswith(("LDL", "STL", "MUFU")) for op in loop), loop
            assert per_thread <= loop["FMNMX"] <= per_thread + 8, loop
            assert loop["FMUL"] == 2 * per_thread, loop  # (dot * inv_src) * inv_dst, no bias
            assert loop.get("FFMA", 0) == 0 and loop.get("FSEL", 0) <= 8, loop


# ----------------------------------------------------------------------------- parity (Hopper GPU)
def _ws(x, layout, **kw):
    lay = layout_on_device(layout.key, "cuda")
    return tmatch._matches(x.cuda() if not x.is_cuda else x, lay, kernel="warp_specialized", **kw)


@needs_hopper
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_warp_specialized_clear_winners_exact_plan(case, dtype):
    layout = _layout(case)
    batch = case[-1]
    metric = _clear_winner_metric(layout, batch, 128, seed=hash(case[0]) % 1000).to(dtype)
    rs, rb = ref_matches(metric, layout)
    for x in (_to_q(metric, heads=2), metric):
        s, b, f = (t.cpu() for t in _ws(x, layout))
        assert f.all()
        assert_equal(b, rb, "destination chosen")
        finite = torch.isfinite(rs)
        assert_equal(torch.isneginf(s), ~finite, "-inf score")
        assert (s[finite] - rs[finite]).abs().max().item() <= 1e-5 if finite.any() else True
        plan, rplan = plan_from_matches(s, b, f, layout), plan_from_matches(rs, rb, f, layout)
        assert_equal(plan.token_to_row, rplan.token_to_row, "plan")


def _long_groups():
    """Groups of 20 frames of 261 tokens: about 2,600 destinations (11 tiles) and sources (21 tiles) each."""
    from helpers import layout_of

    return layout_of(25, 5 + 16 * 16, 2, patch_hw=(16, 16), num_special=5)


@needs_hopper
@pytest.mark.parametrize("heads", [1, 2, 16, 24])  # 1: a single K step per tile (the stagger's edge)
@pytest.mark.parametrize("batch", [1, 2])
def test_warp_specialized_equals_the_triton_kernel(heads, batch):
    """The same MMAs over the same slices in the same order, the same epilogue rounding: bit for bit the Triton
    kernel's output, on packed-qkv views (VGGT's strides), at every launch choice (chunks, ranges)."""
    layout = _long_groups()
    lay = layout_on_device(layout.key, "cuda")
    q, _, _ = video_like_qkv(batch, heads, layout.num_frames, layout.tokens_per_frame, 64, packed=True,
                             dtype=torch.bfloat16, device="cuda", seed=heads)  # fmt: skip
    want = tmatch._matches(q, lay, kernel="triton")
    for kw in ({}, {"budget": 0.0, "parts": 3}, {"budget": 1.0}):
        got = tmatch._matches(q, lay, kernel="warp_specialized", **kw)
        for name, a, b in zip(("score", "destination", "finite"), got, want, strict=True):
            assert_equal(a, b, f"{name} {kw}")
    s, b, _ = (t.cpu() for t in want)
    _check_optimal(q.cpu(), layout, s, b, tol=1e-4)


@needs_hopper
def test_warp_specialized_poisoned_outputs_and_ties():
    """Every output element written; identical destinations: each source takes its group's first one, across
    destination tiles and ranges."""
    layout = _long_groups()
    lay = layout_on_device(layout.key, "cuda")
    x = torch.randn(2, layout.num_tokens, 128)
    do = layout.dst_offsets_host
    for g in range(layout.num_groups):
        dst = layout.dst_index[do[g] : do[g + 1]]
        x[:, dst] = x[:, dst[:1]]
    x = x.to(torch.bfloat16).cuda()
    shape = (2, layout.num_sources)
    out = (torch.full(shape, float("nan"), device="cuda"), torch.full(shape, -7, dtype=torch.int64, device="cuda"),
           torch.zeros(2, layout.num_tokens, dtype=torch.bool, device="cuda"))  # fmt: skip
    for kw in ({}, {"parts": 4}):
        s, b, f = tmatch._matches(x, lay, out=out, kernel="warp_specialized", **kw)
        first = layout.dst_index[layout.dst_offsets[layout.src_group]].cuda()
        assert_equal(b, first.expand_as(b), f"destination of tied sources {kw}")
        assert not torch.isnan(s).any() and f.all(), kw


@needs_hopper
@pytest.mark.parametrize("value", [float("nan"), float("inf")], ids=["nan", "inf"])
def test_warp_specialized_non_finite_rows_never_match(value):
    layout = _layout(CASES[0])
    metric = _clear_winner_metric(layout, 2, 128, seed=21)
    do, so = layout.dst_offsets_host, layout.src_offsets_host
    x = metric.clone()
    x[0, layout.dst_index[do[1] : do[1] + 3], 5] = value
    x[0, layout.src_index[so[1] + 2], 127] = value
    x[1, layout.dst_index[do[0] : do[1]], 0] = value
    x = x.to(torch.float16)
    s, b, f = (t.cpu() for t in _ws(_to_q(x, heads=2), layout))
    rs, rb, rf = _masked_reference(x, layout)
    assert_equal(f, rf, "finite")
    assert_equal(b, rb, "destination chosen")
    assert_equal(torch.isneginf(s), torch.isneginf(rs), "-inf score")
    ok = torch.isfinite(rs)
    assert (s[ok].double() - rs[ok]).abs().max().item() < 1e-5
