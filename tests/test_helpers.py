"""The shared checks themselves: a failed parity check must say where a kernel went wrong, since a GPU run is
often the only one a change gets."""

import pytest
import torch
from helpers import assert_equal, assert_within_2x, where_wrong


def test_where_wrong_names_rows_and_columns():
    bad = torch.zeros(2, 3, 300, 64, dtype=torch.bool)
    bad[1, 2, 128:192, 5] = True  # one 64-row tile, one column
    bad[0, 0, 299, :] = True  # the last row
    assert where_wrong(bad) == (
        "128 of 115200 elements, first at (0, 0, 299, 0); rows (of 300) 128-191, 299; columns 64 of 64"
    )
    assert where_wrong(torch.zeros(5, dtype=torch.bool)) == "no element out of bounds"
    assert where_wrong(torch.tensor([False, True])) == "1 of 2 elements, first at (1,)"
    many = torch.zeros(1, 40, 8, dtype=torch.bool)
    many[0, ::2] = True
    assert where_wrong(many).endswith("rows (of 40) 0, 2, 4, 6, 8, 10 and 14 more ranges; columns 8 of 8")


def test_the_2x_rule_reports_where_the_output_is_wrong():
    gen = torch.Generator().manual_seed(0)
    hi = torch.randn(1, 2, 200, 16, generator=gen)
    lo = hi.half()
    out = lo.clone()
    out[0, 1, 64:128] += 0.5  # a wrong tile
    with pytest.raises(AssertionError, match=r"rows \(of 200\) 64-127; columns 16 of 16"):
        assert_within_2x(out, hi, lo, "tile")
    out = lo.clone()
    out[0, 0, 199, 3] = float("nan")  # an unwritten element
    with pytest.raises(AssertionError, match=r"non-finite.*1 of 6400 elements, first at \(0, 0, 199, 3\)"):
        assert_within_2x(out, hi, lo, "tail")
    assert_within_2x(lo.clone(), hi, lo, "clean")


def test_assert_equal_lists_the_first_differences():
    want = torch.arange(12).view(3, 4)
    got = want.clone()
    got[1, 2] = -1
    got[2, 0] = 99
    with pytest.raises(
        AssertionError, match=r"plan: 2 of 12 elements differ \(got vs want\) \(1, 2\): -1 vs 6, \(2, 0\): 99 vs 8"
    ):
        assert_equal(got, want, "plan")
    nan = torch.tensor([1.0, float("nan")])
    assert_equal(nan, nan.clone())  # NaN where NaN is expected is equal
    with pytest.raises(AssertionError, match="1 of 2 elements differ"):
        assert_equal(torch.tensor([1.0, 2.0]), nan)
    with pytest.raises(AssertionError, match="shape"):
        assert_equal(want, want.flatten())
