"""Shared helpers for the benchmark scripts: percentiles, JSON results, a loopback memd."""

from __future__ import annotations

import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results"


def pct(xs, q) -> float:
    return float(np.percentile(np.asarray(xs, dtype=np.float64), q))


def summary_us(xs) -> dict:
    xs = np.asarray(xs) * 1e6
    return {"p50_us": pct(xs, 50), "p90_us": pct(xs, 90), "p99_us": pct(xs, 99), "n": int(xs.size)}


def save(name: str, payload: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    payload = {
        "benchmark": name,
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"python": platform.python_version(), "cpus": __import__("os").cpu_count(), "platform": platform.platform()},
        **payload,
    }
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2) + "\n")
    return path


def verdict(value: float, target: float, lower_is_better: bool = True) -> str:
    ok = value <= target if lower_is_better else value >= target
    return "meets" if ok else "MISSES"


def faiss_ivf(keys, nlist: int, rng, train_per_list: int = 32):
    """faiss-cpu IndexIVFFlat over the unit-normalised ``keys`` (M, d), inner product, 1 OpenMP
    thread, trained on a sample of ``train_per_list * nlist`` keys: the comparison the index
    benchmarks make.  Returns ``(index, build seconds)``; raises ImportError without faiss
    (an optional benchmark dependency, never a runtime one)."""
    import time

    import faiss
    import numpy as np

    faiss.omp_set_num_threads(1)
    m, d = keys.shape
    unit = keys / np.linalg.norm(keys, axis=1, keepdims=True)  # (M, d)
    fi = faiss.IndexIVFFlat(faiss.IndexFlatIP(d), d, nlist, faiss.METRIC_INNER_PRODUCT)
    t = time.perf_counter()
    fi.train(unit[rng.choice(m, min(m, train_per_list * nlist), replace=False)])
    fi.add(unit)
    return fi, time.perf_counter() - t


def hnsw_index(keys, threads: int = 1, m_links: int = 16, ef_construction: int = 100):
    """hnswlib HNSW over the unit-normalised ``keys`` (M, d), inner product, ``threads`` threads:
    the graph index the index benchmarks compare with.  Returns ``(index, build seconds)``;
    raises ImportError without hnswlib (an optional benchmark dependency, never a runtime one)."""
    import time

    import hnswlib
    import numpy as np

    m, d = keys.shape
    unit = keys / np.linalg.norm(keys, axis=1, keepdims=True)  # (M, d)
    h = hnswlib.Index(space="ip", dim=d)
    t = time.perf_counter()
    h.init_index(max_elements=m, ef_construction=ef_construction, M=m_links, random_seed=0)
    h.set_num_threads(threads)
    h.add_items(unit, np.arange(m))
    h.set_num_threads(1)
    return h, time.perf_counter() - t


def p50_interleaved(fns, qs, n: int) -> list[float]:
    """Single-query p50 in us of each of ``fns`` (callables taking one query (1, d)) over the same
    ``n`` queries from the rows of ``qs``, run query by query in turn (the order reversed every
    other query), so that load drift and cache state hit all of them alike."""
    ts = [[] for _ in fns]
    order = list(range(len(fns)))
    for i in range(n):
        q = qs[i % len(qs)][None]
        for j in (order if i % 2 == 0 else order[::-1]):
            t = time.perf_counter()
            fns[j](q)
            ts[j].append(time.perf_counter() - t)
    return [float(np.median(t) * 1e6) for t in ts]


def recall_at(ref_ids, got_ids) -> float:
    """Mean overlap of the rows of got_ids with ref_ids (Q, k), over k."""
    k = ref_ids.shape[1]
    return float(np.mean([len(set(a) & set(b)) / k for a, b in zip(ref_ids.tolist(), got_ids.tolist())]))


def at_recall(points: list[dict], target: float, key: str) -> dict | None:
    """Latency ``key`` of a curve (points by cost ascending, each with recall_at_8) at recall
    ``target``: linear in recall between the last point below and the first at or above it
    (that point's own latency as ``next``); None if no point reaches it.  ``bound``: the first
    point already reaches it, so the latency there is an upper bound."""
    for i, p in enumerate(points):
        if p["recall_at_8"] >= target:
            if i == 0 or p["recall_at_8"] <= points[i - 1]["recall_at_8"]:
                interp = p[key]
            else:
                a = points[i - 1]
                w = (target - a["recall_at_8"]) / (p["recall_at_8"] - a["recall_at_8"])
                interp = a[key] + w * (p[key] - a[key])
            return {"interp_us": float(interp), "next_us": float(p[key]), "next_param": p.get("nprobe", p.get("ef")),
                    "next_recall": p["recall_at_8"], "bound": i == 0}
    return None
