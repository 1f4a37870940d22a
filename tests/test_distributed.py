"""Frame-parallel asym_sdpa over gloo: every rank's output equals the single-process op on its frames.

Each world size (2, 3, 4) is one spawn of processes (gloo on 127.0.0.1, a free port, a deadline) that runs
every case of that size and writes one JSON result per rank; the tests then read them, one test per case.
Inputs are video-like (spark3r_kernels.synthetic), small enough for 2 CPU cores.
"""

from __future__ import annotations

import datetime
import functools
import json
import os
import re
import socket
import tempfile
import time
import traceback

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from helpers import DIM, Block, build_da3_small, gradient_frames
from torch import nn

import spark3r_kernels as sk
from spark3r_kernels.distributed import FrameChunks, kept_frame_count
from spark3r_kernels.integrations import accelerate, find_layout
from spark3r_kernels.integrations.dispatcher import make_settings
from spark3r_kernels.integrations.frame_parallel import POLICIES, FrameParallelHandle, accelerate_frame_parallel
from spark3r_kernels.plan import merge_layout
from spark3r_kernels.reference import kept_frames
from spark3r_kernels.synthetic import video_like_qkv, video_like_tokens

_DTYPES = {"float32": torch.float32, "float16": torch.float16, "float64": torch.float64}
_ATOL = {"float32": 1e-5, "float16": 2e-3, "float64": 1e-12}
# Gradients vs autograd through the single-process reference, relative to the largest reference gradient: the
# ranks' partial dk/dv are summed in another order than one process sums them.
_GRAD_RTOL = {"float32": 2e-5, "float64": 1e-12}
_DEADLINE_S = 150  # per spawn; a hang fails the tests instead of blocking CI


# ----------------------------------------------------------------------------- single-process checks
@pytest.mark.parametrize("r_q", [2, 5, 10])
@pytest.mark.parametrize("protect", [True, False])
def test_layout_with_frame_offset_is_global_layout_restricted(r_q, protect):
    S, G, h, w, special = 14, 4, 6, 6, 2
    P = special + h * w
    kw = dict(
        tokens_per_frame=P, patch_hw=(h, w), num_special=special, r_q=r_q, group_size=G, protect_first_frame=protect
    )
    full = merge_layout(num_frames=S, **kw)
    for f0, f1 in [(0, 4), (4, 12), (8, 14), (12, 14), (0, 14)]:
        part = merge_layout(num_frames=f1 - f0, frame_offset=f0, **kw)
        lo, hi = f0 * P, f1 * P
        src, dst = full.src_index, full.dst_index
        assert torch.equal(part.src_index, src[(src >= lo) & (src < hi)] - lo)
        assert torch.equal(part.dst_index, dst[(dst >= lo) & (dst < hi)] - lo)
        g0, g1 = f0 // G, -(-f1 // G)
        assert part.merge_counts_host == full.merge_counts_host[g0:g1]
        rows = (f1 - f0) * P - sum(part.merge_counts_host)
        assert part.num_rows == rows and part.frame_offset == f0


def test_frame_offset_zero_is_the_default_layout():
    kw = dict(num_frames=9, tokens_per_frame=5 + 16, num_special=5, r_q=3, group_size=4)
    a, b = merge_layout(**kw), merge_layout(**kw, frame_offset=0)
    assert torch.equal(a.src_index, b.src_index) and torch.equal(a.dst_index, b.dst_index)
    assert a.merge_counts_host == b.merge_counts_host


