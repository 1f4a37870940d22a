"""Triton grouped cosine matching vs the reference (CPU: TRITON_INTERPRET=1, float32/float16, small shapes).

Two kinds of checks (docs/spec.md, "Testing parity without flaky ties"):
(a) inputs built with clear winners (each source a noisy copy of one chosen destination, merged and
    unmerged sources separated by a wide score gap): exact plans;
(b) video-like inputs: optimality within tolerance under the reference similarities.
"""

from __future__ import annotations

import functools
import json

import aot
import pytest
import torch
from helpers import layout_of

from spark3r_kernels import api
from spark3r_kernels import reference as ref
from spark3r_kernels.plan import layout_on_device, merge_layout, plan_from_matches
from spark3r_kernels.synthetic import video_like_qkv, video_like_tokens

tmatch = pytest.importorskip("spark3r_kernels.triton.matching")


def ref_matches(metric, layout):
    """(scores, best) of the reference (its finite flags dropped)."""
    return ref.cosine_matches(metric, layout)[:2]


# (name, num_frames, patch_hw, num_special, r_q, group_size, protect_first_frame, batch)
CASES = [
    ("short_last_group_b2", 5, (6, 6), 5, 2, 3, True, 2),
    ("one_frame", 1, (6, 6), 0, 4, 20, False, 1),
    ("S_lt_group", 3, (4, 4), 1, 3, 20, True, 1),
    ("odd_nonsquare_cell3", 4, (5, 7), 17, 5, 2, False, 1),
    ("nonsquare_ns17", 3, (4, 6), 17, 2, 20, False, 2),
    ("no_destinations", 3, (1, 6), 5, 2, 2, False, 1),
    ("frame0_alone", 4, (4, 4), 5, 4, 1, True, 1),
]


def _layout(case, device="cpu"):
    _, S, hw, ns, r_q, G, protect, _ = case
    P = ns + hw[0] * hw[1]
    return layout_of(S, P, r_q, patch_hw=hw, num_special=ns, group_size=G, protect=protect, device=device)


def _dev(x: torch.Tensor, device) -> torch.Tensor:
    """A copy of ``x`` on ``device`` with exactly the same strides (a view of packed qkv stays one)."""
    if torch.device(device) == x.device:
        return x
    return torch.empty_strided(x.size(), x.stride(), dtype=x.dtype, device=device).copy_(x)


# The launch choices of the one kernel path: as it runs by default, and forced to what the default does on a GPU
# but not on these small CPU inputs: several groups per chunk and one group per chunk, several destination ranges
# per group (their atomic key combine), TMA descriptors and pointer loads.
PATHS = {
    "default": {},
    "chunks_tma": {"budget": 0.0, "parts": 2, "use_tma": True},
    "one_chunk_ranges": {"budget": 1.0, "parts": 3, "use_tma": False},
}
ALL_PATHS = list(PATHS)
FAST_PATHS = ["default", "chunks_tma"]


def _match(x: torch.Tensor, layout, device, config=None, with_finite=False, path="default"):
    """Run the kernel on ``device`` (CPU: the interpreter) and bring ``(scores, best[, finite])`` back to the CPU."""
    lay = layout_on_device(layout.key, device)
    s, b, f = tmatch._matches(_dev(x, device), lay, config=config, **PATHS[path])
    assert f.shape == (x.shape[0], layout.num_tokens) and f.dtype == torch.bool
    return (s.cpu(), b.cpu(), f.cpu()) if with_finite else (s.cpu(), b.cpu())


def _skip_bf16_on_cpu(dtype, device) -> None:
    if dtype == torch.bfloat16 and torch.device(device).type == "cpu":
        pytest.skip("the Triton interpreter's bf16 tl.dot returns garbage (upstream bug)")


DTYPES = [torch.float32, torch.float16, torch.bfloat16]


