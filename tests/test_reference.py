"""The reference backend: merge/unmerge, frame-stride attention, asym_sdpa, autocast, autograd."""

import pytest
import torch
import torch.nn.functional as F
from helpers import assert_within_2x

import spark3r_kernels as sk
from spark3r_kernels import reference as ref
from spark3r_kernels.synthetic import video_like_qkv


def qkv(B=2, H=2, S=6, P=5 + 16, D=8, dtype=torch.float32, packed=False, seed=0):
    return video_like_qkv(B, H, S, P, D, dtype=dtype, packed=packed, seed=seed)


def test_identity_factors_equal_sdpa():
    q, k, v = qkv()
    out = sk.asym_sdpa(q, k, v, num_frames=6, r_q=1, r_kv=1, backend="torch")
    torch.testing.assert_close(out, F.scaled_dot_product_attention(q, k, v), rtol=0, atol=0)


def test_short_sequence_defaults_are_plain_attention():
    q, k, v = qkv()
    out = sk.asym_sdpa(q, k, v, num_frames=6)  # S <= 100: r_q = r_kv = 1
    torch.testing.assert_close(out, F.scaled_dot_product_attention(q, k, v))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_identity_factors_low_precision_within_rounding(dtype):
    q, k, v = qkv(dtype=dtype)
    out = sk.asym_sdpa(q, k, v, num_frames=6, r_q=1, r_kv=1)
    assert out.dtype == dtype
    hi = ref.sdpa_fp32(q, k, v).float()
    lo = F.scaled_dot_product_attention(q.float(), k.float(), v.float()).to(dtype)
    assert_within_2x(out, hi, lo)


@pytest.mark.parametrize("r_kv", [1, 2, 3, 7, 50])
def test_frame_stride_attention_equals_sdpa_on_kept_frames(r_kv):
    S, P = 7, 5 + 9
    q, k, v = qkv(S=S, P=P)
    kept = [f for f in range(S) if f % r_kv == 0]
    rows = torch.cat([torch.arange(f * P, (f + 1) * P) for f in kept])
    expected = F.scaled_dot_product_attention(q[:, :, :11], k[:, :, rows], v[:, :, rows], scale=0.3)
    out = sk.frame_stride_attention(q[:, :, :11], k, v, num_frames=S, r_kv=r_kv, scale=0.3)
    torch.testing.assert_close(out, expected)


def test_packed_strided_qkv():
    q, k, v = qkv(packed=True)
    assert not v.is_contiguous() and v.stride(2) == 3 * 2 * 8
    out = sk.asym_sdpa(q, k, v, num_frames=6, r_q=2, r_kv=2)
    expected = sk.asym_sdpa(q.contiguous(), k.contiguous(), v.contiguous(), num_frames=6, r_q=2, r_kv=2)
    torch.testing.assert_close(out, expected)


def test_merge_is_exact_member_mean():
    q, _, _ = qkv(B=2, S=8)
    plan = sk.plan_merge(q, num_frames=8, r_q=2)
    merged = sk.merge(q, plan)
    assert merged.shape == (2, 2, plan.num_rows, 8)
    for b in range(2):
        for r in torch.randint(0, plan.num_rows, (20,)).tolist() + [plan.num_rows - 1]:
            members = (plan.token_to_row[b] == r).nonzero().squeeze(1)
            torch.testing.assert_close(merged[b, :, r], q[b, :, members].mean(1))


def test_merge_3d_metric_layout():
    x = torch.randn(2, 8 * 21, 12)
    plan = sk.plan_merge(x, num_frames=8, r_q=2)
    merged = sk.merge(x, plan)
    assert merged.shape == (2, plan.num_rows, 12)
    via_4d = sk.merge(x.unsqueeze(1), plan).squeeze(1)
    torch.testing.assert_close(merged, via_4d)
    assert sk.unmerge(merged, plan).shape == x.shape


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_merge_accumulates_in_fp32(dtype):
    q, _, _ = qkv(S=8, dtype=dtype)
    plan = sk.plan_merge(q, num_frames=8, r_q=2)
    out = sk.merge(q, plan)
    assert out.dtype == dtype
    exact = sk.merge(q.float(), plan).to(dtype)
    torch.testing.assert_close(out, exact, rtol=0, atol=0)


