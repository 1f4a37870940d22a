"""Frame-parallel asym_sdpa over gloo: every rank's output equals the single-process op on its frames.

Each world size (2, 3, 4) is one spawn of processes (gloo on 127.0.0.1, a free port, a deadline) that runs
every case of that size and writes one JSON result per rank; the tests then read them, one test per case.
Inputs are video-like (spark3r_kernels.synthetic), small enough for 2 CPU cores.
"""

from __future__ import annotations

import datetime
import json
import os
import re
import socket
import tempfile
import time
import traceback

import pytest
import torch
import torch.multiprocessing as mp

import spark3r_kernels as sk
from spark3r_kernels.distributed import FrameChunks, kept_frame_count
from spark3r_kernels.plan import merge_layout
from spark3r_kernels.reference import kept_frames
from spark3r_kernels.synthetic import video_like_qkv, video_like_tokens

_DTYPES = {"float32": torch.float32, "float16": torch.float16}
_ATOL = {"float32": 1e-5, "float16": 2e-3}
_DEADLINE_S = 150  # per spawn; a hang fails the tests instead of blocking CI


# ----------------------------------------------------------------------------- single-process checks
@pytest.mark.parametrize("r_q", [2, 5, 10])
@pytest.mark.parametrize("protect", [True, False])
def test_layout_with_frame_offset_is_global_layout_restricted(r_q, protect):
    S, G, h, w, special = 14, 4, 6, 6, 2
    P = special + h * w
    full = merge_layout(
        num_frames=S,
        tokens_per_frame=P,
        patch_hw=(h, w),
        num_special=special,
        r_q=r_q,
        group_size=G,
        protect_first_frame=protect,
    )
    for f0, f1 in [(0, 4), (4, 12), (8, 14), (12, 14), (0, 14)]:
        part = merge_layout(
            num_frames=f1 - f0,
            tokens_per_frame=P,
            patch_hw=(h, w),
            num_special=special,
            r_q=r_q,
            group_size=G,
            protect_first_frame=protect,
            frame_offset=f0,
        )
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


# ----------------------------------------------------------------------------- the spawned cases
def _case(name, S, chunks, *, B=1, H=2, D=8, hw=(4, 4), special=1, dtype="float32", expect="equal", **kw):
    return dict(name=name, S=S, chunks=chunks, B=B, H=H, D=D, hw=hw, special=special, dtype=dtype, expect=expect, **kw)


