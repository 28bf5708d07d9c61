"""Import-replay drill: ``skillmemo-mem import`` run again, or cut short and run again, stores
each entry of the file exactly once.

A real memd holds a bank of ``--entries`` entries (several robots; some batches share one
provenance record, as a batch insert with one ``Provenance`` stores them); it is exported to
MCAP and then imported with the CLI (``skillmemo-mem import FILE --as copy``):

* replays: the same file imported ``--replays`` times into the copy, and once into the
  original bank itself; the entry count after each must be the file's;
* cut short: ``--cuts`` times, a fresh copy is imported and the import is stopped once the copy
  holds a random number of entries, by SIGKILL of the CLI or by kill -9 of memd (restarted on
  its directory), then run again until it exits 0;
* after all of it every bank holds each entry of the file exactly once: compared by identity
  (key, value, robot, task, episode, created), no entry missing, none twice.

    .venv/bin/python bench/chaos/import_replay.py            # rewrites its section of RELIABILITY.md
    .venv/bin/python bench/chaos/import_replay.py --entries 2000 --cuts 2 --no-report

``tests/chaos/test_import_replay.py`` runs a short variant.
"""

from __future__ import annotations

import argparse
import random
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from _report import finish, load_average  # a sibling module: bench/chaos is on sys.path when a drill runs

ROOT = Path(__file__).resolve().parents[2]
D, N, L = 16, 4, 8
REPORT_BEGIN = "<!-- import:begin -->"
REPORT_END = "<!-- import:end -->"


@dataclass
class ImportResult:
    entries: int
    replays: int
    cuts: int
    counts_after_replays: list[int] = field(default_factory=list)  # the copy, after each import
    count_into_original: int = 0  # the original bank after importing its own export
    cut_by: list[str] = field(default_factory=list)  # "cli" or "memd", per cut
    cut_at_entries: list[int] = field(default_factory=list)  # entries in the copy when it was cut
    runs_to_finish: list[int] = field(default_factory=list)  # imports run after the cut until rc 0
    missing: int = 0  # entries of the file absent from a bank, over all banks checked
    duplicates: int = 0  # extra copies, over all banks checked
    banks_checked: int = 0
    load: str = ""
    seconds: float = 0.0

    def ok(self) -> bool:
        return (self.entries > 0 and all(c == self.entries for c in self.counts_after_replays)
                and self.count_into_original == self.entries and self.missing == 0 and self.duplicates == 0
                and len(self.runs_to_finish) == self.cuts)


def _cli(endpoint: str, *args: str) -> list[str]:
    exe = shutil.which("skillmemo-mem") or str(Path(sys.executable).with_name("skillmemo-mem"))
    return [exe, "--connect", endpoint, "--timeout", "20", *args]


def _identities(mem, bank: str) -> Counter:
    from skillmemo.memory_server.bank_io import entry_identity

    out, offset = Counter(), 0
    while page := mem.entries(bank, offset=offset, limit=500, with_arrays=True):
        out.update(entry_identity(e.key, e.value, e.provenance) for e in page)
        offset += len(page)
    return out


