"""Large banks (issue: IVF index and cheap pruning), each figure against a baseline of the same run.

    python bench/bench_index.py               # M = 1e3, 1e4, 1e5, 1e6 and start-up with 1e6; ~8 min
    python bench/bench_index.py --quick       # M up to 1e5, start-up with 1e5
    python bench/bench_index.py --max-m 100000 --startup-m 200000

d = 256, N = 5, L = 16, top-8, 1 BLAS thread (threadpoolctl), synthetic clustered keys
(M / 100 Gaussian centres, noise 0.5 per dimension; queries are keys plus the same noise).
Per M, in-process, through ``Bank.retrieve`` with the lock held, single-query p50:

* ``legacy``: ``Bank.retrieve`` as it was before this change (one product, ``argpartition`` of
  the negated block, a Python loop per query with nonzero/lexsort/mean and the usage updates):
  the baseline;
* ``exact``: the bank with ``index="exact"``; ``ivf``: with ``index="ivf"`` (recall@8 of its
  ids against exact's);
* ``faiss``: faiss-cpu IndexIVFFlat with the same nlist / nprobe, search call only, when
  ``import faiss`` works (never a dependency);
* insert into a full bank (capacity M): validate + plan_insert, p50 / p99 / max, ivf bank;
* the crossover: exact vs ivf p50 at the M above (``auto`` switches at ``IVF_MIN_ENTRIES``).

Start-up: a data directory with ``--startup-m`` stored entries (written through LocalMemory,
whose close saves the IVF index), then a fresh process opens it (``LocalMemory(dir)``: SQLite
load and the saved index restored) and reports the time, its RSS and peak RSS against the raw
key + value bytes; twice, then twice more without the saved index (the rebuild path: the
index trained and laid out anew), side by side.  Writes bench/results/index.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from _common import save, verdict

from skillmemo.memory_server.bank import IVF_MIN_ENTRIES, Bank
from skillmemo.protocol.schema import BankSchema, Provenance

D, N, L, TOP = 256, 5, 16, 8
NOISE = 0.5


def clustered(rng: np.random.Generator, m: int, centres: np.ndarray) -> np.ndarray:
    """m keys (m, d) float32 around random rows of ``centres`` (C, d)."""
    out = np.empty((m, centres.shape[1]), np.float32)
    for a in range(0, m, 100_000):
        b = min(m, a + 100_000)
        out[a:b] = centres[rng.integers(0, len(centres), b - a)]
        out[a:b] += NOISE * rng.standard_normal((b - a, centres.shape[1]), dtype=np.float32)
    return out


def gates(rng: np.random.Generator, m: int) -> np.ndarray:
    g = rng.random((m, L, N), dtype=np.float32) + 0.05  # (m, L, N)
    return g / g.sum(axis=2, keepdims=True)


class Legacy:
    """Bank.retrieve as it was before the index (the baseline): normalised keys kept apart,
    one product, ``argpartition`` of the negated block, then a Python loop per query with
    nonzero / lexsort / mean and the usage updates."""

    def __init__(self, keys: np.ndarray, vals: np.ndarray):
        n = len(keys)
        self.unit = keys / np.linalg.norm(keys, axis=1, keepdims=True)  # (n, d)
        self.ids, self.values = np.arange(1, n + 1), vals
        self.uses, self.failures = np.zeros(n, np.int64), np.zeros(n, np.int64)
        self.last_used, self.dirty = np.zeros(n), set()

    def retrieve(self, q_unit: np.ndarray, top_n: int, delta: float, now: float):
        n = self.unit.shape[0]
        sims = q_unit @ self.unit.T  # (Q, n)
        k = min(top_n, n)
        ids_all = self.ids
        part = np.argpartition(-sims, k - 1, axis=1)[:, :k]  # (Q, k) unordered
        out = []
        for qi in range(sims.shape[0]):
            row = sims[qi]
            thr = row[part[qi]].min()
            cand = np.nonzero(row >= thr)[0]
            order = cand[np.lexsort((ids_all[cand], -row[cand]))[:k]]
            s = row[order].astype(np.float32)
            mean = float(s.mean())
            if mean >= delta:
                self.uses[order] += 1
                self.last_used[order] = now
                vals = self.values[order].copy()  # (k, L, N)
            else:
                self.failures[order] += 1
                vals = None
            self.dirty.update(ids_all[order].tolist())
            out.append((ids_all[order].copy(), s, mean, vals))
        return out


def p50_us(fn, qs, n):
    ts = []
    for i in range(n):
        q = qs[i % len(qs)][None]
        t = time.perf_counter()
        fn(q)
        ts.append(time.perf_counter() - t)
    return float(np.median(ts) * 1e6), ts


def make_bank(kind: str, keys, vals, capacity: int) -> Bank:
    m = len(keys)
    b = Bank(BankSchema(f"b-{kind}", D, N, L, "fs", capacity=capacity, delta=0.0, index=kind))
    b.load_arrays(np.arange(1, m + 1), keys, vals, np.full(m, time.time()), np.zeros(m), np.zeros(m, np.int64),
                  np.zeros(m, np.int64), np.zeros(m, np.int64), np.zeros(m, np.int64),
                  np.full(m, "r", object), np.full(m, "t", object), np.full(m, "e", object))
    return b


def one_size(m: int, n_q: int, rng) -> dict:
    centres = rng.standard_normal((max(16, m // 100), D), dtype=np.float32)
    keys = clustered(rng, m, centres)
    vals = gates(rng, m)
    qs = clustered(rng, 256, keys[rng.integers(0, m, 256)] / 1.0)
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)  # (256, d) unit queries
    out: dict = {"M": m}
    now = time.time()
    t = time.perf_counter()
    ivf = make_bank("ivf", keys, vals, m)
    out["ivf_build_s"] = time.perf_counter() - t
    out["ivf_info"] = ivf.index.info()
    ex = make_bank("exact", keys, vals, m)
    if m <= 100_000:
        leg = Legacy(keys, vals)
        out["legacy_p50_us"], _ = p50_us(lambda q: leg.retrieve(q, TOP, 0.0, now), qs, n_q)
        del leg
    n_ex = n_q if m < 1_000_000 else max(30, n_q // 10)
    out["exact_p50_us"], _ = p50_us(lambda q: ex.retrieve(q, TOP, 0.0, now), qs, n_ex)
    out["ivf_p50_us"], _ = p50_us(lambda q: ivf.retrieve(q, TOP, 0.0, now), qs, n_q)
    ref = ex.index.search(qs, TOP, ex._ids[: ex.n])[0]
    got = ivf.index.search(qs, TOP, ivf._ids[: ivf.n])[0]
    ref_ids, got_ids = ex._ids[ref], ivf._ids[got]  # (256, 8) entry ids
    out["recall_at_8"] = float(np.mean([len(set(a) & set(b)) / TOP for a, b in zip(ref_ids.tolist(), got_ids.tolist())]))
    del ex
    try:
        import faiss  # optional, never a dependency
    except ImportError:
        out["faiss"] = None
    else:
        faiss.omp_set_num_threads(1)
        unit = keys / np.linalg.norm(keys, axis=1, keepdims=True)
        nl = ivf.index.nlist
        qz = faiss.IndexFlatIP(D)
        fi = faiss.IndexIVFFlat(qz, D, nl, faiss.METRIC_INNER_PRODUCT)
        t = time.perf_counter()
        fi.train(unit[rng.choice(m, min(m, 32 * nl), replace=False)])
        fi.add(unit)
        fb = time.perf_counter() - t
        fi.nprobe = ivf.index.nprobe
        fp50, _ = p50_us(lambda q: fi.search(q, TOP), qs, n_q)
        fids = fi.search(qs, TOP)[1] + 1
        frec = float(np.mean([len(set(a) & set(b)) / TOP for a, b in zip(ref_ids.tolist(), fids.tolist())]))
        out["faiss"] = {"p50_us": fp50, "recall_at_8": frec, "build_s": fb}
        del unit, fi
    # insert into the full ivf bank (capacity m): validate + plan_insert, single entries
    ins_keys = clustered(rng, 400, centres)
    ins_vals = gates(rng, 400)
    p = Provenance("bench")
    ts = []
    for i in range(400):
        t = time.perf_counter()
        k, v, provs = ivf.validate_insert(ins_keys[i], ins_vals[i], p, "fs")
        with ivf.lock:
            ivf.plan_insert(k, v, provs, time.time())
        ts.append(time.perf_counter() - t)
    ts = np.asarray(ts[20:]) * 1e6
    out["insert_full_us"] = {"p50": float(np.median(ts)), "p99": float(np.percentile(ts, 99)), "max": float(ts.max())}
    ivf.wait_index()
    return out


def crossover(rng, n_q: int) -> list[dict]:
    """exact vs ivf p50 (and recall@8) between 1e3 and 2e4: where ``auto`` should switch."""
    out = []
    for m in (2_000, 3_000, 5_000, 7_000, 20_000):
        centres = rng.standard_normal((max(16, m // 100), D), dtype=np.float32)
        keys, vals = clustered(rng, m, centres), gates(rng, m)
        qs = clustered(rng, 256, keys[rng.integers(0, m, 256)])
        qs /= np.linalg.norm(qs, axis=1, keepdims=True)  # (256, d)
        ex, iv = make_bank("exact", keys, vals, m), make_bank("ivf", keys, vals, m)
        e, _ = p50_us(lambda q: ex.retrieve(q, TOP, 0.0, 1.0), qs, n_q)
        i, _ = p50_us(lambda q: iv.retrieve(q, TOP, 0.0, 1.0), qs, n_q)
        a, b = ex.index.search(qs, TOP, ex._ids[:m])[0], iv.index.search(qs, TOP, iv._ids[:m])[0]
        rec = float(np.mean([len(set(x) & set(y)) / TOP for x, y in zip(a.tolist(), b.tolist())]))
        out.append({"M": m, "exact_p50_us": e, "ivf_p50_us": i, "recall_at_8": rec})
    return out


STARTUP = textwrap.dedent(
    """
    import json, sys, time
    t0 = time.perf_counter()
    import psutil
    from skillmemo.memory_server.local import LocalMemory
    from threadpoolctl import threadpool_limits
    t1 = time.perf_counter()
    with threadpool_limits(1):
        mem = LocalMemory(sys.argv[1])
    t2 = time.perf_counter()
    st = mem.stats("big")
    out = {"import_s": t1 - t0, "open_s": t2 - t1, "entries": st["entries"], "index": st["index"],
           "rss": psutil.Process().memory_info().rss,
           # VmHWM: this process's own peak (ru_maxrss keeps the parent's across exec)
           "peak_rss": int(next(l for l in open("/proc/self/status") if l.startswith("VmHWM")).split()[1]) * 1024,
           "load": open("/proc/loadavg").read().split()[0]}
    t3 = time.perf_counter()
    mem.close()  # saves the index if it is not current (after a rebuild at open)
    out["close_s"] = time.perf_counter() - t3
    print(json.dumps(out))
    """
)


def _open(d: Path) -> dict:
    return json.loads(subprocess.run([sys.executable, "-c", STARTUP, str(d)], capture_output=True, text=True,
                                     check=True).stdout)


def startup(m: int, tmp: Path, rng) -> dict:
    from skillmemo.memory_server.local import LocalMemory

    d = tmp / "big"
    centres = rng.standard_normal((max(16, m // 100), D), dtype=np.float32)
    t = time.perf_counter()
    with threadpool_limits(1), LocalMemory(d) as mem:
        mem.create_bank(BankSchema("big", D, N, L, "fs", capacity=m))
        for a in range(0, m, 50_000):
            b = min(m, a + 50_000)
            mem.insert("big", clustered(rng, b - a, centres), gates(rng, b - a), Provenance("bench"), "fs")
        bk = mem.bank("big")
        bk.wait_index()
        with bk.lock:  # the last growth retrain was at 1/4 of m: train on all m, as the rebuild path below does
            bk.rebuild_index(background=False)
    fill = time.perf_counter() - t  # the close above saved the index (<data>/index/big.npz)
    saved = d / "index" / "big.npz"
    index_file_bytes = saved.stat().st_size
    loaded = [_open(d) for _ in range(2)]  # the saved index restored
    rebuilt = []
    for _ in range(2):  # the rebuild path: no saved index (each open saves one at close, removed again)
        saved.unlink()
        rebuilt.append(_open(d))
    best = min(loaded, key=lambda r: r["open_s"])
    best_rb = min(rebuilt, key=lambda r: r["open_s"])
    raw = m * (D + L * N) * 4
    return {"M": m, "fill_s": fill, **best, "raw_key_value_bytes": raw, "rss_ratio": best["rss"] / raw,
            "peak_rss_ratio": best["peak_rss"] / raw, "index_file_bytes": index_file_bytes,
            "loaded_runs": loaded, "rebuilt_runs": rebuilt,
            "rebuilt": {**best_rb, "rss_ratio": best_rb["rss"] / raw, "peak_rss_ratio": best_rb["peak_rss"] / raw}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--max-m", type=int, default=None, help="largest bank size (default 1e6, 1e5 with --quick)")
    ap.add_argument("--startup-m", type=int, default=None, help="stored entries for the start-up figure (0 = skip)")
    ap.add_argument("--out", default="index", help="results name: bench/results/<out>.json")
    args = ap.parse_args(argv)
    max_m = args.max_m or (100_000 if args.quick else 1_000_000)
    st_m = args.startup_m if args.startup_m is not None else (100_000 if args.quick else 1_000_000)
    n_q = 100 if args.quick else 300
    rng = np.random.default_rng(0)
    res: dict = {"d": D, "N": N, "L": L, "top_n": TOP, "blas_threads": 1, "ivf_min_entries": IVF_MIN_ENTRIES, "sizes": []}
    lines = []
    with threadpool_limits(1):
        for m in (1_000, 10_000, 100_000, 1_000_000):
            if m > max_m:
                continue
            r = one_size(m, n_q, rng)
            res["sizes"].append(r)
            leg = r.get("legacy_p50_us")
            f = r["faiss"]
            lines.append(
                f"M={m:>8}: exact p50 {r['exact_p50_us']:8.0f} us"
                + (f" ({r['exact_p50_us'] / leg:.2f}x legacy {leg:.0f} us)" if leg else "")
                + f"  ivf p50 {r['ivf_p50_us']:6.0f} us ({r['ivf_p50_us'] / r['exact_p50_us']:.3f}x exact)"
                f"  recall@8 {r['recall_at_8']:.3f}  nlist {r['ivf_info']['nlist']}  build {r['ivf_build_s']:.1f} s"
                + (f"  faiss p50 {f['p50_us']:.0f} us recall {f['recall_at_8']:.3f}" if f else "  faiss: not installed")
            )
            ins = r["insert_full_us"]
            lines.append(f"            insert into the full bank p50 {ins['p50']:.0f} us  p99 {ins['p99']:.0f} us  max {ins['max']:.0f} us")
            print(lines[-2], "\n" + lines[-1], flush=True)
        res["crossover"] = crossover(rng, n_q)
    lines.append("crossover (auto switches at %d): " % IVF_MIN_ENTRIES + ", ".join(
        f"M={c['M']} exact {c['exact_p50_us']:.0f} / ivf {c['ivf_p50_us']:.0f} us ({c['ivf_p50_us'] / c['exact_p50_us']:.2f}x, "
        f"recall {c['recall_at_8']:.3f})" for c in res["crossover"]))
    print(lines[-1], flush=True)
    big = next((r for r in res["sizes"] if r["M"] == 1_000_000), None)
    if big:
        lines.append(f"target 1e6 ivf p50 <= 1000 us: {verdict(big['ivf_p50_us'], 1000)}; recall@8 >= 0.95: "
                     f"{verdict(big['recall_at_8'], 0.95, False)}; insert p50 <= 5000 us: {verdict(big['insert_full_us']['p50'], 5000)}")
    for r in res["sizes"]:
        if r["M"] <= 10_000 and r.get("legacy_p50_us"):
            best = min(r["exact_p50_us"], r["ivf_p50_us"]) if r["M"] >= IVF_MIN_ENTRIES else r["exact_p50_us"]
            lines.append(f"target M={r['M']} auto path no slower than legacy: {verdict(best, r['legacy_p50_us'])} "
                         f"({best:.0f} vs {r['legacy_p50_us']:.0f} us)")
    if st_m:
        tmp = Path(tempfile.mkdtemp(prefix="skillmemo-bench-index-"))
        s = startup(st_m, tmp, rng)
        res["startup"] = s
        rb = s["rebuilt"]

        def runs(key):
            return (", ".join(f"{r['open_s']:.1f}" for r in s[key]) + " s at load "
                    + ", ".join(r["load"] for r in s[key]))

        lines.append(
            f"start-up with {st_m} stored entries, saved index: open {s['open_s']:.1f} s (+{s['import_s']:.1f} s imports; "
            f"runs {runs('loaded_runs')}), index {s['index']['kind']} {s['index'].get('origin')} nlist "
            f"{s['index'].get('nlist')}, file {s['index_file_bytes'] / 2**20:.0f} MiB; RSS {s['rss'] / 2**30:.2f} GiB = "
            f"{s['rss_ratio']:.2f}x raw key+value ({s['raw_key_value_bytes'] / 2**30:.2f} GiB), peak {s['peak_rss_ratio']:.2f}x  "
            f"[open <= 20 s: {verdict(s['open_s'], 20)}; RSS <= 1.5x: {verdict(s['rss_ratio'], 1.5)}]")
        print(lines[-1], flush=True)
        lines.append(
            f"start-up with {st_m} stored entries, no saved index (rebuild): open {rb['open_s']:.1f} s (runs "
            f"{runs('rebuilt_runs')}), index {rb['index'].get('origin')}, close (saves it) {rb['close_s']:.1f} s; "
            f"RSS {rb['rss_ratio']:.2f}x, peak {rb['peak_rss_ratio']:.2f}x")
        print(lines[-1], flush=True)
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    res["report"] = lines
    print("\n".join(lines))
    print(f"wrote {save(args.out, res)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