CASES: dict[int, list[dict]] = {
    2: [
        _case("even_rkv_not_dividing_chunk_B2", 16, [(0, 8), (8, 8)], B=2, opts=dict(r_q=2, r_kv=3, group_size=4)),
        _case("uneven_kept_counts", 16, [(0, 4), (4, 12)], opts=dict(r_q=2, r_kv=5, group_size=4)),
        _case("ranks_not_in_frame_order", 16, [(8, 8), (0, 8)], B=2, opts=dict(r_q=3, r_kv=3, group_size=4)),
        _case(
            "cell3_cyclic_offsets_global",
            12,
            [(0, 4), (4, 8)],
            hw=(6, 6),
            special=2,
            opts=dict(r_q=5, r_kv=2, group_size=4),
        ),
        _case(
            "cell3_no_frame0_protection",
            12,
            [(0, 4), (4, 8)],
            hw=(6, 6),
            special=2,
            opts=dict(r_q=6, r_kv=4, group_size=4, protect_first_frame=False),
        ),
        # S = 120 > 100: the defaults (r_q, r_kv) = (2, 3) come from the global count; each rank's 60 frames
        # alone would give (1, 1), a different result (checked: differs_from_local).
        _case("defaults_from_global_count", 120, [(0, 60), (60, 60)], H=1, opts={}, differs_from_local=True),
        _case(
            "preset_layer_rule", 16, [(0, 8), (8, 8)], opts=dict(r_q=2, r_kv=2, group_size=4, preset="vggt", layer=0)
        ),
        _case(
            "skipped_layer_is_full_attention",
            8,
            [(0, 4), (4, 4)],
            opts=dict(r_q=2, r_kv=2, group_size=4, preset="vggt_omega", layer=2),
        ),
        _case("identity_rq1", 12, [(0, 4), (4, 8)], opts=dict(r_q=1, r_kv=4, group_size=4)),
        _case(
            "float16_with_metric",
            16,
            [(0, 8), (8, 8)],
            dtype="float16",
            metric=True,
            opts=dict(r_q=2, r_kv=3, group_size=4),
        ),
        _case(
            "precomputed_chunks", 16, [(0, 4), (4, 12)], B=2, frame_chunks=True, opts=dict(r_q=2, r_kv=3, group_size=4)
        ),
        _case(
            "split_group_is_an_error",
            16,
            [(0, 6), (6, 10)],
            opts=dict(r_q=2, r_kv=3, group_size=4),
            expect="error",
            error={0: "split merge groups.*allow_split_groups", 1: "split merge groups"},
        ),
        _case(
            "split_group_accepted",
            16,
            [(0, 6), (6, 10)],
            opts=dict(r_q=2, r_kv=3, group_size=4, allow_split_groups=True),
            expect="equal_split",
        ),
        _case(
            "ranks_disagree_on_r_kv",
            16,
            [(0, 8), (8, 8)],
            opts=dict(r_q=2, r_kv=3, group_size=4),
            rank_opts={1: dict(r_kv=4)},
            expect="error",
            error={0: "disagree on r_kv", 1: "rank 1: 4"},
        ),
        _case(
            # P = 1 + 3*3 = 10, so with num_frames = S = 16 the local tokens read as P = 5 = 1 + 2*2 per
            # frame, a valid square grid: only the exchange can tell
            "global_num_frames_by_mistake",
            16,
            [(0, 8), (8, 8)],
            hw=(3, 3),
            pass_patch_hw=False,
            opts=dict(r_q=2, r_kv=3, group_size=4),
            pass_global_num_frames=True,
            expect="error",
            error={0: "tile.*LOCAL", 1: "tile.*LOCAL"},
        ),
        _case(
            "bad_input_on_one_rank",
            16,
            [(0, 8), (8, 8)],
            opts=dict(r_q=2, r_kv=3, group_size=4),
            rank_opts={1: dict(dropout_p=0.1)},
            expect="error",
            error={0: r"rank\(s\) \[1\] failed", 1: "dropout_p"},
        ),
        _case(
            "global_num_frames_not_dividing_local_tokens",
            16,
            [(0, 8), (8, 8)],
            opts=dict(r_q=2, r_kv=3, group_size=4),
            pass_global_num_frames=True,
            expect="error",
            error={0: "LOCAL frame count", 1: "LOCAL frame count"},
        ),
    ],
    3: [
        _case("three_uneven_chunks_B2", 20, [(0, 4), (4, 8), (12, 8)], B=2, opts=dict(r_q=2, r_kv=3, group_size=4)),
    ],
    4: [
        _case(
            "four_chunks_short_last_group",
            18,
            [(0, 4), (4, 4), (8, 8), (16, 2)],
            opts=dict(r_q=3, r_kv=4, group_size=4),
        ),
    ],
}


def _inputs(case):
    dtype = _DTYPES[case["dtype"]]
    h, w = case["hw"]
    P = case["special"] + h * w
    q, k, v = video_like_qkv(case["B"], case["H"], case["S"], P, case["D"], dtype=dtype, seed=7)
    metric = video_like_tokens(case["B"], case["S"], P, 6, seed=11, dtype=dtype) if case.get("metric") else None
    return q, k, v, metric, P


def _single_process(case, q, k, v, metric):
    opts = dict(case["opts"])
    opts.pop("allow_split_groups", None)
    h, w = case["hw"]
    return sk.asym_sdpa(
        q,
        k,
        v,
        num_frames=case["S"],
        patch_hw=(h, w),
        num_special=case["special"],
        metric=metric,
        backend="torch",
        **opts,
    )


