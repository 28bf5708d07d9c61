"""Bounded work per request: large retrievals neither starve small ones nor take unbounded memory.

A 32 KB retrieval (1024 queries, top_n 256) on a 20,000-entry bank used to add ~309 MB to memd's
RSS (four at once 1.58 GB: the full similarity matrix, a negated copy, int64 partition indices,
64 queued requests merged into one batch), and a small retrieval waited 334-567 ms behind one.
Now large requests have their own lane (one at a time), the search runs in chunks with the
bank's lock released in between, and the reply is encoded one result at a time.
"""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from skillmemo.memory_server.local import LocalMemory
from skillmemo.protocol import limits
from skillmemo.protocol.schema import BankSchema, Provenance

from float_tol import assert_same_ranking, cosine_tol  # noqa: E402

_spec = importlib.util.spec_from_file_location("skillmemo_bench_fairness",
                                               Path(__file__).resolve().parents[2] / "bench" / "bench_fairness.py")
fairness = sys.modules[_spec.name] = importlib.util.module_from_spec(_spec)  # (dataclasses look their module up)
_spec.loader.exec_module(fairness)  # the drill: bench/bench_fairness.py (its speed targets are its own)


@pytest.mark.slow
@pytest.mark.timeout(1800)  # at load 30 one large round trip took 53 s
def test_small_retrievals_are_not_held_behind_large_ones_and_memory_is_bounded(memd, tmp_path):
    res = fairness.run_fairness(memd, tmp_path, large=4, small=150)
    print(res.line())
    # every large client answered at least the request it had in flight, in the large lane
    assert res.large_done >= 4 and res.server_large >= res.large_done
    # No speed bound here (bench/bench_fairness.py measures it against its targets).  What is
    # checked is that no small retrieval waited behind a large one: before the large lane, a small
    # one waited for the large one being served (its median 334-567 ms, longer than a large round
    # trip's half).  Both sides are measured in the same run, on the same loaded machine: the
    # small median must stay under a quarter of the large round trip's.
    assert np.median(res.during_s) < 0.25 * np.median(res.large_s), res.line()
    # The documented bound: a large request is served one at a time, and its transient memory is
    # a few times its reply (results, their encoding, Zenoh's copy): at most 8x here.  Before:
    # +1.58 GB for four at once.
    assert res.peak_rss_mb - res.base_rss_mb <= 8 * res.reply_mb, res.line()


def test_search_is_chunked_and_answers_as_one_piece():
    """A retrieval bigger than one search step is answered exactly as step by step."""
    mem = LocalMemory()
    # exact: an "auto" bank of 5000 entries would switch to IVF in the background mid-test (IVF_MIN_ENTRIES)
    mem.create_bank(BankSchema("b", 64, 2, 3, "fs", capacity=5000, index="exact"))
    rng = np.random.default_rng(1)
    mem.insert("b", rng.normal(size=(5000, 64)), rng.dirichlet(np.ones(2), size=(5000, 3)), Provenance(), "fs")
    q = rng.normal(size=(300, 64)).astype(np.float32)  # 300 x 5000 x 64 = 96 M multiply-adds: several steps
    assert 300 * 5000 * 64 > 4 * limits.SEARCH_CHUNK_WORK
    whole = mem.retrieve("b", q, 8, "fs", delta=-1.0)
    for i in (0, 57, 299):
        [one] = mem.retrieve("b", q[i], 8, "fs", delta=-1.0)
        # one query (a matrix-vector product) and a batch (matrix products, in steps) sum in other
        # orders: the same ranking up to float32 rounding of a d = 64 cosine
        assert_same_ranking(whole[i].ids, whole[i].similarities, one.ids, one.similarities, cosine_tol(64))
    assert mem.stats("b")["retrievals"] == 303
