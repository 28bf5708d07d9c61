"""Short variant of bench/chaos/import_replay.py (the long one writes RELIABILITY.md)."""

import pytest

from _load import load

import_replay = load("import_replay")


@pytest.mark.slow
def test_import_replayed_or_cut_short_stores_each_entry_once(tmp_path):
    res = import_replay.run(tmp_path, entries=2500, replays=2, cuts=2, seed=1)
    print(res)
    assert res.counts_after_replays == [2500, 2500] and res.count_into_original == 2500
    assert res.cut_by == ["cli", "memd"] and len(res.runs_to_finish) == 2
    assert res.banks_checked == 4 and res.missing == 0 and res.duplicates == 0
