"""Merge plans of the reference backend against a from-scratch reading of docs/spec.md, section 1."""

import math

import pytest
import torch
import torch.nn.functional as F
from helpers import layout_of

import spark3r_kernels as sk
from spark3r_kernels.plan import merge_layout
from spark3r_kernels.reference import cosine_matches
from spark3r_kernels.synthetic import video_like_qkv


def spec_roles(S, P, h, w, num_special, r_q, protect):
    """Role of every token, written straight from docs/spec.md: 'keep' (never merged), 'src' or 'dst'."""
    s = max(2, math.ceil(math.sqrt(r_q)))
    roles = []
    for n in range(S * P):
        f, i = divmod(n, P)
        if i < num_special or (protect and f == 0):
            roles.append("keep")
            continue
        y, x = divmod(i - num_special, w)
        oy, ox = divmod(f % (s * s), s)
        in_cell = y // s < h // s and x // s < w // s
        roles.append("dst" if in_cell and y % s == oy and x % s == ox else "src")
    return roles


def spec_plan(metric, S, P, h, w, num_special, r_q, G, protect):
    """token_to_row from docs/spec.md with float64 cosine; for inputs whose winners are clear.

    A token whose metric row is not finite is absent from its group (docs/spec.md, section 3b): it keeps its own row and
    counts neither in n_g nor as a source or destination.
    """
    N = S * P
    roles = spec_roles(S, P, h, w, num_special, r_q, protect)
    finite = torch.isfinite(metric).all(-1).tolist()
    x = metric.double()
    x = x / x.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    target = {}
    for g0 in range(0, S, G):
        toks = [n for n in range(g0 * P, min(g0 + G, S) * P) if finite[n]]
        src = [n for n in toks if roles[n] == "src"]
        dst = [n for n in toks if roles[n] == "dst"]
        if not dst:
            continue
        n_g = len(toks)
        m = min(max(n_g - math.ceil(n_g / r_q), 0), len(src))
        best = {}
        for n in src:
            sims = [(x[n] @ x[d]).item() for d in dst]
            j = max(range(len(dst)), key=lambda i: (sims[i], -i))
            best[n] = (sims[j], dst[j])
        for n in sorted(src, key=lambda n: (-best[n][0], n))[:m]:
            target[n] = best[n][1]
    rows, t2r = 0, [0] * N
    for n in range(N):
        if n not in target:
            t2r[n] = rows
            rows += 1
    for n, d in target.items():
        t2r[n] = t2r[d]
    return torch.tensor(t2r), rows


def clear_winner_metric(S, P, h, w, num_special, r_q, protect, C=48, seed=0):
    """Sources are noisy copies of one destination of their group, with well separated noise levels."""
    gen = torch.Generator().manual_seed(seed)
    roles = spec_roles(S, P, h, w, num_special, r_q, protect)
    x = torch.randn(S * P, C, generator=gen)
    perm = torch.randperm(S * P, generator=gen)
    for g0 in range(0, S, 20):
        toks = range(g0 * P, min(g0 + 20, S) * P)
        dst = [n for n in toks if roles[n] == "dst"]
        src = [n for n in toks if roles[n] == "src"]
        for n in src:
            d = dst[perm[n].item() % len(dst)] if dst else n
            noise = torch.randn(C, generator=gen)
            level = 0.02 + 0.9 * perm[n].item() / (S * P)  # distinct per source: a clear top-m cut
            x[n] = x[d] + level * noise / noise.norm() * x[d].norm()
    return x


GRIDS = [
    # (S, h, w, num_special, r_q, protect)
    (5, 6, 6, 5, 2, True),  # S < G
    (1, 4, 4, 5, 2, False),  # one frame
    (1, 4, 4, 5, 2, True),  # one protected frame: nothing can merge
    (23, 4, 4, 1, 4, True),  # short last group
    (7, 5, 7, 0, 3, True),  # odd, non-square grid, no special tokens
    (6, 3, 5, 17, 2, False),  # 17 special tokens
    (9, 7, 7, 5, 9, True),  # 3x3 cells, leftover row/col
    (4, 9, 9, 1, 16, False),  # 4x4 cells
]


