"""Triton merge (CSR segment mean) and unmerge (row gather) vs the reference (CPU: TRITON_INTERPRET=1)."""

from __future__ import annotations

import json

import aot
import pytest
import torch
from helpers import ATOL, assert_within_2x, poison_like

from spark3r_kernels import api
from spark3r_kernels import reference as ref
from spark3r_kernels.plan import MergePlan, merge_layout, plan_from_matches
from spark3r_kernels.synthetic import video_like_qkv, video_like_tokens

tmerge = pytest.importorskip("spark3r_kernels.triton.merge_unmerge")


def _layout(S=5, hw=(6, 6), ns=5, r_q=4, G=3):
    return merge_layout(
        num_frames=S, tokens_per_frame=ns + hw[0] * hw[1], patch_hw=hw, num_special=ns, r_q=r_q, group_size=G
    )


def _dev(x: torch.Tensor, device) -> torch.Tensor:
    """A copy of ``x`` on ``device`` with exactly the same strides (a view of packed qkv stays one)."""
    if torch.device(device) == x.device:
        return x
    return torch.empty_strided(x.size(), x.stride(), dtype=x.dtype, device=device).copy_(x)


def _merge(x: torch.Tensor, plan: MergePlan, device, block_r: int | None = None) -> torch.Tensor:
    """The kernel on ``device`` (CPU: the interpreter), result back on the CPU."""
    return tmerge._run("merge", _dev(x, device), plan.to(device), block=block_r).cpu()


def _unmerge(y: torch.Tensor, plan: MergePlan, device, block_t: int | None = None) -> torch.Tensor:
    return tmerge._run("unmerge", _dev(y, device), plan.to(device), block=block_t).cpu()


def _plan(layout, batch: int, kind: str) -> MergePlan:
    """A real plan (reference matching on video-like tokens) or a skewed one (every merged source of a
    group into its first destination: one row with many members, the rest with one)."""
    from test_triton_matching import ref_matches

    x = video_like_tokens(batch, layout.num_frames, layout.tokens_per_frame, 32, seed=2)
    scores, best = ref_matches(x, layout)
    if kind == "skewed":
        best = layout.dst_index[layout.dst_offsets[layout.src_group]].expand_as(best).clone()
    plan = plan_from_matches(scores, best, torch.ones(batch, layout.num_tokens, dtype=torch.bool), layout)
    if kind == "skewed":
        assert plan.row_counts.max() > 10
    return plan


def _exact_mean64(x: torch.Tensor, plan: MergePlan) -> torch.Tensor:
    """Float64 member mean, independent of the reference's code path."""
    xs = x if x.dim() == 4 else x.unsqueeze(1)
    B, H, N, D = xs.shape
    out = torch.zeros(B, H, plan.num_rows, D, dtype=torch.float64)
    for b in range(B):
        out[b].index_add_(1, plan.token_to_row[b], xs[b].double())
    out /= plan.row_counts.double().view(B, 1, -1, 1)
    return out if x.dim() == 4 else out.squeeze(1)


def _inputs(plan: MergePlan, form: str, dtype: torch.dtype) -> torch.Tensor:
    B = plan.batch_size
    S = plan.layout.num_frames
    P = plan.layout.tokens_per_frame
    if form == "packed":  # (B, H, N, D) view of packed qkv: token stride 3*H*D
        q, _, _ = video_like_qkv(B, 2, S, P, 16, dtype=dtype, packed=True, seed=4)
        return q
    if form == "head_dim_24":
        q, _, _ = video_like_qkv(B, 3, S, P, 24, dtype=dtype, seed=4)
        return q
    if form == "bnc_40":
        return video_like_tokens(B, S, P, 40, dtype=dtype, seed=4)
    if form == "bnc_200":  # wider than one 128-channel chunk, non-contiguous channel view
        return video_like_tokens(B, S, P, 256, dtype=dtype, seed=4)[..., 16:216]
    raise ValueError(form)


FORMS = ["packed", "head_dim_24", "bnc_40", "bnc_200"]


@pytest.mark.parametrize(("form", "kind"), [(f, "real") for f in FORMS] + [("packed", "skewed"), ("bnc_200", "skewed")])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_merge_is_member_mean(form, kind, dtype, device):
    plan = _plan(_layout(), 2, kind)
    x = _inputs(plan, form, dtype)
    y = _merge(x, plan, device)
    assert y.dtype == dtype and y.shape == ref.merge(x, plan).shape
    exact = _exact_mean64(x, plan)
    if dtype == torch.float32:
        torch.testing.assert_close(y.double(), exact, rtol=1e-6, atol=1e-6)
    else:
        assert_within_2x(y, exact, ref.merge(x, plan), what=f"{dtype} merge")
    # deterministic: a second run is bitwise identical
    assert torch.equal(_merge(x, plan, device), y)


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_unmerge_is_exact_gather(form, dtype, device):
    plan = _plan(_layout(), 2, "real")
    y = _merge(_inputs(plan, form, dtype), plan, device)
    if form == "packed":  # a non-contiguous y too
        y = y.transpose(1, 2).contiguous().transpose(1, 2)
    out = _unmerge(y, plan, device)
    assert torch.equal(out, ref.unmerge(y, plan))


