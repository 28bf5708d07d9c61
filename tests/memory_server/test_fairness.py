"""Bounded work per request: large retrievals neither starve small ones nor take unbounded memory.

A 32 KB retrieval (1024 queries, top_n 256) on a 20,000-entry bank used to add ~309 MB to memd's
RSS (four at once 1.58 GB: the full similarity matrix, a negated copy, int64 partition indices,
64 queued requests merged into one batch), and a small retrieval waited 334-567 ms behind one.
Now large requests have their own lane (one at a time), the search runs in chunks with the
bank's lock released in between, and the reply is encoded one result at a time.
"""

import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from skillmemo.memory_server.local import LocalMemory
from skillmemo.protocol import limits
from skillmemo.protocol.schema import BankSchema, Provenance

D, N, L, M = 8, 5, 8, 20_000

_LARGE_CLIENT = textwrap.dedent("""
    import sys, numpy as np
    from pathlib import Path
    from skillmemo.protocol.client import MemoryClient
    c = MemoryClient(sys.argv[1], mode="peer", timeout=60)
    q = np.random.default_rng(int(sys.argv[3])).normal(size=(1024, 8)).astype(np.float32)  # (1024, d): 32 KB
    n = 0
    while not Path(sys.argv[2]).exists():
        c.retrieve("b", q, 256, "fs", delta=-1.0, timeout=60)  # every result reliable: values included
        n += 1
    print(n)
""")


def _vm(pid: int, field: str) -> float:
    """VmRSS / VmHWM of a process, MB."""
    for line in open(f"/proc/{pid}/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise KeyError(field)


def _small_latencies(c, rng, n=150):
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        [r] = c.retrieve("b", rng.normal(size=D), 4, "fs", timeout=5)
        out.append(time.perf_counter() - t0)
        assert len(r.ids) == 4
        time.sleep(0.002)
    return np.asarray(out)


@pytest.mark.slow
def test_small_retrievals_stay_fast_and_memory_bounded_while_large_ones_run(memd, tmp_path):
    c = memd.client(timeout=60)
    c.create_bank(BankSchema("b", D, N, L, "fs", capacity=M))
    rng = np.random.default_rng(0)
    for _ in range(0, M, 5000):
        c.insert("b", rng.normal(size=(5000, D)), rng.dirichlet(np.ones(N), size=(5000, L)), Provenance("r"), "fs")
    alone = _small_latencies(c, rng)
    base_rss = _vm(memd.proc.pid, "VmRSS")
    stop = tmp_path / "stop"
    script = tmp_path / "large_client.py"
    script.write_text(_LARGE_CLIENT)
    large = [subprocess.Popen([sys.executable, str(script), memd.endpoint, str(stop), str(i)], stdout=subprocess.PIPE)
             for i in range(4)]
    try:
        time.sleep(2.0)  # all four large clients are sending
        during = _small_latencies(c, rng)
    finally:
        stop.touch()
        done = sum(int(p.communicate(timeout=120)[0] or 0) for p in large)
    hwm = _vm(memd.proc.pid, "VmHWM")
    reply_mb = 1024 * 256 * L * N * 4 / 2**20  # the values of one large answer, (1024, 256, L, N) float32
    print(f"small retrieval alone p50 {np.median(alone) * 1e3:.2f} ms p95 {np.percentile(alone, 95) * 1e3:.2f} ms; "
          f"with 4 large clients p50 {np.median(during) * 1e3:.2f} ms p95 {np.percentile(during, 95) * 1e3:.2f} ms "
          f"max {during.max() * 1e3:.1f} ms; {done} large answered; memd RSS {base_rss:.0f} MB -> peak {hwm:.0f} MB "
          f"(+{hwm - base_rss:.0f} MB, one large reply {reply_mb:.0f} MB)")
    assert done >= 2 and c.server_stats()["server"]["large"] >= done
    # Generous bounds (2 shared cores: four large clients decoding 40 MB replies compete with
    # memd for the CPU); before, the median small retrieval waited 334-567 ms.
    assert np.median(during) <= max(5 * np.median(alone), 0.010)
    assert np.percentile(during, 95) <= 0.100
    # The documented bound: a large request is served one at a time, and its transient memory is
    # a few times its reply (results, their encoding, Zenoh's copy): at most 8x here.  Before:
    # +1.58 GB for four at once.
    assert hwm - base_rss <= 8 * reply_mb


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
        assert whole[i].ids.tolist() == one.ids.tolist()
        np.testing.assert_allclose(whole[i].similarities, one.similarities, atol=1e-6)
    assert mem.stats("b")["retrievals"] == 303