def test_unmerge_copies_rows_and_keeps_row_constants():
    q, _, _ = qkv(S=9)
    plan = sk.plan_merge(q, num_frames=9, r_q=3)
    y = torch.randn(2, 2, plan.num_rows, 8)
    out = sk.unmerge(y, plan)
    for b in range(2):
        torch.testing.assert_close(out[b], y[b][:, plan.token_to_row[b]])
    # a tensor constant on each row survives unmerge(merge(.)) exactly
    row_value = torch.randn(2, 2, plan.num_rows, 8)
    per_token = sk.unmerge(row_value, plan)
    torch.testing.assert_close(sk.unmerge(sk.merge(per_token, plan), plan), per_token)


def test_asym_sdpa_equals_its_pipeline():
    q, k, v = qkv(S=9, B=3)
    plan = sk.plan_merge(q, num_frames=9, r_q=2, group_size=4)
    expected = sk.unmerge(sk.frame_stride_attention(sk.merge(q, plan), k, v, num_frames=9, r_kv=3), plan)
    out = sk.asym_sdpa(q, k, v, num_frames=9, r_q=2, r_kv=3, group_size=4)
    torch.testing.assert_close(out, expected)
    assert out.shape == q.shape


def test_asym_sdpa_with_custom_metric():
    q, k, v = qkv(S=6)
    metric = torch.randn(2, q.shape[2], 10)
    plan = sk.plan_merge(metric, num_frames=6, r_q=2)
    expected = sk.unmerge(sk.frame_stride_attention(sk.merge(q, plan), k, v, num_frames=6, r_kv=2), plan)
    torch.testing.assert_close(sk.asym_sdpa(q, k, v, num_frames=6, r_q=2, r_kv=2, metric=metric), expected)


def test_preset_layer_rule():
    q, k, v = qkv(S=6)
    low = sk.asym_sdpa(q, k, v, num_frames=6, r_q=1, r_kv=1, preset="vggt", layer=0)
    torch.testing.assert_close(low, sk.frame_stride_attention(q, k, v, num_frames=6, r_kv=3))
    high = sk.asym_sdpa(q, k, v, num_frames=6, r_q=1, r_kv=2, preset="vggt", layer=12)
    torch.testing.assert_close(high, sk.frame_stride_attention(q, k, v, num_frames=6, r_kv=2))
    skipped = sk.asym_sdpa(q, k, v, num_frames=6, r_q=2, r_kv=2, preset="vggt_omega", layer=2)
    torch.testing.assert_close(skipped, F.scaled_dot_product_attention(q, k, v))
    custom = sk.asym_sdpa(q, k, v, num_frames=6, r_q=1, r_kv=1, preset=sk.Preset(3, high=[1], multiplier=2), layer=0)
    torch.testing.assert_close(custom, sk.frame_stride_attention(q, k, v, num_frames=6, r_kv=2))
    with_mult = sk.asym_sdpa(q, k, v, num_frames=6, r_q=1, r_kv=1, preset="pi3", layer=0, multiplier=5)
    torch.testing.assert_close(with_mult, sk.frame_stride_attention(q, k, v, num_frames=6, r_kv=5))


def test_autocast_mixed_dtypes_like_vggt():
    """VGGT hands fp32 q, k and bf16 v under bf16 autocast: cast all three as autocast casts SDPA."""
    q, k, v = qkv(S=6)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = sk.asym_sdpa(q, k, v.bfloat16(), num_frames=6, r_q=2, r_kv=2)
        sdpa = F.scaled_dot_product_attention(q, k, v.bfloat16())
    assert out.dtype == sdpa.dtype == torch.bfloat16
    expected = sk.asym_sdpa(q.bfloat16(), k.bfloat16(), v.bfloat16(), num_frames=6, r_q=2, r_kv=2)
    torch.testing.assert_close(out, expected)


def test_mixed_dtypes_outside_autocast_is_an_error():
    q, k, v = qkv(S=6)
    with pytest.raises(TypeError, match=r"q, k, v must share one dtype outside torch.autocast.*v: torch.bfloat16"):
        sk.asym_sdpa(q, k, v.bfloat16(), num_frames=6)


def test_reference_is_differentiable():
    q, k, v = (t.requires_grad_() for t in qkv(S=6))
    out = sk.asym_sdpa(q, k, v, num_frames=6, r_q=2, r_kv=2)
    out.square().sum().backward()
    for t in (q, k, v):
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0
    # frames dropped from K/V get no gradient
    P = q.shape[2] // 6
    assert k.grad[:, :, P : 2 * P].abs().sum() == 0