def test_layout_clips_groups_that_straddle_the_chunk():
    # chunk [6, 10) with G = 4 holds frames 6-7 of group 1 and 8-9 of group 2: two groups of 2 frames
    P = 1 + 16
    part = merge_layout(num_frames=4, tokens_per_frame=P, num_special=1, r_q=2, group_size=4, frame_offset=6)
    assert part.num_groups == 2
    assert part.src_offsets_host[1] == part.src_offsets_host[2] - part.src_offsets_host[1]
    assert part.merge_counts_host == (2 * P - (2 * P + 1) // 2,) * 2


def test_kept_frame_count_and_split_groups():
    for r in (1, 2, 3, 7):
        for o in range(12):
            for n in range(1, 9):
                assert kept_frame_count(o, n, r) == sum(f % r == 0 for f in range(o, o + n))
    chunks = FrameChunks(offsets=(0, 8, 20), counts=(8, 12, 3), rank=1)
    assert chunks.num_frames == 23 and chunks.frame_offset == 8 and chunks.local_frames == 12
    assert chunks.split_group_ranks(4) == []  # 23 is the video's end
    assert chunks.split_group_ranks(8) == [1, 2]
    assert chunks.kept_counts(5) == (2, 2, 1)


def test_needs_a_process_group():
    q, k, v = video_like_qkv(1, 1, 2, 5, 4)
    with pytest.raises(RuntimeError, match="init_process_group"):
        sk.distributed.asym_sdpa(q, k, v, num_frames=2, frame_offset=0)


def test_frame_parallel_refusals_before_any_collective():
    model = TinyVGGT(camera_head=True).eval()
    handle = accelerate_frame_parallel(model, sk.Preset(3, high=(0,)), adapter="vggt", frame_offset=4)
    with handle, pytest.raises(ValueError, match="camera_head rank-locally.*all_gather_frames"):
        model(gradient_frames(4, (28, 28)))
    assert model.aggregator.camera_token.shape == (1, 2, 1, DIM)
    with pytest.raises(ValueError, match="skipped layers|leaves layers"):
        accelerate_frame_parallel(model, sk.Preset(3, skip=(1,)), adapter="vggt", frame_offset=0)
    with pytest.raises(ValueError, match="reuse_plan"):
        accelerate_frame_parallel(model, sk.Preset(3), adapter="vggt", frame_offset=0, reuse_plan=2)
    with pytest.raises(ValueError, match="frame_offset must be an int"):
        accelerate_frame_parallel(model, sk.Preset(3), adapter="vggt", frame_offset=-1)
    # no hook is left behind by a refused construction or by the handle
    assert all(not m._forward_pre_hooks and not m._forward_hooks for m in model.modules())


def test_frame_parallel_refuses_vggt_omega():
    agg = nn.Module()
    agg.inter_frame_blocks = nn.ModuleList(Block() for _ in range(24))
    agg.inter_frame_attention_types = ["register" if i in (2, 6, 9, 14, 20) else "global" for i in range(24)]
    model = nn.Module()
    model.aggregator = agg
    with pytest.raises(ValueError, match="refused for vggt_omega: .*register-attention"):
        accelerate_frame_parallel(model, frame_offset=0)


# ----------------------------------------------------------------------------- the spawned cases
_OPTS = dict(r_q=2, r_kv=3, group_size=4)


def _case(name, S, chunks, opts=_OPTS, *, B=1, H=2, D=8, hw=(4, 4), special=1, dtype="float32", expect="equal", **kw):
    shape = dict(B=B, H=H, D=D, hw=hw, special=special, dtype=dtype)
    return dict(kw, name=name, S=S, chunks=chunks, opts=opts, expect=expect, **shape)


_grad_case = functools.partial(_case, kind="grad")


def _model_case(name, model, kind="model", expect="equal", **kw):
    """A frame-parallel model case (spark3r_kernels.integrations.frame_parallel): see _model_setup."""
    return dict(kw, name=name, kind=kind, model=model, expect=expect)


# Gradients of q, k, v on every rank vs autograd through the single-process reference (one line a case).
# fmt: off
GRAD_CASES_2 = [
    _grad_case("grad_uneven_chunks_B2", 16, [(0, 4), (4, 12)], B=2),
    _grad_case("grad_float64_specials_strided", 12, [(0, 4), (4, 8)], dict(r_q=3, r_kv=2, group_size=4),
               dtype="float64", special=2, hw=(4, 5), strided=True),
    # rank 0 holds frames [4, 16) (kept 6, 9, 12, 15), rank 1 frames [0, 4) (kept 0, 3)
    _grad_case("grad_ranks_not_in_frame_order_float64", 16, [(4, 12), (0, 4)], dtype="float64", B=2),
    _grad_case("grad_metric_without_gradient", 16, [(0, 8), (8, 8)],
               dict(r_q=5, r_kv=4, group_size=4, protect_first_frame=False), metric=True, special=5),
    _grad_case("grad_identity_rq1", 12, [(0, 4), (4, 8)], dict(r_q=1, r_kv=4, group_size=4)),
    _grad_case("grad_split_group", 16, [(0, 6), (6, 10)], dict(_OPTS, allow_split_groups=True),
               expect="equal_split"),
    _grad_case("grad_precomputed_chunks_k_only", 16, [(0, 8), (8, 8)], frame_chunks=True, requires_grad="k"),
    # the fused Triton forward and backward (interpreter on CPU) on the gathered, token-major strided K/V
    _grad_case("grad_triton_backend", 8, [(0, 4), (4, 4)], H=1, D=32, backend="triton"),
    _grad_case("grad_ranks_disagree_on_requires_grad", 16, [(0, 8), (8, 8)], rank_requires_grad={1: "q"},
               expect="error", error=dict.fromkeys((0, 1), "disagree on k or v requiring grad")),
    _grad_case("grad_double_backward_refused", 8, [(0, 4), (4, 4)], double_backward=True, expect="error",
               error=dict.fromkeys((0, 1), "differentiate twice|no autograd formula")),
]
GRAD_CASES_3 = [
    _grad_case("grad_three_uneven_chunks_B2", 20, [(0, 4), (4, 8), (12, 8)], B=2),
    # r_kv=6 keeps frames 0, 6, 12, 18: rank 1 ([8, 12)) has none, its dk/dv are all zeros, and a merge group is
    # cut by every boundary but the video's end (group_size=8)
    _grad_case("grad_rank_without_kept_frames_float64", 20, [(0, 8), (8, 4), (12, 8)],
               dict(r_q=3, r_kv=6, group_size=8, allow_split_groups=True), dtype="float64", expect="equal_split",
               special=0),
]

CASES: dict[int, list[dict]] = {
    2: [
        _case("even_rkv_not_dividing_chunk_B2", 16, [(0, 8), (8, 8)], B=2),
        _case("uneven_kept_counts", 16, [(0, 4), (4, 12)], dict(r_q=2, r_kv=5, group_size=4)),
        _case("ranks_not_in_frame_order", 16, [(8, 8), (0, 8)], dict(r_q=3, r_kv=3, group_size=4), B=2),
        _case("cell3_cyclic_offsets_global", 12, [(0, 4), (4, 8)], dict(r_q=5, r_kv=2, group_size=4), hw=(6, 6),
              special=2),
        _case("cell3_no_frame0_protection", 12, [(0, 4), (4, 8)],
              dict(r_q=6, r_kv=4, group_size=4, protect_first_frame=False), hw=(6, 6), special=2),
        # S = 120 > 100: the defaults (r_q, r_kv) = (2, 3) come from the global count; each rank's 60 frames
        # alone would give (1, 1), a different result (checked: differs_from_local).
        _case("defaults_from_global_count", 120, [(0, 60), (60, 60)], {}, H=1, differs_from_local=True),
        _case("preset_layer_rule", 16, [(0, 8), (8, 8)], dict(r_q=2, r_kv=2, group_size=4, preset="vggt", layer=0)),
        _case("skipped_layer_is_full_attention", 8, [(0, 4), (4, 4)],
              dict(r_q=2, r_kv=2, group_size=4, preset="vggt_omega", layer=2)),
        _case("identity_rq1", 12, [(0, 4), (4, 8)], dict(r_q=1, r_kv=4, group_size=4)),
        # the fused kernels (Triton interpreter on CPU) on the gathered, token-major strided K/V
        _case("triton_backend", 8, [(0, 4), (4, 4)], H=1, D=32, backend="triton", tol=1e-4),
        _case("float16_with_metric", 16, [(0, 8), (8, 8)], dtype="float16", metric=True),
        _case("precomputed_chunks", 16, [(0, 4), (4, 12)], B=2, frame_chunks=True),
        *GRAD_CASES_2,
        _case("split_group_is_an_error", 16, [(0, 6), (6, 10)], expect="error",
              error={0: "split merge groups.*allow_split_groups", 1: "split merge groups"}),
        _case("split_group_accepted", 16, [(0, 6), (6, 10)], dict(_OPTS, allow_split_groups=True),
              expect="equal_split"),
        _case("ranks_disagree_on_r_kv", 16, [(0, 8), (8, 8)], rank_opts={1: dict(r_kv=4)}, expect="error",
              error={0: "disagree on r_kv", 1: "rank 1: 4"}),
        # P = 1 + 3*3 = 10, so with num_frames = S = 16 the local tokens read as P = 5 = 1 + 2*2 per frame, a valid
        # square grid: only the exchange can tell
        _case("global_num_frames_by_mistake", 16, [(0, 8), (8, 8)], hw=(3, 3), pass_patch_hw=False,
              pass_global_num_frames=True, expect="error", error={0: "tile.*LOCAL", 1: "tile.*LOCAL"}),
        _case("bad_input_on_one_rank", 16, [(0, 8), (8, 8)], rank_opts={1: dict(dropout_p=0.1)}, expect="error",
              error={0: r"rank\(s\) \[1\] failed", 1: "dropout_p"}),
        _case("global_num_frames_not_dividing_local_tokens", 16, [(0, 8), (8, 8)], pass_global_num_frames=True,
              expect="error", error={0: "LOCAL frame count", 1: "LOCAL frame count"}),
        _model_case("vggt_tree_frame_parallel", "vggt"),
        _model_case("vggt_tree_causal_global_refused", "vggt_causal", expect="error",
                    error={0: "cannot run frame-parallel.*is_causal", 1: "cannot run frame-parallel"}),
        _model_case("da3_small_frame_parallel", "da3"),
        _model_case("vggt_tree_frame_parallel_fp8_matching", "vggt", fp8_matching=True),
        _model_case("vggt_tree_frame_parallel_training", "vggt", "model_train"),
        _model_case("vggt_tree_frame_parallel_training_checkpointed", "vggt", "model_train", checkpoint=True),
        _model_case("da3_small_frame_parallel_training", "da3", "model_train"),
        _model_case("da3_reference_choice_refused", "da3", strategy="saddle_balanced", expect="error",
                    error={0: "ref_view_strategy='first'", 1: "reference view from all frames"}),
    ],
    3: [
        _case("three_uneven_chunks_B2", 20, [(0, 4), (4, 8), (12, 8)], B=2),
        dict(name="all_gather_frames_uneven", kind="gather", chunks=[(5, 3), (0, 5), (8, 1)], expect="gathered"),
        *GRAD_CASES_3,
        dict(name="gather_kept_kv_backward", kind="gather_grad", chunks=[(5, 3), (0, 5), (8, 4)], r_kv=3,
             expect="gathered"),
    ],
    4: [_case("four_chunks_short_last_group", 18, [(0, 4), (4, 4), (8, 8), (16, 2)],
              dict(r_q=3, r_kv=4, group_size=4))],
}
# fmt: on


def _inputs(case, rank):
    """The whole video's q, k, v, metric (None unless the case has one) and P; this rank's frames ``offset``,
    ``count``, the slice of their tokens, and the keywords of its sk.distributed.asym_sdpa call."""
    dtype = _DTYPES[case["dtype"]]
    P = case["special"] + case["hw"][0] * case["hw"][1]
    q, k, v = video_like_qkv(case["B"], case["H"], case["S"], P, case["D"], dtype=dtype, seed=7)
    metric = video_like_tokens(case["B"], case["S"], P, 6, seed=11, dtype=dtype) if case.get("metric") else None
    offset, count = case["chunks"][rank]
    kw = dict(
        num_frames=case["S"] if case.get("pass_global_num_frames") else count,
        frame_offset=offset,
        chunks=sk.distributed.frame_chunks(count, offset) if case.get("frame_chunks") else None,
        patch_hw=case["hw"] if case.get("pass_patch_hw", True) else None,
        num_special=case["special"],
        backend=case.get("backend", "torch"),
    )
    return q, k, v, metric, P, offset, count, slice(offset * P, (offset + count) * P), kw


def _reference_kw(case):
    """The single-process ops' keywords of a case: its patch grid, on the reference backend."""
    return dict(patch_hw=case["hw"], num_special=case["special"], backend="torch")


def _single_process(case, q, k, v, metric):
    opts = {key: val for key, val in case["opts"].items() if key != "allow_split_groups"}
    return sk.asym_sdpa(q, k, v, num_frames=case["S"], metric=metric, **_reference_kw(case), **opts)


def _split_reference(case, q, k, v, P, offset, count):
    """Per-chunk plan (groups clipped at the chunk's ends), attention to the globally kept frames."""
    r_q, r_kv, G = (case["opts"][key] for key in ("r_q", "r_kv", "group_size"))
    sl = slice(offset * P, (offset + count) * P)
    plan = sk.plan_merge(
        q[:, :, sl], num_frames=count, r_q=r_q, group_size=G, frame_offset=offset, **_reference_kw(case)
    )
    kk, vv = kept_frames(k, case["S"], r_kv), kept_frames(v, case["S"], r_kv)
    y = sk.frame_stride_attention(sk.merge(q[:, :, sl], plan), kk, vv, num_frames=kk.shape[2] // P, r_kv=1)
    return sk.unmerge(y, plan)


def _run_case(case, rank):
    q, k, v, metric, P, offset, count, sl, kw = _inputs(case, rank)
    opts = dict(case["opts"], **case.get("rank_opts", {}).get(rank, {}))
    try:
        out = sk.distributed.asym_sdpa(
            q[:, :, sl], k[:, :, sl], v[:, :, sl], metric=None if metric is None else metric[:, sl], **kw, **opts
        )
    except (ValueError, TypeError) as exc:
        return {"status": "raised", "type": type(exc).__name__, "message": str(exc)}
    finally:
        dist.barrier()
    if case["expect"] == "equal_split":
        ref = _split_reference(case, q, k, v, P, offset, count)
    else:
        ref = _single_process(case, q, k, v, metric)[:, :, sl]
    result = {
        "status": "ok",
        "shape_ok": tuple(out.shape) == tuple(ref.shape) and out.dtype == ref.dtype,
        "finite": bool(torch.isfinite(out).all()),
        "max_err": (out.float() - ref.float()).abs().max().item(),
    }
    if case.get("differs_from_local"):
        alone = sk.asym_sdpa(q[:, :, sl], k[:, :, sl], v[:, :, sl], num_frames=count, **_reference_kw(case))
        result["local_defaults_err"] = (alone.float() - ref.float()).abs().max().item()
    return result


def _leaf(x: torch.Tensor, grad: bool, strided: bool) -> torch.Tensor:
    """A leaf copy of ``x`` (B, H, N, D); ``strided``: in (B, N, H, D) memory, as a fused qkv linear gives."""
    x = x.detach()
    x = x.transpose(1, 2).contiguous().transpose(1, 2) if strided else x.clone()
    return x.requires_grad_(grad)


def _run_grad_case(case, rank):
    """Local q, k, v leaves -> distributed asym_sdpa -> (out * w).sum() backward, vs autograd through the
    single-process reference on all frames of the same loss summed over the ranks."""
    q, k, v, metric, P, offset, count, sl, kw = _inputs(case, rank)
    wanted = case.get("rank_requires_grad", {}).get(rank, case.get("requires_grad", "qkv"))
    strided = case.get("strided", False)
    local = [_leaf(t[:, :, sl], name in wanted, strided) for name, t in zip("qkv", (q, k, v), strict=True)]
    local_metric = None if metric is None else metric[:, sl].clone().requires_grad_()
    weight = torch.randn(q.shape, generator=torch.Generator().manual_seed(5), dtype=torch.float64).to(q.dtype)
    try:
        out = sk.distributed.asym_sdpa(*local, metric=local_metric, **kw, **case["opts"])
        loss = (out * weight[:, :, sl]).sum()
        if case.get("double_backward"):
            grads = torch.autograd.grad(loss, local, create_graph=True)
            sum(g.square().sum() for g in grads).backward()
        else:
            loss.backward()
    except (ValueError, TypeError, RuntimeError) as exc:
        return {"status": "raised", "type": type(exc).__name__, "message": str(exc)}
    finally:
        dist.barrier()

    full = [_leaf(t, name in wanted, False) for name, t in zip("qkv", (q, k, v), strict=True)]
    if case["expect"] == "equal_split":
        parts = sorted(case["chunks"])
        ref = torch.cat([_split_reference(case, *full, P, o, n) for o, n in parts], dim=2)
    else:
        ref = _single_process(case, *full, metric)
    (ref * weight).sum().backward()
    result = {
        "status": "ok",
        "max_err": (out.double() - ref[:, :, sl].double()).abs().max().item(),
        "metric_grad_is_none": local_metric is None or local_metric.grad is None,
    }
    pruned = [f - offset for f in range(offset, offset + count) if f % case["opts"]["r_kv"]]
    for name, mine, whole in zip("qkv", local, full, strict=True):
        if name not in wanted:
            result[f"d{name}"] = {"none": mine.grad is None}
            continue
        want = whole.grad[:, :, sl]
        g = mine.grad
        result[f"d{name}"] = {
            "none": g is None,
            "shape_ok": g is not None and g.shape == want.shape and g.dtype == want.dtype,
            "finite": g is not None and bool(torch.isfinite(g).all()),
            "rel_err": float("inf") if g is None else ((g - want).abs().max() / whole.grad.abs().max()).item(),
            # frames f % r_kv != 0 get exactly zero (k, v)
            "pruned_nonzero": 0
            if g is None or name == "q"
            else int(g.unflatten(2, (count, P))[:, :, pruned].count_nonzero()),
            # the check can fail: the reference gradient is nonzero (k, v: where this rank has a kept frame)
            "ref_nonzero": bool(want.abs().max() > 0)
            or (name != "q" and not kept_frame_count(offset, count, case["opts"]["r_kv"])),
        }
    return result


# ----------------------------------------------------------------------------- model trees
class TinyVGGTAggregator(nn.Module):
    """VGGT's aggregator in miniature: frame 0 takes camera/register tokens [:, 0], other frames [:, 1]."""

    def __init__(self, depth: int = 3, causal_global: bool = False) -> None:
        super().__init__()
        self.patch_size, self.patch_start_idx = 14, 5
        self.patch_embed = nn.Conv2d(3, DIM, 14, 14)
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, DIM))
        self.register_token = nn.Parameter(torch.randn(1, 2, 4, DIM))
        self.frame_blocks = nn.ModuleList(Block() for _ in range(depth))
        self.global_blocks = nn.ModuleList(Block(causal=causal_global) for _ in range(depth))

    @staticmethod
    def _first_and_rest(tok, B, S):
        first, rest = tok[:, :1].expand(B, 1, *tok.shape[2:]), tok[:, 1:].expand(B, S - 1, *tok.shape[2:])
        return torch.cat([first, rest], dim=1).flatten(0, 1)

    def forward(self, images):
        B, S = images.shape[:2]
        x = self.patch_embed(images.flatten(0, 1)).flatten(2).transpose(1, 2)
        special = [self._first_and_rest(t, B, S) for t in (self.camera_token, self.register_token)]
        x = torch.cat([*special, x], dim=1)
        P = x.shape[1]
        for frame, glob in zip(self.frame_blocks, self.global_blocks, strict=True):
            x = glob(frame(x).reshape(B, S * P, DIM)).reshape(B * S, P, DIM)
        return x.reshape(B, S, P, DIM)


