"""Task vocabulary, instructions, the paper's splits and the seed ranges."""

import pytest

from skillmemo.sim_bridge.tasks import (
    ALL_PAIRS,
    OBJECTS,
    RECEPTACLES,
    SEED_RANGES,
    SINGLE_TASKS,
    SPLITS,
    TOKEN_VOCAB_SIZES,
    Task,
    check_seeds,
    parse_task,
    resolve_tasks,
    seeds_for,
)


def test_vocabularies():
    assert OBJECTS == ("strawberry", "lemon", "corn", "butter", "chip_bucket")
    assert RECEPTACLES == ("bowl", "plate", "pot", "table")
    assert TOKEN_VOCAB_SIZES == (5, 4)
    assert len(ALL_PAIRS) == 20


def test_text_tokens_and_parsing_round_trip():
    for t in ALL_PAIRS:
        assert parse_task(t.text) == t == parse_task(t.short) == Task.from_tokens(t.tokens)
    assert Task("chip_bucket", "table").text == "put chip bucket on table"
    assert Task("corn", "pot").text == "put corn in pot"
    assert parse_task("Put the lemon onto the plate") == Task("lemon", "plate")
    with pytest.raises(ValueError, match="sink"):
        parse_task("put lemon in sink")
    with pytest.raises(ValueError):
        Task.from_tokens([5, 0])


def test_paper_splits():
    s = {t.short for t in SINGLE_TASKS}
    assert s == {"strawberry->bowl", "lemon->plate", "corn->pot", "butter->pot", "chip_bucket->table"}
    c1, c2 = SPLITS["comp1"], SPLITS["comp2"]
    assert [t.short for t in c1.train] == ["strawberry->bowl", "lemon->plate"]
    assert [t.short for t in c1.test_unseen] == ["strawberry->plate", "lemon->bowl"]
    assert [t.short for t in c2.train] == ["strawberry->bowl", "lemon->plate", "butter->pot"]
    assert [t.short for t in c2.test_unseen] == ["strawberry->pot", "lemon->pot", "butter->bowl", "butter->plate"]
    for sp in (c1, c2):
        assert not set(sp.train) & set(sp.test_unseen)
        assert sp.eval_tasks == sp.test_seen + sp.test_unseen
    assert resolve_tasks("comp2:train") == c2.train
    assert resolve_tasks("comp1") == c1.eval_tasks
    assert resolve_tasks("lemon->bowl, corn->table") == (Task("lemon", "bowl"), Task("corn", "table"))


def test_seed_ranges_disjoint_and_checked():
    rs = list(SEED_RANGES.values())
    for i in range(len(rs)):
        for j in range(i + 1, len(rs)):
            assert not set(range(rs[i].start, rs[i].stop, 997)) & set(rs[j])
            assert rs[i].stop <= rs[j].start or rs[j].stop <= rs[i].start
    assert seeds_for("test", 3) == [2_000_000, 2_000_001, 2_000_002]
    check_seeds("train", [0, 999_999])
    with pytest.raises(ValueError, match="outside the test range"):
        check_seeds("test", [5])