def test_gradcheck_merge_unmerge_attention():
    q, k, v = (t.double().requires_grad_() for t in qkv(B=1, H=1, S=3, P=1 + 4, D=3))
    plan = sk.plan_merge(q.detach().float(), num_frames=3, r_q=2, num_special=1, protect_first_frame=False)
    assert not plan.is_identity

    def fn(q, k, v):  # float64 for gradcheck: the reference functions directly (the API takes fp32/16/bf16)
        return ref.unmerge(ref.frame_stride_attention(ref.merge(q, plan), k, v, num_frames=3, r_kv=2), plan)

    assert torch.autograd.gradcheck(fn, (q, k, v))


@pytest.mark.parametrize("num_special", [0, 1, 5, 17])
def test_special_tokens_are_never_merged(num_special):
    S, h, w = 6, 4, 5
    P = num_special + h * w
    q, k, v = qkv(S=S, P=P)
    plan = sk.plan_merge(q, num_frames=S, r_q=2, patch_hw=(h, w), num_special=num_special)
    counts = plan.row_counts[0, plan.token_to_row[0]].view(S, P)
    assert (counts[:, :num_special] == 1).all()
    assert (counts[0] == 1).all()  # frame 0 protected by default
    out = sk.asym_sdpa(q, k, v, num_frames=S, r_q=2, r_kv=2, patch_hw=(h, w), num_special=num_special)
    assert out.shape == q.shape and torch.isfinite(out).all()


def test_one_frame_and_global_matching():
    q, k, v = qkv(S=1)
    out = sk.asym_sdpa(q, k, v, num_frames=1, r_q=2, r_kv=4, protect_first_frame=False)
    assert torch.isfinite(out).all()
    q, k, v = qkv(S=30, B=1)
    plan = sk.plan_merge(q, num_frames=30, r_q=2, group_size=30)  # global matching
    assert plan.layout.num_groups == 1 and plan.factor > 1.5


class TestAblations:
    def test_kv_random_sampling(self):
        q, k, v = qkv(S=6)
        out = ref.kv_random_sampling_attention(q, k, v, r_kv=4)
        idx = ref.ablations.kv_random_indices(k.shape[2], 4)
        assert idx.numel() == -(-k.shape[2] // 4) and torch.equal(idx, idx.sort().values)
        assert idx.unique().numel() == idx.numel()
        torch.testing.assert_close(out, F.scaled_dot_product_attention(q, k[:, :, idx], v[:, :, idx]))
        again = ref.kv_random_sampling_attention(q, k, v, r_kv=4)
        torch.testing.assert_close(out, again)  # default seed 0: deterministic

    def test_kv_merge_by_averaging(self):
        q, k, v = qkv(S=6)
        P = k.shape[2] // 6
        plan = ref.ablations.kv_merge_plan(k, num_frames=6, r_kv=3)
        assert plan.num_rows == 2 * P
        # kept-frame tokens are their own rows, in order
        kept = torch.cat([torch.arange(0, P), torch.arange(3 * P, 4 * P)])
        assert torch.equal(plan.token_to_row[0, kept], torch.arange(2 * P))
        out = ref.kv_merge_attention(q, k, v, num_frames=6, r_kv=3)
        expected = F.scaled_dot_product_attention(q, sk.merge(k, plan), sk.merge(v, plan))
        torch.testing.assert_close(out, expected)
        biased = ref.kv_merge_attention(q, k, v, num_frames=6, r_kv=3, size_bias=True)
        assert not torch.allclose(biased, out)

    def test_uniform_reduction(self):
        q, k, v = qkv(S=6)
        out = ref.uniform_reduction_attention(q, k, v, num_frames=6, r=2)
        plan = sk.plan_merge(q, num_frames=6, r_q=2)
        expected = sk.unmerge(F.scaled_dot_product_attention(*(sk.merge(t, plan) for t in (q, k, v))), plan)
        torch.testing.assert_close(out, expected)
        biased = ref.uniform_reduction_attention(q, k, v, num_frames=6, r=2, size_bias=True)
        assert biased.shape == q.shape and not torch.allclose(biased, out)