def test_unmerge_of_merge_keeps_row_constants(device):
    """Tokens of one row carrying the same (exactly representable) value come back unchanged."""
    plan = _plan(_layout(S=4, hw=(4, 6), ns=1, r_q=2, G=2), 2, "real")
    B, N, R = plan.batch_size, plan.num_tokens, plan.num_rows
    per_row = torch.randint(-16, 16, (B, 3, R, 16)).float() / 4
    x = torch.gather(per_row, 2, plan.token_to_row.view(B, 1, N, 1).expand(B, 3, N, 16))
    for dtype in (torch.float32, torch.float16):
        xd = x.to(dtype)
        assert torch.equal(_unmerge(_merge(xd, plan, device), plan, device), xd)


def test_poisoned_preallocated_outputs(device):
    plan_cpu = _plan(_layout(), 2, "skewed")
    x_cpu = _inputs(plan_cpu, "packed", torch.float16)
    plan, x = plan_cpu.to(device), _dev(x_cpu, device)
    B, H, N, D = x.shape
    R = plan.num_rows
    # outputs with non-contiguous strides: (B, R, H, D) storage seen as (B, H, R, D)
    out_m = poison_like(torch.empty(B, R, H, D, dtype=x.dtype, device=device)).transpose(1, 2)
    y = tmerge.merge(x, plan, out=out_m)
    assert y is out_m and torch.isfinite(y).all()
    assert_within_2x(y.cpu(), _exact_mean64(x_cpu, plan_cpu), ref.merge(x_cpu, plan_cpu), what="merge into out=")
    out_u = poison_like(torch.empty(B, N, H, D, dtype=x.dtype, device=device)).transpose(1, 2)
    z = tmerge.unmerge(y, plan, out=out_u)
    assert z is out_u and torch.equal(z, ref.unmerge(y, plan))
    with pytest.raises(ValueError):
        tmerge.merge(x, plan, out=torch.empty(B, H, R + 1, D, dtype=x.dtype, device=device))


def test_block_sizes_do_not_change_results(device):
    plan = _plan(_layout(), 1, "skewed")
    x = _inputs(plan, "bnc_200", torch.float32)
    y = _merge(x, plan, device)
    for br in (16, 64):
        assert torch.equal(_merge(x, plan, device, block_r=br), y)
    z = _unmerge(y, plan, device)
    for bt in (16, 128):
        assert torch.equal(_unmerge(y, plan, device, block_t=bt), z)


@pytest.mark.parametrize("form", ["packed", "bnc_40"])
def test_rows_without_members_are_zero(form, device):
    """A batch element can have fewer rows than plan.num_rows (non-finite tokens change its plan): its empty
    rows are written as 0 (never 0/0 = NaN); here empty trailing rows and an empty row inside."""
    base = _plan(_layout(), 2, "real")
    t2r = base.token_to_row.clone()
    t2r[1] += (t2r[1] >= 3).long()  # batch 1: row 3 has no members, its rows shift up by one
    plan = MergePlan(t2r, base.num_rows + 4, base.layout)
    x = _dev(_inputs(plan, form, torch.float16), device)
    shape = (*x.shape[:-2], plan.num_rows, x.shape[-1]) if x.dim() == 4 else (2, plan.num_rows, x.shape[-1])
    out = poison_like(torch.empty(shape, dtype=x.dtype, device=device))
    y = tmerge.merge(x, plan.to(device), out=out).cpu()
    counts = plan.row_counts
    empty = counts == 0
    assert int(empty[0].sum()) == 4 and int(empty[1].sum()) == 4 and bool(empty[1, 3])
    rows = y if y.dim() == 3 else y.transpose(1, 2)  # (B, R, ...)
    assert torch.equal(rows[empty], torch.zeros_like(rows[empty]))
    keep = ~empty[:, :, None] if y.dim() == 3 else ~empty[:, None, :, None]  # the other rows: the member mean
    hi, lo = _exact_mean64(x.cpu(), plan), ref.merge(x.cpu(), plan)
    assert_within_2x(y, torch.where(keep, hi, 0), torch.where(keep, lo, 0), what="rows with members")