def _clear_winner_metric(layout, batch: int, channels: int, seed: int) -> torch.Tensor:
    """(B, N, C) float32: each source = its destination + eps * noise; merged sources (by construction)
    have eps in [0.05, 0.3], the others eps in [0.7, 1.0], so both the argmax and the top-m cut are clear."""
    gen = torch.Generator().manual_seed(seed)
    N = layout.num_tokens
    x = torch.randn(batch, N, channels, generator=gen)
    so, do, mc = layout.src_offsets_host, layout.dst_offsets_host, layout.merge_counts_host
    for b in range(batch):
        for g in range(layout.num_groups):
            n_s, n_d = so[g + 1] - so[g], do[g + 1] - do[g]
            if n_s == 0 or n_d == 0:
                continue
            src = layout.src_index[so[g] : so[g + 1]]
            dst = layout.dst_index[do[g] : do[g + 1]]
            pick = dst[torch.randint(n_d, (n_s,), generator=gen)]
            perm = torch.randperm(n_s, generator=gen)
            m = mc[g]
            eps = torch.empty(n_s)
            eps[perm[:m]] = torch.linspace(0.05, 0.3, m)
            eps[perm[m:]] = torch.linspace(0.7, 1.0, n_s - m)
            noise = torch.randn(n_s, channels, generator=gen)
            noise = noise / noise.norm(dim=-1, keepdim=True) * x[b, pick].norm(dim=-1, keepdim=True)
            x[b, src] = x[b, pick] + eps[:, None] * noise
    return x


def _check_optimal(metric, layout, scores, best, tol):
    """Each choice is optimal within tol under float64 similarities; the top-m cut holds within tol."""
    B, src = scores.shape[0], layout.src_index
    nm = (ref.metric_from_q(metric) if metric.dim() == 4 else metric).double()
    nm = nm / nm.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    so, do = layout.src_offsets_host, layout.dst_offsets_host
    sim_all = torch.full((B, layout.num_sources), float("-inf"), dtype=torch.float64)
    best_ref = sim_all.clone()
    for g in range(layout.num_groups):
        a, e = so[g], so[g + 1]
        if a == e:
            continue
        if do[g] == do[g + 1]:
            assert torch.isneginf(scores[:, a:e]).all() and (best[:, a:e] == -1).all()
            continue
        dst = layout.dst_index[do[g] : do[g + 1]]
        assert torch.isin(best[:, a:e], dst).all(), "a chosen destination is not in the source's group"
        sim = nm[:, src[a:e]] @ nm[:, dst].transpose(1, 2)
        best_ref[:, a:e] = sim.max(-1).values
        chosen = torch.searchsorted(dst, best[:, a:e])
        sim_all[:, a:e] = torch.gather(sim, 2, chosen[..., None])[..., 0]
    valid = torch.isfinite(best_ref)
    assert (sim_all[valid] >= best_ref[valid] - tol).all(), "a source's choice is not optimal within tol"
    assert (scores.double()[valid] - sim_all[valid]).abs().max().item() <= tol if valid.any() else True
    plan = plan_from_matches(scores, best, torch.ones(B, layout.num_tokens, dtype=torch.bool), layout)
    t2r = plan.token_to_row
    merged = (t2r[:, src] == torch.gather(t2r, 1, best.clamp_min(0))) & (best >= 0)
    for b in range(B):
        for g in range(layout.num_groups):
            a, e = so[g], so[g + 1]
            mg, s = merged[b, a:e], sim_all[b, a:e]
            assert int(mg.sum()) == layout.merge_counts_host[g]
            if mg.any() and (~mg).any():
                assert s[mg].min() >= s[~mg].max() - tol, "the merged set is not the top-m within tol"


def _tied_destinations(layout) -> torch.Tensor:
    """(2, N, 32) random tokens in which every destination of a group equals the group's first one.

    Their values are quarters in [-1, 1], so that every dot product is exact in fp32 in any summation order:
    the ties are exact on every backend. With Gaussian values a BLAS may round the same dot differently in
    different output columns (the interpreter's matmul edge tiles do on some CPUs), which breaks the tie
    before any tie rule is reached."""
    gen = torch.Generator().manual_seed(11)
    x = torch.randint(-4, 5, (2, layout.num_tokens, 32), generator=gen).float() / 4
    do = layout.dst_offsets_host
    for g in range(layout.num_groups):
        dst = layout.dst_index[do[g] : do[g + 1]]
        x[:, dst] = x[:, dst[:1]]
    return x


