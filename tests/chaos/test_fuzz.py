"""Short variant of the wire fuzzer in bench/chaos/fuzz.py (the long one writes RELIABILITY.md)."""

import pytest

pytest.importorskip("hypothesis")

from _load import load  # noqa: E402

fuzz = load("fuzz")


@pytest.mark.slow
@pytest.mark.timeout(1800)  # 2500 messages: 302 s on one core beside a CPU hog (the 300 s default ended it)
def test_hostile_wire_messages_get_structured_answers_and_change_nothing_else(tmp_path):
    # a hang is no reply in 30 s (the drill: 5 s): under any load a served message is answered well within
    res = fuzz.run_fuzz(tmp_path, messages=2500, seed=3, check_every=250, timeout=30.0)
    print(res)
    assert res.sent >= 2000
    assert res.ok > 100 and sum(res.errors.values()) > 1000  # both kinds of answer were exercised
    assert res.internal == 0 and res.unstructured == 0 and res.wrong_shape == 0, res.failures
    assert res.hangs == 0 and res.alive, res.failures
    assert res.model_mismatches == 0, res.failures  # the bank changed only by accepted requests
    assert res.hwm_mb <= fuzz.RSS_BOUND_MB
