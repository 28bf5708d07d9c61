"""The study's statistics: paired differences against their known properties."""

import pytest

from skillmemo.study.stats import paired_difference, wilson_interval


def _pairs(a, b, c, d):
    return [(True, True)] * a + [(True, False)] * b + [(False, True)] * c + [(False, False)] * d


@pytest.mark.parametrize("table", [(10, 5, 5, 10), (30, 12, 2, 36), (0, 0, 0, 20), (20, 0, 0, 0), (3, 9, 1, 7), (0, 40, 0, 0)])
def test_paired_difference_interval_properties(table):
    r = paired_difference(_pairs(*table))
    a, b, c, d = table
    assert r["n"] == sum(table) and r["a_only"] == b and r["b_only"] == c
    assert r["diff"] == pytest.approx((b - c) / sum(table))
    lo, hi = r["ci"]
    assert -1 <= lo <= r["diff"] <= hi <= 1
    swapped = paired_difference(_pairs(a, c, b, d))  # A and B exchanged: the interval mirrors
    assert swapped["ci"] == pytest.approx([-hi, -lo])
    assert swapped["p_mcnemar"] == pytest.approx(r["p_mcnemar"])
    if b == c:
        assert lo <= 0 <= hi and r["p_mcnemar"] == 1.0


def test_paired_difference_resolves_what_unpaired_intervals_cannot():
    # 60 matched episodes, 45% vs 30%: the two Wilson intervals overlap ...
    r = paired_difference(_pairs(18, 9, 0, 33))
    a_lo, a_hi = wilson_interval(27, 60)
    b_lo, b_hi = wilson_interval(18, 60)
    assert a_lo < b_hi
    # ... but every discordant pair favours A, so the paired interval excludes 0
    assert r["ci"][0] > 0
    assert r["p_mcnemar"] == pytest.approx(2 * 0.5**9)


def test_paired_difference_empty():
    assert paired_difference([])["diff"] is None