def run(workdir: Path, entries: int = 20_000, replays: int = 3, cuts: int = 6, seed: int = 0) -> ImportResult:
    from skillmemo.memory_server.bank_io import export_bank
    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.protocol.errors import MemoryRejected
    from skillmemo.protocol.schema import BankSchema, Provenance

    t0 = time.monotonic()
    rnd = random.Random(seed)
    rng = np.random.default_rng(seed)
    res = ImportResult(entries, replays, cuts)
    memd = MemdProcess(workdir / "data", log_path=workdir / "memd.log")
    memd.start(wait=60)
    try:
        c = memd.client(timeout=30)
        c.create_bank(BankSchema("orig", D, N, L, "fs", capacity=max(entries, 1000)))
        done = 0
        while done < entries:
            b = min(int(rng.integers(1, 200)), entries - done)
            k = rng.normal(size=(b, D))  # (B, d)
            v = rng.dirichlet(np.ones(N), size=(b, L))  # (B, L, N)
            robot = f"robot-{done % 7}"
            prov = Provenance(robot, "t", f"ep{done}") if done % 3 == 0 else [Provenance(robot, "t", f"ep{done + i}") for i in range(b)]
            c.insert("orig", k, v, prov, "fs")
            done += b
        f = workdir / "orig.mcap"
        export_bank(c, "orig", f)
        want = _identities(c, "orig")

        def check(bank: str) -> None:
            got = _identities(memd.client(timeout=30), bank)
            res.banks_checked += 1
            res.missing += sum((want - got).values())
            res.duplicates += sum((got - want).values())

        for _ in range(replays):
            p = subprocess.run(_cli(memd.endpoint, "import", str(f), "--as", "copy"), capture_output=True, text=True, timeout=600)
            if p.returncode != 0:
                raise RuntimeError(f"import failed: {p.stderr[-2000:]}")
            res.counts_after_replays.append(memd.client(timeout=30).stats("copy")["entries"])
        check("copy")
        p = subprocess.run(_cli(memd.endpoint, "import", str(f)), capture_output=True, text=True, timeout=600)
        if p.returncode != 0:
            raise RuntimeError(f"import into the original failed: {p.stderr[-2000:]}")
        res.count_into_original = memd.client(timeout=30).stats("orig")["entries"]

        for i in range(cuts):
            bank = f"cut{i}"
            how = "cli" if i % 2 == 0 else "memd"
            res.cut_by.append(how)
            proc = subprocess.Popen(_cli(memd.endpoint, "import", str(f), "--as", bank), stdout=subprocess.DEVNULL,
                                    stderr=subprocess.DEVNULL)
            target = rnd.randrange(1, entries)  # cut once the copy holds at least this many entries
            watch = memd.client(timeout=5)
            at = 0
            while proc.poll() is None and at < target:
                time.sleep(0.01)
                try:
                    at = watch.stats(bank)["entries"]
                except MemoryRejected:  # unknown_bank: not created yet
                    at = 0
            if how == "cli":
                proc.kill()
                proc.wait()
            else:
                memd.kill()
                proc.wait(120)
                memd.start(wait=60)
            res.cut_at_entries.append(at)
            runs = 0
            while True:
                runs += 1
                p = subprocess.run(_cli(memd.endpoint, "import", str(f), "--as", bank), capture_output=True, text=True, timeout=600)
                if p.returncode == 0 or runs >= 5:
                    break
            res.runs_to_finish.append(runs)
            check(bank)
        check("orig")
    finally:
        memd.close()
    res.load = load_average()
    res.seconds = round(time.monotonic() - t0, 1)
    return res


def report_section(r: ImportResult, command: str) -> str:
    cuts = ", ".join(f"{b} at {n}" for b, n in zip(r.cut_by, r.cut_at_entries)) or "-"
    lines = [
        REPORT_BEGIN,
        f"Measured {time.strftime('%Y-%m-%d')} on this machine with `{command}` ({r.load}):",
        "",
        "| import replay | value |",
        "|---|---|",
        f"| entries in the exported bank | {r.entries} |",
        f"| entries in the copy after each of {r.replays} imports of the same file | **{' / '.join(map(str, r.counts_after_replays))}** |",
        f"| entries in the original bank after importing its own export into it | **{r.count_into_original}** |",
        f"| imports cut short (by, at entries) / runs until rc 0 | {cuts} / {', '.join(map(str, r.runs_to_finish)) or '-'} |",
        f"| banks checked entry by entry / entries missing / stored twice | {r.banks_checked} / **{r.missing} / {r.duplicates}** |",
        f"| wall time | {r.seconds} s |",
        REPORT_END,
    ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--entries", type=int, default=20_000, help="entries in the exported bank (default 20000)")
    p.add_argument("--replays", type=int, default=3, help="imports of the same file into one bank (default 3)")
    p.add_argument("--cuts", type=int, default=6, help="imports cut short (CLI or memd killed), then re-run (default 6)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--report", default=str(ROOT / "RELIABILITY.md"), help="file whose measured section is rewritten")
    p.add_argument("--no-report", action="store_true", help="print the results only")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="skillmemo-import-") as tmp:
        res = run(Path(tmp), args.entries, args.replays, args.cuts, args.seed)
    return finish(res, report_section, "import_replay.py", argv, args.report, args.no_report, REPORT_BEGIN, REPORT_END, res.ok())


if __name__ == "__main__":
    sys.exit(main())