@pytest.mark.parametrize(("S", "h", "w", "num_special", "r_q", "protect"), GRIDS)
def test_plan_exact_on_clear_winners(S, h, w, num_special, r_q, protect):
    P = num_special + h * w
    metric = torch.stack([clear_winner_metric(S, P, h, w, num_special, r_q, protect, seed=b) for b in range(2)])
    grid = dict(patch_hw=(h, w), num_special=num_special, protect_first_frame=protect)
    plan = sk.plan_merge(metric, num_frames=S, r_q=r_q, backend="torch", **grid)
    for b in range(2):
        t2r, rows = spec_plan(metric[b], S, P, h, w, num_special, r_q, 20, protect)
        assert plan.num_rows == rows
        assert torch.equal(plan.token_to_row[b], t2r)
    assert plan.factor == pytest.approx(S * P / plan.num_rows)
    assert plan.token_to_row.dtype == torch.int64


@pytest.mark.parametrize(("S", "h", "w", "num_special", "r_q", "protect"), GRIDS)
def test_layout_roles_and_counts(S, h, w, num_special, r_q, protect):
    P = num_special + h * w
    layout = layout_of(S, P, r_q, patch_hw=(h, w), num_special=num_special, protect=protect)
    roles = spec_roles(S, P, h, w, num_special, r_q, protect)
    assert layout.src_index.tolist() == [n for n, r in enumerate(roles) if r == "src"]
    assert layout.dst_index.tolist() == [n for n, r in enumerate(roles) if r == "dst"]
    expected_rows = S * P
    for g, g0 in enumerate(range(0, S, 20)):
        toks = range(g0 * P, min(g0 + 20, S) * P)
        n_src = sum(roles[n] == "src" for n in toks)
        n_dst = sum(roles[n] == "dst" for n in toks)
        n_g = len(toks)
        m = 0 if n_dst == 0 else min(max(n_g - math.ceil(n_g / r_q), 0), n_src)
        assert layout.merge_counts_host[g] == m
        expected_rows -= m
    assert layout.num_rows == expected_rows


def test_vggt_shape_reaches_requested_factor():
    # VGGT at 518x518: 37x37 patches, 5 special tokens; a full group of 20 frames, frame 0 protected.
    layout = merge_layout(num_frames=40, tokens_per_frame=1374, r_q=2)
    assert layout.patch_hw == (37, 37)
    assert layout.merge_counts_host[1] == 20 * 1374 // 2
    # frame 0 protected: group 0 has 19 frames of 1045 sources, fewer than r_q = 4 asks for
    protected = merge_layout(num_frames=40, tokens_per_frame=1374, r_q=4)
    assert protected.merge_counts_host[0] == 19 * (37 * 37 - 18 * 18) < 20 * 1374 * 3 // 4
    layout4 = merge_layout(num_frames=20, tokens_per_frame=1374, r_q=4, protect_first_frame=False)
    assert layout4.factor == 4.0  # the leftover 37th row and column are sources too
    # an unreachable request is capped, not an error: a 2x2 grid has 3 sources a frame, too few for r_q = 4
    capped = merge_layout(num_frames=20, tokens_per_frame=9, patch_hw=(2, 2), r_q=4, protect_first_frame=False)
    assert capped.merge_counts_host[0] == capped.num_sources == 60 and capped.factor == 180 / 120


def test_group_without_destinations_merges_nothing():
    # 1x1 grid: a 2x2 cell never fits, so there are no destinations at all
    q = torch.randn(1, 2, 4 * 6, 8)
    plan = sk.plan_merge(q, num_frames=4, r_q=2, num_special=5, backend="torch")
    assert plan.num_rows == 24
    assert torch.equal(plan.token_to_row[0], torch.arange(24))