class TinyVGGT(nn.Module):
    def __init__(self, camera_head: bool = False, **kw) -> None:
        super().__init__()
        self.aggregator = TinyVGGTAggregator(**kw)
        self.camera_head = nn.Linear(DIM, 9) if camera_head else None
        self.track_head = None

    def forward(self, images):
        tokens = self.aggregator(images)
        return tokens if self.camera_head is None else self.camera_head(tokens[:, :, 0])


def _outputs(out) -> list[torch.Tensor]:
    if isinstance(out, torch.Tensor):
        return [out]
    return [out[k] for k in ("depth", "depth_conf", "extrinsics", "intrinsics")]


def _rel(a: list[torch.Tensor], b: list[torch.Tensor]) -> float:
    return max(((x - y).abs().max() / y.abs().max()).item() for x, y in zip(a, b, strict=True))


def _model_setup(case):
    """``(family, model, images, preset, chunks, opts, call kwargs)`` of a model case: each rank holds half the
    frames (VGGT tree: 8, DA3-Small: 4), one merge group."""
    torch.manual_seed(0)
    if case["model"] == "da3":
        family, model, S, hw, preset = "da3", build_da3_small(), 4, (56, 70), sk.Preset(4, high=(1, 2))
    else:
        model = TinyVGGT(causal_global=case["model"] == "vggt_causal").eval()
        family, S, hw, preset = "vggt", 8, (56, 56), sk.Preset(3, high=(0, 1))
    call = {"ref_view_strategy": case.get("strategy", "first")} if family == "da3" else {}
    opts = dict(group_size=S // 2, r_q=2, r_kv=2, backend="torch", fp8_matching=case.get("fp8_matching", False))
    return family, model, gradient_frames(S, hw), preset, [(0, S // 2), (S // 2, S // 2)], opts, call


def _run_model_case(case, rank):
    family, model, images, preset, chunks, opts, call = _model_setup(case)
    offset, count = chunks[rank]
    local = images[:, offset : offset + count]
    with torch.no_grad():
        try:
            with accelerate_frame_parallel(model, preset, adapter=family, frame_offset=offset, **opts) as handle:
                out = _outputs(model(local, **call))
                layers = handle.stats.total_asym
        except ValueError as exc:
            return {"status": "raised", "type": type(exc).__name__, "message": str(exc)}
        # the same frame-parallel run without the adapter's policy (pi3's: nothing handled)
        layout = find_layout(model, family)
        settings = make_settings(preset, opts, layout.protect_first_frame)
        with FrameParallelHandle(model, layout, settings, frame_offset=offset, policy=POLICIES["pi3"]):
            bare = _outputs(model(local, **call))
        with accelerate(model, preset, adapter=family, **opts):
            ref = [t[:, offset : offset + count] for t in _outputs(model(images, **call))]
    return {
        "status": "ok",
        "shape_ok": all(a.shape == b.shape for a, b in zip(out, ref, strict=True)),
        "finite": all(bool(torch.isfinite(t).all()) for t in out),
        "rel_err": _rel(out, ref),
        "rel_err_without_policy": _rel(bare, ref),
        "asym_layers": layers,
    }


def _run_model_train_case(case, rank):
    """Frame-parallel training step: each rank's loss covers its frames, the parameters' gradients summed over
    the ranks (what DDP does) must equal the single-process accelerated model's on the whole video."""
    family, model, images, preset, chunks, opts, call = _model_setup(case)
    model.train()
    offset, count = chunks[rank]
    S = images.shape[1]

    def loss_of(out: list[torch.Tensor], frames: slice) -> torch.Tensor:
        # a weighted sum over frames (output i: (B, S, ...)), so the whole video's loss is the sum of the ranks'
        def weight(i: int, t: torch.Tensor) -> torch.Tensor:
            return torch.randn(t.shape[0], S, *t.shape[2:], generator=torch.Generator().manual_seed(i))[:, frames]

        return sum((t * weight(i, t)).sum() for i, t in enumerate(out))

    if case.get("checkpoint"):
        from torch.utils.checkpoint import checkpoint

        # activation checkpointing of the global blocks: the backward recomputes them, all-gather included
        for block in model.aggregator.global_blocks:
            block.forward = functools.partial(checkpoint, block.forward, use_reentrant=False)
    params = dict(model.named_parameters())
    with accelerate_frame_parallel(model, preset, adapter=family, frame_offset=offset, **opts) as handle:
        loss_of(_outputs(model(images[:, offset : offset + count], **call)), slice(offset, offset + count)).backward()
        layers = handle.stats.total_asym
        recomputed = handle.stats.recomputed
    grads = {}
    for name, p in params.items():  # the same order on every rank: one all_reduce each
        g = torch.zeros_like(p) if p.grad is None else p.grad.clone()
        dist.all_reduce(g)
        grads[name] = g
    model.zero_grad(set_to_none=True)
    with accelerate(model, preset, adapter=family, **opts):
        loss_of(_outputs(model(images, **call)), slice(None)).backward()
    errors = {
        name: ((grads[name] - p.grad).abs().max() / p.grad.abs().max()).item()
        for name, p in params.items()
        if p.grad is not None and p.grad.abs().max() > 1e-6
    }
    worst = max(errors, key=errors.get)
    return {
        "status": "ok",
        "training": model.training,
        "asym_layers": layers,
        "recomputed": recomputed,
        "with_grad": len(errors),
        "missing": sorted(n for n, p in params.items() if (p.grad is None) != (grads[n].abs().max() == 0)),
        "worst": worst,
        "rel_err": errors[worst],
    }


def _run_gather_case(case, rank):
    """all_gather_frames of (B, S_local, 2) tensors whose entries name (global frame, rank)."""
    offset, count = case["chunks"][rank]
    chunks = sk.distributed.frame_chunks(count, offset)
    x = torch.stack([torch.arange(offset, offset + count).float(), torch.full((count,), float(rank))], -1)
    out = sk.distributed.all_gather_frames(x.expand(2, count, 2), chunks=chunks)
    owner = [r for f in range(chunks.num_frames) for r, (o, n) in enumerate(case["chunks"]) if o <= f < o + n]
    want = torch.stack([torch.arange(chunks.num_frames).float(), torch.tensor(owner).float()], -1).expand(2, -1, 2)
    return {"status": "ok", "equal": bool(torch.equal(out, want)), "shape": list(out.shape)}


def _run_gather_grad_case(case, rank):
    """gather_kept_kv's backward: every rank weights the gathered kept K/V with the same (global) weights, so
    the owner's dk, dv are world_size times its kept frames' weights, zeros on its pruned frames."""
    offset, count = case["chunks"][rank]
    S, P, r_kv = sum(n for _, n in case["chunks"]), 3, case["r_kv"]
    chunks = sk.distributed.frame_chunks(count, offset)
    gen = torch.Generator().manual_seed(rank)
    k, v = (torch.randn(2, 2, count * P, 4, generator=gen, dtype=torch.float64).requires_grad_() for _ in "kv")
    k_kept, v_kept = sk.distributed.gather_kept_kv(k, v, chunks=chunks, r_kv=r_kv)
    w = torch.randn(2, 2, 2, S * P, 4, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    want = [kept_frames(x, S, r_kv) for x in w]  # the weights of the kept frames, in global order
    ((k_kept * want[0]).sum() + (v_kept * want[1]).sum()).backward()
    expected = [torch.zeros_like(k), torch.zeros_like(v)]
    for f in range(offset, offset + count):
        if f % r_kv == 0:
            for e, x in zip(expected, w, strict=True):
                e[:, :, (f - offset) * P : (f - offset + 1) * P] = chunks.world_size * x[:, :, f * P : (f + 1) * P]
    close = all(torch.allclose(g, e, rtol=1e-12, atol=0) for g, e in zip((k.grad, v.grad), expected, strict=True))
    return {"status": "ok", "equal": close}


_RUNNERS = {"model": _run_model_case, "model_train": _run_model_train_case, "grad": _run_grad_case}
_RUNNERS.update(gather=_run_gather_case, gather_grad=_run_gather_grad_case)


def _skip_reason(case) -> str | None:
    """Why this machine cannot run ``case`` (its test is then skipped), or None."""
    if case.get("backend") == "triton" and os.environ.get("TRITON_INTERPRET", "0") in ("", "0"):
        # gloo ranks hold CPU tensors: the Triton kernels run on them only under the interpreter (CPU machines);
        # on a GPU machine bench/gpu_distributed.py runs them on CUDA tensors.
        return "Triton on CPU needs TRITON_INTERPRET=1"
    if case.get("model") == "da3":
        try:
            import depth_anything_3  # noqa: F401
        except ImportError:
            return "depth_anything_3 not installed (.ci/install_models.sh)"
    return None


def _worker(rank, world, port, cases, outdir):
    torch.set_num_threads(1)
    os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
    dist.init_process_group(
        "gloo",
        init_method=f"tcp://127.0.0.1:{port}",
        rank=rank,
        world_size=world,
        timeout=datetime.timedelta(seconds=60),
    )
    results = {}
    try:
        for case in cases:
            try:
                reason = _skip_reason(case)
                run = _RUNNERS.get(case.get("kind"), _run_case)
                results[case["name"]] = {"status": "skipped", "reason": reason} if reason else run(case, rank)
            except Exception:  # recorded, so that one broken case does not hide the others
                results[case["name"]] = {"status": "crashed", "traceback": traceback.format_exc()}
    finally:
        with open(os.path.join(outdir, f"rank{rank}.json"), "w") as f:
            json.dump(results, f)
        dist.barrier()
        # Leave without the interpreter's teardown: gloo's and torch's background threads are sometimes still
        # joinable when static destructors run, and the process then dies in std::terminate ("terminate
        # called without an active exception") after its results are written, which failed runs at random.
        # Every rank has passed the barrier, so no peer still waits on this one.
        os._exit(0)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# What this module and the ranks' cases import (the server skips one that is missing, e.g. triton).
_PRELOAD = [
    "pytest",
    "torch.distributed",
    "spark3r_kernels.distributed",
    "spark3r_kernels.integrations.frame_parallel",
    "spark3r_kernels.synthetic",
    "spark3r_kernels.triton",
]


@functools.cache
def _spawn(world: int) -> list[dict]:
    cases = CASES[world]
    # forkserver, with torch and the package preloaded: the server imports them once per test process and forks
    # every rank of every world from there, where "spawn" started each of the 2 + 3 + 4 ranks as a fresh
    # interpreter that imported them again. The ranks stay separate processes that share nothing but imported
    # code (no CUDA, no process group, no thread before the fork). This module itself is not preloadable (its
    # folder is on sys.path only inside pytest): each rank still imports it, cheaply once its imports are there.
    mp.set_forkserver_preload(_PRELOAD)
    with tempfile.TemporaryDirectory() as outdir:
        ctx = mp.start_processes(
            _worker, args=(world, _free_port(), cases, outdir), nprocs=world, join=False, start_method="forkserver"
        )
        deadline = time.monotonic() + _DEADLINE_S
        try:
            while not ctx.join(timeout=1.0):
                if time.monotonic() > deadline:
                    pytest.fail(f"{world} gloo processes still running after {_DEADLINE_S} s (a hang?)")
        finally:
            for p in ctx.processes:
                if p.is_alive():
                    p.terminate()
        results = []
        for r in range(world):
            with open(os.path.join(outdir, f"rank{r}.json")) as f:
                results.append(json.load(f))
        return results


# One spawn serves every case of its world size, and one forkserver every world: under pytest-xdist all cases run
# in one worker (--dist loadgroup), where a worker handed some of them would start its own server and worlds.
@pytest.mark.parametrize(
    "world, case",
    [pytest.param(w, c, id=c["name"], marks=pytest.mark.xdist_group("gloo")) for w, cs in CASES.items() for c in cs],
)
def test_distributed_case(world, case):
    results = _spawn(world)
    for rank in range(world):
        res = results[rank][case["name"]]
        assert res["status"] != "crashed", f"rank {rank}:\n{res.get('traceback')}"
        if res["status"] == "skipped":
            pytest.skip(res["reason"])
        if case["expect"] == "error":
            assert res["status"] == "raised", f"rank {rank} did not raise: {res}"
            pattern = case["error"][rank]
            assert re.search(pattern, res["message"]), f"rank {rank}: {res['message']!r} !~ {pattern!r}"
            continue
        assert res["status"] == "ok", f"rank {rank} raised {res.get('type')}: {res.get('message')}"
        if case["expect"] == "gathered":
            assert res["equal"], f"rank {rank}: {res}"
            continue
        if case.get("kind") == "grad":
            _check_grads(case, rank, res)
            continue
        if case.get("kind") == "model_train":
            assert res["training"] and res["asym_layers"] > 0 and res["with_grad"] > 10, f"rank {rank}: {res}"
            assert not res["missing"], f"rank {rank}: gradients missing or extra: {res['missing']}"
            assert res["recomputed"] == (3 if case.get("checkpoint") else 0), f"rank {rank}: {res}"
            assert res["rel_err"] <= 1e-4, f"rank {rank}: {res['worst']} relative error {res['rel_err']:.3e}"
            continue
        assert res["shape_ok"] and res["finite"], f"rank {rank}: {res}"
        if case.get("kind") == "model":
            # frame-wise layers run on fewer frames than in the single-process model: GEMM rounding differs
            assert res["rel_err"] <= 1e-4, f"rank {rank}: {res}"
            if rank > 0:  # where frame 0 is elsewhere, the adapter's policy matters
                assert res["rel_err_without_policy"] > 1e-2, f"rank {rank}: the case does not test the policy"
            continue
        tol = case.get("tol", _ATOL[case["dtype"]])
        assert res["max_err"] <= tol, f"rank {rank}: max error {res['max_err']:.3e}"
        if case.get("differs_from_local"):
            assert res["local_defaults_err"] > 100 * _ATOL[case["dtype"]], "the case does not tell global from local"


def _check_grads(case, rank, res):
    assert res["max_err"] <= _ATOL[case["dtype"]], f"rank {rank}: forward max error {res['max_err']:.3e}"
    assert res["metric_grad_is_none"], f"rank {rank}: the metric got a gradient (the plan is a constant)"
    wanted = case.get("requires_grad", "qkv")
    for name in "qkv":
        g = res[f"d{name}"]
        if name not in wanted:
            assert g["none"], f"rank {rank}: d{name} computed although {name} does not require grad"
            continue
        assert not g["none"] and g["shape_ok"] and g["finite"], f"rank {rank}: d{name} {g}"
        assert g["rel_err"] <= _GRAD_RTOL[case["dtype"]], f"rank {rank}: d{name} relative error {g['rel_err']:.3e}"
        assert g["pruned_nonzero"] == 0, f"rank {rank}: d{name} is not zero on the pruned frames"
        assert g["ref_nonzero"], f"rank {rank}: the reference d{name} is zero (the case tests nothing)"
