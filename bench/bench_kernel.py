"""Does a native kernel pay for the exact scan + top-k + usage step?  (issue 10, item 3)

    python bench/bench_kernel.py            # M = 1e3 and 1e4, d = 256, top-8; about 1 minute
    python bench/bench_kernel.py --quick    # fewer calls

One retrieval's server-side core, for one query, three ways, measured in the same run:

* ``numpy``: what memd runs today, ``ExactIndex.search`` (one BLAS mat-vec, scale by 1/||k||,
  ``topk_rows``: partition, nonzero, lexsort) and the usage step of ``Bank.retrieve``
  (uses += 1, last_used = now, dirty flag) by fancy indexing;
* ``numba``: one ``@njit`` function doing the scan (float32 dot products), a k-slot insertion
  top-k (similarity descending, then id ascending) and the usage step, outputs allocated per call;
* ``c``: the same loop in C (``gcc -O3 -march=native -ffast-math``), called through ctypes with
  the array pointers looked up per call (``c``) and cached (``c_cached``, as a bank could cache
  them until its arrays are reallocated).

Figures: thread CPU time per call, call overhead included, in a hot loop and with a 1 ms sleep
between calls (memd's situation: a closed-loop client leaves the core idle between requests);
and the agreement of the top-8 sets with numpy's.  Writes bench/results/kernel.json.  numba and
gcc are optional: a variant that cannot be built is reported as skipped.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import save

from skillmemo.memory_server.index import ExactIndex

D, TOP = 256, 8

C_SOURCE = r"""
#include <stdint.h>
/* one query: scan n keys (n, d), top-k by (sim desc, id asc), usage of the k winners */
int64_t scan_topk_usage(const float *keys, const float *inv, const float *q, int64_t n, int64_t d,
                        int64_t k, const int64_t *ids, int64_t *uses, double *last_used,
                        uint8_t *dirty, double now, int64_t *out_slot, float *out_sim) {
    int64_t cnt = 0;
    for (int64_t i = 0; i < n; i++) {
        const float *row = keys + i * d;
        float s = 0.0f;
        for (int64_t j = 0; j < d; j++) s += row[j] * q[j];
        s *= inv[i];
        if (cnt == k) {
            float ls = out_sim[k - 1];
            if (s < ls || (s == ls && ids[i] > ids[out_slot[k - 1]])) continue;
        } else {
            cnt++;
        }
        int64_t p = cnt - 1;
        while (p > 0 && (out_sim[p - 1] < s || (out_sim[p - 1] == s && ids[out_slot[p - 1]] > ids[i]))) {
            out_sim[p] = out_sim[p - 1];
            out_slot[p] = out_slot[p - 1];
            p--;
        }
        out_sim[p] = s;
        out_slot[p] = i;
    }
    for (int64_t r = 0; r < cnt; r++) {
        int64_t sl = out_slot[r];
        uses[sl] += 1;
        last_used[sl] = now;
        dirty[sl] = 1;
    }
    return cnt;
}
"""


def build_c(tmp: Path):
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return None, "no C compiler"
    src, lib = tmp / "kernel.c", tmp / "kernel.so"
    src.write_text(C_SOURCE)
    r = subprocess.run([cc, "-O3", "-march=native", "-ffast-math", "-shared", "-fPIC", str(src), "-o", str(lib)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        return None, r.stderr[-500:]
    so = ctypes.CDLL(str(lib))
    f = so.scan_topk_usage
    P, I = ctypes.c_void_p, ctypes.c_int64
    f.argtypes = [P, P, P, I, I, I, P, P, P, P, ctypes.c_double, P, P]
    f.restype = I
    return f, None


def build_numba():
    try:
        import numba
    except ImportError:
        return None, "numba not installed"

    @numba.njit(nogil=True, fastmath=True, cache=False)
    def kernel(keys, inv, q, n, k, ids, uses, last_used, dirty, now, out_slot, out_sim):
        d = q.shape[0]
        cnt = 0
        for i in range(n):
            s = np.float32(0.0)
            for j in range(d):
                s += keys[i, j] * q[j]
            s *= inv[i]
            if cnt == k:
                ls = out_sim[k - 1]
                if s < ls or (s == ls and ids[i] > ids[out_slot[k - 1]]):
                    continue
            else:
                cnt += 1
            p = cnt - 1
            while p > 0 and (out_sim[p - 1] < s or (out_sim[p - 1] == s and ids[out_slot[p - 1]] > ids[i])):
                out_sim[p] = out_sim[p - 1]
                out_slot[p] = out_slot[p - 1]
                p -= 1
            out_sim[p] = s
            out_slot[p] = i
        for r in range(cnt):
            sl = out_slot[r]
            uses[sl] += 1
            last_used[sl] = now
            dirty[sl] = True
        return cnt

    return kernel, None


def measure(fn, queries, n_calls: int, gap_s: float) -> dict:
    """Thread CPU and wall time per call (us); with ``gap_s`` a sleep between calls (not counted)."""
    for i in range(50):
        fn(queries[i % len(queries)])
    cpu, wall = [], []
    if gap_s == 0:
        c0, w0 = time.thread_time_ns(), time.perf_counter_ns()
        for i in range(n_calls):
            fn(queries[i % len(queries)])
        return {"cpu_us": (time.thread_time_ns() - c0) / n_calls / 1e3, "wall_us": (time.perf_counter_ns() - w0) / n_calls / 1e3}
    for i in range(n_calls):
        time.sleep(gap_s)
        c0, w0 = time.thread_time_ns(), time.perf_counter_ns()
        fn(queries[i % len(queries)])
        cpu.append(time.thread_time_ns() - c0)
        wall.append(time.perf_counter_ns() - w0)
    return {"cpu_us": float(np.median(cpu)) / 1e3, "wall_us": float(np.median(wall)) / 1e3,
            "cpu_mean_us": float(np.mean(cpu)) / 1e3}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10_000])
    args = ap.parse_args(argv)
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)  # memd's default (--blas-threads 1)
    tmp = Path(tempfile.mkdtemp(prefix="skillmemo-kernel-"))
    c_fn, c_why = build_c(tmp)
    t = time.perf_counter()
    nb_fn, nb_why = build_numba()
    res: dict = {"d": D, "top_n": TOP, "loadavg_start": os.getloadavg(), "skipped": {}, "sizes": {}}
    if c_fn is None:
        res["skipped"]["c"] = c_why
    if nb_fn is None:
        res["skipped"]["numba"] = nb_why
    rng = np.random.default_rng(0)
    hot_calls = 2000 if args.quick else 10_000
    gap_calls = 300 if args.quick else 1000
    lines = [f"load average at start {res['loadavg_start'][0]:.1f}; d={D}, top-{TOP}, 1 BLAS thread; "
             f"CPU us per call (hot loop / with 1 ms gaps, median)"]
    for m in args.sizes:
        keys = rng.normal(size=(m, D)).astype(np.float32)  # (M, d)
        idx = ExactIndex(D, m)
        idx.add(keys, (1.0 / np.linalg.norm(keys, axis=1)).astype(np.float32))
        ids = np.arange(1, m + 1, dtype=np.int64)  # (M,)
        uses = np.zeros(m, np.int64)
        last_used = np.zeros(m, np.float64)
        dirty = np.zeros(m, bool)
        q = keys[:64] + 0.3 * rng.normal(size=(64, D)).astype(np.float32)
        q = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)  # (64, d) unit queries
        kr, invr = idx._keys, idx._inv  # the index's own arrays, as a kernel would read them

        def np_path(qv):
            slots, sims = idx.search(qv[None], TOP, ids)  # (1, k), (1, k)
            s0 = slots[0]
            uses[s0] += 1
            last_used[s0] = 1.0
            dirty[s0] = True
            return s0, sims[0]

        variants = {"numpy": np_path}
        if nb_fn is not None:
            t0 = time.perf_counter()
            nb_fn(kr, invr, q[0], m, TOP, ids, uses, last_used, dirty, 1.0, np.empty(TOP, np.int64), np.empty(TOP, np.float32))
            res.setdefault("numba_compile_s", time.perf_counter() - t0)

            def nb_path(qv):
                out_slot, out_sim = np.empty(TOP, np.int64), np.empty(TOP, np.float32)
                nb_fn(kr, invr, qv, m, TOP, ids, uses, last_used, dirty, 1.0, out_slot, out_sim)
                return out_slot, out_sim

            variants["numba"] = nb_path
        if c_fn is not None:
            def c_path(qv):
                out_slot, out_sim = np.empty(TOP, np.int64), np.empty(TOP, np.float32)
                c_fn(kr.ctypes.data, invr.ctypes.data, qv.ctypes.data, m, D, TOP, ids.ctypes.data, uses.ctypes.data,
                     last_used.ctypes.data, dirty.ctypes.data, 1.0, out_slot.ctypes.data, out_sim.ctypes.data)
                return out_slot, out_sim

            ptrs = [a.ctypes.data for a in (kr, invr)]
            uptrs = [a.ctypes.data for a in (ids, uses, last_used, dirty)]

            def c_cached(qv):
                out_slot, out_sim = np.empty(TOP, np.int64), np.empty(TOP, np.float32)
                c_fn(ptrs[0], ptrs[1], qv.ctypes.data, m, D, TOP, *uptrs, 1.0, out_slot.ctypes.data, out_sim.ctypes.data)
                return out_slot, out_sim

            variants["c"] = c_path
            variants["c_cached"] = c_cached
        ref = [set(np_path(qv)[0].tolist()) for qv in q]
        row: dict = {}
        for name, fn in variants.items():
            agree = float(np.mean([set(fn(qv)[0].tolist()) == r for qv, r in zip(q, ref)]))
            hot = measure(fn, q, hot_calls, 0.0)
            gapped = measure(fn, q, gap_calls, 0.001)
            row[name] = {"hot": hot, "gap_1ms": gapped, "top8_agreement": agree}
        res["sizes"][str(m)] = row
        base_h, base_g = row["numpy"]["hot"]["cpu_us"], row["numpy"]["gap_1ms"]["cpu_us"]
        lines.append(f"M={m}: " + "; ".join(
            f"{n} {r['hot']['cpu_us']:.1f} / {r['gap_1ms']['cpu_us']:.1f} us "
            f"({r['hot']['cpu_us'] / base_h:.2f}x / {r['gap_1ms']['cpu_us'] / base_g:.2f}x numpy, agree {r['top8_agreement']:.2f})"
            for n, r in row.items()))
    res["loadavg_end"] = os.getloadavg()
    lines.append(f"load average at end {res['loadavg_end'][0]:.1f}; skipped: {res['skipped'] or 'none'}; "
                 f"numba import + compile {res.get('numba_compile_s', 0) + 0:.2f} s (first call), build total {time.perf_counter() - t:.1f} s")
    res["report"] = lines
    print("\n".join(lines))
    print(f"wrote {save('kernel', res)}")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