def test_public_api_merge_unmerge_triton(device):
    layout = _layout()
    plan = _plan(layout, 2, "real")
    q = _dev(_inputs(plan, "packed", torch.float32), device)
    plan = plan.to(device)
    y = api.merge(q, plan, backend="triton")
    torch.testing.assert_close(y, api.merge(q, plan, backend="torch"), rtol=1e-6, atol=ATOL[torch.float32])
    assert torch.equal(api.unmerge(y, plan, backend="triton"), api.unmerge(y, plan, backend="torch"))
    plan2 = api.plan_merge(q, num_frames=5, r_q=4, patch_hw=(6, 6), group_size=3, backend="triton")
    assert plan2.num_rows == layout.num_rows
    assert api.unmerge(api.merge(q, plan2, backend="triton"), plan2, backend="triton").shape == q.shape


_COMPILE_SM90 = r"""
import importlib, json, sys
from aot import compile_sm90, report
mod, kernel, signature, constexprs, aligned, num_warps, num_stages = json.loads(sys.argv[1])
fn = getattr(importlib.import_module(mod), kernel)
k = compile_sm90(fn, signature, constexprs, aligned, num_warps=num_warps, num_stages=num_stages)
print(json.dumps({**report(k), "ptx": k.asm["ptx"]}))
"""


def _compile_sm90(specs: list[tuple[str, str, dict, dict, list]], num_warps: int = 4, num_stages: int = 3) -> list:
    """ptxas' report (registers, stack bytes: spills) and the PTX of each kernel ``(module, name, signature,
    constexprs, aligned)`` compiled for Hopper on this GPU-less machine, all in one subprocess."""
    runs = [[json.dumps([*spec, num_warps, num_stages])] for spec in specs]
    return [aot.unpack(entry) for entry in aot.run_each(_COMPILE_SM90, runs)]


def test_merge_kernels_compile_for_sm90_with_vector_accesses():
    """The compiled (non-interpreter) path: Triton 3.6 once failed on a masked index load in the merge
    loop, and a channel mask would split 16-byte accesses. Catch both without a GPU."""
    sig = dict(
        x_ptr="*bf16", out_ptr="*bf16", members_ptr="*i64", offsets_ptr="*i64", N="i32", R="i32", D="i32",
        NUM_CHUNKS="constexpr", xs_b="i64", xs_h="i32", xs_n="i32", xs_d="constexpr", os_b="i64", os_h="i32",
        os_r="i32", os_d="constexpr", BLOCK_R="constexpr", BLOCK_D="constexpr", EVEN_D="constexpr", MEAN="constexpr",
    )  # fmt: skip
    aligned = ["x_ptr", "out_ptr", "members_ptr", "offsets_ptr", "xs_b", "xs_h", "xs_n", "os_b", "os_h", "os_r", "D"]
    mod, specs, cases = "spark3r_kernels.triton.merge_unmerge", [], []
    for mean in (True, False):  # merge, and unmerge's backward (the segment sum)
        const = dict(NUM_CHUNKS=1, xs_d=1, os_d=1, BLOCK_R=64, BLOCK_D=64, EVEN_D=True, MEAN=mean)
        specs.append((mod, "_merge_kernel", sig, const, aligned))
        cases.append(("merge", mean))
    sig = dict(
        y_ptr="*bf16", out_ptr="*bf16", t2r_ptr="*i64", counts_ptr="*i64", N="i32", R="i32", D="i32",
        NUM_CHUNKS="constexpr", ys_b="i64", ys_h="i32", ys_r="i32", ys_d="constexpr", os_b="i64", os_h="i32",
        os_n="i32", os_d="constexpr", BLOCK_T="constexpr", BLOCK_D="constexpr", EVEN_D="constexpr",
        DIVIDE="constexpr",
    )  # fmt: skip
    aligned = ["y_ptr", "out_ptr", "t2r_ptr", "counts_ptr", "ys_b", "ys_h", "ys_r", "os_b", "os_h", "os_n", "D"]
    for divide in (False, True):  # unmerge, and merge's backward (the gather scaled by 1 / count)
        const = dict(NUM_CHUNKS=1, ys_d=1, os_d=1, BLOCK_T=128, BLOCK_D=64, EVEN_D=True, DIVIDE=divide)
        specs.append((mod, "_unmerge_kernel", sig, const, aligned))
        cases.append(("unmerge", divide))
    for case, rep in zip(cases, _compile_sm90(specs), strict=True):
        assert "ld.global.v4" in rep["ptx"] and "st.global.v4" in rep["ptx"] and rep["stack"] == 0, case
