"""Head-of-line blocking: a small retrieval sent right behind one 1024-query retrieval.

Per trial: a big retrieval (1024 queries, top_n 8, d=256, on a bank of ``--entries`` entries)
is sent, and 2 ms later a small one (1 query); both on their own session (``--same-session``:
both on one, so they share one Zenoh link).  Recorded per trial: the small one's latency, the
big one's, which finished first, memd's CPU time over the trial (``/proc/<pid>/stat``) and
whether memd answered the small one inline (``server.inline``).  The small one alone, in the
same run, is the baseline.  The CPU time separates memd's own work from the machine's load: a
small retrieval that waits while memd's CPU time does not grow waited for a CPU, not for memd.

    .venv/bin/python bench/chaos/hol.py                    # writes RELIABILITY.md
    .venv/bin/python bench/chaos/hol.py --trials 10 --no-report
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from _report import add_report_args, finish  # a sibling module: bench/chaos is on sys.path when a drill runs

ROOT = Path(__file__).resolve().parents[2]
REPORT_BEGIN = "<!-- hol:begin -->"
REPORT_END = "<!-- hol:end -->"
D, N, L = 256, 5, 16
BIG_Q = 1024


def _cpu_s(pid: int) -> float:
    """utime + stime of a process, seconds."""
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


@dataclass
class HolResult:
    entries: int
    trials: int
    same_session: bool
    load_before: float = 0.0
    load_after: float = 0.0
    alone_p50_ms: float = 0.0
    alone_max_ms: float = 0.0
    small_ms: list = field(default_factory=list)
    big_ms: list = field(default_factory=list)
    small_first: int = 0  # trials where the small one was answered before the big one
    small_inline: int = 0  # trials where memd answered the small one on Zenoh's thread
    memd_cpu_ms: list = field(default_factory=list)  # memd's CPU time over each trial

    def ok(self) -> bool:
        return self.small_first == self.trials


def run_hol(workdir: Path, entries: int = 20_000, trials: int = 20, same_session: bool = False) -> HolResult:
    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.protocol.schema import BankSchema, Provenance

    workdir.mkdir(parents=True, exist_ok=True)
    res = HolResult(entries, trials, same_session)
    rng = np.random.default_rng(0)
    with MemdProcess(workdir / "data").start() as memd:
        c = memd.client(timeout=60)
        c.create_bank(BankSchema("b", D, N, L, "fs", capacity=entries))
        for a in range(0, entries, 5000):
            n = min(5000, entries - a)
            c.insert("b", rng.normal(size=(n, D)), rng.dirichlet(np.ones(N), size=(n, L)), Provenance("seed"), "fs")
        big_c = c
        small_c = c if same_session else memd.client(timeout=60)
        big_q = rng.normal(size=(BIG_Q, D)).astype(np.float32)  # (1024, 256)
        for _ in range(20):  # warm both paths
            small_c.retrieve("b", rng.normal(size=D), 8, "fs")
        big_c.retrieve("b", big_q, 8, "fs")
        alone = []
        for _ in range(50):
            t0 = time.perf_counter()
            small_c.retrieve("b", rng.normal(size=D), 8, "fs")
            alone.append((time.perf_counter() - t0) * 1e3)
            time.sleep(0.01)
        res.alone_p50_ms, res.alone_max_ms = round(float(np.median(alone)), 2), round(float(np.max(alone)), 2)
        res.load_before = round(os.getloadavg()[0], 2)
        for _ in range(trials):
            done = {}

            def big():
                t0 = time.perf_counter()
                big_c.retrieve("b", big_q, 8, "fs")
                done["big"] = time.perf_counter()
                done["big_ms"] = (done["big"] - t0) * 1e3

            inline0 = c.server_stats()["server"]["inline"]
            cpu0 = _cpu_s(memd.proc.pid)
            th = threading.Thread(target=big)
            th.start()
            time.sleep(0.002)
            t0 = time.perf_counter()
            small_c.retrieve("b", rng.normal(size=D), 8, "fs")
            t_small = time.perf_counter()
            th.join()
            res.memd_cpu_ms.append(round((_cpu_s(memd.proc.pid) - cpu0) * 1e3, 1))
            res.small_ms.append(round((t_small - t0) * 1e3, 2))
            res.big_ms.append(round(done["big_ms"], 1))
            res.small_first += int(t_small < done["big"])
            res.small_inline += int(c.server_stats()["server"]["inline"] - inline0 >= 1)
            time.sleep(0.05)
        res.load_after = round(os.getloadavg()[0], 2)
    return res


def _q(xs, p) -> float:
    return round(float(np.percentile(xs, p)), 1) if xs else 0.0


def report_section(rs: list[HolResult], command: str) -> str:
    lines = [
        REPORT_BEGIN,
        f"Measured {time.strftime('%Y-%m-%d')} on this machine with `{command}` (load {rs[0].load_before} before, "
        f"{rs[-1].load_after} after):",
        "",
        "| small retrieval right behind a 1024-query one | separate sessions | one session |",
        "|---|---|---|",
    ]
    by = {r.same_session: r for r in rs}
    rows = [
        ("bank entries / trials", lambda r: f"{r.entries} / {r.trials}"),
        ("small one alone: p50 / max", lambda r: f"{r.alone_p50_ms} / {r.alone_max_ms} ms"),
        ("small one behind the big one: p50 / p90 / max", lambda r: f"{_q(r.small_ms, 50)} / {_q(r.small_ms, 90)} / {_q(r.small_ms, 100)} ms"),
        ("big one: p50 / max", lambda r: f"{_q(r.big_ms, 50)} / {_q(r.big_ms, 100)} ms"),
        ("small one answered first / answered inline", lambda r: f"**{r.small_first}** / {r.small_inline} of {r.trials}"),
        ("memd CPU time per trial: p50 / max", lambda r: f"{_q(r.memd_cpu_ms, 50)} / {_q(r.memd_cpu_ms, 100)} ms"),
    ]
    for name, f in rows:
        lines.append(f"| {name} | {f(by[False]) if False in by else '-'} | {f(by[True]) if True in by else '-'} |")
    lines.append(REPORT_END)
    return "\n".join(lines) + "\n"


@dataclass
class HolRuns:
    runs: list


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--entries", type=int, default=20_000)
    p.add_argument("--trials", type=int, default=20)
    add_report_args(p, ROOT / "RELIABILITY.md")
    args = p.parse_args(argv)
    runs = []
    for same in (False, True):
        with tempfile.TemporaryDirectory(prefix="skillmemo-hol-") as tmp:
            runs.append(run_hol(Path(args.workdir or tmp) / ("same" if same else "sep"), args.entries, args.trials, same))
    res = HolRuns(runs)
    return finish(res, lambda r, cmd: report_section(r.runs, cmd), "hol.py", argv, args.report, args.no_report,
                  REPORT_BEGIN, REPORT_END, all(r.ok() for r in runs))


if __name__ == "__main__":
    sys.exit(main())
