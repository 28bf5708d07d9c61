"""Large banks (issue: IVF index and cheap pruning), each figure against a baseline of the same run.

    python bench/bench_index.py               # M = 1e3, 1e4, 1e5, 1e6 and start-up with 1e6; ~8 min
    python bench/bench_index.py --quick       # M up to 1e5, start-up with 1e5
    python bench/bench_index.py --max-m 100000 --startup-m 200000
    python bench/bench_index.py --pareto      # recall / latency curves vs faiss IVF and hnswlib at 1e5 and 1e6
    python bench/bench_index.py --pareto --sizes 1000000 --assign-top 0 --nprobes 1,2,4,8,16
    python bench/bench_index.py --grow 300000  # a bank grown by inserts of 5,000 against bulk-built ones
    python bench/bench_index.py --pareto --sizes 100000,1000000 --nprobes 1,2,4,8,16 --assign-top 0 \
        --hnsw-max 1000000 --hnsw-threads 2 --efs 16,32,64,128 --rss --faiss-alt   # the issue-20 table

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

``--pareto`` (only this, no other figure): per M in ``--sizes``, the recall / latency curve of
our IVF and faiss IndexIVFFlat (same nlist, trained on a sample of the same size from the same
keys, 1 OpenMP thread; ``--faiss-alt`` adds faiss at 2 sqrt(M) lists) over ``--nprobes``, ours
built once per ``--assign-top`` value (``index.ASSIGN_TOP``: 0 = exact assignment, T = under the
T best top centroids only), measured alternately per nprobe: single-query p50 of
``Bank.retrieve`` (server compute) and of ``IVFIndex.search`` alone (the like of faiss's search
call), and recall@8 against exact, the three query by query in turn; and hnswlib (M 16,
ef_construction 100, built on ``--hnsw-threads``, searched on 1) over ``--efs`` up to
``--hnsw-max`` entries; with ``--rss``, the RSS of a fresh process holding a bulk-built bank of
each size against the raw key + value bytes.  Then the latency of each at recall@8 0.95 and 0.99
(linear in recall between the two measured points around the target; ``next`` is the measured
point at or above it) and the ratio ours / faiss against the goals (0.8x at 0.95, 1.0x at 0.99;
a build at most 0.5x faiss's).  Writes
bench/results/index-pareto.json and, when matplotlib imports, index-pareto.png.

``--grow M`` (only this): a bank grown by inserts of ``--batch`` entries (``auto`` index,
validate + plan_insert with the lock held) traced along the growth and, side by side (query by
query in turn), against banks bulk-built beforehand from the same keys at M/4, M/2, 3M/4 and M,
and once no rebuild is left in flight; every insert's time, those that swapped a build in apart.
Writes bench/results/index-grow.json.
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

from _common import at_recall, faiss_ivf, hnsw_index, p50_interleaved, recall_at, save, verdict

from skillmemo.memory_server.bank import IVF_MIN_ENTRIES, Bank
from skillmemo.memory_server.index import ExactIndex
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
        fi, fb = faiss_ivf(keys, ivf.index.nlist, rng)  # optional, never a dependency
    except ImportError:
        out["faiss"] = None
    else:
        fi.nprobe = ivf.index.nprobe
        fp50, _ = p50_us(lambda q: fi.search(q, TOP), qs, n_q)
        fids = fi.search(qs, TOP)[1] + 1
        frec = float(np.mean([len(set(a) & set(b)) / TOP for a, b in zip(ref_ids.tolist(), fids.tolist())]))
        out["faiss"] = {"p50_us": fp50, "recall_at_8": frec, "build_s": fb}
        del fi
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


def pareto(m: int, n_q: int, nprobes: list[int], assign_tops: list[int], efs: list[int], hnsw_max: int, rng,
           faiss_alt: bool = False, rss: bool = False, hnsw_threads: int = 1, hnsw_cache=None) -> dict:
    """Our IVF (built once per ``index.ASSIGN_TOP`` in ``assign_tops``; 0 = exact assignment),
    faiss IndexIVFFlat over ``nprobes`` (ours and faiss alternately per nprobe) and hnswlib over
    ``efs`` (when m <= hnsw_max) on one bank of m synthetic clustered keys."""
    import faiss  # optional, never a dependency: --pareto needs it

    from skillmemo.memory_server import index as index_mod

    faiss.omp_set_num_threads(1)
    centres = rng.standard_normal((max(16, m // 100), D), dtype=np.float32)
    t = time.perf_counter()
    keys = clustered(rng, m, centres)
    vals = gates(rng, m)
    qs = clustered(rng, 256, keys[rng.integers(0, m, 256)])
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)  # (256, d) unit queries
    out: dict = {"M": m, "n_queries": n_q, "nprobes": nprobes, "keys_s": time.perf_counter() - t,
                 "load_start": open("/proc/loadavg").read().split()[:3]}
    out["rss"] = rss_child(m) if rss else None
    ex = make_bank("exact", keys, vals, m)
    ref_ids = ex._ids[ex.index.search(qs, TOP, ex._ids[:m])[0]]  # (256, 8) exact entry ids
    del ex
    nl = index_mod.nlist_for(m)  # what our build asks for (the two-level split can round it by a few)
    fi, out["faiss_build_s"] = faiss_ivf(keys, nl, rng, index_mod.TRAIN_PER_LIST)  # our sample size
    out["faiss_version"], out["faiss_nlist"] = faiss.__version__, nl
    out["hnsw"] = None
    if m <= hnsw_max:
        try:
            hi, hb = hnsw_index(keys, threads=hnsw_threads, cache_dir=hnsw_cache)
        except ImportError:
            print("  hnswlib not installed: no HNSW curve", flush=True)
        else:
            pts = []
            for ef in efs:
                hi.set_ef(max(ef, TOP))
                us, _ = p50_us(lambda q: hi.knn_query(q, TOP), qs, n_q)
                pts.append({"ef": ef, "search_p50_us": us, "recall_at_8": recall_at(ref_ids, hi.knn_query(qs, TOP)[0] + 1)})
                print(f"  hnswlib ef {ef:>4}: {us:7.0f} us  recall {pts[-1]['recall_at_8']:.3f}", flush=True)
            out["hnsw"] = {"build_s": hb, "build_threads": hnsw_threads, "M": 16, "ef_construction": 100, "points": pts,
                           "version": "hnswlib"}
            del hi
    default_top = index_mod.ASSIGN_TOP
    out["default_assign_top"], out["runs"] = default_top, []
    try:
        for top in assign_tops:
            index_mod.ASSIGN_TOP = top
            t = time.perf_counter()
            ivf = make_bank("ivf", keys, vals, m)
            run: dict = {"assign_top": top, "ivf_build_s": time.perf_counter() - t, "ivf_info": ivf.index.info()}
            ids = ivf._ids[: ivf.n]
            ours, theirs = [], []
            for p in nprobes:
                ivf.index.nprobe = p
                fi.nprobe = p
                bank_us, search_us, f_us = p50_interleaved(  # query by query in turn
                    [lambda q: ivf.retrieve(q, TOP, 0.0, 1.0), lambda q: ivf.index.search(q, TOP, ids),
                     lambda q: fi.search(q, TOP)], qs, n_q)
                got = ivf._ids[ivf.index.search(qs, TOP, ids)[0]]  # (256, 8)
                ours.append({"nprobe": p, "bank_p50_us": bank_us, "search_p50_us": search_us,
                             "recall_at_8": recall_at(ref_ids, got)})
                theirs.append({"nprobe": p, "search_p50_us": f_us,
                               "recall_at_8": recall_at(ref_ids, fi.search(qs, TOP)[1] + 1)})
                print(f"  M {m} assign_top {top} nprobe {p:>3}: ours bank {bank_us:7.0f} us  search {search_us:7.0f} us  "
                      f"recall {ours[-1]['recall_at_8']:.3f}  | faiss {f_us:7.0f} us  recall "
                      f"{theirs[-1]['recall_at_8']:.3f}", flush=True)
            run["ours"], run["faiss"] = ours, theirs
            run["at_recall"] = {}
            for target in (0.95, 0.99):
                f = at_recall(theirs, target, "search_p50_us")
                row = {"faiss": f, "hnsw": at_recall(out["hnsw"]["points"], target, "search_p50_us") if out["hnsw"] else None}
                for key in ("bank_p50_us", "search_p50_us"):
                    o = at_recall(ours, target, key)
                    row[f"ours_{key[:-7]}"] = o
                    row[f"ratio_{key[:-7]}"] = o["interp_us"] / f["interp_us"] if o and f else None
                run["at_recall"][str(target)] = row
            out["runs"].append(run)
            del ivf
    finally:
        index_mod.ASSIGN_TOP = default_top
    del fi
    if not faiss_alt:
        out["faiss4"] = None
        out["load_end"] = open("/proc/loadavg").read().split()[:3]
        return out
    # faiss at half our lists too (2 * sqrt(M)): the ratios are taken against its better curve
    nl4 = int(round(2.0 * np.sqrt(m)))
    fi4, out["faiss4_build_s"] = faiss_ivf(keys, nl4, rng, index_mod.TRAIN_PER_LIST)
    pts = []
    for p in nprobes:
        fi4.nprobe = p
        f_us, _ = p50_us(lambda q: fi4.search(q, TOP), qs, n_q)
        pts.append({"nprobe": p, "search_p50_us": f_us, "recall_at_8": recall_at(ref_ids, fi4.search(qs, TOP)[1] + 1)})
        print(f"  M {m} faiss nlist {nl4} nprobe {p:>3}: {f_us:7.0f} us  recall {pts[-1]['recall_at_8']:.3f}", flush=True)
    out["faiss4"] = {"nlist": nl4, "points": pts}
    del fi4
    for run in out["runs"]:
        for target, row in run["at_recall"].items():
            f4 = at_recall(pts, float(target), "search_p50_us")
            row["faiss4"] = f4
            best = min((x for x in (row["faiss"], f4) if x), key=lambda x: x["interp_us"], default=None)
            row["faiss_best"] = best
            for key in ("bank", "search"):
                o = row[f"ours_{key}"]
                row[f"ratio_{key}_best"] = o["interp_us"] / best["interp_us"] if o and best else None
    out["load_end"] = open("/proc/loadavg").read().split()[:3]
    return out


RSS_CHILD = textwrap.dedent(
    """
    import gc, json, sys
    import numpy as np
    from threadpoolctl import threadpool_limits
    sys.path.insert(0, sys.argv[3])
    from bench_index import D, clustered, gates, make_bank

    def status(key):
        return int(next(l for l in open("/proc/self/status") if l.startswith(key)).split()[1]) * 1024

    m = int(sys.argv[1])
    rng = np.random.default_rng(int(sys.argv[2]))
    base = status("VmRSS:")
    centres = rng.standard_normal((max(16, m // 100), D), dtype=np.float32)
    keys, vals = clustered(rng, m, centres), gates(rng, m)
    raw = keys.nbytes + vals.nbytes
    with threadpool_limits(1):
        bank = make_bank("ivf", keys, vals, m)
    del keys, vals, centres
    gc.collect()
    print(json.dumps({"M": m, "raw_key_value_bytes": raw, "base_rss": base, "rss": status("VmRSS:"),
                      "peak_rss": status("VmHWM:"), "index": bank.index.info()["kind"]}))
    """
)


def rss_child(m: int) -> dict:
    """RSS of a fresh process holding one bank of m entries built in bulk (``Bank.load_arrays``,
    IVF), after the caller's key and value arrays are freed, against the raw key + value bytes.
    The peak includes those input arrays (held during the build), so it is at least 2x by
    construction here; the start-up figure (``bench_index.py`` without ``--pareto``) loads in
    chunks instead."""
    r = json.loads(subprocess.run([sys.executable, "-c", RSS_CHILD, str(m), "7", str(Path(__file__).parent)],
                                  capture_output=True, text=True, check=True).stdout)
    r["rss_ratio"] = r["rss"] / r["raw_key_value_bytes"]
    r["rss_ratio_net"] = (r["rss"] - r["base_rss"]) / r["raw_key_value_bytes"]
    r["peak_ratio"] = r["peak_rss"] / r["raw_key_value_bytes"]
    print(f"  RSS with a bulk-built bank of {m}: {r['rss'] / 2**30:.2f} GiB = {r['rss_ratio']:.2f}x raw key+value "
          f"({r['raw_key_value_bytes'] / 2**30:.2f} GiB; {r['rss_ratio_net']:.2f}x without the interpreter's "
          f"{r['base_rss'] / 2**20:.0f} MiB), peak {r['peak_ratio']:.2f}x [<= 1.5x: {verdict(r['rss_ratio'], 1.5)}]",
          flush=True)
    return r


def pareto_plot(results: list[dict], path: Path) -> Path | None:
    """Recall@8 against p50 (log) of the curves, one panel per M, nprobe / ef labelled; None
    without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, axes = plt.subplots(1, len(results), figsize=(6.4 * len(results), 4.6), squeeze=False)
    for ax, r in zip(axes[0], results):
        main = next((x for x in r["runs"] if x["assign_top"] == r["default_assign_top"]), r["runs"][0])
        curves = [(f"faiss {r['faiss_version']} IndexIVFFlat (nprobe)", main["faiss"], "search_p50_us", "C3", "^-")]
        if r.get("faiss4"):
            curves.append((f"faiss IndexIVFFlat nlist {r['faiss4']['nlist']} (nprobe)", r["faiss4"]["points"],
                           "search_p50_us", "C1", "v-"))
        if r.get("hnsw"):
            curves.append(("hnswlib HNSW M=16 (ef)", r["hnsw"]["points"], "search_p50_us", "C2", "D-"))
        for i, run in enumerate(r["runs"]):
            how = "exact assignment" if run["assign_top"] == 0 else f"ASSIGN_TOP {run['assign_top']}"
            tag = " (default)" if run is main else ""
            curves.append((f"ours {how}{tag}, Bank.retrieve", run["ours"], "bank_p50_us", "C0" if run is main else "C7", "o-"))
            if run is main:
                curves.append((f"ours {how}, IVFIndex.search alone", run["ours"], "search_p50_us", "C0", "s:"))
        for label, pts, key, colour, style in curves:
            x, y = [p["recall_at_8"] for p in pts], [p[key] for p in pts]
            ax.plot(x, y, style, color=colour, label=label, ms=4)
            if style != "s:":
                for p, xi, yi in zip(pts, x, y):
                    ax.annotate(str(p.get("nprobe", p.get("ef"))), (xi, yi), textcoords="offset points",
                                xytext=(4, -9), fontsize=7, color=colour)
        for t in (0.95, 0.99):
            ax.axvline(t, color="grey", lw=0.6, ls=":")
        ax.set_yscale("log")
        ax.set_xlabel("recall@8 against exact")
        ax.set_ylabel("single-query p50 (us), 1 thread")
        ax.set_title(f"M = {r['M']:.0e}, d = {D}, nlist ~ {r['faiss_nlist']}, clustered keys; load "
                     f"{r['load_start'][0]} -> {r['load_end'][0]}", fontsize=8)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main_pareto(sizes: list[int], n_q: int, nprobes: list[int], assign_tops: list[int], efs: list[int],
                hnsw_max: int, out_name: str, faiss_alt: bool = False, rss: bool = False, hnsw_threads: int = 1,
                hnsw_cache=None) -> int:
    from _common import RESULTS

    rng = np.random.default_rng(0)
    load0 = open("/proc/loadavg").read().split()[:3]
    print(f"pareto: M {sizes}, nprobe {nprobes}, ASSIGN_TOP {assign_tops}, hnswlib ef {efs} up to M {hnsw_max}, "
          f"{n_q} single queries per point, load {' '.join(load0)}", flush=True)
    results = []
    with threadpool_limits(1):
        for m in sizes:
            results.append(pareto(m, n_q, nprobes, assign_tops, efs, hnsw_max, rng, faiss_alt, rss, hnsw_threads, hnsw_cache))
    lines = []

    def fmt(x):
        if not x:
            return "not reached"
        return (f"{x['interp_us']:.0f} us (next: {x['next_param']} {x['next_us']:.0f} us at {x['next_recall']:.3f}"
                + (", the cheapest point: an upper bound" if x["bound"] else "") + ")")

    for r in results:
        h = r["hnsw"]
        lines.append(f"M={r['M']}: faiss train + add {r['faiss_build_s']:.1f} s, nlist {r['faiss_nlist']}"
                     + (f"; hnswlib build {h['build_s']:.1f} s on {h['build_threads']} thread(s)" if h else "; hnswlib not run")
                     + (f"; RSS {r['rss']['rss_ratio']:.2f}x raw [<= 1.1x: {verdict(r['rss']['rss_ratio'], 1.1)}]"
                        if r.get("rss") else "")
                     + f"; load {' '.join(r['load_start'])} -> {' '.join(r['load_end'])}")
        for run in r["runs"]:
            how = "exact assignment" if run["assign_top"] == 0 else f"ASSIGN_TOP {run['assign_top']}"
            lines.append(f"  ours, {how}" + (" (default)" if run["assign_top"] == r["default_assign_top"] else "")
                         + f": ivf build {run['ivf_build_s']:.1f} s ({run['ivf_build_s'] / r['faiss_build_s']:.2f}x "
                         f"faiss's [<= 0.5x: {verdict(run['ivf_build_s'] / r['faiss_build_s'], 0.5)}]), nlist {run['ivf_info']['nlist']}")
            for t, row in run["at_recall"].items():
                lines.append(f"    at recall@8 {t}: faiss {fmt(row['faiss'])}; hnswlib "
                             f"{fmt(row['hnsw']) if r['hnsw'] else 'not run'}; "
                             f"ours search {fmt(row['ours_search'])}; ours bank {fmt(row['ours_bank'])}")
                if r.get("faiss4"):
                    lines.append(f"      faiss at nlist {r['faiss4']['nlist']}: {fmt(row['faiss4'])}")
                goal = 0.8 if t == "0.95" else 1.0  # issue 31's goals
                if row["ratio_search"] is not None:
                    lines.append(f"      ours / faiss (same nlist): search {row['ratio_search']:.2f}x "
                                 f"[<= {goal}x: {verdict(row['ratio_search'], goal)}], bank {row['ratio_bank']:.2f}x "
                                 f"[{verdict(row['ratio_bank'], goal)}]")
                if row.get("ratio_search_best") is not None:
                    lines.append(f"      ours / faiss's better nlist: search {row['ratio_search_best']:.2f}x "
                                 f"[<= {goal}x: {verdict(row['ratio_search_best'], goal)}], bank "
                                 f"{row['ratio_bank_best']:.2f}x [{verdict(row['ratio_bank_best'], goal)}]")
    print("\n".join(lines))
    png = pareto_plot(results, RESULTS / f"{out_name}.png")
    print(f"wrote {save(out_name, {'sizes': results, 'report': lines, 'plot': png.name if png else None})}"
          + (f" and {png}" if png else ""))
    return 0


def grow(m: int, batch: int, n_q: int, rng, checkpoints: int = 4) -> dict:
    """A bank grown by inserts (``auto`` index, validate + plan_insert of ``batch`` entries at a
    time, lock held per insert, as memd does) against banks bulk-built from the same keys,
    side by side: at ``checkpoints`` sizes along the growth (m/4, m/2, 3m/4, m by default; the
    bulk-built banks are made before the growth starts, so measuring them does not pause it),
    then once the rebuild in flight (if any) is swapped in.  Each side by side is single-query
    ``Bank.retrieve`` p50, the two banks query by query in turn, and recall@8 against exact
    over the keys so far.  The trace in between is the grown bank alone; every insert's time
    (a swap of a finished build happens inside one) is kept for the stall figure."""
    centres = rng.standard_normal((max(16, m // 100), D), dtype=np.float32)
    keys, vals = clustered(rng, m, centres), gates(rng, m)
    qs = clustered(rng, 256, keys[rng.integers(0, m, 256)])
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)  # (256, d) unit
    marks = sorted({min(m, max(batch, int(round(m * (i + 1) / checkpoints / batch)) * batch)) for i in range(checkpoints)})
    refs, bulks, bulk_build = {}, {}, {}
    for n in marks:
        ex = ExactIndex(D, n)
        ex.add(keys[:n], (1.0 / np.linalg.norm(keys[:n], axis=1)).astype(np.float32))
        ids = np.arange(1, n + 1)
        refs[n] = ids[ex.search(qs, TOP, ids)[0]]  # (256, 8) entry ids; grown ids are 1.. in order too
        del ex
        t = time.perf_counter()
        bulks[n] = make_bank("auto", keys[:n], vals[:n], m)
        bulk_build[n] = time.perf_counter() - t
        print(f"  bulk-built bank of {n}: {bulk_build[n]:.1f} s, index {bulks[n].stats()['index'].get('nlist')} lists",
              flush=True)
    g = Bank(BankSchema("grown", D, N, L, "fs", capacity=m, delta=0.0, index="auto"))
    p = Provenance("bench")

    def side_by_side(tag: str, n: int) -> dict:
        bulk = bulks[n]
        gs, bs = p50_interleaved([lambda q: g.retrieve(q, TOP, 0.0, 1.0), lambda q: bulk.retrieve(q, TOP, 0.0, 1.0)],
                                 qs, n_q)
        gi, bi = g.stats()["index"], bulk.stats()["index"]
        r = {"n": n, "grown_p50_us": gs, "bulk_p50_us": bs,
             "grown_recall": recall_at(refs[n], g._ids[g.index.search(qs, TOP, g._ids[: g.n])[0]]),
             "bulk_recall": recall_at(refs[n], bulk._ids[bulk.index.search(qs, TOP, bulk._ids[: bulk.n])[0]]),
             "grown_index": gi, "bulk_index": bi, "load": open("/proc/loadavg").read().split()[:3]}
        r["ratio"] = r["grown_p50_us"] / r["bulk_p50_us"]
        print(f"  {tag}: grown p50 {gs:.0f} us recall {r['grown_recall']:.3f} ({gi['kind']} trained_on "
              f"{gi.get('trained_on')} nlist {gi.get('nlist')} rebuilding {gi['rebuilding']}) | bulk {bs:.0f} "
              f"us recall {r['bulk_recall']:.3f} (trained_on {bi.get('trained_on')} nlist {bi.get('nlist')}) | "
              f"ratio {r['ratio']:.2f}x [<= 1.25x: {verdict(r['ratio'], 1.25)}] load {r['load'][0]}", flush=True)
        return r

    trace, ins, sides, swap_ins, plain_ins = [], [], [], [], []
    t0 = time.perf_counter()
    for a in range(0, m, batch):
        b = min(m, a + batch)
        t = time.perf_counter()
        k, v, provs = g.validate_insert(keys[a:b], vals[a:b], p, "fs")
        with g.lock:
            before = g._rebuilds
            g.plan_insert(k, v, provs, time.time())
            swapped = g._rebuilds != before  # this write swapped a finished build in
        ins.append(time.perf_counter() - t)
        (swap_ins if swapped else plain_ins).append(ins[-1])
        if b in bulks:
            sides.append(side_by_side(f"grown to {b:>7}", b))
        elif (b // batch) % 6 == 0:
            us = p50_interleaved([lambda q: g.retrieve(q, TOP, 0.0, 1.0)], qs, 60)[0]
            info = g.stats()["index"]
            trace.append({"n": b, "t_s": time.perf_counter() - t0, "p50_us": us, "kind": info["kind"],
                          "trained_on": info.get("trained_on"), "nlist": info.get("nlist"), "rebuilding": info["rebuilding"]})
            print(f"  grown to {b:>7}: p50 {us:6.0f} us  index {info['kind']} trained_on {info.get('trained_on')} nlist "
                  f"{info.get('nlist')} rebuilding {info['rebuilding']}  ({trace[-1]['t_s']:.0f} s)", flush=True)
    ins_ms = np.asarray(ins) * 1e3
    out: dict = {"M": m, "batch": batch, "grow_s": time.perf_counter() - t0, "trace": trace, "checkpoints": sides,
                 "bulk_build_s": {str(n): v for n, v in bulk_build.items()},
                 "insert_ms": {"p50": float(np.median(ins_ms)), "p99": float(np.percentile(ins_ms, 99)),
                               "max": float(ins_ms.max())},
                 "insert_swap_ms": [float(x * 1e3) for x in swap_ins],
                 "insert_plain_max_ms": float(max(plain_ins, default=0.0) * 1e3),
                 "rebuilds": g.stats()["index"]["rebuilds"], "splits": g.stats()["index"].get("splits")}
    out["at_end"] = sides[-1]
    t = time.perf_counter()
    g.wait_index()
    with g.lock:
        g.maintain_index(background=False)  # a retrain the sizes now ask for (none came after the last swap)
    out["settle_s"] = time.perf_counter() - t
    out["settled"] = side_by_side(f"settled (+{out['settle_s']:.1f} s)", m)
    worst = max(sides, key=lambda r: r["ratio"])
    print(f"  worst checkpoint: {worst['ratio']:.2f}x at {worst['n']} [<= 1.25x: {verdict(worst['ratio'], 1.25)}]; "
          f"insert of {batch} p50 {out['insert_ms']['p50']:.0f} ms, p99 {out['insert_ms']['p99']:.0f} ms, max "
          f"{out['insert_ms']['max']:.0f} ms (the {len(swap_ins)} that swapped a build in: "
          f"{', '.join(f'{x:.0f}' for x in out['insert_swap_ms'])} ms; the others at most "
          f"{out['insert_plain_max_ms']:.0f} ms); {out['rebuilds']} rebuilds, {out['splits']} splits", flush=True)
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
    ap.add_argument("--out", default=None, help="results name: bench/results/<out>.json (default index, "
                    "index-pareto with --pareto)")
    ap.add_argument("--pareto", action="store_true", help="only the recall / latency sweep against faiss IVF and "
                    "hnswlib (needs faiss-cpu; hnswlib optional) at --sizes")
    ap.add_argument("--sizes", default=None, help="--pareto: bank sizes, comma-separated (default 100000,1000000; "
                    "100000 with --quick)")
    ap.add_argument("--nprobes", default="1,2,4,8,16,32", help="nprobe values of the --pareto sweep, comma-separated")
    ap.add_argument("--assign-top", default="0,4", help="--pareto: build our IVF once per value of index.ASSIGN_TOP "
                    "(0: exact assignment; T: under the T best top centroids only), comma-separated")
    ap.add_argument("--efs", default="16,32,64,128,256", help="--pareto: hnswlib ef values, comma-separated")
    ap.add_argument("--hnsw-max", type=int, default=200_000, help="--pareto: largest M with an hnswlib curve (its "
                    "single-thread build at 1e6 takes longer than the whole sweep)")
    ap.add_argument("--faiss-alt", action="store_true", help="--pareto: faiss at 2 * sqrt(M) lists too")
    ap.add_argument("--rss", action="store_true", help="--pareto: RSS of a fresh process holding a bulk-built bank "
                    "of each size, against the raw key + value bytes")
    ap.add_argument("--hnsw-threads", type=int, default=1, help="--pareto: threads of the hnswlib build (its searches "
                    "run on 1)")
    ap.add_argument("--hnsw-cache", default=None, metavar="DIR", help="--pareto: keep each hnswlib graph in DIR and load it "
                    "when its parameters and keys match (build it once, e.g. while the machine is busy; time its "
                    "searches later on a quiet one); the build time reported is the cached build's")
    ap.add_argument("--grow", type=int, default=None, metavar="M", help="only the growth figure: a bank grown by "
                    "inserts to M entries against one bulk-built from the same keys")
    ap.add_argument("--batch", type=int, default=5000, help="--grow: entries per insert")
    args = ap.parse_args(argv)

    def ints(text: str, what: str, low: int) -> list[int]:
        try:
            vals = [int(x) for x in text.split(",")]
        except ValueError:
            ap.error(f"{what} must be comma-separated integers, got {text!r}")
        if not vals or min(vals) < low:
            ap.error(f"{what} must be >= {low}, got {text!r}")
        return vals

    if args.grow is not None:
        if args.grow < IVF_MIN_ENTRIES or args.batch < 1:
            ap.error(f"--grow must be >= {IVF_MIN_ENTRIES} and --batch >= 1, got {args.grow} and {args.batch}")
        load0 = open("/proc/loadavg").read().split()[:3]
        print(f"grow: to M={args.grow} by inserts of {args.batch}, load {' '.join(load0)}", flush=True)
        with threadpool_limits(1):
            r = grow(args.grow, args.batch, 300, np.random.default_rng(0))
        r["load_start"] = load0
        print(f"wrote {save(args.out or 'index-grow', r)}")
        return 0
    if args.pareto:
        try:
            import faiss  # noqa: F401  (optional, never a dependency)
        except ImportError:
            ap.error("--pareto compares against faiss: install faiss-cpu in this environment (pip install faiss-cpu)")
        sizes = ints(args.sizes, "--sizes", 1000) if args.sizes else ([100_000] if args.quick else [100_000, 1_000_000])
        return main_pareto(sizes, 100 if args.quick else 300, sorted(set(ints(args.nprobes, "--nprobes", 1))),
                           ints(args.assign_top, "--assign-top", 0), sorted(set(ints(args.efs, "--efs", 1))),
                           args.hnsw_max, args.out or "index-pareto", args.faiss_alt, args.rss, args.hnsw_threads,
                           args.hnsw_cache)
    args.out = args.out or "index"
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
