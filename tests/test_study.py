"""The study command: files, the error curves' basic facts, and merge distances checked against a brute-force
reading of the reference matching."""

from __future__ import annotations

import csv

import torch

from spark3r_kernels import plan_merge
from spark3r_kernels.plan import merge_layout
from spark3r_kernels.reference import cosine_matches
from spark3r_kernels.study import error_vs_reduction, main, merge_distances
from spark3r_kernels.synthetic import video_like_qkv

ARGS = ["--frames", "8", "--grid", "6", "--heads", "2", "--head-dim", "8", "--factors", "1,2,4", "--device", "cpu"]


def test_study_writes_csv_and_png(tmp_path, capsys):
    assert main([*ARGS, "--out", str(tmp_path)]) == 0
    for name in ("error_vs_reduction", "merge_distance"):
        assert (tmp_path / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with (tmp_path / "error_vs_reduction.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["mode"], int(r["factor"])) for r in rows] == [
        (m, f) for m in ("q_only", "kv_only", "joint") for f in (1, 2, 4)
    ]
    err = {(r["mode"], int(r["factor"])): float(r["rel_error"]) for r in rows}
    assert all(err[(m, 1)] < 1e-6 for m in ("q_only", "kv_only", "joint"))
    assert all(0 < err[(m, f)] < 2 for m in ("q_only", "kv_only", "joint") for f in (2, 4))
    assert float(rows[4]["achieved_kv_factor"]) == 2.0  # kv_only, f = 2: 8 frames -> 4 kept
    with (tmp_path / "merge_distance.csv").open() as f:
        dist_rows = list(csv.DictReader(f))
    assert len(dist_rows) == 8 and abs(sum(float(r["fraction"]) for r in dist_rows) - 1) < 1e-4
    assert "Q only" in capsys.readouterr().out


def test_study_without_matplotlib_writes_the_csv_and_says_how_to_plot(tmp_path, capsys, no_matplotlib):
    from spark3r_kernels.benchmark import matplotlib_available

    assert not matplotlib_available()
    assert main([*ARGS, "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["error_vs_reduction.csv", "merge_distance.csv"]
    with (tmp_path / "error_vs_reduction.csv").open() as f:
        assert len(list(csv.DictReader(f))) == 9
    text = capsys.readouterr().out
    assert "matplotlib is not installed" in text and "pip install matplotlib" in text
    assert "Q only" in text  # the table is still printed


def test_kv_reduction_hurts_less_than_query_reduction():
    # The paper's asymmetry on redundant video-like tokens, at the same factor.
    q, k, v = video_like_qkv(1, 2, 20, 5 + 64, 16, seed=3)
    pts = {(p.mode, p.factor): p.rel_error for p in error_vs_reduction(q, k, v, num_frames=20, factors=[2, 4])}
    for f in (2, 4):
        assert pts[("kv_only", f)] < pts[("q_only", f)]
        assert pts[("joint", f)] >= pts[("q_only", f)] * 0.9


def test_merge_distances_match_the_reference_matching():
    S, grid, special = 6, 4, 5
    P = special + grid * grid
    q, _, _ = video_like_qkv(1, 2, S, P, 8, seed=5)
    got = merge_distances(q, num_frames=S, r_q=2, num_special=special, backend="torch")
    layout = merge_layout(num_frames=S, tokens_per_frame=P, r_q=2, num_special=special, group_size=S)
    metric = q.transpose(1, 2).flatten(2)
    best = cosine_matches(metric, layout)[1]
    t2r = plan_merge(q, num_frames=S, r_q=2, num_special=special, group_size=S, backend="torch").token_to_row[0]
    src, best = layout.src_index, best[0]
    merged = t2r[src] == t2r[best]
    want = ((src[merged] // P) - (best[merged] // P)).abs()
    assert got.numel() == layout.merge_counts_host[0] > 0
    assert torch.equal(torch.sort(got).values, torch.sort(want).values)


def test_the_study_subcommand_runs_through_the_package_main(tmp_path):
    from spark3r_kernels.__main__ import main as package_main

    assert package_main(["study", *ARGS, "--factors", "1,2", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "merge_distance.csv").exists()
