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


def test_barrier_protocol_tells_which_threads_arrive():
    """The PTX reading behind the compiled kernels' barrier checks: an arrive predicated on tid % 128 == 0 (also
    ORed with a loop condition) is one per warpgroup, on tid % 32 == 0 one per warp, an unpredicated one is every
    thread's, a folded predicate never arrives, and a predicate it cannot trace is reported, not guessed."""
    from aot import barrier_protocol

    ptx = """
	mov.u32 	%r1, %tid.x;
	@%p1 mbarrier.init.shared::cta.b64 [%r9], 2;
	@%p1 mbarrier.init.shared::cta.b64 [%r10], 1;
	@%p1 mbarrier.init.shared::cta.b64 [%r11], 2;
	and.b32 	%r5, %r1, 127;
	setp.eq.b32 	%p2, %r5, 0;
	@%p2 mbarrier.arrive.shared::cta.b64 _, [%r9];
	or.b32 	%r6, %r7, %r5;
	setp.eq.b32 	%p3, %r6, 0;
	@%p3 mbarrier.arrive.shared::cta.b64 _, [%r10];
	and.b32 	%r8, %r1, 31;
	setp.eq.b32 	%p4, %r8, 0;
	@%p4 mbarrier.arrive.expect_tx.shared.b64 _, [%r11], 32768;
	cp.async.mbarrier.arrive.noinc.shared::cta.b64 [%r11];
	mbarrier.arrive.shared::cta.b64 _, [%r11];
	mov.pred 	%p5, 0;
	@%p5 mbarrier.arrive.shared::cta.b64 _, [%r9];
	setp.lt.u32 	%p6, %r5, 64;
	@%p6 mbarrier.arrive.shared::cta.b64 _, [%r9];
"""

    class Compiled:
        asm = {"ptx": ptx}

    protocol = barrier_protocol(Compiled())
    assert protocol["init"] == {"2": 2, "1": 1}
    assert protocol["arrive"] == {
        "arrive: one per warpgroup": 2,
        "expect_tx: one per warp": 1,
        "cp.async: all": 1,
        "arrive: all": 1,
        "arrive: never": 1,
        "arrive: unknown (setp.lt.u32 %r5, 64)": 1,
    }