def test_cyclic_offsets_use_global_frame_index():
    layout = merge_layout(num_frames=30, tokens_per_frame=16, num_special=0, r_q=2, group_size=7)
    dst_by_frame = {}
    for n in layout.dst_index.tolist():
        dst_by_frame.setdefault(n // 16, []).append(n % 16)
    for f, offs in dst_by_frame.items():
        oy, ox = divmod(f % 4, 2)
        assert offs == [(2 * cy + oy) * 4 + 2 * cx + ox for cy in range(2) for cx in range(2)]


def random_metric(B, N, C, seed):
    return torch.randn(B, N, C, generator=torch.Generator().manual_seed(seed))


def test_random_inputs_choices_optimal_within_tolerance():
    """On random inputs, every choice is optimal under float64 similarities (docs/spec.md, "Testing parity
    without flaky ties")."""
    S, h, w, ns = 25, 6, 6, 5
    P = ns + h * w
    metric = random_metric(2, S * P, 32, 1).half()
    layout = merge_layout(num_frames=S, tokens_per_frame=P, num_special=ns, r_q=3)
    scores, best, finite = cosine_matches(metric, layout)
    assert finite.all()
    x = metric.double()
    x = x / x.norm(dim=-1, keepdim=True)
    tol = 1e-5
    for g in range(layout.num_groups):
        s0, s1 = layout.src_offsets_host[g : g + 2]
        d0, d1 = layout.dst_offsets_host[g : g + 2]
        src, dst = layout.src_index[s0:s1], layout.dst_index[d0:d1]
        sim = x[:, src] @ x[:, dst].transpose(1, 2)
        chosen = (x[:, src] * x[torch.arange(2)[:, None], best[:, s0:s1]]).sum(-1)
        assert (chosen >= sim.max(-1).values - tol).all()
        assert torch.allclose(scores[:, s0:s1].double(), chosen, atol=tol)
        assert torch.isin(best[:, s0:s1], dst).all()


def test_merged_set_scores_above_cut():
    S, P = 21, 5 + 25
    metric = random_metric(1, S * P, 16, 2)
    plan = sk.plan_merge(metric, num_frames=S, r_q=2, backend="torch")
    layout = plan.layout
    scores, _, _ = cosine_matches(metric, layout)
    src = layout.src_index
    # a merged source shares its row with its destination; an unmerged one is alone in its row
    merged = plan.row_counts[0, plan.token_to_row[0, src]] >= 2
    for g in range(layout.num_groups):
        s0, s1 = layout.src_offsets_host[g : g + 2]
        m = layout.merge_counts_host[g]
        assert merged[s0:s1].sum().item() == m
        if 0 < m < s1 - s0:
            cut = scores[0, s0:s1][~merged[s0:s1]].max()
            assert (scores[0, s0:s1][merged[s0:s1]] >= cut - 1e-6).all()


def test_canonical_row_order():
    S, P = 10, 5 + 16
    q = torch.randn(1, 2, S * P, 4)
    plan = sk.plan_merge(q, num_frames=S, r_q=2, backend="torch")
    t2r = plan.token_to_row[0]
    is_src = torch.zeros(S * P, dtype=torch.bool)
    is_src[plan.layout.src_index] = True
    representative = ~is_src | (plan.row_counts[0, t2r] == 1)
    assert torch.equal(t2r[representative], torch.arange(plan.num_rows))  # rows in representatives' order
    assert plan.row_counts.sum().item() == S * P
    assert (plan.row_counts >= 1).all()


def test_identity_plan_for_rq_1():
    q = torch.randn(2, 2, 3 * 9, 4)
    plan = sk.plan_merge(q, num_frames=3, r_q=1, num_special=0)
    assert plan.is_identity and plan.num_rows == 27 and plan.factor == 1.0
    assert sk.merge(q, plan) is q and sk.unmerge(q, plan) is q


def test_batch_elements_share_row_count():
    q = torch.randn(3, 2, 8 * 21, 4)
    plan = sk.plan_merge(q, num_frames=8, r_q=2)
    assert plan.token_to_row.shape == (3, 8 * 21)
    assert int(plan.token_to_row.max()) == plan.num_rows - 1
    assert not torch.equal(plan.token_to_row[0], plan.token_to_row[1])


def test_plan_matches_q_heads_concatenated():
    q = torch.randn(2, 3, 6 * 21, 4)
    metric = q.permute(0, 2, 1, 3).reshape(2, 6 * 21, 12)
    a = sk.plan_merge(q, num_frames=6, r_q=2)
    b = sk.plan_merge(metric, num_frames=6, r_q=2)
    assert torch.equal(a.token_to_row, b.token_to_row)


def test_plan_is_built_without_gradients():
    q = torch.randn(1, 2, 4 * 21, 4, requires_grad=True)
    plan = sk.plan_merge(q, num_frames=4, r_q=2)
    assert not plan.token_to_row.requires_grad


def test_plan_to_device_roundtrip():
    q = torch.randn(1, 2, 4 * 21, 4)
    plan = sk.plan_merge(q, num_frames=4, r_q=2)
    moved = plan.to("cpu")
    assert torch.equal(moved.token_to_row, plan.token_to_row) and moved.num_rows == plan.num_rows


# ------------------------------------------------------------------- non-finite metric rows (docs/spec.md, section 3b)
def poison_rows(metric, tokens, values=(float("nan"), float("inf"), float("-inf"))):
    """A copy of ``metric`` (N, C) with one channel of each listed token set to NaN / +-Inf in turn."""
    out = metric.clone()
    for i, n in enumerate(tokens):
        out[n, i % out.shape[1]] = values[i % len(values)]
    return out


@pytest.mark.parametrize(("S", "h", "w", "num_special", "r_q", "protect"), GRIDS)
def test_plan_exact_with_non_finite_rows(S, h, w, num_special, r_q, protect):
    """Non-finite tokens of every role (special, frame 0, source, destination) in batch element 1 only: each
    element gets the spec's plan, and R is the larger row count."""
    P = num_special + h * w
    gen = torch.Generator().manual_seed(S * 100 + r_q)
    clean = clear_winner_metric(S, P, h, w, num_special, r_q, protect, seed=3)
    roles = spec_roles(S, P, h, w, num_special, r_q, protect)
    picks = [n for role in ("dst", "src", "keep") for n in [i for i, r in enumerate(roles) if r == role][:2]]
    picks += torch.randperm(S * P, generator=gen)[: max(1, S * P // 10)].tolist()
    metric = torch.stack([clean, poison_rows(clean, sorted(set(picks)))])
    plan = sk.plan_merge(
        metric, num_frames=S, r_q=r_q, patch_hw=(h, w), num_special=num_special, protect_first_frame=protect
    )
    rows = []
    for b in range(2):
        t2r, n_rows = spec_plan(metric[b], S, P, h, w, num_special, r_q, 20, protect)
        assert torch.equal(plan.token_to_row[b], t2r), f"batch element {b}"
        rows.append(n_rows)
    assert plan.num_rows == max(rows) and rows[0] == plan.layout.num_rows and rows[1] >= rows[0]
    counts = plan.row_counts
    assert (counts[1, rows[1] :] == 0).all() and (counts[1, : rows[1]] >= 1).all()  # trailing rows are empty
    bad = (~torch.isfinite(metric[1]).all(-1)).nonzero().squeeze(1)
    assert (counts[1, plan.token_to_row[1, bad]] == 1).all()  # a non-finite token is alone in its row


def test_reference_matches_mark_non_finite_rows():
    S, P = 4, 1 + 16
    layout = merge_layout(num_frames=S, tokens_per_frame=P, num_special=1, r_q=2, protect_first_frame=False)
    metric = random_metric(1, S * P, 8, 5)
    dst_all = layout.dst_index.tolist()
    src_all = layout.src_index.tolist()
    bad_src, bad_dst = src_all[3], dst_all[1]
    metric[0, bad_src, 2] = float("nan")
    metric[0, bad_dst, 0] = float("inf")
    metric[0, dst_all[4:8], 1] = float("nan")  # frame 1: every destination of one frame, not of the group
    scores, best, finite = cosine_matches(metric, layout)
    assert finite.dtype == torch.bool and finite.shape == (1, S * P)
    assert (~finite[0]).nonzero().squeeze(1).tolist() == sorted([bad_src, bad_dst, *dst_all[4:8]])
    i = src_all.index(bad_src)
    assert scores[0, i] == float("-inf") and best[0, i] == -1
    assert torch.isfinite(scores[0, torch.arange(len(src_all)) != i]).all()
    assert not torch.isin(best[0], torch.tensor([bad_dst, *dst_all[4:8]])).any()  # never chosen
    # a group whose destinations are all non-finite: no source can merge
    metric[0, dst_all, 0] = float("nan")
    scores, best, _ = cosine_matches(metric, layout)
    assert (scores == float("-inf")).all() and (best == -1).all()
    plan = sk.plan_merge(metric, num_frames=S, r_q=2, num_special=1, protect_first_frame=False)
    assert plan.num_rows == S * P and torch.equal(plan.token_to_row[0], torch.arange(S * P))


@pytest.mark.parametrize("seed", range(6))
def test_random_non_finite_rows_follow_the_rule(seed):
    """Random inputs, random non-finite tokens: the counts of docs/spec.md, section 3b, per group and batch element,
    the merged set at the top of the finite scores, non-finite tokens alone, destinations receiving only finite
    tokens."""
    gen = torch.Generator().manual_seed(seed)
    S, G, r_q = 11, 4, 2 + seed % 3
    h, w, ns = 4, 6, 1 + seed % 2
    P = ns + h * w
    B = 3
    metric = torch.randn(B, S * P, 12, generator=gen)
    bad = torch.rand(B, S * P, generator=gen) < 0.08 * (seed % 3)
    metric[bad] = float("nan")
    protect = seed % 2 == 0
    kw = dict(num_frames=S, r_q=r_q, patch_hw=(h, w), num_special=ns, group_size=G, protect_first_frame=protect)
    plan = sk.plan_merge(metric, **kw)
    layout = plan.layout
    scores, best, finite = cosine_matches(metric, layout)
    assert torch.equal(finite, ~bad)
    roles = spec_roles(S, P, h, w, ns, r_q, protect)
    t2r, counts = plan.token_to_row, plan.row_counts
    row_counts = [0] * B
    for b in range(B):
        merged = counts[b, t2r[b]] > 1  # tokens sharing a row
        assert not merged[bad[b]].any()
        for g0 in range(0, S, G):
            toks = [n for n in range(g0 * P, min(g0 + G, S) * P) if not bad[b, n]]
            src = [n for n in toks if roles[n] == "src"]
            has_dst = any(roles[n] == "dst" for n in toks)
            m = min(max(len(toks) - math.ceil(len(toks) / r_q), 0), len(src)) if has_dst else 0
            merged_src = [n for n in src if merged[n]]
            assert len(merged_src) == m
            if 0 < m < len(src):
                idx = {n: i for i, n in enumerate(layout.src_index.tolist())}
                merged_scores = scores[b, [idx[n] for n in merged_src]]
                others = scores[b, [idx[n] for n in src if n not in set(merged_src)]]
                assert merged_scores.min() >= others.max() - 1e-6
        row_counts[b] = int((counts[b] > 0).sum())
        receivers = t2r[b, layout.src_index][counts[b, t2r[b, layout.src_index]] > 1]
        assert finite[b, layout.dst_index][torch.isin(t2r[b, layout.dst_index], receivers)].all()
    assert plan.num_rows == max(row_counts)
    x = torch.randn(B, 2, S * P, 4, generator=gen)
    y = sk.merge(x, plan)
    assert torch.isfinite(y).all()
    for b in range(B):
        assert (y[b, :, row_counts[b] :] == 0).all()  # empty trailing rows are 0, never 0/0
    torch.testing.assert_close(sk.unmerge(sk.merge(sk.unmerge(y, plan), plan), plan), sk.unmerge(y, plan))


def test_nan_in_q_at_a_destination_poisons_what_sdpa_poisons():
    """One NaN in q at a merge destination: no more NaN outputs than dense SDPA (there: that token's row)."""
    S, P = 8, 5 + 36
    q, k, v = video_like_qkv(2, 2, S, P, 8, seed=3)
    layout = merge_layout(num_frames=S, tokens_per_frame=P, r_q=2)
    d = layout.dst_index[layout.dst_offsets_host[0] + 20].item()  # a destination of frame >= 1
    clean = sk.asym_sdpa(q, k, v, num_frames=S, r_q=2, r_kv=2)
    q[1, 0, d, 3] = float("nan")
    dense = F.scaled_dot_product_attention(q, k, v)
    out = sk.asym_sdpa(q, k, v, num_frames=S, r_q=2, r_kv=2)
    assert torch.equal(out.isnan().any(-1), dense.isnan().any(-1))  # exactly (b=1, h=0, n=d)
    assert out.isnan().any(-1).sum() == 1
    # the other batch element is untouched, and batch element 1 elsewhere differs only by its own plan
    torch.testing.assert_close(out[0], clean[0])
    plan = sk.plan_merge(q, num_frames=S, r_q=2)
    assert plan.num_rows > layout.num_rows and (plan.row_counts[0, layout.num_rows :] == 0).all()
