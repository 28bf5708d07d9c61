"""Short variant of bench/chaos/policy_loop.py: a policy's control loop, memd frozen and killed."""

import pytest

pytest.importorskip("torch")

from _load import load  # noqa: E402

policy_loop = load("policy_loop")


@pytest.mark.slow
@pytest.mark.timeout(1200)  # a deadline for a loaded machine, not a speed bound
def test_control_loop_keeps_its_deadline_and_reconnects_on_its_own(tmp_path):
    res = policy_loop.run_policy_loop(tmp_path, cycles=1, down_s=1.0, seed=0)
    print(policy_loop.report_section(res, "test"))
    # counts, not rates: chunks run for fixed times, so a loaded machine runs fewer (33 on one core
    # beside a CPU hog); at least 1 + 2 x (1 down + 1 recovering + 10 after) always run
    assert res.chunks >= 25
    assert res.statuses.get("ok", 0) >= 1 and res.statuses.get("late", 0) >= 1  # both outcomes happened
    # no chunk waited for its call, frozen or killed.  The bar (deadline + 5 ms, res.over_bar) is
    # the drill's (bench/chaos/policy_loop.py, RELIABILITY.md), not the test's: on a loaded machine
    # the OS alone wakes a thread late by any amount.  What the test tells apart: a chunk that stops
    # at its 20 ms deadline from one that waits for the robot client's 1 s call timeout (the bug).
    assert res.max_wait_ms < 1000 * 0.6, (res.max_wait_ms, res.p99_wait_ms, res.over_bar)
    assert res.fused_while_down == 0
    assert res.recovered == res.restarts == 2, res.recover_s  # the same client, on its own
