"""Congruence: the same calls against the in-process bank and a real memd over Zenoh."""

import numpy as np
import pytest

from skillmemo.memory_server.local import LocalMemory
from skillmemo.protocol.errors import MemoryRejected
from skillmemo.protocol.schema import BankSchema, PruneCriteria, Provenance

D, N, L = 32, 5, 8


def _scenario(mem):
    """A fixed sequence of calls; returns everything observable, normalised for comparison."""
    rng = np.random.default_rng(42)
    out = []
    out.append(mem.create_bank(BankSchema("c", D, N, L, "fs", capacity=50, delta=0.3)).to_wire())
    out.append(mem.create_bank(BankSchema("c", D, N, L, "fs", capacity=50, delta=0.3), exist_ok=True).to_wire())
    out.append([s.to_wire() for s in mem.list_banks()])
    keys = rng.normal(size=(60, D)).astype(np.float32)
    vals = rng.dirichlet(np.ones(N), size=(60, L)).astype(np.float32)
    provs = [Provenance(f"robot{i % 3}", f"task{i % 2}", f"ep{i}", 1e9 + i) for i in range(40)]
    out.append(mem.insert("c", keys[:40], vals[:40], provs, "fs"))
    out.append(mem.insert("c", keys[40], vals[40], Provenance("robot9", "t", "e", 2e9), "fs"))
    qs = keys[:6] + 0.1 * rng.normal(size=(6, D)).astype(np.float32)
    for delta in (None, 0.95, -1.0):
        for r in mem.retrieve("c", qs, 4, "fs", delta=delta):
            out.append((r.ids.tolist(), np.round(r.similarities, 5).tolist(), round(r.mean_similarity, 5), r.reliable,
                        r.delta, None if r.values is None else r.values.tolist()))
    out.append(mem.retrieve("c", qs[0], 100, "fs")[0].ids.tolist())  # top_n > entries
    out.append(mem.feedback("c", [1, 2, 3, 999], True))
    out.append(mem.feedback("c", [4], False))
    out.append(mem.insert("c", keys[41:60], vals[41:60], Provenance("robot1", "t", "e", 3e9), "fs"))  # prunes
    rep = mem.prune("c", PruneCriteria(keep=30), dry_run=True)
    out.append((rep.dry_run, rep.ids, rep.reasons))
    rep = mem.prune("c", PruneCriteria(min_failure_ratio=0.5, min_lookups=1))
    out.append((rep.dry_run, rep.ids, rep.reasons))
    out.append(mem.delete("c", [5, 6, 7, 12345]))
    for e in mem.entries("c", offset=2, limit=7):
        w = e.to_wire()
        w["last_used"] = w["last_used"] > 0
        out.append(w)
    e = mem.entry("c", mem.entries("c", limit=1)[0].id)
    out.append((e.key.tolist(), e.value.tolist(), e.provenance.to_wire()))
    st = mem.stats("c")
    out.append({k: v for k, v in st.items() if k != "latency_us"})
    errors = []
    for call in (
        lambda: mem.insert("c", keys[:2, :5], vals[:2], Provenance(), "fs"),
        lambda: mem.insert("c", keys[:2], vals[:2], Provenance(), "other-fs"),
        lambda: mem.retrieve("c", np.full(D, np.nan), 4, "fs"),
        lambda: mem.retrieve("nope", qs[0], 4, "fs"),
        lambda: mem.retrieve("c", qs[0], 0, "fs"),
        lambda: mem.entry("c", 10**9),
        lambda: mem.create_bank(BankSchema("c", D + 1, N, L, "fs")),
        lambda: mem.prune("c", PruneCriteria()),
    ):
        with pytest.raises(MemoryRejected) as ei:
            call()
        errors.append((ei.value.code, ei.value.message))
    out.append(errors)
    out.append(mem.stats("c")["entries"])
    return out


def test_local_and_remote_agree(memd):
    local = _scenario(LocalMemory())
    remote = _scenario(memd.client())
    assert len(local) == len(remote)
    for i, (a, b) in enumerate(zip(local, remote)):
        assert a == b, f"step {i} differs:\nlocal  {a}\nremote {b}"
