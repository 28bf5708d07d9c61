"""What ``PRAGMA quick_check`` costs when memd opens a 1e6-entry store.

Builds (once; reused when ``--workdir`` already holds it) a data directory with one bank of
``--entries`` entries (d=256, L=16, N=5, exact index: no IVF training in the figures), then
opens it ``--opens`` times with :class:`~skillmemo.memory_server.local.LocalMemory` and, on a
separate connection, times ``PRAGMA quick_check`` alone; the load is read next to each figure.

    .venv/bin/python bench/chaos/quickcheck.py --workdir /tmp/qc1e6      # writes RELIABILITY.md
    .venv/bin/python bench/chaos/quickcheck.py --entries 100000 --no-report
"""

from __future__ import annotations

import argparse
import os
import sqlite3
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from _report import add_report_args, finish  # a sibling module: bench/chaos is on sys.path when a drill runs

ROOT = Path(__file__).resolve().parents[2]
REPORT_BEGIN = "<!-- quickcheck:begin -->"
REPORT_END = "<!-- quickcheck:end -->"
D, N, L = 256, 5, 16
BATCH = 50_000


@dataclass
class QuickCheckResult:
    entries: int
    db_mb: float = 0.0
    build_s: float = 0.0
    quick_check_s: list = field(default_factory=list)  # PRAGMA quick_check alone, per open
    open_s: list = field(default_factory=list)  # LocalMemory(dir) as memd opens it (quick_check included)
    loads: list = field(default_factory=list)  # 1-min load at each open

    def ok(self) -> bool:
        return bool(self.open_s)


def build(data: Path, entries: int) -> float:
    from skillmemo.memory_server.local import LocalMemory
    from skillmemo.protocol.schema import BankSchema, Provenance

    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    mem = LocalMemory(str(data))
    mem.create_bank(BankSchema("big", D, N, L, "fs", capacity=entries, index="exact"))
    for a in tqdm(range(0, entries, BATCH), desc="build", unit="batch"):
        n = min(BATCH, entries - a)
        mem.insert("big", rng.normal(size=(n, D)).astype(np.float32),
                   rng.dirichlet(np.ones(N), size=(n, L)).astype(np.float32), Provenance("bench", "t", f"e{a}"), "fs")
    mem.close()
    (data / "BUILT").write_text(str(entries))
    return time.perf_counter() - t0


def run_quickcheck(workdir: Path, entries: int = 1_000_000, opens: int = 3) -> QuickCheckResult:
    from skillmemo.memory_server.local import LocalMemory

    data = workdir / "data"
    res = QuickCheckResult(entries)
    if not (data / "BUILT").exists() or (data / "BUILT").read_text() != str(entries):
        res.build_s = round(build(data, entries), 1)
    db = next(data.glob("*.sqlite"))
    res.db_mb = round(db.stat().st_size / 2**20, 1)
    for _ in tqdm(range(opens), desc="open", unit="open"):
        res.loads.append(round(os.getloadavg()[0], 2))
        conn = sqlite3.connect(db)
        t0 = time.perf_counter()
        assert conn.execute("PRAGMA quick_check(5)").fetchall() == [("ok",)]
        res.quick_check_s.append(round(time.perf_counter() - t0, 2))
        conn.close()
        t0 = time.perf_counter()
        mem = LocalMemory(str(data))
        res.open_s.append(round(time.perf_counter() - t0, 2))
        assert mem.stats("big")["entries"] == entries
        mem.close()
    return res


def report_section(r: QuickCheckResult, command: str) -> str:
    lines = [
        REPORT_BEGIN,
        f"Measured {time.strftime('%Y-%m-%d')} on this machine with `{command}` (load {', '.join(map(str, r.loads))} "
        f"at the opens; the file in the OS page cache):",
        "",
        "| quick_check at open | value |",
        "|---|---|",
        f"| entries / database size | {r.entries} / {r.db_mb:.0f} MB |",
        f"| `PRAGMA quick_check` alone, per open | {' / '.join(f'{x} s' for x in r.quick_check_s)} |",
        f"| LocalMemory open (as memd opens it), per open | {' / '.join(f'{x} s' for x in r.open_s)} |",
        REPORT_END,
    ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--entries", type=int, default=1_000_000)
    p.add_argument("--opens", type=int, default=3)
    add_report_args(p, ROOT / "RELIABILITY.md", "where the store is built (and reused when it is there); default a temp dir")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="skillmemo-quickcheck-") as tmp:
        res = run_quickcheck(Path(args.workdir or tmp), args.entries, args.opens)
    return finish(res, report_section, "quickcheck.py", argv, args.report, args.no_report, REPORT_BEGIN, REPORT_END, res.ok())


if __name__ == "__main__":
    sys.exit(main())
