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