def _every_case_dtype_path(test):
    """Parametrize ``test`` over every case, dtype and launch choice."""
    test = pytest.mark.parametrize("path", ALL_PATHS)(test)
    test = pytest.mark.parametrize("dtype", DTYPES)(test)
    return pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])(test)


def _to_q(metric: torch.Tensor, heads: int) -> torch.Tensor:
    """(B, N, C) -> (B, H, N, D) non-contiguous view (heads concatenated = the metric)."""
    B, N, C = metric.shape
    return metric.view(B, N, heads, C // heads).permute(0, 2, 1, 3)


@_every_case_dtype_path
def test_clear_winners_exact_plan(case, dtype, path, device):
    _skip_bf16_on_cpu(dtype, device)
    layout = _layout(case)
    batch = case[-1]
    metric = _clear_winner_metric(layout, batch, 64, seed=hash(case[0]) % 1000).to(dtype)
    q = _to_q(metric, heads=4)
    rs, rb = ref_matches(metric, layout)
    for x in (q, metric):
        s, b, f = _match(x, layout, device, with_finite=True, path=path)
        assert f.all()
        assert s.dtype == torch.float32 and b.dtype == torch.int64
        assert s.shape == b.shape == (batch, layout.num_sources)
        assert torch.equal(b, rb)
        finite = torch.isfinite(rs)
        assert torch.equal(torch.isneginf(s), ~finite)
        assert (s[finite] - rs[finite]).abs().max().item() <= 1e-5 if finite.any() else True
        plan, rplan = plan_from_matches(s, b, f, layout), plan_from_matches(rs, rb, f, layout)
        assert torch.equal(plan.token_to_row, rplan.token_to_row)


@_every_case_dtype_path
def test_video_like_optimal_within_tol(case, dtype, path, device):
    _skip_bf16_on_cpu(dtype, device)
    layout = _layout(case)
    batch = case[-1]
    P = layout.tokens_per_frame
    q, _, _ = video_like_qkv(batch, 2, layout.num_frames, P, 16, dtype=dtype, packed=True, seed=3)
    assert q.stride(-2) == 3 * 2 * 16  # a strided view of packed qkv, as VGGT passes it
    s, b = _match(q, layout, device, path=path)
    _check_optimal(q, layout, s, b, tol=1e-5 if dtype == torch.float32 else 1e-4)


@pytest.mark.parametrize("channels", [40, 96])
@pytest.mark.parametrize("path", ALL_PATHS)
def test_bnc_metric_unaligned_channels(channels, path, device):
    """(B, N, C) metrics with C not a multiple of the 64-wide chunk (masked last chunk)."""
    layout = _layout(CASES[0])
    x = video_like_tokens(2, layout.num_frames, layout.tokens_per_frame, channels, seed=5)
    s, b = _match(x, layout, device, path=path)
    _check_optimal(x, layout, s, b, tol=1e-5)
    # non-contiguous token stride: the same metric inside a wider buffer
    wide = torch.randn(2, layout.num_tokens, channels + 8)
    wide[..., :channels] = x
    s2, b2 = _match(wide[..., :channels], layout, device, path=path)
    assert torch.equal(b2, b) and torch.allclose(s2, s, atol=1e-6)


@pytest.mark.parametrize("path", ALL_PATHS)
def test_head_dim_not_power_of_two(path, device):
    layout = _layout(CASES[3])
    q, _, _ = video_like_qkv(1, 3, layout.num_frames, layout.tokens_per_frame, 24, seed=7)
    s, b = _match(q, layout, device, path=path)
    _check_optimal(q, layout, s, b, tol=1e-5)


def _tiles(block_m: int, block_n: int) -> dict:
    return {"block_m": block_m, "block_n": block_n, "num_warps": 4, "num_stages": 1}


@pytest.mark.parametrize("block_n", [16, 32])
@pytest.mark.parametrize("path", ALL_PATHS)
def test_ties_go_to_smallest_destination(block_n, path, device):
    """All destinations of a group identical: every source must pick the group's first destination,
    inside one destination tile and across tiles (27 destinations per group: two tiles of 16)."""
    layout = _layout(CASES[0])
    x = _tied_destinations(layout)
    s, b = _match(x, layout, device, config=_tiles(32, block_n), path=path)
    rs, rb = ref_matches(x, layout)
    assert torch.equal(b, rb)
    first = layout.dst_index[layout.dst_offsets[layout.src_group]]
    assert torch.equal(b, first.expand_as(b))


def test_poisoned_outputs_fully_written(device):
    """Through cosine_matches: every element of the given outputs is written."""
    layout = _layout(CASES[0], device)
    q, _, _ = video_like_qkv(2, 2, layout.num_frames, layout.tokens_per_frame, 16, seed=1, device=device)
    shape = (2, layout.num_sources)
    out = (
        torch.full(shape, float("nan"), device=device),
        torch.full(shape, -7, dtype=torch.int64, device=device),
        torch.zeros(2, layout.num_tokens, dtype=torch.bool, device=device),
    )
    s, b, f = tmatch.cosine_matches(q, layout, out=out)
    assert all(x is o for x, o in zip((s, b, f), out, strict=True))
    assert not torch.isnan(s).any() and (b >= 0).all() and f.all()
    rs, rb = ref_matches(q, layout)
    assert (s - rs).abs().max() < 1e-5


@pytest.mark.parametrize("path", ALL_PATHS)
def test_zero_vectors_use_eps(path, device):
    """An all-zero token has inverse norm 1e6 and similarity 0 (x / max(|x|, 1e-6)), as the reference."""
    layout = _layout(CASES[2])
    x = torch.randn(1, layout.num_tokens, 32)
    x[:, layout.src_index[:3]] = 0
    s, b = _match(x, layout, device, path=path)
    rs, _ = ref_matches(x, layout)
    assert torch.equal(s[:, :3], torch.zeros(1, 3)) and torch.allclose(s, rs, atol=1e-6)
    inv, finite = tmatch.inverse_norms(_dev(x, device))
    assert torch.allclose(inv.cpu(), 1 / x.norm(dim=-1).clamp_min(1e-6), rtol=1e-6) and finite.all()


def test_public_api_triton_backend(device):
    case = CASES[0]
    layout = _layout(case)
    metric = _clear_winner_metric(layout, 2, 64, seed=11).to(device)
    q = _to_q(metric, heads=4)
    kwargs = dict(num_frames=case[1], r_q=case[4], patch_hw=case[2], num_special=case[3], group_size=case[5])
    plan_t = api.plan_merge(q, backend="triton", **kwargs)
    plan_r = api.plan_merge(q, backend="torch", **kwargs)
    assert torch.equal(plan_t.token_to_row, plan_r.token_to_row)
    y = api.merge(q, plan_t, backend="triton")
    assert torch.allclose(y, api.merge(q, plan_r, backend="torch"), atol=1e-6)
    out = api.unmerge(y, plan_t, backend="triton")
    assert torch.equal(out, ref.unmerge(y, plan_r))


@pytest.mark.parametrize("case", [CASES[0], CASES[3], CASES[5]], ids=[CASES[i][0] for i in (0, 3, 5)])
@pytest.mark.parametrize("path", FAST_PATHS)
def test_tile_sizes_do_not_change_the_choice(case, path, device):
    """16- and 32-wide destination tiles accumulate each similarity over the same heads in the same order."""
    layout = _layout(case)
    q, _, _ = video_like_qkv(case[-1], 3, layout.num_frames, layout.tokens_per_frame, 16, packed=True, seed=9)
    s0, b0 = _match(q, layout, device, config=_tiles(16, 16), path=path)
    s1, b1 = _match(q, layout, device, config=_tiles(32, 32), path=path)
    assert torch.equal(b0, b1) and torch.allclose(s0, s1, atol=1e-6, rtol=0)


# ----------------------------------------------------------------------------- non-finite rows, empty channels
def _masked_reference(metric: torch.Tensor, layout):
    """float64 matching where a non-finite row neither chooses nor is chosen: (scores, best, finite)."""
    m = metric if metric.dim() == 3 else ref.metric_from_q(metric)
    finite = torch.isfinite(m).all(dim=-1)
    unit = torch.where(finite[..., None], m, 0).double()
    unit = unit / unit.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    B = m.shape[0]
    scores = torch.full((B, layout.num_sources), float("-inf"), dtype=torch.float64)
    best = torch.full((B, layout.num_sources), -1, dtype=torch.int64)
    so, do = layout.src_offsets_host, layout.dst_offsets_host
    for g in range(layout.num_groups):
        if so[g] == so[g + 1] or do[g] == do[g + 1]:
            continue
        src, dst = layout.src_index[so[g] : so[g + 1]], layout.dst_index[do[g] : do[g + 1]]
        sim = unit[:, src] @ unit[:, dst].transpose(1, 2)
        sim = sim.masked_fill(~finite[:, dst][:, None, :], float("-inf"))
        val, arg = sim.max(dim=-1)
        ok = finite[:, src] & torch.isfinite(val)
        scores[:, so[g] : so[g + 1]] = torch.where(ok, val, float("-inf"))
        best[:, so[g] : so[g + 1]] = torch.where(ok, dst[arg], -1)
    return scores, best, finite


@pytest.mark.parametrize("value", [float("nan"), float("inf")], ids=["nan", "inf"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
@pytest.mark.parametrize("path", ALL_PATHS)
def test_non_finite_rows_never_match(dtype, value, path, device):
    """A destination whose metric row holds a NaN/Inf is never chosen; such a source gets (-inf, -1); a source
    whose group has no finite destination left gets (-inf, -1) too; finite[b, n] flags exactly those rows."""
    layout = _layout(CASES[0])
    metric = _clear_winner_metric(layout, 2, 64, seed=21)
    do, so = layout.dst_offsets_host, layout.src_offsets_host
    x = metric.clone()
    x[0, layout.dst_index[do[1] : do[1] + 3], 5] = value  # three destinations of group 1, batch 0
    x[0, layout.src_index[so[1] + 2], 63] = value  # one source of group 1
    x[1, layout.dst_index[do[0] : do[1]], 0] = value  # every destination of group 0, batch 1
    x = x.to(dtype)
    s, b, f = _match(_to_q(x, heads=4), layout, device, with_finite=True, path=path)
    rs, rb, rf = _masked_reference(x, layout)
    assert torch.equal(f, rf) and int((~f).sum()) == 3 + 1 + (do[1] - do[0])
    assert torch.equal(b, rb)
    assert torch.equal(torch.isneginf(s), torch.isneginf(rs))
    ok = torch.isfinite(rs)
    assert (s[ok].double() - rs[ok]).abs().max().item() < 1e-5
    assert (b[0, so[1] + 2] == -1) and (b[1, so[0] : so[1]] == -1).all()
    assert not torch.isin(b[0], layout.dst_index[do[1] : do[1] + 3]).any()
    # Rows that are finite keep the plan the reference gives them (clear winners elsewhere)
    _, clean_b = ref_matches(metric, layout)
    same = torch.ones_like(ok)
    same[0, so[1] : so[2]] = False
    same[1, so[0] : so[1]] = False
    assert torch.equal(b[same], clean_b[same])


@pytest.mark.parametrize("shape", ["bnc_c0", "bhnd_d0"])
@pytest.mark.parametrize("path", ALL_PATHS)
def test_metric_without_channels(shape, path, device):
    """C = 0 (or D = 0): no ZeroDivisionError; every similarity is 0 (the cosine of zero vectors, as the
    reference's x / max(|x|, 1e-6)), so each source takes its group's first destination with score 0."""
    layout = _layout(CASES[0])
    x = torch.empty(2, layout.num_tokens, 0) if shape == "bnc_c0" else torch.empty(2, 4, layout.num_tokens, 0)
    s, b, f = _match(x, layout, device, with_finite=True, path=path)
    first = layout.dst_index[layout.dst_offsets[layout.src_group]]
    assert f.all() and torch.equal(b, first.expand_as(b)) and torch.equal(s, torch.zeros_like(s))


def test_empty_inputs(device):
    layout = _layout(CASES[0])
    s, b, f = tmatch.cosine_matches(torch.empty(0, layout.num_tokens, 8, device=device), layout)
    assert s.shape == (0, layout.num_sources) and b.shape == s.shape and f.shape == (0, layout.num_tokens)


# ----------------------------------------------------------------------------- tiles, launch choices
def test_match_config_is_a_table():
    for dtype in (torch.float32, torch.float16, torch.bfloat16):
        for arch in (80, 90, 100):
            cfg = tmatch.packed_match_config(dtype, arch)
            assert set(cfg) == {"block_m", "block_n", "num_warps", "num_stages"}
    bf16 = {"block_m": 128, "block_n": 256, "num_warps": 8, "num_stages": 4}
    assert tmatch.packed_match_config(torch.bfloat16, 90) == bf16


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_launch_choices_do_not_change_a_bit(case, dtype, device):
    """Every launch choice sums the same products in the same channel order, so each (chunks of one group or of
    all groups, destination ranges, TMA or pointer loads) returns exactly the default's output."""
    layout = _layout(case)
    q, _, _ = video_like_qkv(case[-1], 2, layout.num_frames, layout.tokens_per_frame, 16, dtype=dtype, packed=True)
    ref_out = _match(q, layout, device, with_finite=True)
    for path in ALL_PATHS[1:]:
        got = _match(q, layout, device, with_finite=True, path=path)
        assert all(torch.equal(a, b) for a, b in zip(got, ref_out, strict=True)), path
    # Other tiles, the same for both (other tiles may sum an MMA's K step in another order on a GPU)
    small = _match(q, layout, device, config=_tiles(16, 16), with_finite=True)
    got = _match(q, layout, device, config=_tiles(16, 16), with_finite=True, path="chunks_tma")
    assert all(torch.equal(a, b) for a, b in zip(got, small, strict=True))


@pytest.mark.parametrize("path", ALL_PATHS[1:])
def test_keys_order_negative_scores(path, device):
    """Every similarity negative (sources in the negative orthant, destinations in the positive one): the keys'
    order-preserving encoding of negative floats keeps the largest (least negative) score, decoded exactly."""
    layout = _layout(CASES[0])
    gen = torch.Generator().manual_seed(4)
    x = torch.randn(2, layout.num_tokens, 32, generator=gen).abs() + 0.01
    x[:, layout.src_index] *= -1
    s, b = _match(x, layout, device, config=_tiles(16, 16), path=path)
    s0, b0 = _match(x, layout, device, config=_tiles(16, 16))
    assert (s < 0).all() and torch.equal(b, b0) and torch.equal(s, s0)
    _check_optimal(x, layout, s, b, tol=1e-5)


def test_signed_zero_ties_across_ranges(device):
    """A zero source scores 0 against every destination, +0.0 or -0.0 by the products' signs (destinations of
    negative values give -0.0 sums); the float comparison calls them equal, so the first destination must win
    across destination ranges too: the keys make -0.0 into +0.0 before they compare."""
    layout = _layout(CASES[0])
    x = torch.randn(2, layout.num_tokens, 32)
    do = layout.dst_offsets_host
    for g in range(layout.num_groups):
        dst = layout.dst_index[do[g] : do[g + 1]]
        x[:, dst[: len(dst) // 2]] = x[:, dst[: len(dst) // 2]].abs()  # first half: +0.0 sums
        x[:, dst[len(dst) // 2 :]] = -x[:, dst[len(dst) // 2 :]].abs()  # second half: -0.0 sums
    x[:, layout.src_index[:5]] = 0
    s, b = _match(x, layout, device, config=_tiles(16, 16), path="chunks_tma")
    first = layout.dst_index[layout.dst_offsets[layout.src_group[:5]]]
    assert torch.equal(b[:, :5], first.expand(2, -1)) and (s[:, :5] == 0).all()
    s0, b0 = _match(x, layout, device, config=_tiles(16, 16))
    assert torch.equal(b, b0)


@pytest.mark.parametrize("parts", [1, 2, 3, 100])
def test_ties_across_destination_ranges(parts, device):
    """All destinations of a group identical and split into several ranges (programs): the atomic key combine
    must still give every source the group's first destination (27 destinations per group: two 16-wide tiles, so
    up to two ranges; 16 is the smallest tile a compiled tl.dot takes)."""
    layout = _layout(CASES[0])
    x = _tied_destinations(layout)
    lay = layout if torch.device(device).type == "cpu" else _layout(CASES[0], device)
    s, b, _ = tmatch._matches(_dev(x, device), lay, config=_tiles(16, 16), parts=parts, budget=0.0)
    first = layout.dst_index[layout.dst_offsets[layout.src_group]]
    assert torch.equal(b.cpu(), first.expand(2, -1))


def test_units_cover_each_pair_once():
    """Units of every chunk: each (source tile, destination) pair of a group exactly once, ranges of whole tiles,
    sources in tiles of block_m from the group's start; chunks are consecutive groups within the budget."""
    layout = merge_layout(num_frames=45, tokens_per_frame=5 + 37 * 37, patch_hw=(37, 37), num_special=5, r_q=4)
    so, do = layout.src_offsets_host, layout.dst_offsets_host
    row_bytes = 1024 * 2
    budget = 1.5 * (do[2] - do[1]) * row_bytes  # groups of 20, 20 and 5 frames: the last two fit together
    chunks = tmatch._pack_chunks(layout, row_bytes, budget)
    assert chunks == [(0, 1), (1, 3)] and layout.num_groups == 3
    assert tmatch._pack_chunks(layout, row_bytes, 0.0) == [(0, 1), (1, 2), (2, 3)]
    assert tmatch._pack_chunks(layout, row_bytes, layout.num_destinations * row_bytes) == [(0, 3)]
    for parts in (None, 1, 3, 7):
        for num_sms in (1, 132):
            seen = {}
            for g0, g1 in chunks:
                units = tmatch._units(layout, g0, g1, 128, 256, parts, num_sms).tolist()
                for s0, s_end, d0, d1 in units:
                    g = next(g for g in range(g0, g1) if so[g] <= s0 < so[g + 1])
                    assert s_end == so[g + 1] and (s0 - so[g]) % 128 == 0
                    assert do[g] <= d0 < d1 <= do[g + 1] and ((d0 - do[g]) % 256 == 0)
                    assert (d1 - d0) % 256 == 0 or d1 == do[g + 1]
                    for d in range(d0, d1, 256):
                        assert (s0, d) not in seen
                        seen[(s0, d)] = True
            expect = sum(-(-(so[g + 1] - so[g]) // 128) * -(-(do[g + 1] - do[g]) // 256) for g in range(3))
            assert len(seen) == expect


def test_split_parts_balances_a_launch():
    """Few source tiles per launch (a small chunk) are split into destination ranges so that the launch's last
    wave is nearly full; many keep whole groups (ranges cost a pipeline fill each)."""
    assert tmatch._split_parts([164] * 50, [26] * 50, 132) == 1  # 8200 units: 62.1 waves already
    p = tmatch._split_parts([164] * 2, [26] * 2, 132)  # 328 units: 2.5 waves unsplit
    assert p > 1
    units = 328 * p
    waves = -(-units // 132)
    assert units / (132 * waves) > 0.9
    assert tmatch._split_parts([3], [5], 1) == 1


def test_packed_buffer_within_budget(device):
    """The packed rows allocated at once stay within the budget (a fraction of the metric's bytes), or hold one
    group when a single group exceeds it; the default budget is 1% of the metric."""
    layout = _layout(CASES[0], device)
    x = torch.randn(2, layout.num_tokens, 64, device=device)
    for budget in (0.0, 0.3, 1.0):
        chunks, pk, pk_inv = tmatch._packed_buffers(x, layout, budget)
        do = layout.dst_offsets_host
        biggest = max(do[g + 1] - do[g] for g in range(layout.num_groups))
        assert pk.shape[0] == 2 and pk.shape[2] == 64 and pk_inv.shape == pk.shape[:2]
        if budget == 1.0:  # every destination row fits the metric's own bytes: one chunk
            assert pk.shape[1] == layout.num_destinations and len(chunks) == 1
        else:
            assert pk.numel() * 4 <= max(budget * x.numel() * 4, biggest * 2 * 64 * 4)
    assert tmatch._PACK_BUDGET == 0.01


_COMPILE_PACKED = r"""
import json, sys
from aot import compile_sm90, report
from spark3r_kernels.triton import matching as M

dt, tma = json.loads(sys.argv[1])
cfg = M.packed_match_config({"bf16": M.torch.bfloat16, "fp32": M.torch.float32}[dt], 90)
sig = dict(x_ptr="*" + dt, inv_ptr="*fp32", pk_ptr="*" + dt, pk_inv_ptr="*fp32", src_idx_ptr="*i64", unit_ptr="*i64",
           key_ptr="*i64", N="i32", n_src="i32", rows="i32", dst_row0="i32", H="constexpr", D="i32", C="i32",
           stride_b="i64", stride_h="i32", stride_n="i32", stride_d="constexpr")
const = dict(H=16, stride_d=1, BLOCK_M=cfg["block_m"], BLOCK_N=cfg["block_n"], BLOCK_D=64,
             PRECISION="ieee" if dt == "fp32" else "tf32", EVEN_D=True, USE_TMA=tma)
sig.update({k: "constexpr" for k in const if k not in sig})
aligned = [n for n in sig if n.endswith("_ptr")] + ["stride_b", "stride_h", "stride_n", "D", "C"]
k = compile_sm90(M._match_packed_kernel, sig, const, aligned, num_warps=cfg["num_warps"], num_stages=cfg["num_stages"])
print(json.dumps({**report(k), "wait1": "wgmma.wait_group.sync.aligned 1" in k.asm["ptx"]}))
"""


_PACKED_CASES = [("bf16", True), ("bf16", False), ("fp32", False)]


@functools.cache
def _packed_reports() -> list:
    """The three cases compiled in one subprocess (one interpreter start and compiler set-up for all)."""
    return aot.run_each(_COMPILE_PACKED, [[json.dumps(case)] for case in _PACKED_CASES])


@pytest.mark.xdist_group("aot_match_packed")  # one worker compiles the three cases, once
@pytest.mark.parametrize("dtype, tma", _PACKED_CASES, ids=["bf16_tma", "bf16_pointers", "fp32_pointers"])
def test_match_kernel_compiles_for_sm90(dtype, tma):
    """The compiled Hopper path (never run by the interpreter), from the SASS and ptxas' report: no spills; HGMMA
    for 16-bit metrics with one MMA group left in flight across iterations; TMA loads (UTMALDG) for the packed
    destinations, pipelined cp.async (LDGSTS) for the sources gathered by index. float32 (FMA dots) loads by
    pointer: its TMA variant spills, which is why the launcher never picks it."""
    rep = aot.unpack(_packed_reports()[_PACKED_CASES.index((dtype, tma))])
    ops = rep["ops"]
    assert rep["stack"] == 0 and rep["local"] == 0, rep
    assert (ops.get("HGMMA", 0) > 0) == (dtype == "bf16"), rep
    if dtype == "bf16":
        assert rep["wait1"], "every MMA is waited for at once: the K loop does not overlap loads with MMAs"
    assert (ops.get("UTMALDG", 0) > 0) == tma, rep
    assert ops.get("LDGSTS", 0) > 0, rep
