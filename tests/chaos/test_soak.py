"""Short variant of the soak in bench/chaos/soak.py (the long one writes RELIABILITY.md)."""

import pytest

from _load import load

soak = load("soak")


@pytest.mark.slow
def test_eight_robots_at_capacity_no_errors_exact_counters_flat_rss(tmp_path):
    # a 30 s call timeout: an error here is a rejection or a lost request, not a slow machine
    res = soak.run_soak(tmp_path, robots=8, seconds=12.0, seed=1, call_timeout=30.0)
    print(soak.report_section(res, "test"))
    assert res.calls > 100  # work was done (a count, not a rate: the rate is the drill's, RELIABILITY.md)
    assert res.errors == 0, res.error_samples
    assert res.mismatches == [], res.mismatches  # memd's counters are exactly what clients saw
    assert res.client["inserted"] > 0 and res.client["feedback"] > 0
    assert res.rss_flat(), res.rss_mb