def _split_reference(case, q, k, v, P, offset, count):
    """Per-chunk plan (groups clipped at the chunk's ends), attention to the globally kept frames."""
    opts = case["opts"]
    sl = slice(offset * P, (offset + count) * P)
    plan = sk.plan_merge(
        q[:, :, sl],
        num_frames=count,
        r_q=opts["r_q"],
        patch_hw=case["hw"],
        num_special=case["special"],
        group_size=opts["group_size"],
        frame_offset=offset,
        backend="torch",
    )
    kk, vv = kept_frames(k, case["S"], opts["r_kv"]), kept_frames(v, case["S"], opts["r_kv"])
    y = sk.frame_stride_attention(sk.merge(q[:, :, sl], plan), kk, vv, num_frames=kk.shape[2] // P, r_kv=1)
    return sk.unmerge(y, plan)


def _run_case(case, rank):
    import torch.distributed as dist

    q, k, v, metric, P = _inputs(case)
    offset, count = case["chunks"][rank]
    sl = slice(offset * P, (offset + count) * P)
    opts = dict(case["opts"], **case.get("rank_opts", {}).get(rank, {}))
    chunks = sk.distributed.frame_chunks(count, offset) if case.get("frame_chunks") else None
    num_frames = case["S"] if case.get("pass_global_num_frames") else count
    try:
        out = sk.distributed.asym_sdpa(
            q[:, :, sl],
            k[:, :, sl],
            v[:, :, sl],
            num_frames=num_frames,
            frame_offset=offset,
            chunks=chunks,
            patch_hw=case["hw"] if case.get("pass_patch_hw", True) else None,
            num_special=case["special"],
            metric=None if metric is None else metric[:, sl],
            backend="torch",
            **opts,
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
        alone = sk.asym_sdpa(
            q[:, :, sl],
            k[:, :, sl],
            v[:, :, sl],
            num_frames=count,
            patch_hw=case["hw"],
            num_special=case["special"],
            backend="torch",
        )
        result["local_defaults_err"] = (alone.float() - ref.float()).abs().max().item()
    return result


def _worker(rank, world, port, cases, outdir):
    import torch.distributed as dist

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
                results[case["name"]] = _run_case(case, rank)
            except Exception:  # recorded, so that one broken case does not hide the others
                results[case["name"]] = {"status": "crashed", "traceback": traceback.format_exc()}
    finally:
        with open(os.path.join(outdir, f"rank{rank}.json"), "w") as f:
            json.dump(results, f)
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spawn(world: int) -> list[dict]:
    cases = CASES[world]
    with tempfile.TemporaryDirectory() as outdir:
        ctx = mp.start_processes(
            _worker, args=(world, _free_port(), cases, outdir), nprocs=world, join=False, start_method="spawn"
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


_RESULTS: dict[int, list[dict]] = {}


@pytest.fixture(scope="module")
def spawned():
    def get(world: int) -> list[dict]:
        if world not in _RESULTS:
            _RESULTS[world] = _spawn(world)
        return _RESULTS[world]

    return get


@pytest.mark.parametrize(
    "world, case", [(w, c) for w, cs in CASES.items() for c in cs], ids=[c["name"] for cs in CASES.values() for c in cs]
)
def test_distributed_case(spawned, world, case):
    results = spawned(world)
    for rank in range(world):
        res = results[rank][case["name"]]
        assert res["status"] != "crashed", f"rank {rank}:\n{res.get('traceback')}"
        if case["expect"] == "error":
            assert res["status"] == "raised", f"rank {rank} did not raise: {res}"
            pattern = case["error"][rank]
            assert re.search(pattern, res["message"]), f"rank {rank}: {res['message']!r} !~ {pattern!r}"
            continue
        assert res["status"] == "ok", f"rank {rank} raised {res.get('type')}: {res.get('message')}"
        assert res["shape_ok"] and res["finite"], f"rank {rank}: {res}"
        assert res["max_err"] <= _ATOL[case["dtype"]], f"rank {rank}: max error {res['max_err']:.3e}"
        if case.get("differs_from_local"):
            assert res["local_defaults_err"] > 100 * _ATOL[case["dtype"]], "the case does not tell global from local"
