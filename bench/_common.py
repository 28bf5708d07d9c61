"""Shared helpers for the benchmark scripts: percentiles, JSON results, a bare Zenoh router and
the CPU / memory use of a process."""

from __future__ import annotations

import json
import os
import platform
import select
import subprocess
import sys
import textwrap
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


def save(name: str, payload: dict, path: str | Path | None = None) -> Path:
    """Write ``payload`` with the benchmark's name, the time and the machine, as JSON, to
    ``path`` (default bench/results/<name>.json)."""
    path = Path(path) if path is not None else RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "benchmark": name,
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
        **payload,
    }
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


def hnsw_index(keys, threads: int = 1, m_links: int = 16, ef_construction: int = 100, cache_dir=None):
    """hnswlib HNSW over the unit-normalised ``keys`` (M, d), inner product, ``threads`` threads:
    the graph index the index benchmarks compare with.  Returns ``(index, build seconds)``;
    raises ImportError without hnswlib (an optional benchmark dependency, never a runtime one).

    ``cache_dir``: keep the built graph there, named by its parameters and a digest of the keys,
    and load it instead of building when it is there (a 1e6 build takes many minutes; its search,
    not its build, is what a quiet run times).  The build seconds are then the cached build's."""
    import hashlib
    import json
    import time
    from pathlib import Path

    import hnswlib
    import numpy as np

    m, d = keys.shape
    unit = keys / np.linalg.norm(keys, axis=1, keepdims=True)  # (M, d)
    h = hnswlib.Index(space="ip", dim=d)
    path = None
    if cache_dir is not None:
        digest = hashlib.sha1(np.ascontiguousarray(keys[:: max(1, m // 4096)]).tobytes()).hexdigest()[:12]
        path = Path(cache_dir) / f"hnsw-M{m}-d{d}-links{m_links}-efc{ef_construction}-{digest}.bin"
        if path.exists() and path.with_suffix(".json").exists():
            h.load_index(str(path), max_elements=m)
            h.set_num_threads(1)
            return h, json.loads(path.with_suffix(".json").read_text())["build_s"]
    t = time.perf_counter()
    h.init_index(max_elements=m, ef_construction=ef_construction, M=m_links, random_seed=0)
    h.set_num_threads(threads)
    h.add_items(unit, np.arange(m))
    h.set_num_threads(1)
    built = time.perf_counter() - t
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        h.save_index(str(path))
        path.with_suffix(".json").write_text(json.dumps({"build_s": built, "threads": threads}))
    return h, built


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


def read_line(proc: subprocess.Popen, timeout: float, what: str) -> str:
    """The next line ``proc`` writes on its stdout (a pipe), within ``timeout`` s.  RuntimeError
    naming ``what`` when the process exits first (its status) or stays silent that long."""
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise RuntimeError(f"{what}: no line on stdout within {timeout:g} s")
        ready, _, _ = select.select([proc.stdout], [], [], min(left, 0.5))
        if ready:
            line = proc.stdout.readline()
            if line:
                return line.decode() if isinstance(line, bytes) else line
        if proc.poll() is not None:
            raise RuntimeError(f"{what}: exited with status {proc.returncode} before writing a line")


_ROUTER = textwrap.dedent("""
    import sys
    from skillmemo.client.session import ZenohArgs
    session = ZenohArgs(mode="router", listen=[sys.argv[1]]).open()  # multicast scouting off: endpoints are explicit
    print("ready", flush=True)
    sys.stdin.read()  # until the bench closes stdin
    session.close()
""")


class ZenohRouter:
    """A bare Zenoh router in its own process, as a lab runs ``zenohd``: a zenoh-python session
    opened in mode ``router`` (the same routing code, without zenohd's plugins), listening on
    ``tcp/127.0.0.1:<port>`` with multicast scouting off, until :meth:`close`.  memd and robots
    connect to :attr:`endpoint` as Zenoh clients.  A port taken between :func:`free_port` and the
    router's bind is replaced by another (up to 4 tries), as ``MemdProcess`` does.

        with ZenohRouter(tmp / "router.log").start() as router:
            print(router.endpoint, router.pid)
    """

    def __init__(self, log_path: str | Path, port: int | None = None):
        self.log_path = Path(log_path)
        self.port = port
        self.endpoint: str | None = None
        self.proc: subprocess.Popen | None = None

    @property
    def pid(self) -> int:
        if self.proc is None:
            raise RuntimeError("the router is not running")
        return self.proc.pid

    def start(self, wait: float = 30.0) -> "ZenohRouter":
        from skillmemo.memory_server.process import free_port

        given = self.port is not None
        for attempt in range(1 if given else 4):
            port = self.port if given else free_port()
            self.endpoint = f"tcp/127.0.0.1:{port}"
            log = open(self.log_path, "ab")
            try:
                self.proc = subprocess.Popen([sys.executable, "-c", _ROUTER, self.endpoint], stdin=subprocess.PIPE,
                                             stdout=subprocess.PIPE, stderr=log)
            finally:
                log.close()  # the child holds its own descriptor
            try:
                if read_line(self.proc, wait, f"zenoh router on {self.endpoint}").strip() == "ready":
                    self.port = port
                    return self
            except RuntimeError as exc:
                why = exc
            else:
                why = RuntimeError(f"zenoh router on {self.endpoint}: unexpected first line")
            self.close()
            if given or "Address already in use" not in self.log_path.read_text(errors="replace"):
                break
        raise RuntimeError(f"{why}; its log {self.log_path}: {self.log_path.read_text(errors='replace')[-2000:]}")

    def close(self) -> None:
        if self.proc is None:
            return
        try:
            self.proc.stdin.close()
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        finally:
            self.proc.stdout.close()
            self.proc = None

    def __enter__(self) -> "ZenohRouter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _hwm_mb(pid: int) -> float | None:
    """The kernel's peak resident set of ``pid`` over its life (VmHWM, Linux), MB; None elsewhere."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


class ProcUsage:
    """CPU time and resident memory of one process over a window, with psutil (the ``bench``
    extra): :meth:`mark` starts the window, :meth:`sample` (call it every second or so) tracks
    the resident set, :meth:`result` gives CPU seconds (user + system, every thread), the
    window's wall seconds, their ratio (cores used), the peak resident set sampled in the
    window and the kernel's peak over the process's life (VmHWM, start-up included)."""

    def __init__(self, pid: int, name: str):
        import psutil

        self.name = name
        self.proc = psutil.Process(pid)
        self.mark()

    def _cpu(self) -> float:
        t = self.proc.cpu_times()
        return t.user + t.system

    def mark(self) -> None:
        self.t0, self.cpu0 = time.monotonic(), self._cpu()
        self.t1, self.cpu1 = self.t0, self.cpu0
        self.peak_rss = self.proc.memory_info().rss
        self.hwm = _hwm_mb(self.proc.pid)

    def sample(self) -> None:
        import psutil

        try:
            self.peak_rss = max(self.peak_rss, self.proc.memory_info().rss)
            self.hwm = _hwm_mb(self.proc.pid)
            self.cpu1, self.t1 = self._cpu(), time.monotonic()
        except psutil.NoSuchProcess:
            pass  # it exited: the last sample stands

    def result(self) -> dict:
        self.sample()
        wall = self.t1 - self.t0
        cpu = self.cpu1 - self.cpu0
        return {"name": self.name, "pid": self.proc.pid, "cpu_s": cpu, "wall_s": wall, "cores": cpu / wall if wall > 0 else None,
                "peak_rss_mb": self.peak_rss / 2**20, "hwm_rss_mb": self.hwm}
